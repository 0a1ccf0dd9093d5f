"""Atomic CLI outputs get the usual file mode (0666 / 0777 minus the umask), read without a race."""

from __future__ import annotations

import os
import stat

import pytest

from sirf_viewer.cli._io import atomic_folder, atomic_path, current_umask


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield 0o027
    os.umask(old)


def test_current_umask_reads_the_mask_without_changing_it(umask_027):
    assert current_umask() == 0o027
    assert current_umask() == 0o027  # still the same: reading did not reset it


def test_an_atomic_file_gets_0666_minus_the_umask(tmp_path, umask_027):
    target = tmp_path / "map.txt"
    with atomic_path(target) as tmp:
        with open(tmp, "w") as out:
            out.write("1\n")
    assert stat.S_IMODE(target.stat().st_mode) == 0o640
    assert [p.name for p in tmp_path.iterdir()] == ["map.txt"]


def test_an_atomic_folder_gets_0777_minus_the_umask(tmp_path, umask_027):
    target = tmp_path / "report"
    with atomic_folder(target) as tmp:
        (tmp_path / tmp / "a.csv").write_text("x\n")
    assert stat.S_IMODE(target.stat().st_mode) == 0o750
    assert (target / "a.csv").read_text() == "x\n"
