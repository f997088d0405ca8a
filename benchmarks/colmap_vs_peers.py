"""Benchmark: krarup against Ceres on COLMAP sparse models.

For each COLMAP model (default: the Statue of Liberty model found by benchmarks/data.py,
unpacked into a temporary folder), each configuration and each thread count (default 1 and
2), the program runs one solver after another, each in a fresh child process (spawn), on the
same model and the same starting values:

* krarup least squares: ``krarup.read_colmap(path)``, then ``krarup.adjust(model,
  method="least_squares", threads=T, settings=...)``; and ``method="danish"``;
* Ceres 2.2 through ``pyceres.solve``, on the problem that pycolmap's C++ bundle adjuster
  builds from ``pycolmap.Reconstruction(path)`` (``create_default_ceres_bundle_adjuster``:
  autodiff reprojection cost of the model's own camera model, no Python callback), every
  registered image and every 3D point, no gauge held (``BundleAdjustmentGauge.UNSPECIFIED``:
  krarup holds none either), SPARSE_SCHUR and DENSE_SCHUR, ``num_threads = T``, Ceres's default
  tolerances, at most 100 iterations; trivial loss, then Cauchy and Huber at 1 and 2 px.

Configurations: ``poses`` (poses and points free, intrinsics held: krarup's default for
COLMAP) and ``intrinsics`` (also every intrinsic parameter of every camera: krarup
``intrinsics = "all"``, Ceres ``refine_focal_length``, ``refine_principal_point`` and
``refine_extra_params``).

Every final cost is recomputed here from the final model with pycolmap's own projection
(``Camera.img_from_cam`` without the cheirality check) on all observations: 0.5 * sum r^2,
pixels. For krarup the final model is the one ``result.export`` writes, read back by pycolmap
("check": its relative difference to ``result.cost``, and to ``result.cost_kept`` for the kept
observations). A Ceres observation counts as rejected when the norm of its residual 2-vector
is at least 3 x the loss scale; the kept cost is 0.5 * sum r^2 over the others. Times are the
solve call alone, best of ``--repeat``; peak memory is the child's resident-set increase
during the solve (as in ``bal_vs_peers.py``). Ratios are to krarup least squares at the same
configuration and thread count.

    python benchmarks/colmap_vs_peers.py [--models DIR ...] [--threads 1 2] [--repeat N]
        [--configs poses intrinsics] [--json OUT]
"""

from __future__ import annotations

import os

os.environ["OPENBLAS_NUM_THREADS"] = "1"

import argparse
import json
import math
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
from bal_vs_peers import (
    CERES_SOLVERS,
    GOAL_COST,
    GOAL_DANISH,
    GOAL_TIME,
    REJECT_FACTOR,
    ROBUST_LOSSES,
    ceres_adjuster,
    child_peak_mib,
    in_child,
    time_ceres,
    time_krarup,
)
from data import require

STATUE = "colmap/StatueOfLiberty-sparse-06a8452a.tar.bz2"  # found by data.require
CONFIGS = {
    "poses": {"krarup": {}, "ceres": (False, False, False)},
    "intrinsics": {"krarup": {"intrinsics": "all"}, "ceres": (True, True, True)},
}


def residual_table(rec) -> tuple[list[tuple[str, int]], np.ndarray]:
    """(image name, 3D point id) and the residual 2-vector of every observation of ``rec``."""
    keys, residuals = [], []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.image(image_id)
        camera = rec.camera(image.camera_id)
        observed = [p for p in image.points2D if p.has_point3D()]
        if not observed:
            continue
        xyz = np.array([rec.point3D(p.point3D_id).xyz for p in observed])
        xy = np.array([p.xy for p in observed])
        pose = image.cam_from_world().matrix()
        in_camera = xyz @ pose[:, :3].T + pose[:, 3]
        residuals.append(xy - camera.img_from_cam(in_camera, check_cheirality=False))
        keys.extend((image.name, int(p.point3D_id)) for p in observed)
    return keys, np.vstack(residuals)


def model_cost(rec) -> dict:
    keys, res = residual_table(rec)
    norms = np.sqrt((res**2).sum(axis=1))
    return {"keys": keys, "norms": norms, "cost": 0.5 * float((norms**2).sum())}


