"""The package as a user installs it: a wheel in a fresh virtual environment, run from another folder.

The wheel is built from a copy of the sources (so the checkout gets no build/ or egg-info), installed
with ``--no-deps`` into a new venv whose dependencies come from this interpreter's site-packages
through a ``.pth`` line (paths added by ``.pth`` lines are not scanned for ``.pth`` files, so the
checkout's editable-install hook is not loaded there), and ``PYTHONPATH`` is cleared. Then
``sirf match`` with the shipped default dictionary and ``sirf render`` run on the shipped demo pair.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

from conftest import REPO_ROOT

pytestmark = pytest.mark.slow


def _run(args: list, cwd: Path, env: dict, timeout: float = 900) -> subprocess.CompletedProcess:
    result = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, f"{args}: exit {result.returncode}\n{result.stdout}\n{result.stderr}"
    return result


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, dict, Path]:
    """(the new venv's bin folder, a clean environment, a work folder outside the checkout)."""
    root = tmp_path_factory.mktemp("wheel")
    source = root / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO_ROOT / name, source / name)
    shutil.copytree(
        REPO_ROOT / "sirf_viewer", source / "sirf_viewer", ignore=shutil.ignore_patterns("__pycache__", "*.pyc")
    )
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", root / "dist", source], root, env)
    wheels = list((root / "dist").glob("sirf_viewer-*.whl"))
    assert len(wheels) == 1
    target = root / "venv"
    venv.EnvBuilder(with_pip=False).create(target)
    site = Path(
        _run(
            [target / "bin" / "python", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], root, env
        ).stdout.strip()
    )
    (site / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run(
        [sys.executable, "-m", "pip", "--python", target / "bin" / "python", "install", "--no-deps", "-q", wheels[0]],
        root,
        env,
    )
    work = root / "elsewhere"
    work.mkdir()
    return target / "bin", env, work


def test_the_installed_copy_is_imported_and_ships_its_files(installed):
    bin_dir, env, work = installed
    out = _run(
        [
            bin_dir / "python",
            "-c",
            "import sirf_viewer, sirf_viewer.engine.data.package_files as p; "
            "print(sirf_viewer.__file__); print(p.assets_dir()); print(p.default_dictionary_path())",
        ],
        work,
        env,
    ).stdout.split()
    package, assets, dictionary = (Path(line) for line in out)
    venv_dir = bin_dir.parent.resolve()
    assert venv_dir in package.resolve().parents and REPO_ROOT.resolve() not in package.resolve().parents
    assert venv_dir in assets.resolve().parents and dictionary.is_file()
    assert all((assets / name).is_file() for name in ("demo_a.off", "demo_b.off", "demo_map.txt"))


def test_sirf_match_and_render_run_from_the_wheel(installed):
    bin_dir, env, work = installed
    assets = Path(
        _run(
            [bin_dir / "python", "-c", "import sirf_viewer.engine.data.package_files as p; print(p.assets_dir())"],
            work,
            env,
        ).stdout.strip()
    )
    a, b = assets / "demo_a.off", assets / "demo_b.off"
    _run([bin_dir / "sirf", "match", a, b, "--samples", "200", "-o", work / "map.txt"], work, env)
    rows = (work / "map.txt").read_text().split("\n")
    pairs = [line.split() for line in rows if line.strip()]
    assert len(pairs) == 200 and all(len(p) == 2 and p[0].isdigit() and p[1].isdigit() for p in pairs)
    render_env = dict(env, VTK_DEFAULT_OPENGL_WINDOW="vtkEGLRenderWindow")
    render_env.pop("DISPLAY", None)
    # the correspondence view: a match with the shipped dictionary, lines against the shipped demo map
    _run(
        [
            bin_dir / "sirf",
            "render",
            a,
            b,
            "--view",
            "correspondence",
            "--points",
            "200",
            "--lines",
            "50",
            "--out",
            work / "pair.png",
        ],
        work,
        render_env,
    )
    assert (work / "pair.png").stat().st_size > 10_000
