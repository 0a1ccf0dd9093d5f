"""The ``sirf match`` contract on small meshes: file ids as given, bad inputs, nothing partial."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer.cli import main

pytestmark = pytest.mark.filterwarnings("ignore::sirf_viewer.engine.geometry.mesh.MeshWarning")


def _write_off(path, V, F):
    with open(path, "w") as handle:
        handle.write(f"OFF\n{len(V)} {len(F)} 0\n")
        np.savetxt(handle, V, fmt="%.9f")
        np.savetxt(handle, np.column_stack([np.full(len(F), 3), F]), fmt="%d")


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """Source with an unreferenced vertex at file id 0 and a vertex-permuted target."""
    folder = tmp_path_factory.mktemp("meshes")
    V, F = icosphere(2)
    V = V * np.array([1.4, 1.0, 0.7])
    V = V * (1.0 + 0.3 * np.exp(-6 * np.sum((V - [1.0, 0.5, 0.2]) ** 2, axis=1)))[:, None]
    src = folder / "src.off"
    _write_off(src, np.vstack([[5.0, 5.0, 5.0], V]), F + 1)
    perm = np.random.default_rng(0).permutation(len(V))
    tgt = folder / "tgt.off"
    _write_off(tgt, V[perm], np.argsort(perm)[F])
    tiny = folder / "tiny.off"
    _write_off(tiny, V[:4] * 0 + np.eye(4, 3), np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]]))
    return {"src": str(src), "tgt": str(tgt), "tiny": str(tiny), "n": len(V), "perm": perm, "folder": folder}


def _match(meshes, out, *options: str) -> int:
    """``sirf match SRC TGT -o OUT OPTIONS...``; the exit code."""
    return main(["match", meshes["src"], meshes["tgt"], "-o", str(out), *options])


def _read_map(path):
    return np.loadtxt(path, dtype=np.int64, ndmin=2)


def test_match_writes_file_ids(meshes, tmp_path):
    out = tmp_path / "map.txt"
    assert _match(meshes, out, "--descriptor", "sihks", "--samples", "20") == 0
    pairs = _read_map(out)
    assert pairs.shape == (20, 2)
    assert pairs[:, 0].min() >= 1 and pairs[:, 0].max() <= meshes["n"]  # never the unreferenced file vertex 0
    assert len(set(pairs[:, 0].tolist())) == 20
    assert pairs[:, 1].min() >= 0 and pairs[:, 1].max() < meshes["n"]


def test_source_vertices_are_matched_exactly(meshes, tmp_path):
    ids = tmp_path / "ids.txt"
    ids.write_text("5\n17\n# a comment\n3\n")
    out = tmp_path / "map.txt"
    assert _match(meshes, out, "--descriptor", "sihks", "--samples", "10", "--source-vertices", str(ids)) == 0
    assert _read_map(out)[:, 0].tolist() == [5, 17, 3]


def test_refined_gives_every_source_vertex(meshes, tmp_path):
    out = tmp_path / "map.txt"
    assert _match(meshes, out, "--descriptor", "sihks", "--method", "refined", "--samples", "100") == 0
    pairs = _read_map(out)
    assert sorted(pairs[:, 0].tolist()) == list(range(1, meshes["n"] + 1))
    # the target is an exact permuted copy: the refined map should find most vertices exactly
    truth = np.argsort(meshes["perm"])[pairs[:, 0] - 1]
    assert np.mean(pairs[:, 1] == truth) > 0.9


def test_verbose_reports_the_refinement_check(meshes, tmp_path, capsys):
    out = tmp_path / "map.txt"
    assert _match(meshes, out, "--descriptor", "sihks", "--method", "refined", "--samples", "100", "--verbose") == 0
    text = capsys.readouterr().out
    assert "refinement check: gross distortion" in text
    scores = text.split("scores: ")[1].split(";")[0]
    assert "seed" in scores and "zoomout" in scores
    kept = text.split("kept: ")[1].split()[0]
    assert kept in scores
    # the exact copy keeps its orientation, and it is near-isometric
    assert "orientation: seed consistency " in text and "kept map +" in text and "(near-isometric)" in text
    assert "smoothing: not run (near-isometric shapes)" in text


def test_verbose_line_of_the_smoothing_says_which_map_was_kept():
    from sirf_viewer.cli.match import describe_smoothing

    report = {"ran": True, "score_before": 0.08, "score_after": 0.01, "kept": True}
    assert describe_smoothing(report).endswith("0.0800 before, 0.0100 after: smoothed map kept")
    report.update(score_after=0.09, kept=False)
    assert describe_smoothing(report).endswith("0.0900 after: refined map kept as it was")
    assert describe_smoothing({"ran": False, "skipped": "near-isometric"}).endswith("(near-isometric shapes)")
    assert "dense extension" in describe_smoothing({"ran": False, "skipped": "seed kept"})


def test_verbose_line_of_the_seed_rivals_names_the_kept_map():
    from sirf_viewer.cli.match import describe_quality, describe_seed_rivals

    rivals = {"seed_score": 0.1367, "scores": {"zoomout": 0.1139, "reoriented": 0.0426}, "kept": "reoriented"}
    rivals["orientations"] = {"zoomout": 0.42, "reoriented": 0.399}
    line = describe_seed_rivals(rivals)
    assert line.startswith("seed rivals: gross distortion of the seed 0.1367; finished candidates (orientation): ")
    assert line.endswith("zoomout 0.1139 (+0.42), reoriented 0.0426 (+0.40): reoriented kept")
    assert describe_seed_rivals(dict(rivals, kept="seed")).endswith(": seed kept")
    quality = {"criterion": "c", "scores": {"seed": 0.1}, "kept": "reoriented", "seed_rivals": rivals}
    assert line in describe_quality(quality)


def test_verbose_line_of_the_mirrored_parts_says_what_was_flipped():
    from sirf_viewer.cli.match import describe_mirrored_parts

    taken = {"parts": [0.1, 0.05], "scores": [0.03, 0.06], "flipped": 0.1}
    last = {"parts": [0.05], "scores": [0.04], "flipped": None}
    report = {"score_before": 0.07, "score_after": 0.03, "flipped": 0.1, "rounds": [taken, last]}
    line = describe_mirrored_parts(report)
    assert line.startswith("mirrored parts: 1 part(s) flipped to their mirror image (10.0% of the source vertices")
    assert line.endswith("3 tried), gross distortion 0.0700 -> 0.0300")
    report.update(rounds=[last], flipped=0.0, score_after=0.07)
    assert describe_mirrored_parts(report).endswith(
        "1 unoriented part(s) tried, none flipped (none lowered the gross distortion)"
    )
    report.update(rounds=[{"parts": [], "scores": [], "flipped": None}])
    assert describe_mirrored_parts(report) == "mirrored parts: no part of the map reads unoriented"


def _fails(args, capsys, out, needle):
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".tmp-")]


def test_bad_mesh(meshes, tmp_path, capsys):
    bad = tmp_path / "bad.off"
    bad.write_text("OFF\n3 1 0\n0 0 0\n")
    out = tmp_path / "map.txt"
    _fails(["match", str(bad), meshes["tgt"], "-o", str(out), "--descriptor", "sihks"], capsys, out, "bad.off")


def test_empty_and_out_of_range_source_vertices(meshes, tmp_path, capsys):
    out = tmp_path / "map.txt"
    cases = {
        "empty.txt": ("\n", "empty.txt"),
        "far.txt": ("3\n100000\n", "out of range"),
        "removed.txt": ("0\n", "removed"),
    }
    for name, (text, said) in cases.items():  # removed.txt: the unreferenced vertex 0 of the file
        ids = tmp_path / name
        ids.write_text(text)
        args = ["--descriptor", "sihks", "--samples", "10", "--source-vertices", str(ids)]
        _fails(["match", meshes["src"], meshes["tgt"], "-o", str(out), *args], capsys, out, said)


def test_target_smaller_than_samples(meshes, tmp_path, capsys):
    out = tmp_path / "map.txt"
    # the tiny mesh has too few vertices for any descriptor: refused with the minimum stated
    _fails(
        ["match", meshes["src"], meshes["tiny"], "-o", str(out), "--descriptor", "sihks", "--samples", "20"],
        capsys,
        out,
        "at least 100",
    )


def test_dictionary_that_does_not_fit(meshes, tmp_path, capsys):
    from sirf_viewer.engine.coding.dictionary_file import save_dictionary
    from sirf_viewer.engine.coding.sisc import Dictionary

    rng = np.random.default_rng(0)
    atoms = rng.standard_normal((8, 3, 16, 3))  # Nr = 3 rings: the paper's rings are 4
    atoms /= np.linalg.norm(atoms, axis=(2, 3), keepdims=True)
    path = tmp_path / "dict.npz"
    save_dictionary(
        path,
        Dictionary(
            atoms=atoms, lam=0.1, n_samples=80, mean=np.zeros(8), scale=np.ones(8), rho=2.0, history=np.zeros((8, 1))
        ),
    )
    out = tmp_path / "map.txt"
    _fails(
        ["match", meshes["src"], meshes["tgt"], "-o", str(out), "--dictionary", str(path), "--samples", "10"],
        capsys,
        out,
        "n_rings",
    )


def test_existing_output_survives_a_failure(meshes, tmp_path, capsys):
    out = tmp_path / "map.txt"
    out.write_text("keep me\n")
    assert (
        main(["match", meshes["src"], meshes["tiny"], "-o", str(out), "--descriptor", "sihks", "--samples", "20"]) == 2
    )
    assert out.read_text() == "keep me\n"


@pytest.mark.slow
def test_tosca_pair_refined_beats_raw(tosca_dir):
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.data.datasets import TOSCADataset
    from sirf_viewer.engine.matching.dataset_eval import ShapeCache, evaluate_pair
    from sirf_viewer.engine.matching.pipeline import MatchOptions

    ds = TOSCADataset.open(tosca_dir)
    a, b = ds.pairs()[0]
    records = evaluate_pair(
        ds,
        ShapeCache(ds, ShapeAnalysis.from_file, 0),
        a,
        b,
        [("sihks", "raw"), ("sihks", "refined")],
        MatchOptions(n_samples=300),
    )
    raw, refined = records
    assert raw["n"] == 300 and refined["n"] > 4000
    for rec in records:
        assert 0 <= rec["within"] <= rec["within_mirror"] <= 1
        assert rec["mean_error_mirror"] <= rec["mean_error"]
    assert refined["within"] > raw["within"]


def test_eval_pair_selection_offset_and_bad_values(tosca_dir):
    from sirf_viewer.cli import CliError
    from sirf_viewer.cli.eval import select_pairs, side_arguments
    from sirf_viewer.engine.data.datasets import TOSCADataset

    ds = TOSCADataset.open(tosca_dir)
    everything = ds.pairs()
    assert select_pairs(ds, None, 24, None, 12) == everything[12::24]
    assert not set(select_pairs(ds, None, 24, None, 12)) & set(select_pairs(ds, None, 24, None))
    with pytest.raises(CliError, match="--offset"):
        select_pairs(ds, None, 1, None, -1)
    with pytest.raises(CliError, match="--side-functions"):
        side_arguments(-2)
    assert side_arguments(0)["sides"].n_functions == 0 and side_arguments(None) == {}


@pytest.mark.slow
def test_eval_in_two_jobs_gives_the_same_report(tosca_dir, tmp_path, capsys, monkeypatch):
    import csv

    from sirf_viewer.engine.matching import dataset_eval

    monkeypatch.setattr(dataset_eval, "PAIRS_PER_TASK", 1)  # three tasks over the two processes
    args = ["eval", str(tosca_dir), "--limit", "3", "--descriptors", "sihks", "--methods", "raw", "--samples", "150"]

    def rows(folder):
        with open(folder / "pairs.csv") as handle:
            return [row[:-1] for row in csv.reader(handle)]  # all but the seconds

    assert main(args + ["-o", str(tmp_path / "one")]) == 0
    assert main(args + ["--jobs", "2", "-o", str(tmp_path / "two")]) == 0
    assert len(rows(tmp_path / "one")) == 4 and rows(tmp_path / "one") == rows(tmp_path / "two")
    err = capsys.readouterr().err
    assert "[3/3]" in err
    header, first = rows(tmp_path / "one")[:2]
    row = dict(zip(header, first))  # each progress line carries the pair's scores, mean errors included
    expected = f"{float(row['within_0.15']):.3f} / {float(row['mean_error']):.4f}"
    assert f"{row['source']}-{row['target']}: sihks/raw {expected} (" in err
    assert main(args + ["--jobs", "0", "-o", str(tmp_path / "bad")]) == 2
    assert "argument --jobs: must be a whole number in 1..256" in capsys.readouterr().err


def test_eval_progress_marks_the_orientation_decisions():
    from sirf_viewer.cli.eval import orientation_marks

    assert orientation_marks({"quality": {"orientation": {"mirrored": False, "unoriented": False}}}) == ""
    assert orientation_marks({"quality": {"orientation": {"mirrored": True}}}) == " [mirror image kept]"
    assert orientation_marks({"quality": {"orientation": {"unoriented": True}}}) == " [unoriented: seed kept]"
    assert orientation_marks({}) == ""
    smoothed = {"quality": {"orientation": {"mirrored": True}, "smoothing": {"ran": True, "kept": True}}}
    assert orientation_marks(smoothed) == " [mirror image kept] [smoothed]"
    assert orientation_marks({"quality": {"smoothing": {"ran": False, "skipped": "near-isometric"}}}) == ""
    rounds = [{"flipped": 0.1}, {"flipped": 0.05}, {"flipped": None}]
    flipped = {"quality": {"smoothing": {"ran": True, "kept": True}, "mirrored_parts": {"rounds": rounds}}}
    assert orientation_marks(flipped) == " [smoothed] [2 parts flipped]"
    flipped["quality"]["mirrored_parts"]["rounds"] = rounds[1:]
    assert orientation_marks(flipped) == " [smoothed] [1 part flipped]"


def test_verbose_lines_name_every_orientation_decision():
    from sirf_viewer.cli.match import describe_quality

    quality = {"criterion": "gross distortion", "scores": {"seed": 0.1, "zoomout": 0.05}, "kept": "seed"}
    orientation = {"seed_consistency": 0.01, "mirror_consistency": 0.02, "orientation": 0.07}
    orientation.update(seed_distortion=0.25, near_isometric=False, unoriented=True)
    orientation.update(other_orientation=-0.1, mirrored=False)
    text = "\n".join(describe_quality({**quality, "orientation": orientation}))
    assert "the seed's map kept" in text and "0.250 (not near-isometric)" in text
    assert "the seed's dense extension kept" in text
    orientation.update(unoriented=False, mirrored=True)
    text = "\n".join(describe_quality({**quality, "orientation": orientation}))
    assert "the mirror image's map kept" in text and "dense extension" not in text


DEMO = Path(__file__).resolve().parents[1] / "sirf_viewer" / "assets"


def test_proxy_sizes_are_checked_before_any_work(tmp_path, capsys, monkeypatch):
    from sirf_viewer.engine.api import shape

    def no_decimation(*args, **kwargs):
        raise AssertionError("refused options must not decimate")

    monkeypatch.setattr(shape, "decimated_proxy", no_decimation)
    out = tmp_path / "map.txt"
    pair = ["match", str(DEMO / "demo_a.off"), str(DEMO / "demo_b.off"), "-o", str(out)]
    _fails([*pair, "--max-vertices", "500"], capsys, out, "at least 2000")
    _fails([*pair, "--max-vertices", "3000", "--proxy-vertices", "4000"], capsys, out, "above --max-vertices 3000")
    _fails(
        [*pair, "--max-vertices", "3000", "--proxy-vertices", "2500", "--samples", "2600"],
        capsys,
        out,
        "demo_a.off: 4713 vertices are matched on a copy of --proxy-vertices 2500, fewer than --samples 2600",
    )


@pytest.mark.slow
def test_verbose_says_when_the_meshes_were_matched_on_decimated_copies(tmp_path, capsys):
    out = tmp_path / "map.txt"
    pair = ["match", str(DEMO / "demo_a.off"), str(DEMO / "demo_b.off"), "-o", str(out), "--samples", "200", "-v"]
    assert main([*pair, "--max-vertices", "3000", "--proxy-vertices", "2500"]) == 0
    said = capsys.readouterr().out
    assert "matched on 2501 and 2501 vertices (a mesh above --max-vertices 3000 is decimated)" in said
    assert "proxy" in said.splitlines()[0]  # the stage's time in the summary line
    pairs = _read_map(out)
    assert pairs.shape == (200, 2) and pairs.max() < 4713
    assert main([*pair, "--max-vertices", "0"]) == 0
    assert "matched on" not in capsys.readouterr().out


CRASH_MESH = Path(__file__).resolve().parents[2] / "shared" / "data" / "crash_repro" / "shrec07_302.off"


@pytest.mark.slow
@pytest.mark.shared
def test_a_25k_mesh_is_matched_through_its_copy_with_worker_processes(tmp_path, capsys, monkeypatch):
    """The crash mesh (25125 vertices, above --max-vertices) matched to itself as a user runs it."""
    if not CRASH_MESH.is_file():
        pytest.skip("../shared/data/crash_repro is absent")
    from sirf_viewer.engine.parallel import pool

    monkeypatch.setenv("SIRF_RING_PROCESSES", "2")  # as the sirf command: decimations in the workers
    out = tmp_path / "map.txt"
    try:
        assert main(["match", str(CRASH_MESH), str(CRASH_MESH), "-o", str(out), "--method", "refined", "-v"]) == 0
    finally:
        pool.shutdown_pool()
    assert "matched on 8001 and 8001 vertices" in capsys.readouterr().out
    pairs = _read_map(out)
    assert pairs.shape == (25125, 2)
    assert (
        np.mean(pairs[:, 0] == pairs[:, 1]) > 0.6
    )  # the lifted self-match: 0.81 (0.40 by nearest copy vertices alone)


def test_verbose_line_of_a_raw_match_says_how_its_sides_were_made_one():
    from sirf_viewer.cli.match import describe_quality

    sides = {"kept_share": 0.812, "consistency": (0.151, 0.012), "in_doubt": False, "kept": "one-sided"}
    (line,) = describe_quality({"raw_sides": sides})
    assert "0.812 of the raw matches kept" in line and "+0.151, its mirror image +0.012: one-sided kept" in line
    agreement = {"one-sided": 0.12, "one-sided, mirrored": 0.64, "as matched": 0.3, "as matched, mirrored": 0.5}
    sides.update(in_doubt=True, reference_agreement=agreement, kept="one-sided, mirrored")
    (line,) = describe_quality({"raw_sides": sides})
    assert "in doubt" in line and "one-sided 0.120, one-sided, mirrored 0.640" in line
    assert line.endswith("; one-sided, mirrored kept")
