"""Benchmark: krarup on simulated strip-wise aerial blocks of growing size.

For each requested size (default about 100, 1,000 and 5,000 images) the program simulates a
block with ``krarup.simulate`` (or reuses one already in the work folder with the same
parameters), with about 100 image observations per image and planted gross errors at about
1 % of the object points, and then measures, in the same process and with the same thread
count:

* ``krarup.read_project``: reading the project folder (wall seconds);
* ``krarup.adjust(method="least_squares")``: wall seconds, iterations;
* ``krarup.adjust(method="danish")``: wall seconds of the whole Danish schedule (least squares,
  drastic and soft phases and the final weights), iterations (length of ``trace``), solves
  (``timings["solves"]``), seconds per iteration, the engine's own split of the time into
  evaluation, Schur complement and factorisation (``timings``; the rest of the wall time is
  shown as "other"), whether the sparse solver was used, the status, sigma0, and the gross
  errors found against the planted ones (recall);
* the peak resident memory of the process (``resource.getrusage().ru_maxrss``) after the size.

At the end it prints the scaling (seconds per iteration per image across the sizes: constant
means linear time) and whether the goal "a 1,000-image block (~100,000 observations) through
the whole Danish schedule in under 10 s on 2 cores" is met.

    python benchmarks/aerial_blocks.py [--sizes 100 1000 5000] [--threads 2]
        [--workdir DIR] [--seed N] [--repeat N] [--json FILE]

Timings are best of ``--repeat`` runs (default 1). Without ``--workdir`` the blocks are
simulated into a temporary folder that is removed at the end.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import resource
import shlex
import shutil
import sys
import tempfile
import time
from pathlib import Path

import krarup
from krarup.simulate import simulate

# strips x images per strip for the standard sizes; other sizes get a block about twice as
# long as wide (in images)
LAYOUTS = {100: (5, 20), 1000: (20, 50), 5000: (50, 100)}
# with 60 % forward and 25 % side overlap, 11 object points per standard position give
# about 98 image observations per image, at every block size
POINTS_PER_POSITION = 11
GOAL_IMAGES = 1000
GOAL_SECONDS = 10.0
GOAL_THREADS = 2


def layout(images: int) -> tuple[int, int]:
    """Strips and images per strip for a block of about ``images`` images."""
    if images in LAYOUTS:
        return LAYOUTS[images]
    strips = max(1, round(math.sqrt(images / 2.0)))
    return strips, max(2, round(images / strips))


def block_options(images: int) -> dict:
    """The ``simulate`` options of the block of about ``images`` images.

    Image errors are 1 % of the tie points (the simulator makes (n + 2) (2 s + 1) standard
    positions of ``points_per_position`` points for s strips of n images; a few two-ray
    points are dropped); two-ray errors about 1 % of the two-ray points; control errors one
    per 250 images (the simulator's default block, 24 images, has 10 + 1 + 1).
    """
    strips, per_strip = layout(images)
    points = (per_strip + 2) * (2 * strips + 1) * POINTS_PER_POSITION
    return {
        "strips": strips,
        "images_per_strip": per_strip,
        "points_per_position": POINTS_PER_POSITION,
        "image_errors": max(1, round(0.01 * points)),
        "two_ray_errors": max(1, strips // 2),
        "control_errors": max(1, images // 250),
    }


def log(text: str) -> None:
    """Progress on stderr (stdout is flushed first, so the two interleave in order)."""
    sys.stdout.flush()
    print(f"  .. {text}", file=sys.stderr, flush=True)


def ensure_block(workdir: Path, options: dict, seed: int) -> tuple[Path, dict, float | None]:
    """Simulate the block into ``workdir``, or reuse it if it has the same parameters.

    Returns the project folder, the truth dict and the seconds simulating took (None when
    an existing block was reused).
    """
    name = (
        f"block_{options['strips']}x{options['images_per_strip']}"
        f"_p{options['points_per_position']}_s{seed}"
    )
    folder = workdir / name
    truth_file = folder / "truth.json"
    needed = ("project.toml", "images.csv", "observations.csv", "control.csv")
    if truth_file.is_file() and all((folder / f).is_file() for f in needed):
        truth = json.loads(truth_file.read_text())
        same = truth.get("seed") == seed and all(
            truth["options"].get(k) == v for k, v in options.items()
        )
        if same:
            return folder, truth, None
    log(f"simulating {name}")
    start = time.perf_counter()
    truth = simulate(folder, seed=seed, overwrite=True, **options)
    return folder, truth, time.perf_counter() - start


def best_of(repeat: int, fn):
    """Run ``fn`` ``repeat`` times; return the value of the fastest run and its seconds."""
    best = None
    for _ in range(repeat):
        start = time.perf_counter()
        value = fn()
        seconds = time.perf_counter() - start
        if best is None or seconds < best[1]:
            best = (value, seconds)
    return best


def score_errors(planted: list[dict], found: list[dict]) -> dict:
    """Match the flagged groups with the planted errors.

    An image error counts as found when its (image, point) group is flagged; on a two-ray
    point a flag on either ray counts, because no method can tell which of two rays is wrong;
    a control error counts when the control group of its kind at its point is flagged.
    "Extra" are flagged groups on points that carry no planted error.
    """
    flagged = {(g["kind"], g["image"], g["point"]) for g in found}
    flagged_points = {(g["kind"], g["point"]) for g in found}
    categories = {"image": [0, 0], "two_ray": [0, 0], "control": [0, 0]}
    for e in planted:
        if e["kind"] == "image" and e["rays"] == 2:
            cat, hit = "two_ray", ("image", e["point"]) in flagged_points
        elif e["kind"] == "image":
            cat, hit = "image", ("image", e["image"], e["point"]) in flagged
        else:
            cat, hit = "control", (e["kind"], None, e["point"]) in flagged
        categories[cat][0] += int(hit)
        categories[cat][1] += 1
    planted_points = {e["point"] for e in planted}
    matched = sum(hit for hit, _ in categories.values())
    return {
        "found": len(found),
        "planted": len(planted),
        "matched": matched,
        "recall": matched / len(planted) if planted else float("nan"),
        "extra": sum(g["point"] not in planted_points for g in found),
        "by_kind": {k: {"matched": h, "planted": n} for k, (h, n) in categories.items()},
    }


def peak_mib() -> float:
    """Peak resident memory of this process so far, MiB (ru_maxrss is KiB on Linux)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024 * 1024) if sys.platform == "darwin" else rss / 1024


