"""Speed (and correctness) of SISC learning and coding, optionally against sporco.

Prints, for ring descriptors of shape (n, 4, 80, 8) (real TOSCA ones from the sweep cache
when present, else smooth synthetic rings):

1. dictionary learning: 8 dimensions, 80 atoms, 1500 training rings (default parameters);
2. coding 1000 points, all 8 dimensions: time, objective and nonzeros per iteration count
   (``--iterations``, default 10 15 20 30 40) with the dual warm start (the default) and from a
   zero dual (the coding before it, like ``n_iter=30`` then), and the relative objective gap
   over a converged solution (1000 float64 iterations) on the first ``--ref-points`` points;
3. objective reached vs ADMM iterations on real rings (``--real``: cat0 of TOSCA 5k coded with
   sirf_viewer/assets/default_dictionary.npz), relative to a 1000-iteration float64 solution;
4. with ``--chunks``: coding time per chunk size (``sisc.CHUNK``), one thread; with ``--parts``:
   the time of each part of one ADMM iteration (FFTs by scipy.fft and ducc0, the two products);
5. sporco (if importable; ``pip install sporco``) on the same one-dimension problem:
   ``cbpdn.ConvBPDN`` coding of 200 signals with our learned atoms, and with
   ``--sporco-learn`` a small ``ConvBPDNDictLearn``; time and objective beside ours
   (same objective: 0.5 ||sum_j a_j * s_j - F||^2 + lam ||s||_1, circular).

Times: wall (perf_counter) and CPU (process_time, summed over threads). The machine is
shared, so wall times are noisy; CPU is the steadier figure.

Usage::

    python benchmarks/bench_sisc.py [--threads N] [--sporco-learn] [--cache DIR] [--real] [--chunks] [--parts]
        [--skip-learn] [--iterations 10 20 30] [--ref-points 96] [--no-sporco]
"""

from __future__ import annotations

import argparse
import glob
import os
import time
from contextlib import contextmanager, nullcontext
from pathlib import Path

import numpy as np

from sirf_viewer.engine.coding import sisc


def rings(n: int, seed: int, cache: str) -> tuple[np.ndarray, str]:
    files = sorted(glob.glob(f"{cache}/*.npz"))
    if files:
        parts = []
        for f in files:
            with np.load(f) as d:
                rd = d["rd"]
            parts.append(rd[np.all(np.isfinite(rd), axis=(1, 2, 3))])
        x = np.concatenate(parts)
        return x[
            np.random.default_rng(seed).choice(len(x), n, replace=len(x) < n)
        ], f"TOSCA rings ({len(files)} shapes)"
    rng = np.random.default_rng(seed)
    k = np.arange(80)
    x = rng.standard_normal((n, 1, 1, 8))
    for h in range(1, 5):
        x = x + rng.standard_normal((n, 4, 1, 8)) / h * np.cos(
            2 * np.pi * h * k[None, None, :, None] / 80 + rng.uniform(0, 6.3, (n, 4, 1, 8))
        )
    return x + 0.05 * rng.standard_normal(x.shape), "synthetic smooth rings"


REPO = Path(__file__).resolve().parents[1]
TOSCA = Path(os.environ.get("SIRF_SHARED", REPO.parent / "shared")) / "data" / "tosca_isometric_5k"


def real_rings(name: str, n_points: int = 1000) -> np.ndarray:
    """Ring descriptors of FPS points of one TOSCA 5k shape; failed rings filled, NaN rows dropped."""
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.rings.iso_rings import fill_failed_rings

    shape = ShapeAnalysis.from_file(TOSCA / "vtx_5k" / f"{name}.off")
    rd, _ = fill_failed_rings(shape.ring_descriptors(shape.feature_points(n_points)))
    return rd[np.all(np.isfinite(rd), axis=(1, 2, 3))]


