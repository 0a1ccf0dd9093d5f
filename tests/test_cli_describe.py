"""`sirf describe`: the file it writes, and one readable error line for bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import ASSETS
from sirf_viewer.cli import main


def test_describe_writes_points_rings_and_descriptors(tmp_path, capsys):
    out = tmp_path / "demo.npz"
    assert main(["describe", str(ASSETS / "demo_a.off"), "--points", "40", "--seed", "3", "-o", str(out)]) == 0
    data = np.load(out)
    meta = json.loads(str(data["metadata"]))
    assert meta["points"] == 40 and meta["n_rings"] == 4 and meta["n_samples"] == 80
    assert data["points"].shape == (40,) and len(set(data["points"].tolist())) == 40
    assert data["ring_positions"].shape == (40, 4, 80, 3)
    assert data["ring_barycentric"].shape == (40, 4, 80, 3)
    assert data["ring_descriptors"].shape == (40, 4, 80, 8)
    ok = data["ring_status"] <= 1
    assert ok.sum() == meta["rings_ok"] > 30
    assert np.isfinite(data["ring_descriptors"][ok]).all()
    np.testing.assert_allclose(data["ring_barycentric"][ok].sum(axis=-1), 1.0, atol=1e-9)
    # the same seed gives the same file contents
    again = tmp_path / "again.npz"
    main(["describe", str(ASSETS / "demo_a.off"), "--points", "40", "--seed", "3", "-o", str(again)])
    np.testing.assert_array_equal(np.load(again)["ring_descriptors"], data["ring_descriptors"])


@pytest.mark.parametrize(
    "args, message",
    [
        (["missing.off"], "no such file"),
        ([str(ASSETS / "demo_a.off"), "--points", "999999"], "more than the mesh"),
        ([str(ASSETS / "demo_a.off"), "--radius", "-1"], "--radius"),
    ],
)
def test_describe_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "out.npz"
    assert main(["describe", *args, "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and err[0].startswith("sirf describe: error:")
    assert not out.exists() and list(tmp_path.iterdir()) == []
