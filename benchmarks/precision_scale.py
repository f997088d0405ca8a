"""Benchmark: the precision output, exact against the local approximation, on aerial blocks.

For each size the block of ``aerial_blocks.py`` (same layout, same simulator options) is
adjusted by least squares three times in the same process: without precision, with
``precision_method = exact`` and with ``precision_method = approximate``; the precision step
is the engine's own ``precision["seconds"]``. For the approximation it prints the error that
the run states (from its sample of ``precision_sample`` image groups) and, where the exact run
was made, the true error over every image group, and over every point and image sd, from the
two runs' values:

    python benchmarks/precision_scale.py [--sizes 1000 5000] [--exact-up-to 5000]
        [--sample 256] [--threads 2] [--workdir DIR] [--json FILE]

The statements it checks are exact facts (every approximate redundancy number >= the exact
one, every approximate sd <= the exact one); a violation is printed as such.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from aerial_blocks import block_options, ensure_block, log

import krarup


def nearest_rank(x: np.ndarray, q: float) -> float:
    s = np.sort(x)
    return float(s[max(int(np.ceil(q * len(s))), 1) - 1])


def stats(x: np.ndarray) -> dict:
    return {"mean": float(x.mean()), "p95": nearest_rank(x, 0.95), "max": float(x.max())}


def run(project, threads: int, settings: dict):
    start = time.perf_counter()
    res = krarup.adjust(project, method="least_squares", threads=threads, settings=settings)
    return res, time.perf_counter() - start


def measure(images: int, workdir: Path, threads: int, sample: int, exact: bool) -> dict:
    folder, _, _ = ensure_block(workdir, block_options(images), seed=1)
    project = krarup.read_project(folder)
    log(f"{images} images: least squares")
    plain, plain_s = run(project, threads, {})
    record: dict = {
        "images": images,
        "observations": len(plain.groups["kind"]),
        "adjust_s": plain_s,
    }
    log(f"{images} images: approximate precision")
    approx, approx_s = run(
        project,
        threads,
        {
            "precision": "true",
            "precision_method": "approximate",
            "precision_sample": str(sample),
        },
    )
    pa = approx.precision
    record["approximate"] = {
        "precision_s": pa["seconds"],
        "run_s": approx_s,
        **{
            k: v
            for k, v in pa["approximation"].items()
            if not k.startswith("sample_") and k != "control_groups"
        },
        "sample": pa["approximation"]["sample"],
    }
    if exact:
        log(f"{images} images: exact precision")
        ex, ex_s = run(project, threads, {"precision": "true", "precision_method": "exact"})
        pe = ex.precision
        kind = np.asarray(ex.groups["kind"])
        image = kind == "image"
        error = pa["redundancy"] - pe["redundancy"]
        sd = {}
        for table in ("images", "points"):
            sa, se = getattr(approx, table)["sd"], getattr(ex, table)["sd"]
            ok = np.isfinite(se) & (se > 0)
            sd[table] = 1.0 - sa[ok] / se[ok]
        record["exact"] = {"precision_s": pe["seconds"], "run_s": ex_s}
        record["true_error"] = {
            "redundancy_image_groups": stats(error[image]),
            "redundancy_control_groups": stats(error[~image]) if (~image).any() else None,
            "point_sd": stats(sd["points"]),
            "image_sd": stats(sd["images"]),
            "overstatement_total": float(pa["redundancy_sum"] - pe["redundancy_sum"]),
            "bounds_hold": bool(
                np.all(error >= -1e-9) and all(np.all(v >= -1e-12) for v in sd.values())
            ),
        }
        groups = pa["approximation"]["sample_groups"]
        record["sample_check"] = float(
            np.max(
                np.abs(pa["approximation"]["sample_exact_redundancy"] - pe["redundancy"][groups])
            )
        )
    return record


def show(r: dict) -> None:
    a = r["approximate"]
    print(f"\n{r['images']} images, {r['observations']} image observations")
    print(f"  least squares without precision: {r['adjust_s']:.2f} s")
    print(f"  approximate precision: {a['precision_s']:.2f} s (sample {a['sample']} groups)")
    e = a["redundancy_error"]
    print(
        f"    stated redundancy error r_approx - r_exact: mean {e['mean']:.4f}, "
        f"p95 {e['p95']:.4f}, max {e['max']:.4f}"
    )
    e = a["control_redundancy_error"]
    if e:
        print(
            f"    stated control-group redundancy error: mean {e['mean']:.4f}, "
            f"p95 {e['p95']:.4f}, max {e['max']:.4f} ({e['count']} groups)"
        )
    for name in ("point_sd_error", "image_sd_error"):
        e = a[name]
        if e:
            print(
                f"    stated {name} (1 - sd_approx/sd_exact): mean {e['mean']:.4f}, "
                f"p95 {e['p95']:.4f}, max {e['max']:.4f} ({e['count']} values)"
            )
    print(
        f"    overstatement total {a['redundancy_overstatement_total']:.1f} "
        f"of n - u = {a['redundancy_exact_sum']:.1f}"
    )
    if "exact" in r:
        t = r["true_error"]
        print(f"  exact precision: {r['exact']['precision_s']:.2f} s")
        for name, e in t.items():
            if isinstance(e, dict):
                print(
                    f"    true {name}: mean {e['mean']:.4f}, p95 {e['p95']:.4f}, max {e['max']:.4f}"
                )
        print(f"    bounds hold: {t['bounds_hold']}; sample vs exact run: {r['sample_check']:.1e}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000])
    parser.add_argument("--exact-up-to", type=int, default=5000, help="largest exact run")
    parser.add_argument("--sample", type=int, default=256, help="precision_sample (256)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.workdir or Path(tmp)
        records = []
        for n in args.sizes:
            r = measure(n, workdir, args.threads, args.sample, n <= args.exact_up_to)
            show(r)
            records.append(r)
    if args.json:
        args.json.write_text(json.dumps(records, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