def objective_vs_iterations(
    d: sisc.Dictionary, rd: np.ndarray, iterations=(10, 20, 30, 40, 60, 100, 200), n_threads=None
) -> None:
    """Print the mean objective per (point, dim) after n iterations and its excess over a reference."""
    xn = sisc.normalise(d, rd)

    def mean_objective(codes: np.ndarray) -> float:
        return sum(
            sisc.objective(d.atoms[l], codes[:, l].astype(np.float64), xn[..., l], d.lam) for l in range(d.n_dims)
        ) / (len(rd) * d.n_dims)

    ref = mean_objective(sisc.encode(d, rd, n_iter=1000, precision="double", n_threads=n_threads))
    zero = mean_objective(np.zeros((len(rd), d.n_dims, d.n_bases, d.n_samples), np.float32))
    print(
        f"objective per (point, dim), {len(rd)} points: codes 0 -> {zero:.4f}, 1000 iterations (float64) -> {ref:.4f}"
    )
    for n_iter in iterations:
        codes, wall, cpu = timed(sisc.encode, d, rd, n_iter=n_iter, n_threads=n_threads)
        value = mean_objective(codes)
        print(
            f"  {n_iter:4d} iterations: {value:.4f} (+{100 * (value / ref - 1):5.2f}% over the reference)  "
            f"nonzeros {(codes != 0).sum(axis=(2, 3)).mean():4.0f}  {cpu:5.2f} s cpu {wall:5.2f} s wall",
            flush=True,
        )


def chunk_sizes(d: sisc.Dictionary, rd: np.ndarray, sizes=(8, 16, 32, 64)) -> None:
    """Coding time (one thread, 40 iterations) per chunk size."""
    saved = sisc.CHUNK
    try:
        for size in sizes:
            sisc.CHUNK = size
            _, wall, cpu = timed(sisc.encode, d, rd, n_threads=1)
            print(
                f"  chunk {size:3d}: {cpu:6.2f} s cpu {wall:6.2f} s wall ({len(rd)} points x {d.n_dims} dims)",
                flush=True,
            )
    finally:
        sisc.CHUNK = saved


@contextmanager
def zero_dual():
    """Code from a zero dual (the coding before the dual warm start)."""
    saved = sisc._CodeSolver.initial_dual
    sisc._CodeSolver.initial_dual = lambda self, bf: np.zeros(
        (self.n_samples, self.D.shape[2], bf.shape[2]), self.dtype
    )
    try:
        yield
    finally:
        sisc._CodeSolver.initial_dual = saved


def mean_objective(d: sisc.Dictionary, rd: np.ndarray, codes: np.ndarray) -> float:
    """Objective per (point, dimension) of codes of raw rings rd."""
    xn = sisc.normalise(d, rd)
    return sum(
        sisc.objective(d.atoms[l], codes[:, l].astype(np.float64), xn[..., l], d.lam) for l in range(d.n_dims)
    ) / (len(rd) * d.n_dims)


def coding_table(d: sisc.Dictionary, rd: np.ndarray, iterations, n_ref: int, n_threads=None) -> None:
    """Coding time, objective gap over a converged solution and nonzeros per iteration count."""
    sub = rd[:n_ref]
    _, wall, cpu = timed(sisc.encode, d, sub, n_iter=1000, precision="double", n_threads=n_threads)
    ref = mean_objective(d, sub, _)
    print(
        f"reference: {n_ref} points coded with 1000 float64 iterations ({cpu:.0f} s cpu), objective per "
        f"(point, dim) {ref:.4f}; codes 0: {mean_objective(d, sub, np.zeros_like(_)):.4f}"
    )
    print(
        f"coding {len(rd)} points x {d.n_dims} dims, float32, threads {n_threads or sisc.default_threads()} "
        f"(default n_iter={sisc.DEFAULT_CODE_ITER}, dual warm start):"
    )
    print(f"  {'n_iter':>6s} {'start':>9s} {'cpu s':>7s} {'wall s':>7s} {'objective':>9s} {'gap':>7s} {'nonzeros':>8s}")
    for n_iter in iterations:
        for start in ("dual", "zero dual"):
            with zero_dual() if start == "zero dual" else nullcontext():
                codes, wall, cpu = timed(sisc.encode, d, rd, n_iter=n_iter, n_threads=n_threads)
            value = mean_objective(d, sub, codes[:n_ref])
            print(
                f"  {n_iter:6d} {start:>9s} {cpu:7.2f} {wall:7.2f} {value:9.4f} {100 * (value / ref - 1):+6.2f}% "
                f"{(codes != 0).sum(axis=(2, 3)).mean():8.0f}",
                flush=True,
            )


