"""Scale benchmark: a synthetic BAL-like problem of 5,000 cameras and 5 million observations
through the whole Danish schedule; prints time and peak memory.

The cameras stand on a grid looking down (an aerial-like block), each point is seen by the
`--track` cameras around it, observations carry 1 px noise and 0.5 % of them a gross error of
20-50 px, and the starting values are perturbed. The problem is written once as a BAL text
file into the work folder and reused.

    python benchmarks/bal_scale.py [--cameras 5000] [--observations 5000000] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np

import krarup


def simulate(path: Path, cameras: int, observations: int, track: int, seed: int) -> dict:
    """An aerial-like block: cameras on a grid at height 5 looking down (BAL cameras look
    along their -z axis), each ground point seen by the `track` cameras around it."""
    rng = np.random.default_rng(seed)
    points = observations // track
    cols = int(np.ceil(np.sqrt(cameras * 2)))
    rows = int(np.ceil(cameras / cols))
    grid = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), -1).reshape(-1, 2)[:cameras]
    centres = np.column_stack([grid.astype(float), np.full(cameras, 5.0)])
    w = rng.normal(0.0, 0.01, (cameras, 3))
    # R(w) ~ I + [w]x for these small angles; t = -R C keeps the cameras where they are.
    t = -(centres + np.cross(w, centres))
    focal = 500.0
    # Ground points spread over the grid; each seen by the cameras of the 2x2 (or larger)
    # neighbourhood of grid nodes around it.
    ground = rng.uniform([0.0, 0.0], [cols - 1.0, rows - 1.0], (points, 2))
    base = np.floor(ground).astype(int)
    offsets = np.array([[0, 0], [1, 0], [0, 1], [1, 1], [-1, 0], [0, -1], [2, 0], [0, 2]])[:track]
    nodes = np.clip(base[:, None, :] + offsets[None, :, :], 0, [cols - 1, rows - 1])
    cam_idx = (nodes[..., 1] * cols + nodes[..., 0]).ravel()
    valid = cam_idx < cameras
    xyz = np.column_stack([ground, rng.uniform(-1.5, 1.5, points)])  # relief fixes f
    pt_idx = np.repeat(np.arange(points), track)
    # A point must keep two distinct cameras; duplicates (clipped at the border) are dropped.
    pairs = np.unique(np.column_stack([cam_idx[valid], pt_idx[valid]]), axis=0)
    cam_idx, pt_idx = pairs[:, 0], pairs[:, 1]
    keep = np.bincount(pt_idx, minlength=points)[pt_idx] >= 2
    cam_idx, pt_idx = cam_idx[keep], pt_idx[keep]
    used, pt_idx = np.unique(pt_idx, return_inverse=True)
    xyz = xyz[used]
    p = xyz[pt_idx] + np.cross(w[cam_idx], xyz[pt_idx]) + t[cam_idx]
    xy = focal * (-p[:, :2] / p[:, 2:3]) + rng.normal(0.0, 1.0, (len(p), 2))
    n_gross = int(0.005 * len(xy))
    gross = rng.choice(len(xy), n_gross, replace=False)
    xy[gross] += rng.choice([-1, 1], (n_gross, 2)) * rng.uniform(20, 50, (n_gross, 1))
    cams = np.column_stack([w, t, np.full(cameras, focal), np.zeros((cameras, 2))])
    cams[:, 3:6] += rng.normal(0.0, 0.01, (cameras, 3))
    xyz = xyz + rng.normal(0.0, 0.01, xyz.shape)
    with open(path, "w") as f:
        f.write(f"{cameras} {len(xyz)} {len(xy)}\n")
        np.savetxt(f, np.column_stack([cam_idx, pt_idx, xy]), fmt=["%d", "%d", "%.6f", "%.6f"])
        np.savetxt(f, cams.reshape(-1, 1), fmt="%.17g")
        np.savetxt(f, xyz.reshape(-1, 1), fmt="%.17g")
    return {"cameras": cameras, "points": len(xyz), "observations": len(xy), "planted": n_gross}


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=5000)
    parser.add_argument("--observations", type=int, default=5_000_000)
    parser.add_argument("--track", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workdir", default="/tmp/krarup-bal-scale")
    parser.add_argument("--method", default="danish")
    parser.add_argument("--json")
    args = parser.parse_args()
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    path = work / f"scale-{args.cameras}-{args.observations}-{args.track}-{args.seed}.txt"
    if not path.exists():
        t0 = time.perf_counter()
        facts = simulate(path, args.cameras, args.observations, args.track, args.seed)
        print(f"simulated {facts} in {time.perf_counter() - t0:.1f} s -> {path}")
    t0 = time.perf_counter()
    project = krarup.read_bal(path)
    t_read = time.perf_counter() - t0
    print(f"read {project.counts} in {t_read:.1f} s, peak {peak_mib():.0f} MiB")
    t0 = time.perf_counter()
    result = krarup.adjust(project, method=args.method, threads=args.threads)
    wall = time.perf_counter() - t0
    peak = peak_mib()
    phases = [t["phase"] for t in result.trace]
    report = {
        "method": args.method,
        "threads": args.threads,
        "status": result.status,
        "iterations": len(result.trace),
        "phases": {p: phases.count(p) for p in dict.fromkeys(phases)},
        "wall_s": wall,
        "read_s": t_read,
        "peak_mib": peak,
        "sigma0": result.sigma0,
        "gross_errors": int(result.gross.sum()),
        "timings": result.timings,
    }
    print(json.dumps(report, indent=1))
    print(
        f"goal: within 8 GiB of memory: {'met' if peak < 8192 else 'NOT met'} "
        f"(peak {peak / 1024:.2f} GiB)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
