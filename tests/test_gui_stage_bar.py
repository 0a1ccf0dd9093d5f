"""Which progress bar of the panel shows each engine stage (the decimated copy counts as preparation)."""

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
