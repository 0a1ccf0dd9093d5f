"""Data sets and demo shapes: TOSCA-style collections with ground truth, the procedural demo pair."""
