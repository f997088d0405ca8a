"""Monte-Carlo comparison of the gross error detection methods on simulated blocks.

``evaluate(outdir, ...)`` simulates blocks with ``krarup.simulate`` (several geometries,
many seeds, planted errors of 3 to 100 sigma at a given rate, and the same blocks without
errors), adjusts each with every method and writes

- ``summary.csv`` and ``summary.md``: one row per geometry and method;
- ``errors.csv``: every planted error and whether each method flagged it;
- ``recall_by_size.png`` and ``recall_by_rays.png`` when matplotlib is installed.

Definitions (docs/evaluation.md):

- a flag is *true* when it names a planted error's group; flags on the other ray of a
  two-ray point that carries a planted error are left out (nothing tells the two rays
  apart); every other flag is *false*;
- ``recall``: planted errors flagged / planted errors, every kind and size;
- ``recall_10``: the same over the errors of at least 10 sigma on points with >= 3 rays and
  on control (the goal: >= 0.98); ``recall_10_image`` and ``recall_10_control`` split it
  into the image errors and the control errors;
- ``precision``: true flags / (true + false flags);
- ``success``: share of blocks in which every planted error on >= 3-ray points and control
  was flagged and no false flag was raised; ``success_10`` the same for the errors of at
  least 10 sigma (smaller errors may be missed);
- ``clean_false``: mean number of flags on the blocks without errors; ``clean_ok``: share
  of those blocks with no flag at all;
- ``rmse_check``: 3-D RMSE (m) of the adjusted check points against their true coordinates;
- ``time_s``: mean wall time of one adjustment.
"""

from __future__ import annotations

import argparse
import csv
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import krarup
from krarup._arguments import DEFAULT_GEOMETRIES, GEOMETRIES, METHODS, evaluate_arguments
from krarup.simulate import simulate

SIZE_BINS = (3.0, 5.0, 10.0, 20.0, 50.0, 100.0)
COLUMNS = (
    "geometry",
    "method",
    "blocks",
    "planted",
    "ran",
    "converged",
    "recall",
    "recall_10",
    "recall_10_image",
    "recall_10_control",
    "precision",
    "success",
    "success_10",
    "clean_false",
    "clean_ok",
    "rmse_check",
    "time_s",
)
ERROR_COLUMNS = (
    "geometry",
    "seed",
    "method",
    "kind",
    "image",
    "point",
    "rays",
    "size_sigma",
    "found",
)


def _read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _key(kind, image, point) -> tuple[str, str, str]:
    return (str(kind), str(image or ""), str(point))


def _check_rmse(result, folder: Path) -> float:
    truth = {r["point"]: r for r in _read_csv(folder / "truth_points.csv")}
    checks = [p for p, r in truth.items() if r["role"] == "check"]
    adjusted = dict(zip(result.points["point"], result.points["xyz"]))
    sq = [
        sum((float(adjusted[p][i]) - float(truth[p][c])) ** 2 for i, c in enumerate("XYZ"))
        for p in checks
        if p in adjusted
    ]
    return math.sqrt(sum(sq) / len(sq)) if sq else float("nan")


def _score(result, truth: dict) -> dict:
    """Compare one result with its block's planted errors."""
    planted = {_key(e["kind"], e["image"], e["point"]): e for e in truth["errors"]}
    flags = {_key(g["kind"], g["image"], g["point"]) for g in result.gross_errors}
    two_ray = {str(e["point"]) for e in truth["errors"] if e["kind"] == "image" and e["rays"] == 2}
    true = flags & set(planted)
    false = {k for k in flags - set(planted) if not (k[0] == "image" and k[2] in two_ray)}

    def must(e, min_size=0.0):
        return (e["kind"] != "image" or e["rays"] >= 3) and e["size_sigma"] >= min_size

    def all_found(min_size):
        return all(k in flags for k, e in planted.items() if must(e, min_size))

    return {
        "found": {k: k in flags for k in planted},
        "true": len(true),
        "false": len(false),
        "success": all_found(0.0) and not false,
        "success_10": all_found(10.0) and not false,
    }


def parse_method(spec: str) -> tuple[str, dict[str, str]]:
    """``name`` or ``name+option=value+...`` (a method with options changed, e.g.
    ``danish_redundancy+sigma0_weighted=false``) -> (name, settings)."""
    name, *pairs = spec.split("+")
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHODS)}")
    settings = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in krarup.OPTION_NAMES:
            raise ValueError(f"{spec!r}: expected option=value with a known option, got {pair!r}")
        settings[key] = value
    return name, settings