def iteration_parts(d: sisc.Dictionary, repeats: int = 2000) -> None:
    """Time per part of one ADMM iteration on a 16-signal chunk (one thread): the FFTs by scipy.fft
    and by ducc0, and ``alpha D^H y`` as a complex product and as the real one the coding uses."""
    import ducc0
    import scipy.fft as sfft

    from sirf_viewer.engine.parallel.threads import single_threaded_blas

    ns, n = d.n_samples, sisc.CHUNK
    solver = sisc._CodeSolver(sisc.atom_spectra(d.atoms[0], ns), d.lam, d.rho, ns, np.float32)
    rng = np.random.default_rng(0)
    v = rng.standard_normal((ns, d.n_bases, n)).astype(np.float32)
    vf = sfft.rfft(v, axis=0)
    y = rng.standard_normal((vf.shape[0], d.n_rings, n)) + 1j * rng.standard_normal(vf.shape[:1] + (d.n_rings, n))
    y = y.astype(np.complex64)
    stacked = np.empty((y.shape[0], 2 * d.n_rings, 2 * n), np.float32)
    xf = np.empty_like(vf)
    dh_alpha = (sisc.ALPHA * solver.DH).astype(np.complex64)
    parts = {
        "rfft, scipy.fft": lambda: sfft.rfft(v, axis=0),
        "rfft, ducc0 (used)": lambda: sisc._rfft_samples(v, out=xf),
        "irfft, scipy.fft": lambda: sfft.irfft(vf, n=ns, axis=0),
        "irfft, ducc0": lambda: ducc0.fft.c2r(vf, axes=(0,), lastsize=ns, forward=False, inorm=2),
        "M D v, complex (used)": lambda: solver.MD @ vf,
        "alpha D^H y, complex": lambda: dh_alpha @ y,
        "alpha D^H y, real (used)": lambda: np.matmul(solver.DH_alpha_real, sisc._stacked_dual(y, stacked)),
    }
    print(f"one ADMM iteration, parts, ({ns}, {d.n_bases}, {n}) float32 chunk, one thread, {repeats} repeats:")
    with single_threaded_blas():
        for name, fn in parts.items():
            fn()
            start = time.perf_counter()
            for _ in range(repeats):
                fn()
            print(f"  {name:28s} {1e6 * (time.perf_counter() - start) / repeats:7.1f} us", flush=True)


def timed(fn, *a, **kw):
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn(*a, **kw)
    return out, time.perf_counter() - wall, time.process_time() - cpu


def sporco_code(atoms: np.ndarray, signals: np.ndarray, lam: float, n_iter: int):
    """sporco ConvBPDN on one dimension. atoms (B, q, R), signals (n, R, Ns) normalised."""
    from sporco.admm import cbpdn

    D = atoms.transpose(1, 2, 0)  # (q, R, B)
    S = signals.transpose(2, 1, 0)  # (Ns, R, n)
    opt = cbpdn.ConvBPDN.Options({"Verbose": False, "MaxMainIter": n_iter, "RelStopTol": 0.0, "AuxVarObj": True})
    solver = cbpdn.ConvBPDN(D, S, lam, opt, dimK=1, dimN=1)
    solver.solve()
    return solver.getitstat().ObjFun[-1]


