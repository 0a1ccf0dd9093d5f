"""The memory an option set needs, estimated before anything is allocated, and the budget.

Every command that allocates by an option (ring samples, rings, points, figure size,
dictionary size) calls :func:`require` with an estimate first; past the budget it stops
with one line that names the options, the estimate and the limit crossed. The model
(coefficients measured on this machine; see docs/reliability.md, "Memory"):

* a mesh: :data:`PROCESS_BASE` + :data:`BYTES_PER_VERTEX` per vertex (eigenpairs, Laplacian,
  geodesic solvers, per-vertex descriptors, the worker processes' copies);
* rings: :data:`BYTES_PER_RING_SAMPLE` per point x ring x sample (positions, faces,
  barycentric coordinates, the 8 descriptors, their copies while being built and written);
* SI-RF / sparse codes: :data:`BYTES_PER_CODE` per point x dimension x atom x sample;
* a figure: :data:`RENDER_BASE` + :data:`BYTES_PER_PIXEL` per output pixel (measured: 0.35 GiB
  at 800x500, 4.3 GiB at 8000x8000).

The budget is the smallest of: ``SIRF_MEMORY_LIMIT`` (bytes, or a size like ``8GB``) when
set; :data:`AVAILABLE_FRACTION` of the machine's available memory (``MemAvailable``); the
room left under the process's address-space limit (``ulimit -v``) and under its cgroup's
``memory.max``.
"""

from __future__ import annotations

import os
import re
from typing import Optional

from . import CliError

AVAILABLE_FRACTION = 0.8
PROCESS_BASE = 400 * 2**20
BYTES_PER_VERTEX = 16_000
BYTES_PER_RING_SAMPLE = 400
BYTES_PER_CODE = 8
RENDER_BASE = 350 * 2**20
BYTES_PER_PIXEL = 66

_UNITS = {
    "": 1,
    "b": 1,
    "kb": 10**3,
    "mb": 10**6,
    "gb": 10**9,
    "tb": 10**12,
    "k": 10**3,
    "m": 10**6,
    "g": 10**9,
    "t": 10**12,
    "kib": 2**10,
    "mib": 2**20,
    "gib": 2**30,
    "tib": 2**40,
}


def parse_size(text: str) -> Optional[int]:
    """Bytes in ``text`` ('8GB', '512MiB', '2e9'); None when it is not a size."""
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", text)
    if not match or match.group(2).lower() not in _UNITS:
        return None
    return int(float(match.group(1)) * _UNITS[match.group(2).lower()])


def human(n_bytes: float) -> str:
    """'1.5 GiB', '300 MiB', ... (binary units)."""
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20)):
        if n_bytes >= size:
            return f"{n_bytes / size:.1f} {unit}"
    return f"{n_bytes / 2**10:.0f} KiB"


def _proc_field(path: str, key: str) -> Optional[int]:
    """The ``key:`` field of a /proc file such as /proc/meminfo (a size in kB), in bytes; None if absent."""
    try:
        with open(path) as handle:
            for line in handle:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _cgroup_room() -> Optional[int]:
    try:
        with open("/proc/self/cgroup") as handle:
            rel = next((ln.strip().split(":", 2)[2] for ln in handle if ln.startswith("0::")), None)
        if rel is None:
            return None
        folder = os.path.join("/sys/fs/cgroup", rel.lstrip("/"))
        with open(os.path.join(folder, "memory.max")) as handle:
            text = handle.read().strip()
        if text == "max":
            return None
        with open(os.path.join(folder, "memory.current")) as handle:
            current = int(handle.read().strip())
        return max(0, int(text) - current)
    except (OSError, ValueError, StopIteration):
        return None


def budget() -> tuple[int, str]:
    """(bytes, what limits them): the most memory a command may plan to use."""
    limits: list[tuple[int, str]] = []
    env = os.environ.get("SIRF_MEMORY_LIMIT", "").strip()
    if env:
        size = parse_size(env)
        if size is None:
            raise CliError(f"SIRF_MEMORY_LIMIT={env!r} is not a memory size (like 8GB)")
        limits.append((size, f"SIRF_MEMORY_LIMIT={env}"))
    available = _proc_field("/proc/meminfo", "MemAvailable")
    if available:
        limits.append(
            (
                int(AVAILABLE_FRACTION * available),
                f"{AVAILABLE_FRACTION:.0%} of the available memory ({human(available)})",
            )
        )
    import resource

    for name, key, label in (("RLIMIT_AS", "VmSize", "ulimit -v"), ("RLIMIT_DATA", "VmData", "ulimit -d")):
        soft = resource.getrlimit(getattr(resource, name))[0]
        if soft != resource.RLIM_INFINITY:
            limits.append(
                (
                    max(0, soft - (_proc_field("/proc/self/status", key) or 0)),
                    f"the room left under {label} ({human(soft)})",
                )
            )
    room = _cgroup_room()
    if room is not None:
        limits.append((room, f"the room left in this cgroup's memory.max ({human(room)})"))
    if not limits:
        return 2**62, "no known limit"
    return min(limits)


def require(n_bytes: float, what: str) -> None:
    """Raise :class:`CliError` when ``n_bytes`` (an estimate) is more than the :func:`budget`.

    ``what`` names the options responsible, e.g. ``"--points 1000 x --rings 4 x --samples 1e7"``.
    """
    limit, reason = budget()
    if n_bytes > limit:
        raise CliError(
            f"{what} needs about {human(n_bytes)} of memory, more than {reason}: {human(limit)}; use smaller values"
        )


def mesh_bytes(n_vertices: int) -> int:
    """Memory of one analysed mesh (descriptors, eigenpairs, solvers) of ``n_vertices`` vertices."""
    return PROCESS_BASE + BYTES_PER_VERTEX * int(n_vertices)


def rings_bytes(n_points: int, n_rings: int, n_samples: int) -> int:
    """Memory of the rings and ring descriptors of ``n_points`` points."""
    return BYTES_PER_RING_SAMPLE * int(n_points) * int(n_rings) * int(n_samples)


def codes_bytes(n_points: int, n_dims: int, n_bases: int, n_samples: int) -> int:
    """Memory of the sparse codes / SI-RF of ``n_points`` points."""
    return BYTES_PER_CODE * int(n_points) * int(n_dims) * int(n_bases) * int(n_samples)


def render_bytes(width: int, height: int, scale: float) -> int:
    """Memory of an off-screen figure of ``width x height`` at ``scale``."""
    return int(RENDER_BASE + BYTES_PER_PIXEL * round(width * scale) * round(height * scale))


def dictionary_limit() -> int:
    """The most memory a dictionary file's arrays may take: the budget, at most 1 GiB."""
    return min(2**30, budget()[0])
