"""The CLI fuzzed as a hostile user would (issue 16): every bad input is one line, exit 2.

For each hostile file of :mod:`hostile_files` and each command that reads meshes, and for
bad values of every option of the 8 commands: exit status 2, exactly one stderr line that
names the file or the option, no traceback, no output and no temporary file left behind,
and the input file unchanged. The commands run in-process through ``main(argv)``; a few
cases run as a subprocess where the exit status and the absence of a traceback must be
shown end to end. The slow part (accepted odd files computed in full, memory refusals in
a subprocess) is marked ``slow``.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import hostile_files as hf
from conftest import ASSETS, REPO_ROOT, icosphere
from sirf_viewer.cli import main

MESH_COMMANDS = ("describe", "learn", "match-source", "match-target", "render", "eval", "sweep")


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "-"


@pytest.fixture(scope="session")
def hostile(tmp_path_factory) -> dict[str, Path]:
    files = hf.write_all(tmp_path_factory.mktemp("hostile"))
    good = hf.write_off(files["coff_rgba.off"].parent / "good.off", *icosphere(3))
    files["good.off"] = good
    return files


@pytest.fixture(scope="session")
def digests(hostile) -> dict[str, str]:
    return {name: _digest(path) for name, path in hostile.items()}


def _tosca(folder: Path, good: Path, bad: Path) -> Path:
    """A TOSCA-layout data set with one pair: the good mesh and the hostile one."""
    mesh_dir = folder / "vtx_5k"
    (mesh_dir / "corres").mkdir(parents=True)
    (mesh_dir / "good0.off").write_bytes(good.read_bytes())
    (mesh_dir / "bad0.off").write_bytes(bad.read_bytes())
    for name in ("good0", "bad0"):
        (mesh_dir / "corres" / f"{name}.vts").write_text("1\n2\n3\n")
    (folder / "test_pairs.txt").write_text("good0\tbad0\n")
    return folder


def _argv(command: str, mesh: Path, good: Path, out_dir: Path) -> tuple[list[str], Path]:
    if command == "describe":
        out = out_dir / "out.npz"
        return ["describe", str(mesh), "--points", "10", "-o", str(out)], out
    if command == "learn":
        out = out_dir / "dict.npz"
        return ["learn", str(good), str(mesh), "--points", "10", "--iterations", "1", "--quiet", "-o", str(out)], out
    if command == "match-source":
        out = out_dir / "map.txt"
        return ["match", str(mesh), str(good), "--descriptor", "sihks", "--samples", "10", "-o", str(out)], out
    if command == "match-target":
        out = out_dir / "map.txt"
        return ["match", str(good), str(mesh), "--descriptor", "sihks", "--samples", "10", "-o", str(out)], out
    if command == "render":
        out = out_dir / "fig.png"
        return ["render", str(mesh), "--descriptor", "none", "-o", str(out)], out
    if command in ("eval", "sweep"):
        data = _tosca(out_dir.parent / f"data-{command}", good, mesh)
        out = out_dir / "report"
        extra = (
            ["--descriptors", "sihks", "--methods", "raw"]
            if command == "eval"
            else ["--radii", "0.08", "--skip", "bases", "--methods", "raw", "--every", "1"]
        )
        return [command, str(data), "--samples", "10", *extra, "-o", str(out)], out
    raise AssertionError(command)


def _assert_one_line(capsys, command: str, needles: list[str]) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"sirf {command}: error: "), lines[0]
    assert "Traceback" not in err
    for needle in needles:
        assert needle.lower() in lines[0].lower(), (needle, lines[0])
    return lines[0]


def _no_leftovers(folder: Path) -> None:
    left = [p for p in folder.rglob("*")]
    assert left == [], left


@pytest.mark.parametrize("command", MESH_COMMANDS)
@pytest.mark.parametrize("name", sorted(hf.REFUSED))
def test_hostile_mesh_is_one_line_and_leaves_nothing(hostile, digests, tmp_path, capsys, command, name):
    if command in ("eval", "sweep") and not name.endswith(".off"):
        pytest.skip("TOSCA-layout data sets hold .off meshes")
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    argv, out = _argv(command, hostile[name], hostile["good.off"], out_dir)
    assert main(argv) == 2
    cmd = argv[0]
    shown = name if command not in ("eval", "sweep") else "bad0.off"
    _assert_one_line(capsys, cmd, [shown, hf.REFUSED[name]])
    assert not out.exists()
    _no_leftovers(out_dir)
    assert _digest(hostile[name]) == digests[name]


def test_batch_records_each_hostile_mesh_as_one_failure_line(hostile, tmp_path, capsys):
    """batch goes on past bad meshes: exit 1, each file's one-line reason in failures.csv."""
    data = tmp_path / "data"
    data.mkdir()
    names = sorted(n for n in hf.REFUSED if n.endswith(".off"))
    for name in names:
        (data / name).write_bytes(hostile[name].read_bytes())
    cache = tmp_path / "cache"
    code = main(
        ["batch", str(data), "-o", str(cache), "--no-dictionary", "--points", "10", "--workers", "1", "--no-progress"]
    )
    assert code == 1
    assert "Traceback" not in capsys.readouterr().err
    rows = {line.split(",", 1)[0]: line for line in (cache / "failures.csv").read_text().splitlines()[1:]}
    for name in names:
        row = next(r for f, r in rows.items() if f.endswith(name))
        assert hf.REFUSED[name].lower() in row.lower(), row


