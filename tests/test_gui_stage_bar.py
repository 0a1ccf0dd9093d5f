"""The panel's texts: which progress bar shows each engine stage, and the status after a match."""

import pytest

pytest.importorskip("PySide6")

from sirf_viewer.gui.panel import STAGES, stage_bar  # noqa: E402


@pytest.mark.parametrize(
    ("stage", "bar"),
    [
        ("proxy", "descriptors"),
        ("rings", "descriptors"),
        ("AGD", "descriptors"),
        ("coding", "coding"),
        ("dictionary l=3", "dictionary"),
        ("refining", "matching"),
        ("something new", "matching"),
    ],
)
def test_each_engine_stage_has_its_bar(stage: str, bar: str) -> None:
    assert stage_bar(stage) == bar and bar in STAGES


def test_the_match_status_names_the_decimated_copies_when_there_were_some() -> None:
    from sirf_viewer.gui.panel import match_status

    assert match_status("sirf", "refined", None) == "matched: sirf refined"
    assert match_status("sirf", "raw", (8001, 7998)) == "matched: sirf raw (on copies of 8001 / 7998 vertices)"
