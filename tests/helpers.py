"""Shared helpers of the end-to-end tests: reading simulated blocks and comparing results."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np

from krarup.simulate import project_points, simulate

EO = ("X0", "Y0", "Z0", "omega", "phi", "kappa")
#: a standard block with planted errors: the simulator's defaults (3 strips x 8 images,
#: 10 image errors on >= 3-ray points, 1 on a two-ray point, 1 control error)
STANDARD_SEEDS = (1, 2, 3)
#: a small block for the tests that only need a valid project
SMALL = {
    "strips": 2,
    "images_per_strip": 4,
    "image_errors": 2,
    "two_ray_errors": 0,
    "control_errors": 0,
}


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def truth_of(folder: Path) -> dict:
    return json.loads((Path(folder) / "truth.json").read_text())


def truth_points(folder: Path) -> dict[str, np.ndarray]:
    return {
        r["point"]: np.array([float(r[k]) for k in "XYZ"])
        for r in rows(Path(folder) / "truth_points.csv")
    }


def truth_images(folder: Path) -> dict[str, np.ndarray]:
    return {
        r["image"]: np.array([float(r[k]) for k in EO])
        for r in rows(Path(folder) / "truth_images.csv")
    }


def planted(truth: dict) -> set[tuple[str, str, str]]:
    """(kind, image or '', point) of every planted error."""
    return {(e["kind"], e["image"] or "", str(e["point"])) for e in truth["errors"]}


def planted_many_rays(truth: dict) -> set[tuple[str, str, str]]:
    """Planted errors that the method must find: image errors on >= 3-ray points, control."""
    return {
        (e["kind"], e["image"] or "", str(e["point"]))
        for e in truth["errors"]
        if e["kind"] != "image" or e["rays"] >= 3
    }


def planted_two_ray_points(truth: dict) -> set[str]:
    return {str(e["point"]) for e in truth["errors"] if e["kind"] == "image" and e["rays"] == 2}


def flagged(result) -> set[tuple[str, str, str]]:
    return {(g["kind"], g["image"] or "", g["point"]) for g in result.gross_errors}


def false_flags(result, truth: dict) -> set[tuple[str, str, str]]:
    """Flags that are not planted errors, leaving out the groups of unresolved points (both
    rays of a two-ray point with an error fall: the method cannot tell which one is wrong)."""
    unresolved = set(result.unresolved)
    return {k for k in flagged(result) - planted(truth) if k[2] not in unresolved}


def points_by_name(result) -> dict[str, np.ndarray]:
    pts = result.points
    return dict(zip(pts["point"], pts["xyz"]))


def images_by_name(result) -> dict[str, np.ndarray]:
    ims = result.images
    return dict(zip(ims["image"], ims["orientation"]))


def make_exact(folder: Path) -> None:
    """Rewrite observations.csv and control.csv of a noise-free simulated block from its truth
    files at full precision, so that truth_points.csv / truth_images.csv (as printed) are the
    exact solution. The simulator prints control to 0.1 mm and image coordinates to 1e-6 mm,
    which is not exact enough for a 1e-6 m comparison."""
    folder = Path(folder)
    tp, ti = truth_points(folder), truth_images(folder)
    cam = truth_of(folder)["camera"]
    obs = rows(folder / "observations.csv")
    xy = project_points(
        np.array([ti[o["image"]] for o in obs]),
        (cam["principal_distance"], *cam["principal_point"]),
        np.array([tp[o["point"]] for o in obs]),
    )
    lines = ["image,point,x,y"]
    lines += [f"{o['image']},{o['point']},{float(x)!r},{float(y)!r}" for o, (x, y) in zip(obs, xy)]
    (folder / "observations.csv").write_text("\n".join(lines) + "\n")
    ctl = rows(folder / "control.csv")
    lines = ["point,X,Y,Z,sigma_xy,sigma_z,check"]
    for c in ctl:
        x, y, z = (float(v) for v in tp[c["point"]])
        lines.append(f"{c['point']},{x!r},{y!r},{z!r},{c['sigma_xy']},{c['sigma_z']},{c['check']}")
    (folder / "control.csv").write_text("\n".join(lines) + "\n")


def copy_block(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def small_block(folder: Path, seed: int = 3, **options) -> dict:
    return simulate(folder, seed=seed, **{**SMALL, **options})


def soft_weight(u: np.ndarray) -> np.ndarray:
    """The soft weight function as published (k = 0.6, a = 6, polynomial above 6; method.md)."""
    u = np.asarray(u, dtype=float)
    with np.errstate(divide="ignore", over="ignore"):
        return np.where(
            u < 1.0, 1.0, np.where(u <= 6.0, np.exp(-0.05 * (0.6 * u) ** 6), 0.0225 / u**4)
        )