def run_size(images: int, workdir: Path, seed: int, threads: int, repeat: int) -> dict:
    """Simulate (or reuse) one block and time reading it and both adjustments."""
    options = block_options(images)
    folder, truth, sim_seconds = ensure_block(workdir, options, seed)
    log(f"reading {folder.name}")
    project, read_seconds = best_of(repeat, lambda: krarup.read_project(folder))
    counts = project.counts
    log("least_squares")
    ls, ls_seconds = best_of(
        repeat, lambda: krarup.adjust(project, method="least_squares", threads=threads)
    )
    log("danish")
    dan, dan_seconds = best_of(
        repeat, lambda: krarup.adjust(project, method="danish", threads=threads)
    )
    t = dan.timings
    iterations = len(dan.trace)
    parts = {k: float(t[k]) for k in ("evaluation", "schur", "factorization")}
    parts["other"] = dan_seconds - sum(parts.values())
    ls_parts = {k: float(ls.timings[k]) for k in ("evaluation", "schur", "factorization")}
    ls_parts["other"] = ls_seconds - sum(ls_parts.values())
    return {
        "images": counts["images"],
        "strips": options["strips"],
        "images_per_strip": options["images_per_strip"],
        "points_per_position": options["points_per_position"],
        "points": counts["points"],
        "observations": counts["image_observations"],
        "control": counts["control"],
        "check": counts["check"],
        "simulate_seconds": sim_seconds,
        "read_seconds": read_seconds,
        "danish": {
            "seconds": dan_seconds,
            "iterations": iterations,
            "solves": int(t["solves"]),
            "seconds_per_iteration": dan_seconds / iterations if iterations else float("nan"),
            "parts": parts,
            "sparse": bool(t["sparse"]),
            "status": dan.status,
            "sigma0": dan.sigma0,
            "phases": [e["phase"] for e in dan.trace],
            "trace": dan.trace,
            "errors": score_errors(truth["errors"], dan.gross_errors),
        },
        "least_squares": {
            "seconds": ls_seconds,
            "iterations": len(ls.trace),
            "solves": int(ls.timings["solves"]),
            "parts": ls_parts,
            "status": ls.status,
            "sigma0": ls.sigma0,
        },
        "ratio_danish_least_squares": dan_seconds / ls_seconds,
        "peak_rss_mib": peak_mib(),
    }