def sporco_learn(signals: np.ndarray, n_bases: int, q: int, lam: float, n_iter: int, seed: int):
    from sporco.dictlrn import cbpdndl

    rng = np.random.default_rng(seed)
    D0 = rng.standard_normal((q, signals.shape[1], n_bases))
    S = signals.transpose(2, 1, 0)
    opt = cbpdndl.ConvBPDNDictLearn.Options({"Verbose": False, "MaxMainIter": n_iter}, dmethod="cns")
    solver = cbpdndl.ConvBPDNDictLearn(D0, S, lam, opt, dimK=1, dimN=1)
    solver.solve()
    return solver.getitstat().ObjFun[-1]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--sporco-learn", action="store_true")
    parser.add_argument("--cache", default="/tmp/sirf_sweep_cache")
    parser.add_argument("--real", action="store_true", help="objective vs iterations on cat0 rings")
    parser.add_argument("--chunks", action="store_true", help="coding time per chunk size")
    parser.add_argument("--parts", action="store_true", help="time per part of one ADMM iteration")
    parser.add_argument(
        "--skip-learn", action="store_true", help="do not learn: code with sirf_viewer/assets/default_dictionary.npz"
    )
    parser.add_argument(
        "--iterations",
        type=int,
        nargs="+",
        default=[10, 15, 20, 30, 40],
        help="code iteration counts of the coding table",
    )
    parser.add_argument("--ref-points", type=int, default=96, help="points of the converged reference")
    parser.add_argument("--no-sporco", action="store_true", help="skip the comparison with sporco")
    args = parser.parse_args()
    print(
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores, cpu affinity "
        f"{sorted(os.sched_getaffinity(0))}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
    )
    if args.real or args.chunks or args.parts:
        from sirf_viewer.engine.coding.dictionary_file import load_dictionary

        d = load_dictionary(REPO / "sirf_viewer" / "assets" / "default_dictionary.npz")
        if args.parts:
            iteration_parts(d)
            if not (args.real or args.chunks):
                return
        rd = real_rings("cat0")
        if args.real:
            objective_vs_iterations(d, rd[:200], n_threads=args.threads)
        if args.chunks:
            chunk_sizes(d, rd)
    train, source = rings(1500, 0, args.cache)
    test, _ = rings(1000, 1, args.cache)
    print(f"data: {source}; threads {args.threads or sisc.default_threads()}")
    if args.skip_learn:
        from sirf_viewer.engine.coding.dictionary_file import load_dictionary

        d = load_dictionary(REPO / "sirf_viewer" / "assets" / "default_dictionary.npz")
        print(f"dictionary: sirf_viewer/assets/default_dictionary.npz (q={d.q}, lam={d.lam}), not learned here")
    else:
        d, wall, cpu = timed(sisc.learn_dictionary, train, n_threads=args.threads)
        print(
            f"learn 8 dims x 80 atoms (q={d.q}, lam={d.lam}, {d.params['n_iter']} iterations), 1500 rings: "
            f"{wall:6.1f} s wall {cpu:6.1f} s cpu   objective first -> last (mean over dims): "
            f"{d.history[:, 0].mean():.3f} -> {d.history[:, -1].mean():.3f}",
            flush=True,
        )
    codes, wall, cpu = timed(sisc.encode, d, test, n_threads=args.threads)
    print(
        f"encode 1000 points x 8 dims (default: {sisc.DEFAULT_CODE_ITER} ADMM iterations): {wall:6.2f} s wall "
        f"{cpu:6.2f} s cpu   nonzeros per (point, dim): {(codes != 0).sum(axis=(2, 3)).mean():.0f} of {80 * 80}",
        flush=True,
    )
    coding_table(d, test, args.iterations, args.ref_points, args.threads)
    if args.no_sporco:
        return
    # one dimension, 200 signals: ours vs sporco, objective after n iterations
    sig = sisc.normalise(d, test[:200])[..., 0]
    print("one dimension, 200 signals, same atoms and lam (objective = total over signals):")
    for n_iter in (40, 100, 300):
        c, wall, cpu = timed(sisc.encode, d, test[:200], n_iter=n_iter, n_threads=args.threads)
        ours = sisc.objective(d.atoms[0], c[:, 0].astype(np.float64), sig, d.lam)
        line = f"  {n_iter:4d} iterations  ours {cpu / 8:6.2f} s cpu (per dim)  objective {ours:10.3f}"
        try:
            obj, wall, cpu = timed(sporco_code, d.atoms[0], sig, d.lam, n_iter)
            line += f"   sporco ConvBPDN {cpu:6.2f} s cpu  objective {obj:10.3f}"
        except ImportError:
            line += "   sporco: not installed"
        print(line, flush=True)
    if args.sporco_learn:
        small = sisc.normalise(d, train[:300])[..., :1]
        dd, wall, cpu = timed(sisc.learn_dictionary, small, n_bases=80, n_iter=20, n_threads=args.threads)
        line = f"learn 1 dim, 300 rings, 20 iterations: ours {cpu:6.1f} s cpu objective/ring {dd.history[0, -1]:.3f}"
        try:
            obj, wall, cpu = timed(sporco_learn, small[..., 0], 80, d.q, d.lam, 20, 0)
            line += f"   sporco ConvBPDNDictLearn {cpu:6.1f} s cpu objective/ring {obj / 300:.3f}"
        except ImportError:
            line += "   sporco: not installed"
        print(line)


if __name__ == "__main__":
    main()