def run_krarup(path: str, method: str, threads: int, settings: dict, repeat: int) -> dict:
    """krarup.read_colmap, then krarup.adjust; the numbers of the result (child process)."""
    import pycolmap

    import krarup

    start = time.perf_counter()
    model = krarup.read_colmap(path)
    read_s = time.perf_counter() - start
    result, out = time_krarup(model, method, threads, settings, repeat, read_s)
    with tempfile.TemporaryDirectory(prefix="colmap-vs-peers-") as tmp:
        result.export(tmp)
        final = model_cost(pycolmap.Reconstruction(tmp))
    out["check"] = {
        "cost": final["cost"],
        "rel_diff": abs(final["cost"] - out["cost"]) / final["cost"],
    }
    if method == "danish":
        gross = np.asarray(result.gross, dtype=bool)
        groups = result.groups
        flagged = {
            (str(i), int(p)) for i, p, g in zip(groups["image"], groups["point"], gross) if g
        }
        kept = np.array([key not in flagged for key in final["keys"]])
        out["rejected"] = int(gross.sum())
        out["cost_kept"] = float(result.cost_kept)
        if hasattr(result, "rms_kept"):
            out["rms_kept_px"] = float(result.rms_kept)
        out["check"]["cost_kept"] = 0.5 * float((final["norms"][kept] ** 2).sum())
        out["check"]["kept_rel_diff"] = (
            abs(out["check"]["cost_kept"] - out["cost_kept"]) / out["check"]["cost_kept"]
        )
    return out


def run_ceres(
    path: str,
    threads: int,
    solver: str,
    loss: str,
    scale: float,
    refine: tuple,
    gauge: str,
    repeat: int,
) -> dict:
    """pycolmap's bundle-adjustment problem of the model, solved by pyceres (child process)."""
    import pycolmap

    pycolmap.logging.minloglevel = 2  # Ceres's warnings about failed steps: counted, not shown

    best, peak, memory_method, setup_s = math.inf, 0.0, "", math.inf
    for _ in range(repeat):  # a solve changes the reconstruction: rebuild for every run
        start = time.perf_counter()
        rec = pycolmap.Reconstruction(path)
        adjuster = ceres_adjuster(rec, rec.reg_image_ids(), refine, loss, scale, gauge)
        setup_s = min(setup_s, time.perf_counter() - start)
        summary, seconds, mib, memory_method = time_ceres(adjuster.problem, solver, threads)
        best, peak = min(best, seconds), max(peak, mib)
    final = model_cost(rec)
    out = {
        "solver": "ceres",
        "linear_solver": solver,
        "loss": loss,
        "scale": scale,
        "threads": threads,
        "setup_s": setup_s,
        "solve_s": best,
        "peak_mib": peak,
        "memory_method": memory_method,
        "child_peak_mib": child_peak_mib(),
        "cost": final["cost"],
        "gauge": gauge,
        "iterations": summary.num_successful_steps - 1,  # without Ceres's iteration 0
        "unsuccessful_steps": summary.num_unsuccessful_steps,
        "termination": str(summary.termination_type).rsplit(".", 1)[-1],
        "ceres_final_cost": summary.final_cost,
    }
    if loss != "trivial":
        kept = final["norms"] < REJECT_FACTOR * scale
        out["rejected"] = int((~kept).sum())
        out["cost_kept"] = 0.5 * float((final["norms"][kept] ** 2).sum())
    return out


def statue_model(tmp: str) -> str:
    with tarfile.open(require(STATUE)) as archive:
        archive.extractall(tmp, filter="data")
    return str(next(Path(tmp).glob("*/sparse/0")))


def row_text(name: str, r: dict, base: dict | None) -> str:
    if "error" in r:
        return f"| {name} | error: {r['error']} |||||||"
    time_ratio = f"{r['solve_s'] / base['solve_s']:.2f}" if base else "-"
    cost_diff = f"{100 * (r['cost'] / base['cost'] - 1):+.3f} %" if base else "-"
    kept = f"{r['cost_kept']:.2f}" if "cost_kept" in r else ""
    rejected = str(r.get("rejected", ""))
    return (
        f"| {name} | {r['cost']:.2f} | {kept} | {rejected} | {r['iterations']} "
        f"| {r['solve_s']:.3f} | {r['peak_mib']:.0f} | {time_ratio} | {cost_diff} |"
    )