def phase_counts(phases: list[str]) -> str:
    order = ("least_squares", "drastic", "soft")
    short = {"least_squares": "LS", "drastic": "drastic", "soft": "soft"}
    return " + ".join(f"{phases.count(p)} {short[p]}" for p in order if p in phases)


def print_size(r: dict, threads: int) -> None:
    d, ls, e = r["danish"], r["least_squares"], r["danish"]["errors"]
    sim = (
        "reused from the work folder"
        if r["simulate_seconds"] is None
        else f"{r['simulate_seconds']:.2f} s"
    )
    print(
        f"\n== {r['images']} images ({r['strips']} strips x {r['images_per_strip']}, "
        f"{r['points_per_position']} points per position), {threads} threads =="
    )
    rows = [
        ("images", f"{r['images']}"),
        ("points", f"{r['points']}"),
        (
            "observations",
            f"{r['observations']} image ({r['observations'] / r['images']:.1f} per image), "
            f"{r['control']} control + {r['check']} check points",
        ),
        ("simulate", sim),
        ("read_project", f"{r['read_seconds']:.3f} s"),
        (
            "danish",
            f"{d['seconds']:.3f} s wall, {d['iterations']} iterations "
            f"({phase_counts(d['phases'])}), {d['solves']} solves",
        ),
        ("  per iteration", f"{d['seconds_per_iteration']:.4f} s"),
    ]
    for name, seconds in d["parts"].items():
        rows.append((f"  {name}", f"{seconds:8.3f} s {100 * seconds / d['seconds']:5.1f} %"))
    rows += [
        ("  solver", "sparse" if d["sparse"] else "dense"),
        ("  status", f"{d['status']}, sigma0 {d['sigma0']:.6g}"),
        (
            "  gross errors",
            f"{e['found']} found, {e['matched']} of {e['planted']} planted "
            f"(recall {100 * e['recall']:.1f} %), {e['extra']} on unplanted points",
        ),
    ]
    for kind, k in e["by_kind"].items():
        rows.append((f"    {kind.replace('_', '-')}", f"{k['matched']} / {k['planted']}"))
    rows += [
        (
            "least_squares",
            f"{ls['seconds']:.3f} s wall, {ls['iterations']} iterations, {ls['status']}, "
            f"sigma0 {ls['sigma0']:.6g}",
        ),
        (
            "  split",
            ", ".join(f"{k} {v:.3f} s" for k, v in ls["parts"].items()),
        ),
        ("danish / LS", f"{r['ratio_danish_least_squares']:.2f}"),
        ("peak memory", f"{r['peak_rss_mib']:.0f} MiB (process ru_maxrss so far)"),
    ]
    for key, value in rows:
        print(f"  {key:<18} {value}")


def print_summary(records: list[dict], threads: int) -> None:
    print(f"\n== summary, {threads} threads ==")
    head = (
        f"  {'images':>6} {'obs':>8} {'iter':>4} {'danish s':>9} {'s/iter':>8} "
        f"{'us/iter/img':>11} {'vs first':>8} {'eval%':>6} {'schur%':>6} {'fact%':>6} "
        f"{'LS s':>7} {'D/LS':>5} {'recall':>7} {'MiB':>6}"
    )
    print(head)
    base = None
    for r in records:
        d = r["danish"]
        per_image = d["seconds_per_iteration"] / r["images"]
        base = base or per_image
        pct = {k: 100 * v / d["seconds"] for k, v in d["parts"].items()}
        print(
            f"  {r['images']:>6} {r['observations']:>8} {d['iterations']:>4} "
            f"{d['seconds']:>9.3f} {d['seconds_per_iteration']:>8.4f} {1e6 * per_image:>11.1f} "
            f"{per_image / base:>8.2f} {pct['evaluation']:>6.1f} {pct['schur']:>6.1f} "
            f"{pct['factorization']:>6.1f} {r['least_squares']['seconds']:>7.3f} "
            f"{r['ratio_danish_least_squares']:>5.2f} {100 * d['errors']['recall']:>6.1f}% "
            f"{r['peak_rss_mib']:>6.0f}"
        )
    if len(records) >= 2:
        first, last = records[0], records[-1]
        exponent = math.log(
            last["danish"]["seconds_per_iteration"] / first["danish"]["seconds_per_iteration"]
        ) / math.log(last["images"] / first["images"])
        print(
            f"  scaling: time per iteration ~ images^{exponent:.2f} from {first['images']} "
            f"to {last['images']} images (1.00 = linear)"
        )
    print_goal(records, threads)