def test_learn_never_writes_a_dictionary_with_nan_atoms(hostile, tmp_path, capsys):
    out = tmp_path / "d.npz"
    assert main(["learn", str(hostile["good.off"]), "--lam", "inf", "-o", str(out)]) == 2
    _assert_one_line(capsys, "learn", ["--lam"])
    assert not out.exists()


# ------------------------------------------------------------------ options

OPTION_CASES = [
    # (argv with {good}, {out}, the option named in the line)
    ("describe {good} -o {out}/a.npz --seed -1", "--seed"),
    ("describe {good} -o {out}/a.npz --points 0", "--points"),
    ("describe {good} -o {out}/a.npz --rings 1e6", "--rings"),
    ("describe {good} -o {out}/a.npz --samples 2", "--samples"),
    ("describe {good} -o {out}/a.npz --radius nan", "--radius"),
    ("describe {good} -o {out}/a.npz --radius 0.9", "--radius"),
    ("learn {good} -o {out}/a.npz --seed -1", "--seed"),
    ("learn {good} -o {out}/a.npz --max-train -5", "--max-train"),
    ("learn {good} -o {out}/a.npz --bases inf", "--bases"),
    ("learn {good} -o {out}/a.npz --lam inf", "--lam"),
    ("learn {good} -o {out}/a.npz --lam -1", "--lam"),
    ("learn {good} -o {out}/a.npz --iterations 0", "--iterations"),
    ("learn {good} -o {out}/a.npz --q 0", "--q"),
    ("learn {good} -o {out}/a.npz --q 81", "--q"),
    ("match {good} {good} -o {out}/m.txt --samples 1", "--samples"),
    ("match {good} {good} -o {out}/m.txt --seed 1.5", "--seed"),
    ("match {good} {good} -o {out}/m.txt --method magic", "--method"),
    ("eval {out} -o {out}/r --every 0", "--every"),
    ("eval {out} -o {out}/r --offset -1", "--offset"),
    ("eval {out} -o {out}/r --limit 0", "--limit"),
    ("eval {out} -o {out}/r --jobs 0", "--jobs"),
    ("eval {out} -o {out}/r --cache-shapes 1", "--cache-shapes"),
    ("eval {out} -o {out}/r --side-functions -2", "--side-functions"),
    ("eval {out} -o {out}/r --seed -3", "--seed"),
    ("sweep {out} -o {out}/r --bases 20,inf", "--bases"),
    ("sweep {out} -o {out}/r --bases 0", "--bases"),
    ("sweep {out} -o {out}/r --radii 0.1,2", "--radii"),
    ("sweep {out} -o {out}/r --radii ,", "--radii"),
    ("sweep {out} -o {out}/r --train-points 0", "--train-points"),
    ("sweep {out} -o {out}/r --learn-iterations -1", "--learn-iterations"),
    ("batch {out} -o {out}/c --memory-limit abc", "--memory-limit"),
    ("batch {out} -o {out}/c --memory-limit -4GB", "--memory-limit"),
    ("batch {out} -o {out}/c --scheduler localhost:8786", "--scheduler"),
    ("batch {out} -o {out}/c --scheduler tcp://host:99999", "--scheduler"),
    ("batch {out} -o {out}/c --workers 0", "--workers"),
    ("batch {out} -o {out}/c --points 1", "--points"),
    ("batch {out} -o {out}/c --code-iterations 0", "--code-iterations"),
    ("batch {out} -o {out}/c --seed -1", "--seed"),
    ("retrieve {out} -o {out}/r --words 0", "--words"),
    ("retrieve {out} -o {out}/r --words -4", "--words"),
    ("retrieve {out} -o {out}/r --words 1e6", "--words"),
    ("retrieve {out} -o {out}/r --words 1000000", "--words"),
    ("retrieve {out} -o {out}/r --sigma inf", "--sigma"),
    ("retrieve {out} -o {out}/r --sigma 0", "--sigma"),
    ("retrieve {out} -o {out}/r --sirf-power inf", "--sirf-power"),
    ("retrieve {out} -o {out}/r --power nan", "--power"),
    ("retrieve {out} -o {out}/r --fill-neighbours 0", "--fill-neighbours"),
    ("retrieve {out} -o {out}/r --sirf-weight-power -1", "--sirf-weight-power"),
    ("retrieve {out} -o {out}/r --seed -1", "--seed"),
    ("render {good} -o {out}/f.png --size 0x10", "--size"),
    ("render {good} -o {out}/f.png --scale 5", "--scale"),
    ("render {good} -o {out}/f.png --scale inf", "--scale"),
    ("render {good} -o {out}/f.png --lines -1", "--lines"),
    ("render {good} -o {out}/f.png --threshold inf", "--threshold"),
    ("render {good} -o {out}/f.png --ring-vertex -3", "--ring-vertex"),
    ("render {good} -o {out}/f.png --feature-points -1", "--feature-points"),
    ("render {good} -o {out}/f.png --seed -1", "--seed"),
]


