"""Planted gross errors on the geometry of real BAL problems: does krarup find them?

For each BAL problem the program builds a block whose truth is known and whose starting values
are as poor as the real file's:

- truth: the cameras and points of krarup's Danish adjustment of the real file;
- observations: the truth projected with the BAL model through the file's own (camera, point)
  pairs, plus Gaussian noise of `--sigma` px, and on a random `--fraction` of them a gross
  error of `--min-size` to `--max-size` px in a random direction;
- starting values: the real file's cameras and points.

It then runs `krarup.adjust(method="danish")` with each `ls_iterations` of `--ls-iterations`
(100 is the BAL default: least squares to convergence; 3 is the method's) and prints, per run,
the planted errors found, missed and the good observations flagged, the time, and the
iterations; and the same for least squares with the flags of its `u` above the soft bound.

    python benchmarks/bal_planted.py                      # the three real BAL problems
    python benchmarks/bal_planted.py --problems FILE --ls-iterations 100 3 5 --seed 2
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bal_vs_peers import BalProblem, bal_residuals, load_bal  # noqa: E402

import krarup  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from data import SOURCES, data_dir  # noqa: E402

DATA = data_dir("bal")


def write_bal(path: Path, prob: BalProblem, observed: np.ndarray) -> None:
    """Write `prob` with `observed` instead of its own observations, in BAL's text layout."""
    with open(path, "w") as fh:
        fh.write(f"{len(prob.cameras)} {len(prob.points)} {len(observed)}\n")
        for c, p, (x, y) in zip(prob.camera_index, prob.point_index, observed, strict=True):
            fh.write(f"{c} {p} {float(x)!r} {float(y)!r}\n")
        fh.write("\n".join(repr(float(v)) for v in prob.cameras.ravel()) + "\n")
        fh.write("\n".join(repr(float(v)) for v in prob.points.ravel()) + "\n")


def truth_of(prob: BalProblem, threads: int, scratch: Path) -> tuple[np.ndarray, np.ndarray]:
    """Cameras and points of krarup's Danish adjustment of the real file."""
    result = krarup.adjust(krarup.read_bal(prob.path), method="danish", threads=threads)
    out = scratch / "truth.txt"
    result.export(out)
    adjusted = load_bal(out)
    return adjusted.cameras, adjusted.points


def simulate(prob: BalProblem, cams, pts, args, rng) -> tuple[np.ndarray, np.ndarray]:
    """Observations of the truth with noise and planted errors; the planted sizes (0: none)."""
    residuals, _ = bal_residuals(prob, cams, pts)
    pixels = prob.observed + residuals
    observed = pixels + rng.normal(0.0, args.sigma, pixels.shape)
    planted = rng.random(len(observed)) < args.fraction
    size = rng.uniform(args.min_size, args.max_size, planted.sum())
    angle = rng.uniform(0.0, 2.0 * np.pi, planted.sum())
    observed[planted] += size[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    sizes = np.zeros(len(observed))
    sizes[planted] = size
    return observed, sizes


def score(flags: np.ndarray, sizes: np.ndarray, rays: np.ndarray) -> str:
    """Planted errors found (all; those >= 10 px on points of >= 3 rays), good ones flagged."""
    planted = sizes > 0
    large = (sizes >= 10.0) & (rays >= 3)
    found = int((flags & planted).sum())
    return (
        f"found {found:5d} / {int(planted.sum())} (>= 10 px, >= 3 rays: "
        f"{int((flags & large).sum())} / {int(large.sum())})  good flagged "
        f"{int((flags & ~planted).sum()):4d}"
    )


def run(path: Path, args) -> None:
    real = load_bal(path)
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        cams, pts = truth_of(real, args.threads, scratch)
        observed, sizes = simulate(real, cams, pts, args, rng)
        block = scratch / "planted.txt"
        write_bal(block, real, observed)
        project = krarup.read_bal(block)
        rays = np.bincount(real.point_index, minlength=len(real.points))[real.point_index]
        print(
            f"\n{real.name}: {len(observed)} observations, {int((sizes > 0).sum())} planted "
            f"({args.min_size:g}-{args.max_size:g} px), noise {args.sigma:g} px, seed {args.seed}"
        )
        for k in args.ls_iterations:
            start = time.perf_counter()
            result = krarup.adjust(
                project, method="danish", threads=args.threads, settings={"ls_iterations": k}
            )
            seconds = time.perf_counter() - start
            ls = sum(1 for t in result.trace if t["phase"] == "least_squares")
            flags = np.asarray(result.gross, dtype=bool)
            print(
                f"  danish, ls_iterations {k:3d} ({ls:2d} run, {len(result.trace) - ls:2d} "
                f"reweighting)  {seconds:6.3f} s  {score(flags, sizes, rays)}  sigma0 "
                f"{result.sigma0:.4f}  rms kept {result.rms_kept:.4f} px  {result.status}"
            )
        start = time.perf_counter()
        result = krarup.adjust(project, method="least_squares", threads=args.threads)
        seconds = time.perf_counter() - start
        print(
            f"  least squares ({len(result.trace):2d} iterations)            {seconds:6.3f} s  "
            f"sigma0 {result.sigma0:.4f}  {result.status}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--problems", nargs="*", type=Path, default=sorted(DATA.glob("problem-*.bz2")))
    ap.add_argument("--ls-iterations", nargs="*", type=int, default=[100, 3])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sigma", type=float, default=0.5, help="noise, px")
    ap.add_argument(
        "--fraction", type=float, default=0.03, help="share of observations with a gross error"
    )
    ap.add_argument("--min-size", type=float, default=3.0, help="smallest gross error, px")
    ap.add_argument("--max-size", type=float, default=50.0, help="largest gross error, px")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    if not args.problems:
        sys.exit(f"no BAL problems in {DATA}; pass --problems, or fetch them: {SOURCES['bal']}")
    for path in args.problems:
        run(path, args)


if __name__ == "__main__":
    main()