def _mean(values) -> float:
    values = [v for v in values if not (isinstance(v, float) and math.isnan(v))]
    return sum(values) / len(values) if values else float("nan")


def evaluate(
    outdir,
    *,
    seeds: int = 20,
    first_seed: int = 1,
    methods=METHODS,
    geometries=DEFAULT_GEOMETRIES,
    error_rate: float = 0.02,
    error_min: float = 3.0,
    error_max: float = 100.0,
    plot: bool = True,
    progress=None,
    **simulate_options,
) -> list[dict]:
    """Run the comparison and write its tables (and plots) to ``outdir``; returns the rows of
    summary.csv. ``geometries`` are names of ``GEOMETRIES`` or a dict name -> options;
    ``simulate_options`` apply to every block."""
    outdir = Path(outdir)
    if seeds < 1:
        raise ValueError(f"seeds must be at least 1, got {seeds}: no block would be adjusted")
    if not (math.isfinite(error_max) and 0 < error_min <= error_max):
        raise ValueError(
            f"need 0 < error_min <= error_max, both finite; got {error_min}, {error_max}"
        )
    if outdir.exists() and not outdir.is_dir():
        raise ValueError(f"the output {outdir} exists and is not a folder")
    outdir.mkdir(parents=True, exist_ok=True)
    if not isinstance(geometries, dict):
        unknown = [g for g in geometries if g not in GEOMETRIES]
        if unknown:
            raise ValueError(f"unknown geometry {unknown}; known: {sorted(GEOMETRIES)}")
        geometries = {g: GEOMETRIES[g] for g in geometries}
    specs = {m: parse_method(m) for m in methods}
    errors_rows, summary = [], []
    work = Path(tempfile.mkdtemp(prefix="krarup-evaluate-"))
    try:
        for gname, goptions in geometries.items():
            fields = ("scores", "clean", "rmse", "time", "status")
            stats = {m: {k: [] for k in fields} for m in specs}
            for seed in range(first_seed, first_seed + seeds):
                options = {**goptions, **simulate_options}
                dirty, clean = work / f"{gname}-{seed}", work / f"{gname}-{seed}-clean"
                truth = simulate(
                    dirty,
                    seed=seed,
                    error_rate=error_rate,
                    error_min=error_min,
                    error_max=error_max,
                    error_sizes="log_uniform",
                    **options,
                )
                simulate(
                    clean,
                    seed=seed,
                    image_errors=0,
                    two_ray_errors=0,
                    control_errors=0,
                    **options,
                )
                for method, (name, settings) in specs.items():
                    t0 = time.perf_counter()
                    result = krarup.adjust(dirty, method=name, settings=settings)
                    elapsed = time.perf_counter() - t0
                    st = stats[method]
                    st["time"].append(elapsed)
                    st["status"].append(result.status)
                    score = _score(result, truth)
                    st["scores"].append(score)
                    st["rmse"].append(_check_rmse(result, dirty))
                    for e in truth["errors"]:
                        k = _key(e["kind"], e["image"], e["point"])
                        errors_rows.append(
                            {
                                "geometry": gname,
                                "seed": seed,
                                "method": method,
                                "kind": e["kind"],
                                "image": e["image"] or "",
                                "point": e["point"],
                                "rays": e["rays"],
                                "size_sigma": round(e["size_sigma"], 3),
                                "found": int(score["found"][k]),
                            }
                        )
                    clean_result = krarup.adjust(clean, method=name, settings=settings)
                    st["clean"].append(len(clean_result.gross_errors))
                if progress:
                    progress(f"{gname} seed {seed} done")
                shutil.rmtree(dirty)
                shutil.rmtree(clean)
            for method in specs:
                summary.append(_summary_row(gname, method, stats[method], errors_rows))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    _write_csv(outdir / "summary.csv", COLUMNS, summary)
    _write_csv(outdir / "errors.csv", ERROR_COLUMNS, errors_rows)
    (outdir / "summary.md").write_text(markdown_table(summary))
    if plot:
        plot_recall(errors_rows, outdir)
    return summary