@pytest.mark.parametrize("template, option", OPTION_CASES)
def test_bad_option_is_one_line_at_parse_time(hostile, tmp_path, capsys, template, option):
    argv = template.format(good=hostile["good.off"], out=tmp_path).split()
    before = sorted(tmp_path.rglob("*"))
    assert main(argv) == 2
    _assert_one_line(capsys, argv[0], [option])
    assert sorted(tmp_path.rglob("*")) == before


# ------------------------------------------------------------------ outputs


def _output_cases(good: Path, tmp: Path) -> list[tuple[list[str], str]]:
    a_file = tmp / "a_file"
    a_file.write_text("x")
    folder = tmp / "folder.npz"
    folder.mkdir()
    return [
        (["describe", str(good), "-o", str(folder)], "folder"),
        (["describe", str(good), "-o", str(a_file / "x.npz")], "is a file"),
        (["describe", str(good), "-o", "/sys/x.npz"], "/sys"),
        (["describe", str(good), "-o", str(good)], ".npz"),
        (["match", str(good), str(good), "-o", str(good)], "the input"),
        (["render", str(good), "-o", str(a_file / "f.png")], "is a file"),
        (["learn", str(good), "-o", "/sys/d.npz"], "/sys"),
        (["eval", str(tmp), "-o", str(a_file)], "not a folder"),
        (["sweep", str(tmp), "-o", str(a_file / "r")], "is a file"),
        (["batch", str(tmp), "-o", "/sys/cache"], "/sys"),
        (["retrieve", str(tmp), "-o", str(a_file)], "not a folder"),
    ]


def test_unwritable_outputs_are_refused_before_computing(hostile, tmp_path, capsys):
    digest = _digest(hostile["good.off"])
    for argv, needle in _output_cases(hostile["good.off"], tmp_path):
        assert main(argv) == 2, argv
        _assert_one_line(capsys, argv[0], [needle])
        assert not list(tmp_path.rglob(".tmp-*"))
    assert _digest(hostile["good.off"]) == digest