def goal_record(records: list[dict]) -> dict | None:
    near = [r for r in records if abs(r["images"] - GOAL_IMAGES) <= 0.1 * GOAL_IMAGES]
    return near[0] if near else None


def print_goal(records: list[dict], threads: int) -> None:
    r = goal_record(records)
    goal = (
        f"goal: {GOAL_IMAGES}-image block (~100,000 observations) through the whole Danish "
        f"schedule in under {GOAL_SECONDS:g} s on {GOAL_THREADS} cores"
    )
    if r is None:
        print(f"  {goal}: not measured (no size near {GOAL_IMAGES} images)")
        return
    seconds = r["danish"]["seconds"]
    verdict = "MET" if seconds < GOAL_SECONDS else "NOT MET"
    note = "" if threads == GOAL_THREADS else f" (but measured with {threads} threads)"
    print(
        f"  {goal}: {verdict}, {seconds:.2f} s for {r['images']} images and "
        f"{r['observations']} observations{note}"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=[100, 1000, 5000],
        help="approximate numbers of images (100 1000 5000)",
    )
    parser.add_argument("--threads", type=int, default=2, help="threads for adjust (2)")
    parser.add_argument(
        "--workdir",
        type=Path,
        default=None,
        help="folder for the simulated blocks, reused across runs "
        "(default: a temporary folder, removed at the end)",
    )
    parser.add_argument("--seed", type=int, default=1, help="simulator seed (1)")
    parser.add_argument(
        "--repeat", type=int, default=1, help="time each step this many times, keep the best (1)"
    )
    parser.add_argument("--json", type=Path, default=None, help="write the numbers here")
    args = parser.parse_args(argv)
    if args.threads < 1 or args.repeat < 1:
        parser.error("--threads and --repeat must be >= 1")

    temporary = args.workdir is None
    workdir = Path(tempfile.mkdtemp(prefix="krarup-bench-")) if temporary else args.workdir
    workdir.mkdir(parents=True, exist_ok=True)
    print(
        f"krarup {krarup.__version__} aerial block benchmark, "
        f"{datetime.datetime.now().isoformat(timespec='seconds')}, "
        f"{platform.machine()} {platform.processor() or platform.system()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"threads {args.threads}, seed {args.seed}, repeat {args.repeat}, "
        f"load average {os.getloadavg()[0]:.2f} (other processes slow the timings)"
    )
    records = []
    try:
        for images in args.sizes:
            records.append(run_size(images, workdir, args.seed, args.threads, args.repeat))
            print_size(records[-1], args.threads)
    finally:
        if temporary:
            shutil.rmtree(workdir, ignore_errors=True)
    print_summary(records, args.threads)

    if args.json:
        r = goal_record(records)
        report = {
            "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "command": shlex.join(["python", *sys.argv]),
            "krarup": krarup.__version__,
            "machine": platform.machine(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_average_end": os.getloadavg()[0],
            "threads": args.threads,
            "seed": args.seed,
            "repeat": args.repeat,
            "sizes": records,
            "goal": {
                "images": GOAL_IMAGES,
                "seconds": GOAL_SECONDS,
                "threads": GOAL_THREADS,
                "measured_seconds": None if r is None else r["danish"]["seconds"],
                "met": None if r is None else r["danish"]["seconds"] < GOAL_SECONDS,
            },
        }
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