def run_model(path: str, config: str, threads: int, gauges: list[str], repeat: int) -> dict:
    settings = CONFIGS[config]["krarup"]
    refine = CONFIGS[config]["ceres"]
    rows: list[tuple[str, dict]] = []
    ls = in_child(run_krarup, path, "least_squares", threads, settings, repeat)
    rows.append(("krarup least_squares", ls))
    for gauge in gauges:
        for solver in CERES_SOLVERS:
            r = in_child(run_ceres, path, threads, solver, "trivial", 1.0, refine, gauge, repeat)
            rows.append((f"Ceres {solver}, gauge {gauge}", r))
    n_ls = len(rows)
    danish = in_child(run_krarup, path, "danish", threads, settings, repeat)
    rows.append(("krarup danish", danish))
    for gauge in gauges:
        for loss, scale in ROBUST_LOSSES:
            r = in_child(
                run_ceres, path, threads, "SPARSE_SCHUR", loss, scale, refine, gauge, repeat
            )
            rows.append((f"Ceres {loss} {scale:g} px, gauge {gauge}", r))
    base = ls if "error" not in ls else None
    print(f"\n### {Path(path).parent.parent.name}, {config}, {threads} thread(s)\n")
    print(
        "| solver | cost | kept cost | rejected | iter | s | peak MiB "
        "| time / krarup LS | cost vs krarup LS |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, r in rows:
        print(row_text(name, r, base))
    for name, r in rows:
        if r.get("solver") == "krarup" and "check" in r:
            rms = f", RMS kept {r['rms_kept_px']:.4g} px" if "rms_kept_px" in r else ""
            print(
                f"- {name}: status {r['status']}, sigma0 {r['sigma0']:.4f}{rms}, check {r['check']}"
            )
    ceres = [r for name, r in rows[1:n_ls] if "error" not in r]
    goals = {}
    if base and ceres:
        fastest = min(ceres, key=lambda r: r["solve_s"])
        goals["ls_vs_ceres"] = (
            base["cost"] <= (1 + GOAL_COST) * min(r["cost"] for r in ceres)
            and base["solve_s"] <= GOAL_TIME * fastest["solve_s"]
        )
        print(
            f"- least squares: krarup {base['solve_s']:.3f} s, fastest Ceres "
            f"{fastest['solve_s']:.3f} s ({fastest['linear_solver']}, "
            f"gauge {fastest['gauge']}), ratio "
            f"{base['solve_s'] / fastest['solve_s']:.2f}; cost within {100 * GOAL_COST:g} % "
            f"and at most {GOAL_TIME:g} x the time: {'met' if goals['ls_vs_ceres'] else 'not met'}"
        )
    if base and "error" not in danish:
        ratio = danish["solve_s"] / base["solve_s"]
        goals["danish_vs_ls"] = ratio <= GOAL_DANISH
        robust = [r for name, r in rows[n_ls + 1 :] if "error" not in r]
        fastest_robust = min((r["solve_s"] for r in robust), default=math.nan)
        print(
            f"- Danish schedule / krarup least squares: {ratio:.2f} "
            f"({danish['iterations']} iterations against {base['iterations']}); fastest robust "
            f"Ceres / krarup Danish: {fastest_robust / danish['solve_s']:.2f}"
        )
    return {"model": path, "config": config, "threads": threads, "rows": rows, "goals": goals}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="*", help="COLMAP sparse model folders")
    parser.add_argument("--threads", nargs="*", type=int, default=[1, 2])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--configs", nargs="*", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument(
        "--gauges",
        nargs="*",
        default=["UNSPECIFIED", "TWO_CAMS_FROM_WORLD"],
        help="pycolmap BundleAdjustmentGauge values for the Ceres runs",
    )
    parser.add_argument("--json", help="write every number here")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="colmap-models-") as tmp:
        models = args.models or [statue_model(tmp)]
        results = [
            run_model(model, config, threads, args.gauges, args.repeat)
            for model in models
            for config in args.configs
            for threads in args.threads
        ]
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
