"""Command-line arguments of `krarup simulate` and `krarup evaluate`, apart from the modules
that run them: building the parser must not import numpy or the simulator (start-up time)."""

from __future__ import annotations

import argparse
import math

#: the methods `krarup evaluate` compares, in the order of its tables
METHODS = (
    "danish",
    "danish_redundancy",
    "snooping",
    "huber",
    "tukey",
    "cauchy",
    "igg3",
    "l1",
    "lp",
    "least_squares",
)

#: block geometries of `krarup evaluate`: simulate() options over its defaults (3 x 8 images)
GEOMETRIES = {
    "standard": {},
    "high_overlap": {"forward_overlap": 0.8, "side_overlap": 0.6},
    "sparse_control": {"control_spacing": 6.0, "height_control_spacing": 8.0},
    "small": {"strips": 2, "images_per_strip": 4},
}
DEFAULT_GEOMETRIES = ("standard", "high_overlap", "sparse_control")


def whole(minimum: int):
    """An argparse type: a whole number of at least `minimum` (argparse names the flag)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{text}' is not a whole number") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    parse.__name__ = "whole number"
    return parse


def positive(text: str) -> float:
    """An argparse type: a finite number > 0 (nan, inf and 0 are refused)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def share(text: str) -> float:
    """An argparse type: a number in [0, 1)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1), got {text}")
    return value


SIMULATE_FLAGS = [
    ("--strips", whole(1), "number of strips (3)"),
    ("--images-per-strip", whole(2), "images per strip (8)"),
    ("--points-per-position", whole(1), "object points per standard position (2)"),
    ("--check-points", whole(0), "interior check points (4)"),
    ("--image-errors", whole(0), "gross errors on points with >= 3 rays (10)"),
    ("--two-ray-errors", whole(0), "additional gross errors on two-ray points (1)"),
    ("--control-errors", whole(0), "gross errors in control (1)"),
    ("--error-min", positive, "smallest planted error, in sigmas (20)"),
    ("--error-max", positive, "largest planted error, in sigmas (60)"),
    ("--sigma-image", positive, "image sigma in the image unit (0.005 mm)"),
    ("--pixel-size", positive, "pixel size in mm for --image-unit px (0.012)"),
    ("--flying-height", positive, "flying height above mean terrain, m (1500)"),
]


def simulate_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of `krarup simulate` (and `python -m krarup.simulate`)."""
    parser.add_argument("outdir", help="project folder to write (must be empty or new)")
    parser.add_argument("--seed", type=whole(0), required=True, help="random seed (required)")
    for flag, kind, text in SIMULATE_FLAGS:
        parser.add_argument(flag, type=kind, default=None, help=text)
    parser.add_argument("--image-unit", choices=["mm", "px"], default=None, help="image unit (mm)")
    parser.add_argument(
        "--no-noise", action="store_true", help="noise-free observations and control"
    )
    parser.add_argument(
        "--exact-approximations",
        action="store_true",
        help="approximate = true orientations",
    )
    parser.add_argument(
        "--write-points",
        action="store_true",
        help="also write points.csv (truth +- 1 m)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the simulator files in a non-empty folder",
    )


def evaluate_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of `krarup evaluate`."""
    parser.add_argument("--out", required=True, help="folder for summary.csv, summary.md, ...")
    parser.add_argument("--seeds", type=whole(1), default=20, help="blocks per geometry (20)")
    parser.add_argument("--first-seed", type=whole(0), default=1, help="first seed (1)")
    parser.add_argument(
        "--methods",
        default=",".join(METHODS),
        help="comma-separated methods (all); name+option=value runs a method with an option "
        "changed, e.g. danish_redundancy+sigma0_weighted=false (options: `krarup options`)",
    )
    parser.add_argument(
        "--geometries",
        default=",".join(DEFAULT_GEOMETRIES),
        help=f"comma-separated, of {', '.join(GEOMETRIES)} ({','.join(DEFAULT_GEOMETRIES)})",
    )
    parser.add_argument(
        "--error-rate", type=share, default=0.02, help="share of image observations (0.02)"
    )
    parser.add_argument("--error-min", type=positive, default=3.0, help="sigmas (3)")
    parser.add_argument("--error-max", type=positive, default=100.0, help="sigmas (100)")
    parser.add_argument("--no-plot", action="store_true", help="write no plots")