def test_eval_offset_past_the_last_pair_is_an_error(hostile, tmp_path, capsys):
    data = _tosca(tmp_path / "data", hostile["good.off"], hostile["good.off"])
    assert main(["eval", str(data), "--offset", "5", "-o", str(tmp_path / "r")]) == 2
    _assert_one_line(capsys, "eval", ["--offset", "1 pair"])
    assert not (tmp_path / "r").exists()


def test_sweep_refuses_a_dictionary_it_would_ignore(hostile, tmp_path, capsys):
    data = _tosca(tmp_path / "data", hostile["good.off"], hostile["good.off"])
    assert (
        main(["sweep", str(data), "--dictionary", str(ASSETS / "default_dictionary.npz"), "-o", str(tmp_path / "r")])
        == 2
    )
    _assert_one_line(capsys, "sweep", ["--dictionary"])


# -------------------------------------------------------------- dictionaries


def _bad_dictionaries(tmp: Path) -> dict[str, tuple[Path, str]]:
    npy = tmp / "plain.npy"
    np.save(npy, np.zeros((8, 80, 16, 4)))
    as_npz = tmp / "plain_npy.npz"
    as_npz.write_bytes(npy.read_bytes())
    garbage = tmp / "garbage.npz"
    garbage.write_bytes(os.urandom(2048))
    bomb = hf.zip_bomb_dictionary(tmp / "bomb.npz", n_bytes=2**30)
    liar = hf.zip_bomb_dictionary(
        tmp / "liar.npz",
        n_bytes=2**20,
        metadata=(
            '{"format": "sirf-dictionary", "format_version": 1, "lam": 0.1, "rho": 1.0, "n_samples": 80,'
            ' "n_dims": 8, "n_bases": 80, "q": 16, "n_rings": 4}'
        ),
    )
    return {
        "plain.npy": (npy, "plain .npy"),
        "plain_npy.npz": (as_npz, "plain .npy"),
        "garbage.npz": (garbage, "not a .npz"),
        "bomb.npz": (bomb, "MiB"),
        "liar.npz": (liar, "metadata says"),
    }


@pytest.fixture(scope="session")
def bad_dictionaries(tmp_path_factory):
    return _bad_dictionaries(tmp_path_factory.mktemp("dicts"))


@pytest.mark.parametrize("command", ("match", "render", "batch", "eval"))
@pytest.mark.parametrize("name", ("plain.npy", "plain_npy.npz", "garbage.npz", "bomb.npz", "liar.npz"))
def test_bad_dictionary_is_one_line_up_front(hostile, bad_dictionaries, tmp_path, capsys, command, name):
    path, needle = bad_dictionaries[name]
    good = str(hostile["good.off"])
    out = tmp_path / "out"
    if command == "match":
        argv = ["match", good, good, "--dictionary", str(path), "--samples", "10", "-o", str(out / "m.txt")]
    elif command == "render":
        argv = ["render", good, good, "--view", "correspondence", "--dictionary", str(path), "-o", str(out / "f.png")]
    elif command == "batch":
        data = tmp_path / "data"
        data.mkdir()
        (data / "good.off").write_bytes(hostile["good.off"].read_bytes())
        argv = ["batch", str(data), "--dictionary", str(path), "-o", str(out / "cache"), "--no-progress"]
    else:
        data = _tosca(tmp_path / "data", hostile["good.off"], hostile["good.off"])
        argv = ["eval", str(data), "--dictionary", str(path), "-o", str(out / "r")]
    assert main(argv) == 2
    _assert_one_line(capsys, command, [path.name, needle])
    assert not out.exists() or not list(out.rglob("*"))


# --------------------------------------------------------- end to end, slow