def _summary_row(gname, method, st, errors_rows) -> dict:
    mine = [r for r in errors_rows if r["geometry"] == gname and r["method"] == method]
    big = [r for r in mine if r["size_sigma"] >= 10 and (r["kind"] != "image" or r["rays"] >= 3)]
    big_image = [r for r in big if r["kind"] == "image"]
    big_control = [r for r in big if r["kind"] != "image"]
    scores = st["scores"]
    true, false = sum(s["true"] for s in scores), sum(s["false"] for s in scores)
    return {
        "geometry": gname,
        "method": method,
        "blocks": len(scores),
        "planted": len(mine),
        "ran": _mean([s in ("converged", "not_converged") for s in st["status"]]),
        "converged": _mean([s == "converged" for s in st["status"]]),
        "recall": _mean([r["found"] for r in mine]),
        "recall_10": _mean([r["found"] for r in big]),
        "recall_10_image": _mean([r["found"] for r in big_image]),
        "recall_10_control": _mean([r["found"] for r in big_control]),
        "precision": true / (true + false) if true + false else float("nan"),
        "success": _mean([s["success"] for s in scores]),
        "success_10": _mean([s["success_10"] for s in scores]),
        "clean_false": _mean(st["clean"]),
        "clean_ok": _mean([c == 0 for c in st["clean"]]),
        "rmse_check": _mean(st["rmse"]),
        "time_s": _mean(st["time"]),
    }


def _fmt(value) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return ""
        return f"{value:.4g}" if abs(value) < 1 else f"{value:.3f}"
    return str(value)


def _write_csv(path: Path, columns, rows) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for row in rows:
            w.writerow({k: _fmt(v) for k, v in row.items()})


def markdown_table(rows) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for row in rows:
        lines.append("| " + " | ".join(_fmt(row[c]) for c in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def _recall_by(rows, field, bins):
    """Per method: (bin labels, recall per bin) of the errors grouped by ``field``."""
    out = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        values = []
        for lo, hi in bins:
            sel = [r["found"] for r in mine if lo <= r[field] < hi]
            values.append(sum(sel) / len(sel) if sel else float("nan"))
        out[method] = values
    return out


def plot_recall(rows, outdir: Path) -> list[Path]:
    """Recall against error size (errors on >= 3-ray points and control) and against ray count
    (image errors) per method (needs matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    written = []
    image_rows = [r for r in rows if r["kind"] == "image"]
    findable = [r for r in rows if r["kind"] != "image" or r["rays"] >= 3]
    size_bins = list(zip(SIZE_BINS[:-1], SIZE_BINS[1:]))
    size_bins[-1] = (size_bins[-1][0], math.inf)
    ray_bins = [(2, 3), (3, 4), (4, 5), (5, 7), (7, math.inf)]
    size_labels = [f"{a:g}-{b:g}" for a, b in zip(SIZE_BINS, SIZE_BINS[1:])]
    for name, field, bins, data, labels in (
        ("recall_by_size.png", "size_sigma", size_bins, findable, size_labels),
        ("recall_by_rays.png", "rays", ray_bins, image_rows, ["2", "3", "4", "5-6", "7+"]),
    ):
        fig, ax = plt.subplots(figsize=(8, 5))
        colors = plt.get_cmap("tab20").colors
        for i, (method, values) in enumerate(_recall_by(data, field, bins).items()):
            style = "-" if i % 2 == 0 else "--"
            ax.plot(labels, values, style, marker="o", color=colors[i % 20], label=method)
        ax.set_xlabel("error size (sigma)" if field == "size_sigma" else "rays of the point")
        ax.set_ylabel("recall")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, ncol=2)
        fig.tight_layout()
        fig.savefig(outdir / name, dpi=120)
        plt.close(fig)
        written.append(outdir / name)
    return written


# ---------------------------------------------------------------------------
# command line


add_arguments = evaluate_arguments


def run_from_args(args: argparse.Namespace) -> int:
    try:
        rows = evaluate(
            args.out,
            seeds=args.seeds,
            first_seed=args.first_seed,
            methods=[m.strip() for m in args.methods.split(",") if m.strip()],
            geometries=[g.strip() for g in args.geometries.split(",") if g.strip()],
            error_rate=args.error_rate,
            error_min=args.error_min,
            error_max=args.error_max,
            plot=not args.no_plot,
            progress=lambda text: print(text, file=sys.stderr, flush=True),
        )
    except ValueError as exc:
        print(f"krarup evaluate: error: {exc}", file=sys.stderr)
        return 2
    print(markdown_table(rows), end="")
    print(f"tables written to {args.out}")
    return 0
