"""Sweep of the SISC parameters (q, lam) and of the SI-RF variants on TOSCA pairs.

For every setting: learn the 8 dictionaries on ring descriptors of *other* poses
(``--train`` shapes, 1500 rings in all), code 1000 FPS points of each test shape, build
SI-RF variants and match every source point to its nearest target point in feature space
(raw correspondence). Score: fraction of source points whose geodesic error (on the target,
divided by the target's geodesic diameter) is <= 0.15, against the .vts ground truth; also
with mirror matches forgiven (A.sym.vts), to show how many errors are left/right flips.

Ring descriptors are computed once per shape with the ShapeAnalysis facade and cached in
``--cache`` (default /tmp/sirf_sweep_cache). Points whose rings failed (NaN) keep their
finite samples; NaN samples are filled with that point's channel mean.

At the end a table: q, lam, learning time (8 dictionaries, 1500 rings), coding time per
1000 points (8 dimensions), nonzeros per (point, dimension), and per variant the mean over
the pairs of the raw fraction within 0.15 (direct / mirror forgiven). Times are CPU
(process_time, all threads) and wall; pin the run to one core and one thread for steady
figures (benchmarks/results/sweep_q_lambda.txt was made so)::

    SIRF_THREADS=1 taskset -c 1 env OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \
        python benchmarks/sweep_sisc.py | tee benchmarks/results/sweep_q_lambda.txt

``lam`` is ours (objective 0.5 ||.||^2 + lam ||.||_1 on standardised channels): the paper's
lambda is 2 lam.

Usage::

    python benchmarks/sweep_sisc.py [--pairs cat0:cat1 david0:david11 horse0:horse6]
        [--train cat2 david1 horse5] [--grid 8:0.03 16:0.1 ...] [--iterations 25]
        [--code-iterations 10 20 30] [--variants paper recommended | all]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from sirf_viewer.engine.coding import sisc
from sirf_viewer.engine.coding.sirf import RECOMMENDED, SirfOptions, feature_dimension, sirf_features

REPO = Path(__file__).resolve().parents[1]
TOSCA = Path(os.environ.get("SIRF_SHARED", REPO.parent / "shared")) / "data" / "tosca_isometric_5k"

#: the variants of the (q, lam) table (--variants): short name -> (label, options)
TABLE_VARIANTS = {
    "paper": ("paper |FFT| (41 freq)", SirfOptions()),
    "block": ("|FFT| 8 freq sqrt+block", SirfOptions(n_freq=8, power=0.5, block_normalise=True)),
    "recommended": ("sirf.RECOMMENDED", RECOMMENDED),
}
DEFAULT_GRID = [f"{q}:{lam}" for q in (8, 16, 24, 32) for lam in (0.03, 0.1, 0.3)]

VARIANTS = {
    "paper |FFT| (41 freq)": SirfOptions(),
    "|FFT| 8 freq": SirfOptions(n_freq=8),
    "|FFT| 8 freq sqrt+block": SirfOptions(n_freq=8, power=0.5, block_normalise=True),
    "|FFT| 4 freq sqrt+block": SirfOptions(n_freq=4, power=0.5, block_normalise=True),
    "|FFT| 41 sqrt+block": SirfOptions(power=0.5, block_normalise=True),
    "8 freq sqrt+block + orient 0.5": SirfOptions(n_freq=8, power=0.5, block_normalise=True, orientation_weight=0.5),
    "8 freq sqrt+block + orient 1": SirfOptions(n_freq=8, power=0.5, block_normalise=True, orientation_weight=1.0),
    "8 freq sqrt+block + orient 2": SirfOptions(n_freq=8, power=0.5, block_normalise=True, orientation_weight=2.0),
    "8 freq sqrt+block + orient 0.25": SirfOptions(n_freq=8, power=0.5, block_normalise=True, orientation_weight=0.25),
    "8 freq sqrt+block + orient 0.5 w<=3": SirfOptions(
        n_freq=8, power=0.5, block_normalise=True, orientation_weight=0.5, orientation_freqs=3
    ),
    "8 freq sqrt+block + orient 0.5 w=1": SirfOptions(
        n_freq=8, power=0.5, block_normalise=True, orientation_weight=0.5, orientation_freqs=1
    ),
}
#: variants whose orientation terms use the raw ring descriptors instead of the reconstruction
RAW_RINGS = {
    "raw rings: 8 freq sqrt+block + orient 0.5": SirfOptions(
        n_freq=8, power=0.5, block_normalise=True, orientation_weight=0.5
    ),
    "raw rings: 8 freq sqrt+block + orient 0.25": SirfOptions(
        n_freq=8, power=0.5, block_normalise=True, orientation_weight=0.25
    ),
}


def shape_data(name: str, cache: Path) -> dict:
    path = cache / f"{name}.npz"
    if not path.exists():
        from sirf_viewer.engine.api.shape import ShapeAnalysis

        shape = ShapeAnalysis.from_file(TOSCA / "vtx_5k" / f"{name}.off")
        centers = shape.feature_points(1000, seed=0)
        rd = shape.ring_descriptors(centers)
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(path, centers=centers, rd=rd, diameter=shape.diameter)
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def fill_nan(rd: np.ndarray) -> np.ndarray:
    rd = rd.copy()
    mean = np.nanmean(rd, axis=(1, 2), keepdims=True)
    mean = np.where(np.isfinite(mean), mean, np.nanmean(rd, axis=(0, 1, 2), keepdims=True))
    return np.where(np.isfinite(rd), rd, np.broadcast_to(mean, rd.shape))


class PairScorer:
    """Ground truth and target distance fields of one (source, target) pair."""

    def __init__(self, src: str, tgt: str, src_data: dict, tgt_data: dict):
        from sirf_viewer.engine.data.datasets import TOSCADataset
        from sirf_viewer.engine.matching.evaluation import DistanceFields
        from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
        from sirf_viewer.engine.geometry.mesh import load_mesh

        ds = TOSCADataset.open(TOSCA)
        self.src_mesh, self.tgt_mesh = load_mesh(ds.mesh_path(src)), load_mesh(ds.mesh_path(tgt))
        self.gt = ds.ground_truth(src, tgt, self.src_mesh, self.tgt_mesh)
        self.gt_sym = ds.ground_truth(src, tgt, self.src_mesh, self.tgt_mesh, symmetric=True)
        self.fields = DistanceFields(GeodesicSolver(self.tgt_mesh))
        self.diameter = float(tgt_data["diameter"])
        self.src_points, self.tgt_points = src_data["centers"], tgt_data["centers"]

    def score(self, f_src: np.ndarray, f_tgt: np.ndarray) -> tuple[float, float]:
        from sirf_viewer.engine.matching.evaluation import score_matches

        sq = (f_src.astype(np.float64) ** 2).sum(1)[:, None] + (f_tgt.astype(np.float64) ** 2).sum(1)[None]
        nearest = np.argmin(sq - 2.0 * f_src.astype(np.float64) @ f_tgt.T.astype(np.float64), axis=1)
        out = score_matches(
            self.fields,
            self.diameter,
            self.src_points,
            self.tgt_points[nearest],
            self.gt,
            self.gt_sym,
            source_positions=self.src_mesh.vertices,
        )
        return out["within"], out["within_mirror"]


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", nargs="+", default=["cat0:cat1", "david0:david11", "horse0:horse6"])
    parser.add_argument("--train", nargs="+", default=["cat2", "david1", "horse5"])
    parser.add_argument("--grid", nargs="+", default=DEFAULT_GRID, help="q:lam items")
    parser.add_argument("--iterations", type=int, default=sisc.DEFAULT_N_ITER, help="outer learning iterations")
    parser.add_argument(
        "--code-iterations",
        type=int,
        nargs="+",
        default=[sisc.DEFAULT_CODE_ITER],
        help="ADMM iterations of the coding; several values: one table row each",
    )
    parser.add_argument("--n-train", type=int, default=1500)
    parser.add_argument("--cache", default="/tmp/sirf_sweep_cache")
    parser.add_argument(
        "--variants",
        nargs="+",
        default=["paper", "block", "recommended"],
        help=f"any of {sorted(TABLE_VARIANTS)}, or 'all' for every variant of VARIANTS",
    )
    parser.add_argument("--save-codes", action="store_true", help="keep the codes in the cache folder")
    parser.add_argument(
        "--dictionary",
        default=None,
        help="score this dictionary file instead of learning the --grid (e.g. sirf_viewer/assets/default_dictionary.npz)",
    )
    return parser.parse_args()


def chosen_variants(names: list[str]) -> list[tuple[str, SirfOptions, bool]]:
    """(label, options, orientation terms from the raw rings) of the variants to score."""
    if names == ["all"]:
        return [(k, v, False) for k, v in VARIANTS.items()] + [(k, v, True) for k, v in RAW_RINGS.items()]
    unknown = [n for n in names if n not in TABLE_VARIANTS]
    if unknown:
        sys.exit(f"--variants: unknown {unknown}; choose from {sorted(TABLE_VARIANTS)} or 'all'")
    return [(*TABLE_VARIANTS[n], False) for n in names]


def score_setting(
    d: sisc.Dictionary,
    q: int,
    lam: float,
    learn: tuple,
    code_iter: int,
    data: dict,
    pairs: list,
    scorers: dict,
    variants: list,
    cache: Path,
    save_codes: bool,
) -> tuple:
    """Code the pair shapes with ``code_iter`` iterations, print and return one table row."""
    codes, code_cpu, code_wall = {}, 0.0, 0.0
    for n in sorted({n for p in pairs for n in p}):
        rd = fill_nan(data[n]["rd"])
        wall, cpu = time.perf_counter(), time.process_time()
        codes[n] = sisc.encode(d, rd, n_iter=code_iter)
        code_cpu += (time.process_time() - cpu) * 1000 / len(rd)
        code_wall += (time.perf_counter() - wall) * 1000 / len(rd)
        if save_codes:
            np.save(cache / f"codes_q{q}_lam{lam}_it{code_iter}_{n}.npy", codes[n])
    nnz = np.mean([(c != 0).sum(axis=(2, 3)).mean() for c in codes.values()])
    print(
        f"\nq={q} lam={lam}: learn {learn[0]:.0f} s cpu {learn[1]:.0f} s wall; {code_iter} code iterations: "
        f"{code_cpu / len(codes):.1f} s cpu {code_wall / len(codes):.1f} s wall per 1000 points, {nnz:.0f} nonzeros "
        f"per (point, dim), final learning objective {d.history[:, -1].mean():.3f}"
    )
    scores = []
    for label, opts, raw in variants:
        dim = feature_dimension(8, 80, 80, opts)
        res = []
        for (s, t), scorer in scorers.items():
            fs = sirf_features(codes[s], opts, dictionary=d, ring_descriptors=fill_nan(data[s]["rd"]) if raw else None)
            ft = sirf_features(codes[t], opts, dictionary=d, ring_descriptors=fill_nan(data[t]["rd"]) if raw else None)
            res.append(scorer.score(fs, ft))
        res = np.array(res)
        scores.append((res[:, 0].mean(), res[:, 1].mean()))
        per = " ".join(f"{a:.3f}/{b:.3f}" for a, b in res)
        print(
            f"  {label:<34s} D={dim:6d}  mean {res[:, 0].mean():.3f} (mirror forgiven {res[:, 1].mean():.3f})"
            f"  per pair {per}",
            flush=True,
        )
    return q, lam, code_iter, learn, code_cpu / len(codes), code_wall / len(codes), nnz, scores


def main() -> None:
    args = parse_args()
    if not (TOSCA / "vtx_5k").is_dir():
        sys.exit(f"TOSCA data not found at {TOSCA}")
    cache = Path(args.cache)
    pairs = [tuple(p.split(":")) for p in args.pairs]
    names = sorted({n for p in pairs for n in p} | set(args.train))
    data = {n: shape_data(n, cache) for n in names}
    train = np.concatenate([data[n]["rd"][np.all(np.isfinite(data[n]["rd"]), axis=(1, 2, 3))] for n in args.train])
    train = train[np.random.default_rng(0).choice(len(train), min(args.n_train, len(train)), replace=False)]
    scorers = {p: PairScorer(p[0], p[1], data[p[0]], data[p[1]]) for p in pairs}
    variants = chosen_variants(args.variants)
    print(
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; load average {os.getloadavg()[0]:.1f}; "
        f"cpu affinity {sorted(os.sched_getaffinity(0))}; sisc threads {sisc.default_threads()}"
    )
    print(
        f"training rings: {train.shape} from {args.train}; pairs: {args.pairs}; {args.iterations} learning "
        f"iterations, {args.code_iterations} code iterations, 80 atoms, seed 0",
        flush=True,
    )
    rows = []
    if args.dictionary:
        from sirf_viewer.engine.coding.dictionary_file import load_dictionary

        d = load_dictionary(args.dictionary)
        print(f"dictionary {args.dictionary}: q={d.q} lam={d.lam} (not learned here: learn times 0)")
        for code_iter in args.code_iterations:
            rows.append(
                score_setting(
                    d, d.q, d.lam, (0.0, 0.0), code_iter, data, pairs, scorers, variants, cache, args.save_codes
                )
            )
        args.grid = []
    for item in args.grid:
        q, lam = int(item.split(":")[0]), float(item.split(":")[1])
        wall, cpu = time.perf_counter(), time.process_time()
        d = sisc.learn_dictionary(train, n_bases=80, q=q, lam=lam, n_iter=args.iterations, seed=0)
        learn = (time.process_time() - cpu, time.perf_counter() - wall)
        for code_iter in args.code_iterations:
            rows.append(
                score_setting(d, q, lam, learn, code_iter, data, pairs, scorers, variants, cache, args.save_codes)
            )
    print_table(rows, [label for label, _, _ in variants])


def print_table(rows: list, labels: list[str]) -> None:
    """The (q, lam) table: times, nonzeros, raw within 0.15 (direct / mirror forgiven) per variant."""
    print(
        "\nraw nearest-neighbour matching, mean over the pairs of the fraction within 0.15 of the "
        "diameter: direct / mirror forgiven"
    )
    for k, label in enumerate(labels):
        print(f"  [{k + 1}] {label}")
    head = (
        f"{'q':>3s} {'lam':>5s} {'it':>3s} | {'learn cpu':>9s} {'wall':>5s} | {'code cpu':>8s} {'wall':>5s} | "
        f"{'nnz':>5s} | " + " | ".join(f"{f'[{k + 1}]':^13s}" for k in range(len(labels)))
    )
    print(head)
    print("-" * len(head))
    for q, lam, code_iter, learn, code_cpu, code_wall, nnz, scores in rows:
        cells = " | ".join(f"{a:.3f} / {b:.3f}" for a, b in scores)
        print(
            f"{q:3d} {lam:5.2f} {code_iter:3d} | {learn[0]:8.0f}s {learn[1]:4.0f}s | {code_cpu:7.1f}s {code_wall:4.1f}s | "
            f"{nnz:5.0f} | {cells}"
        )


if __name__ == "__main__":
    main()