def _sirf(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    full_env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), **(env or {}))
    return subprocess.run(
        [sys.executable, "-c", "import sys; from sirf_viewer.cli import main; sys.exit(main(sys.argv[1:]))", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=full_env,
    )


@pytest.mark.slow
@pytest.mark.parametrize("name", ("stl_without_facets.stl", "bad_header.ply", "bowtie.off"))
def test_meshio_and_topology_cases_end_to_end(hostile, tmp_path, name):
    """A subprocess: meshio's sys.exit and the bowtie crash are gone (exit 2 or 0, no traceback)."""
    out = tmp_path / "d.npz"
    proc = _sirf("describe", str(hostile[name]), "--points", "10", "-o", str(out))
    assert "Traceback" not in proc.stderr
    if name in hf.REFUSED:
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert not out.exists()
    else:
        assert proc.returncode == 0, proc.stderr


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(hf.ACCEPTED))
@pytest.mark.parametrize("command", ("describe", "match-source", "render"))
def test_accepted_odd_files_run_like_clean_meshes(hostile, tmp_path, capsys, command, name):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    argv, out = _argv(command, hostile[name], hostile["good.off"], out_dir)
    assert main(argv) == 0, capsys.readouterr().err
    assert out.exists()
    assert "Traceback" not in capsys.readouterr().err


# ------------------------------------------------------------------ memory

MEMORY_CASES = [
    ("describe {good} -o {out}/a.npz --points 100 --samples 10000000", "--samples 10000000"),
    ("describe {good} -o {out}/a.npz --points 100 --rings 1000000", "--rings 1000000"),
    ("describe {good} -o {out}/a.npz --points 600 --rings 64 --samples 4000", "--samples 4000"),
    ("learn {good} -o {out}/a.npz --bases 100000", "--bases 100000"),
    ("match {good} {good} -o {out}/m.txt --samples 5000000", "--samples 5000000"),
    ("render {good} -o {out}/f.png --size 8192x8192 --scale 4", "--size 8192x8192 --scale 4"),
    ("render {good} -o {out}/f.png --feature-points 50 --samples 10000000", "--samples 10000000"),
    ("eval {out} -o {out}/r --samples 9000000", "--samples 9000000"),
]


@pytest.mark.parametrize("template, options", MEMORY_CASES)
def test_options_that_cannot_fit_are_refused_before_allocating(
    hostile, tmp_path, capsys, monkeypatch, template, options
):
    monkeypatch.setenv("SIRF_MEMORY_LIMIT", "4GiB")
    argv = template.format(good=hostile["good.off"], out=tmp_path).split()
    assert main(argv) == 2
    line = _assert_one_line(capsys, argv[0], [options, "SIRF_MEMORY_LIMIT=4GiB", "of memory"])
    assert "GiB" in line or "TiB" in line
    assert not [p for p in tmp_path.rglob("*") if p.is_file()]


def test_the_budget_follows_the_address_space_limit(hostile, tmp_path):
    """A subprocess under ulimit -v: the line names that limit (no MemoryError traceback)."""
    code = (
        "import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (6 * 2**30, resource.RLIM_INFINITY)); "
        "from sirf_viewer.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            code,
            "describe",
            str(hostile["good.off"]),
            "--points",
            "100",
            "--samples",
            "1000000",
            "-o",
            str(tmp_path / "a.npz"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, PYTHONPATH=str(REPO_ROOT), SIRF_MEMORY_LIMIT=""),
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "ulimit -v" in proc.stderr and "Traceback" not in proc.stderr


def test_a_zip_bomb_dictionary_is_refused_from_its_headers(tmp_path, capsys, monkeypatch, hostile):
    """64 MiB of zeros in a 64 kB file: refused by the header sizes under a 16 MiB budget."""
    bomb = hf.zip_bomb_dictionary(tmp_path / "bomb.npz", n_bytes=64 * 2**20)
    assert bomb.stat().st_size < 2**20
    monkeypatch.setenv("SIRF_MEMORY_LIMIT", "16MiB")
    good = str(hostile["good.off"])
    assert main(["match", good, good, "--dictionary", str(bomb), "--samples", "10", "-o", str(tmp_path / "m.txt")]) == 2
    _assert_one_line(capsys, "match", ["bomb.npz", "64 MiB", "refused before reading"])


# ---------------------------------------------------------------- progress


def test_describe_shows_progress_per_stage(hostile, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SIRF_PROGRESS", "1")
    assert main(["describe", str(hostile["good.off"]), "--points", "20", "-o", str(tmp_path / "d.npz")]) == 0
    err = capsys.readouterr().err
    for stage in ("farthest point sampling", "eigenpairs", "rings"):
        assert stage in err, err


# ------------------------------------------------- atomic reports, limits


def test_retrieve_writes_its_report_folder_whole_or_not_at_all(tmp_path, capsys, monkeypatch):
    """A failure while the report is written (here: the plot) leaves no report folder and no temp."""
    from test_retrieval import synthetic_cache

    from sirf_viewer.cli import retrieve

    names = [f"{c}{i}.off" for c in ("cat", "dog") for i in range(3)]
    cache = synthetic_cache(tmp_path, names, np.random.default_rng(1))

    def broken_plot(path, curves):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(retrieve, "plot_precision_recall", broken_plot)
    report = tmp_path / "report"
    assert main(["retrieve", str(cache), "-o", str(report), "--words", "3"]) == 2
    line = _assert_one_line(capsys, "retrieve", ["report", "No space left"])
    assert "Traceback" not in line
    assert not report.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_a_file_size_limit_is_one_line_and_leaves_no_temp(hostile, tmp_path):
    """Under ulimit -f (RLIMIT_FSIZE) the write fails with EFBIG: one line, no partial file."""
    code = (
        "import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000)); "
        "from sirf_viewer.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    out = tmp_path / "d.npz"
    proc = subprocess.run(
        [sys.executable, "-c", code, "describe", str(hostile["good.off"]), "--points", "30", "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, PYTHONPATH=str(REPO_ROOT), SIRF_PROGRESS="0"),
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "d.npz" in lines[0] and "file-size limit" in lines[0], proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_an_unreachable_scheduler_is_one_line_within_seconds(hostile, tmp_path, capsys):
    import socket
    import time

    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    data = tmp_path / "data"
    data.mkdir()
    (data / "good.off").write_bytes(hostile["good.off"].read_bytes())
    clock = time.monotonic()
    assert (
        main(
            [
                "batch",
                str(data),
                "-o",
                str(tmp_path / "cache"),
                "--no-dictionary",
                "--scheduler",
                f"tcp://127.0.0.1:{port}",
            ]
        )
        == 2
    )
    # a hang guard, not a speed target: the reachability check has a 3 s timeout, so only a hang
    # (e.g. a client retrying forever) comes near this generous bound
    assert time.monotonic() - clock < 120
    _assert_one_line(capsys, "batch", ["--scheduler", "cannot reach"])


def test_learn_refuses_to_write_nan_atoms(hostile, tmp_path, capsys, monkeypatch):
    """Whatever the learning gives, a dictionary with NaN atoms is never written."""
    from sirf_viewer.engine.coding import sisc

    real = sisc.learn_dictionary

    def poisoned(*args, **kwargs):
        dictionary = real(*args, **kwargs)
        dictionary.atoms[0, 0, 0, 0] = np.nan
        return dictionary

    monkeypatch.setattr(sisc, "learn_dictionary", poisoned)
    out = tmp_path / "d.npz"
    assert (
        main(
            [
                "learn",
                str(hostile["good.off"]),
                "--points",
                "20",
                "--iterations",
                "1",
                "--bases",
                "4",
                "--quiet",
                "-o",
                str(out),
            ]
        )
        == 2
    )
    _assert_one_line(capsys, "learn", ["d.npz", "NaN"])
    assert list(tmp_path.iterdir()) == []


def test_batch_refuses_points_that_cannot_fit_in_a_worker(hostile, tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    (data / "good.off").write_bytes(hostile["good.off"].read_bytes())
    assert main(["batch", str(data), "-o", str(tmp_path / "cache"), "--points", "100000", "--memory-limit", "4GB"]) == 2
    _assert_one_line(capsys, "batch", ["--points 100000", "--memory-limit 4GB"])
    assert not (tmp_path / "cache").exists()


def test_sweep_refuses_training_that_cannot_fit(hostile, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SIRF_MEMORY_LIMIT", "4GiB")
    data = _tosca(tmp_path / "data", hostile["good.off"], hostile["good.off"])
    assert main(["sweep", str(data), "--every", "1", "--train-points", "5000000", "-o", str(tmp_path / "r")]) == 2
    _assert_one_line(capsys, "sweep", ["--train-points 5000000", "SIRF_MEMORY_LIMIT=4GiB"])
    assert not (tmp_path / "r").exists()
