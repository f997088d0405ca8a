"""Synthetic aerial blocks with planted gross errors.

``simulate(outdir, seed=...)`` writes a complete project folder in the project
format (docs/format.md): ``project.toml``, ``images.csv``,
``observations.csv``, ``control.csv`` (and ``points.csv`` on request), plus the
error-free truth (``truth.json``, ``truth_images.csv``, ``truth_points.csv``)
that an evaluation compares the adjustment with.

The block
    ``strips`` x ``images_per_strip`` nadir frame images, strips along +X and
    stacked along +Y. Strips alternate direction: odd strips (1, 3, ...) fly
    towards +X with kappa ~ 0 gon, even strips towards -X with kappa ~ 200 gon
    (image x always points along the flight direction). Images are named
    ``<strip><number>``, e.g. ``101`` ... ``108``, ``201`` ...; within a strip
    they are numbered in flight order.

Tie points
    The von Gruber positions of every image (its nadir, the nadirs of its two
    neighbours in the strip, at x = +-b, and the middle of the side laps at
    y = +-(1 - side_overlap) * format / 2) map to one common ground grid, so
    each ground position is generated once, as a cluster of
    ``points_per_position`` object points. Every point is projected into every
    image and kept where it falls inside the format less ``margin``; points with
    fewer than two rays are dropped. The positions beyond the ends of the
    strips give two-ray points.

Units
    Camera options (``principal_distance``, ``format_size``, ``margin``,
    ``cluster_spread``, ``pixel_size``) are always millimetres. With
    ``image_unit="px"`` everything written (principal distance, principal
    point, ``sigma_image``, image coordinates) is divided by ``pixel_size``:
    the coordinates stay photo coordinates (y up, principal point at (0, 0)),
    so the collinearity equations are unchanged. ``sigma_image`` is given in
    the output image unit (default 0.005 mm, or 0.005 / pixel_size px).
    Object units are metres, angles gon.
"""

from __future__ import annotations

import argparse
import json
import math
import operator
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from krarup._arguments import SIMULATE_FLAGS, simulate_arguments

GON = math.pi / 200.0

DEFAULTS = {
    # block geometry
    "strips": 3,
    "images_per_strip": 8,
    "principal_distance": 153.0,  # mm
    "format_size": 230.0,  # mm, square format
    "forward_overlap": 0.60,
    "side_overlap": 0.25,
    "flying_height": 1500.0,  # m above mean terrain
    "alternate_strips": True,
    "attitude_jitter": 0.3,  # gon, sigma of omega and phi
    "kappa_jitter": 0.3,  # gon, sigma of kappa
    "position_jitter": 5.0,  # m, sigma of X0, Y0, Z0
    "terrain_relief": 50.0,  # m, max - min of the terrain over the block
    # tie points
    "points_per_position": 2,
    "cluster_spread": 3.0,  # mm at image scale, radius of a cluster
    "margin": 5.0,  # mm, kept clear of the format edge
    # control
    "control_spacing": 2.0,  # base lengths, full control along the perimeter
    "height_control_spacing": 4.0,  # base lengths, height control inside
    "check_points": 4,
    "sigma_control_xy": 0.02,  # m
    "sigma_control_z": 0.03,  # m
    # image observations
    "image_unit": "mm",
    "pixel_size": 0.012,  # mm
    "sigma_image": None,  # image_unit; None = 0.005 mm
    "noise": True,
    "noise_scale": 1.0,
    # planted gross errors
    "image_errors": 10,  # on points with >= error_min_rays rays
    "error_min_rays": 3,
    "two_ray_errors": 1,  # in addition, on two-ray points
    "control_errors": 1,
    "control_error_kind": "random",  # random | xy | z
    "error_min": 20.0,  # sigmas
    "error_max": 60.0,  # sigmas
    "error_sizes": "uniform",  # uniform | log_uniform, between error_min and error_max
    "error_rate": None,  # fraction of image observations; None = image_errors
    # approximations
    "approx_position_error": 2.0,  # m
    "approx_angle_error": 0.05,  # gon
    "exact_approximations": False,
    "write_points": False,
    "approx_point_error": 1.0,  # m
    # camera distortion (mm units; image_unit mm only) and the parameters to estimate
    "distortion": None,  # e.g. {"K1": 2e-8, "P1": 1e-7}; see docs/calibration.md
    "estimate": None,  # e.g. ["K1", "K2"]: written to project.toml (self-calibration)
    # output
    "name": "simulated block",
    "camera_id": "cam1",
    "overwrite": False,
}

SIM_FILES = (
    "project.toml",
    "images.csv",
    "observations.csv",
    "control.csv",
    "points.csv",
    "truth.json",
    "truth_images.csv",
    "truth_points.csv",
)


# ---------------------------------------------------------------------------
# collinearity


def rotation_matrix(omega, phi, kappa):
    """R = R_omega R_phi R_kappa (docs/format.md), angles in radians, broadcast.

    Returns an array of shape ``broadcast_shape + (3, 3)``.
    """
    w, p, k = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (omega, phi, kappa)))
    one, zero = np.ones_like(w), np.zeros_like(w)

    def mat(rows):
        return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)

    cw, sw, cp, sp, ck, sk = (
        np.cos(w),
        np.sin(w),
        np.cos(p),
        np.sin(p),
        np.cos(k),
        np.sin(k),
    )
    r_w = mat([[one, zero, zero], [zero, cw, -sw], [zero, sw, cw]])
    r_p = mat([[cp, zero, sp], [zero, one, zero], [-sp, zero, cp]])
    r_k = mat([[ck, -sk, zero], [sk, ck, zero], [zero, zero, one]])
    return r_w @ r_p @ r_k


def _eo_array(eo):
    if isinstance(eo, dict):
        eo = [eo[key] for key in ("X0", "Y0", "Z0", "omega", "phi", "kappa")]
    return np.asarray(eo, dtype=float)


def _camera_tuple(camera):
    if isinstance(camera, dict):
        x0, y0 = camera.get("principal_point", (0.0, 0.0))
        return float(camera["principal_distance"]), float(x0), float(y0)
    c, x0, y0 = camera
    return float(c), float(x0), float(y0)


def image_space(eo, xyz, angle_unit="gon"):
    """Return u = R^T (X - X0) of shape (N, 3); u[:, 2] < 0 means in front."""
    eo = _eo_array(eo)
    scale = {"gon": GON, "deg": math.pi / 180.0, "rad": 1.0}[angle_unit]
    rot = rotation_matrix(eo[..., 3] * scale, eo[..., 4] * scale, eo[..., 5] * scale)
    d = np.asarray(xyz, dtype=float) - eo[..., :3]
    # (R^T d)_j = sum_i r_ij d_i: the numerators and the denominator of docs/format.md
    return np.einsum("...ij,...i->...j", rot, d)


def project_points(eo, camera, xyz, angle_unit="gon"):
    """Project object points with the docs/format.md collinearity equations.

    eo: ``(X0, Y0, Z0, omega, phi, kappa)`` as a sequence, a dict with those
        keys, or an ``(N, 6)`` array (one orientation per point).
    camera: ``(c, x0, y0)`` or a dict with ``principal_distance`` and
        ``principal_point``.
    xyz: ``(3,)`` or ``(N, 3)`` object coordinates.
    Returns image coordinates ``(..., 2)``: x right, y up, in camera units.
    """
    c, x0, y0 = _camera_tuple(camera)
    u = image_space(eo, xyz, angle_unit)
    return np.stack([x0 - c * u[..., 0] / u[..., 2], y0 - c * u[..., 1] / u[..., 2]], axis=-1)


# ---------------------------------------------------------------------------
# the block


def _options(options):
    unknown = sorted(set(options) - set(DEFAULTS))
    if unknown:
        raise TypeError(f"unknown simulate option(s) {unknown}; valid: {sorted(DEFAULTS)}")
    opt = {**DEFAULTS, **options}
    for name in ("pixel_size", "flying_height", "principal_distance", "format_size"):
        if not (math.isfinite(opt[name]) and opt[name] > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {opt[name]}")
    for name in ("error_min", "error_max", "noise_scale"):
        if not math.isfinite(opt[name]):
            raise ValueError(f"{name} must be finite, got {opt[name]}")
    if opt["image_unit"] not in ("mm", "px"):
        raise ValueError(f"image_unit must be 'mm' or 'px', not {opt['image_unit']!r}")
    if opt["control_error_kind"] not in ("random", "xy", "z"):
        raise ValueError("control_error_kind must be 'random', 'xy' or 'z'")
    if opt["strips"] < 1 or opt["images_per_strip"] < 2:
        raise ValueError("need strips >= 1 and images_per_strip >= 2")
    if not 0.5 < opt["forward_overlap"] < 1.0:
        raise ValueError("forward_overlap must be in (0.5, 1) for the standard positions")
    if not 0.0 < opt["side_overlap"] < 1.0:
        raise ValueError("side_overlap must be in (0, 1)")
    if opt["points_per_position"] < 1:
        raise ValueError("points_per_position must be >= 1")
    if not 0 < opt["error_min"] <= opt["error_max"]:
        raise ValueError("need 0 < error_min <= error_max")
    if opt["error_sizes"] not in ("uniform", "log_uniform"):
        raise ValueError("error_sizes must be 'uniform' or 'log_uniform'")
    if opt["error_rate"] is not None and not 0.0 <= opt["error_rate"] < 1.0:
        raise ValueError("error_rate must be in [0, 1) or None")
    unit = 1.0 if opt["image_unit"] == "mm" else 1.0 / opt["pixel_size"]
    if opt["sigma_image"] is None:
        opt["sigma_image"] = 0.005 * unit
    if not (math.isfinite(opt["sigma_image"]) and opt["sigma_image"] > 0):
        raise ValueError(
            f"sigma_image must be a finite number > 0, got {opt['sigma_image']} "
            "(use noise=False for no noise)"
        )
    if not opt["noise"]:
        opt["noise_scale"] = 0.0
    opt["distortion"] = dict(opt["distortion"] or {})
    unknown = sorted(set(opt["distortion"]) - set(DISTORTION_TERMS))
    if unknown:
        raise ValueError(f"unknown distortion term(s) {unknown}; valid: {list(DISTORTION_TERMS)}")
    if opt["distortion"] and opt["image_unit"] != "mm":
        raise ValueError("distortion is simulated in mm: use image_unit='mm'")
    return opt, unit


DISTORTION_TERMS = ("K1", "K2", "K3", "P1", "P2", "B1", "B2")


def distortion(xy, terms):
    """Brown's radial and decentring distortion with affinity and shear at the ideal image
    coordinates ``xy`` (N, 2), principal point at the origin (docs/calibration.md)."""
    g = {k: float(terms.get(k, 0.0)) for k in DISTORTION_TERMS}
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = g["K1"] * r2 + g["K2"] * r2**2 + g["K3"] * r2**3
    dx = x * radial + g["P1"] * (r2 + 2 * x * x) + 2 * g["P2"] * x * y + g["B1"] * x + g["B2"] * y
    dy = y * radial + g["P2"] * (r2 + 2 * y * y) + 2 * g["P1"] * x * y
    return np.stack([dx, dy], axis=-1)


def _terrain(rng, extent, relief):
    """A smooth random surface Z(X, Y), mean 0 and range ``relief`` over extent."""
    xmin, xmax, ymin, ymax = extent
    size = max(xmax - xmin, ymax - ymin, 1.0)
    n = 4
    theta = rng.uniform(0, math.pi, n)
    wavelength = size * rng.uniform(0.5, 1.5, n)
    phase = rng.uniform(0, 2 * math.pi, n)
    amp = rng.uniform(0.5, 1.0, n)

    def raw(x, y):
        x, y = np.asarray(x, float)[..., None], np.asarray(y, float)[..., None]
        arg = 2 * math.pi * (x * np.cos(theta) + y * np.sin(theta)) / wavelength + phase
        return (amp * np.sin(arg)).sum(axis=-1)

    gx, gy = np.meshgrid(np.linspace(xmin, xmax, 60), np.linspace(ymin, ymax, 60))
    g = raw(gx, gy)
    offset, span = g.mean(), max(g.max() - g.min(), 1e-12)
    return lambda x, y: (raw(x, y) - offset) * (relief / span)


def _orientations(opt, rng, base, spacing):
    """True exterior orientations: arrays (names, strip, eo (M, 6) in gon)."""
    n, names, strip_of, rows = opt["images_per_strip"], [], [], []
    width = max(2, len(str(n)))
    for s in range(opt["strips"]):
        reverse = opt["alternate_strips"] and s % 2 == 1
        for i in range(n):
            j = n - 1 - i if reverse else i
            names.append(f"{s + 1}{i + 1:0{width}d}")
            strip_of.append(s + 1)
            rows.append(
                [
                    j * base,
                    s * spacing,
                    opt["flying_height"],
                    0.0,
                    0.0,
                    200.0 if reverse else 0.0,
                ]
            )
    eo = np.array(rows)
    m = len(rows)
    eo[:, :3] += rng.normal(0.0, opt["position_jitter"], (m, 3))
    eo[:, 3:5] += rng.normal(0.0, opt["attitude_jitter"], (m, 2))
    eo[:, 5] += rng.normal(0.0, opt["kappa_jitter"], m)
    return names, np.array(strip_of), eo


def _tie_points(opt, rng, base, spacing, terrain):
    """Ground clusters at the standard positions: xyz (N, 3), grid index (N, 2)."""
    n, ns, k = opt["images_per_strip"], opt["strips"], opt["points_per_position"]
    scale = opt["flying_height"] / opt["principal_distance"]
    jj, kk = np.meshgrid(np.arange(-1, n + 1), np.arange(0, 2 * ns + 1), indexing="ij")
    jj, kk = np.repeat(jj.ravel(), k), np.repeat(kk.ravel(), k)
    radius = opt["cluster_spread"] * scale * np.sqrt(rng.uniform(0, 1, jj.size))
    angle = rng.uniform(0, 2 * math.pi, jj.size)
    x = jj * base + radius * np.cos(angle)
    y = (kk - 1) * spacing / 2.0 + radius * np.sin(angle)
    return np.column_stack([x, y, terrain(x, y)]), np.column_stack([jj, kk])


def _observe(opt, eo, xyz):
    """Noise-free image observations (mm): image index, point index, xy."""
    c, half = opt["principal_distance"], opt["format_size"] / 2.0 - opt["margin"]
    reach = 1.5 * opt["format_size"] * opt["flying_height"] / c
    img_idx, pt_idx, coords = [], [], []
    for m in range(len(eo)):
        near = np.flatnonzero(
            (np.abs(xyz[:, 0] - eo[m, 0]) < reach) & (np.abs(xyz[:, 1] - eo[m, 1]) < reach)
        )
        u = image_space(eo[m], xyz[near])
        front = u[:, 2] < 0
        xy = project_points(eo[m], (c, 0.0, 0.0), xyz[near])
        keep = front & (np.abs(xy[:, 0]) <= half) & (np.abs(xy[:, 1]) <= half)
        img_idx.append(np.full(keep.sum(), m))
        pt_idx.append(near[keep])
        coords.append(xy[keep])
    return np.concatenate(img_idx), np.concatenate(pt_idx), np.concatenate(coords)


def _even_steps(lo, hi, step):
    """About evenly spaced integers from lo to hi (inclusive), about step apart."""
    count = max(1, round((hi - lo) / max(step, 1e-9))) + 1
    return sorted({int(v) for v in np.round(np.linspace(lo, hi, count))})


def _pick_control(opt, rng, grid, rays, xyz, base, spacing):
    """Choose control: returns dict point index -> 'full' | 'height' | 'check'."""
    n, ns = opt["images_per_strip"], opt["strips"]
    kmax = 2 * ns
    role, taken = {}, set()

    def take(j, k, kind):
        if (j, k) in taken:  # one control point per standard position
            return
        taken.add((j, k))
        cand = np.flatnonzero((grid[:, 0] == j) & (grid[:, 1] == k) & (rays >= 2))
        cand = [c for c in cand if c not in role]
        if not cand:  # fall back to the nearest free imaged point
            target = np.array([j * base, (k - 1) * spacing / 2.0])
            order = np.argsort(np.hypot(*(xyz[:, :2] - target).T))
            cand = [c for c in order if rays[c] >= 2 and c not in role][:1]
        if cand:
            best = max(cand, key=lambda c: (rays[c], -c))
            role[int(best)] = kind

    # full control on the perimeter: long edges every control_spacing bases,
    # the strip ends at the outer edges and the side-lap lines
    k_step = max(1, round(opt["control_spacing"] * base / spacing))
    for j in _even_steps(0, n - 1, opt["control_spacing"]):
        for k in (0, kmax):
            take(j, k, "full")
    for k in range(0, kmax + 1, 2 * k_step):
        for j in (0, n - 1):
            take(j, k, "full")
    # height control inside the block, on the interior side-lap lines
    inner_j = [j for j in _even_steps(0, n - 1, opt["height_control_spacing"]) if 0 < j < n - 1]
    if not inner_j and n >= 3:
        inner_j = [n // 2]
    inner_k = list(range(2, kmax, 2)) or [1]
    for k in inner_k:
        for j in inner_j:
            take(j, k, "height")
    # check points: interior, >= 3 rays, spread out by farthest-point sampling
    interior = (grid[:, 0] > 0) & (grid[:, 0] < n - 1) & (grid[:, 1] > 0) & (grid[:, 1] < kmax)
    cand = [c for c in np.flatnonzero(interior & (rays >= 3)) if c not in role]
    chosen = []
    if cand and opt["check_points"] > 0:
        where = xyz[cand, :2]
        dist = np.full(len(cand), np.inf)
        pick = int(rng.integers(len(cand)))
        while len(chosen) < min(opt["check_points"], len(cand)):
            chosen.append(cand[pick])
            dist = np.minimum(dist, np.hypot(*(where - where[pick]).T))
            pick = int(np.argmax(dist))
    for c in chosen:
        role[int(c)] = "check"
    return role


def _components(rng, size, sigma, count, across_base=False):
    """A gross error vector of ``count`` components: one or all of them get
    ``size * sigma`` with a random sign. With ``across_base`` a single-component
    image error goes into y: an error along the base (x) of a point seen in one
    strip changes only its height and cannot be located, whatever the method."""
    signs = rng.choice([-1.0, 1.0], count)
    if count == 1 or rng.uniform() < 0.5:
        mask = np.ones(count)
    elif across_base:
        mask = np.array([0.0, 1.0])
    else:
        mask = np.eye(count)[rng.integers(count)]
    return signs * mask * size * sigma + 0.0  # + 0.0: no negative zeros


def _across_base(obs, obs_pt, obs_img, eo):
    """Unit vector in the image of ``obs`` perpendicular to the base towards the other
    image of its two-ray point: an error along the base only moves the point in depth."""
    other = [int(k) for k in np.flatnonzero(obs_pt == obs_pt[obs]) if k != obs]
    e1, e2 = eo[obs_img[obs]], eo[obs_img[other[0]]]
    b = image_space(e1, np.asarray(e2[:3], dtype=float))
    d = np.array([-b[1], b[0]])
    return d / np.linalg.norm(d)


def _plant_errors(opt, rng, obs_pt, rays, role, names_pts, sigma_img, images):
    """Choose and size the planted errors; returns (list of dicts, obs deltas)."""
    obs_img, eo = images
    used = set()  # points that already carry an error
    planted, obs_delta, ctrl_delta = [], {}, {}

    def choose(cands, count, what, exclude=()):
        cands = [c for c in cands if c not in used and c not in exclude]
        if count > len(cands):
            raise ValueError(f"cannot plant {count} {what}: only {len(cands)} candidate points")
        picks = [int(c) for c in rng.choice(cands, count, replace=False)] if count else []
        used.update(picks)
        return picks

    def error_size():
        lo, hi = opt["error_min"], opt["error_max"]
        if opt["error_sizes"] == "log_uniform":
            return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        return rng.uniform(lo, hi)

    # control and check points carry no image error
    many = np.flatnonzero(rays >= opt["error_min_rays"])
    count = opt["image_errors"]
    if opt["error_rate"] is not None:
        count = int(round(opt["error_rate"] * len(obs_pt)))
    image_points = choose(many, count, "image errors", role)
    two = np.flatnonzero(rays == 2)
    two_ray_points = choose(two, opt["two_ray_errors"], "two-ray errors", role)
    for p in image_points + two_ray_points:
        size = error_size()
        obs = int(rng.choice(np.flatnonzero(obs_pt == p)))
        vec = _components(rng, size, sigma_img, 2, across_base=True)
        if rays[p] == 2:
            # same r = size * sigma, in the one direction a two-ray point can reveal
            sign = rng.choice([-1.0, 1.0])
            vec = sign * np.sqrt(2.0) * size * sigma_img * _across_base(obs, obs_pt, obs_img, eo)
        obs_delta[obs] = vec
        planted.append(
            {
                "kind": "image",
                "obs": obs,
                "point": names_pts[p],
                "rays": int(rays[p]),
                "error": vec.tolist(),
                "size_sigma": float(size),
                "sigma": float(sigma_img),
            }
        )

    kind_opt = opt["control_error_kind"]
    ctrl = [c for c, r in role.items() if r == "full" or (r == "height" and kind_opt != "xy")]
    # Errors go on the best-imaged control points: on a point seen in one strip
    # only, a control error and an error of its rays can be told apart only weakly.
    most = max((rays[c] for c in ctrl), default=0)
    ctrl = [c for c in ctrl if rays[c] >= min(most, 5)]
    for p in choose(sorted(ctrl), opt["control_errors"], "control errors"):
        if role[p] == "height" or kind_opt == "z":
            kind = "control_z"
        else:
            kind = "control_xy" if kind_opt == "xy" or rng.uniform() < 0.5 else "control_z"
        sigma = opt["sigma_control_xy"] if kind == "control_xy" else opt["sigma_control_z"]
        size = error_size()
        vec = _components(rng, size, sigma, 2 if kind == "control_xy" else 1)
        ctrl_delta[p] = (kind, vec)
        planted.append(
            {
                "kind": kind,
                "image": None,
                "point": names_pts[p],
                "rays": int(rays[p]),
                "error": vec.tolist(),
                "size_sigma": float(size),
                "sigma": float(sigma),
            }
        )
    return planted, obs_delta, ctrl_delta


# ---------------------------------------------------------------------------
# writing


def _csv(path, header, columns, formats):
    """Write columns (equal-length sequences) with per-column % formats."""
    lines = [",".join(header)]
    fmt = ",".join(formats)
    lines.extend(fmt % row for row in zip(*columns))
    path.write_text("\n".join(lines) + "\n")


def _project_toml(opt, unit, files):
    c = opt["principal_distance"] * unit
    lines = [
        f"name = {json.dumps(opt['name'])}",
        'angle_unit = "gon"',
        f'image_unit = "{opt["image_unit"]}"',
        f"sigma_image = {opt['sigma_image']!r}",
        f"flying_height = {float(opt['flying_height'])!r}",
        "",
        "[files]",
        *(f'{key} = "{value}"' for key, value in files.items()),
        "",
        "[[camera]]",
        f"id = {json.dumps(opt['camera_id'])}",
        f"principal_distance = {c!r}",
        "principal_point = [0.0, 0.0]",
    ]
    if opt["estimate"]:
        lines.append(f"estimate = {json.dumps(list(opt['estimate']))}")
    lines.append("")
    return "\n".join(lines)


def _install(tmp, outdir, overwrite):
    """Move the finished folder ``tmp`` into place as ``outdir``."""
    if not outdir.exists():
        os.rename(tmp, outdir)
        return
    if not any(outdir.iterdir()):
        outdir.rmdir()
        os.rename(tmp, outdir)
        return
    if not overwrite:
        raise FileExistsError(f"{outdir} is not empty (use overwrite=True)")
    # replace the simulator's files; any other file in the folder is left alone
    new = {f.name for f in tmp.iterdir()}
    for name in SIM_FILES:
        if name in new:
            os.replace(tmp / name, outdir / name)
        elif (outdir / name).is_file():
            (outdir / name).unlink()
    shutil.rmtree(tmp)


def simulate(outdir, *, seed, **options):
    """Write a synthetic aerial block with planted gross errors to ``outdir``.

    Options (see ``DEFAULTS`` for every default) include ``strips`` (3),
    ``images_per_strip`` (8), ``principal_distance`` (153 mm),
    ``format_size`` (230 mm), ``forward_overlap`` (0.60), ``side_overlap``
    (0.25), ``flying_height`` (1500 m), ``terrain_relief`` (50 m),
    ``points_per_position`` (2), ``check_points`` (4), ``sigma_control_xy``
    (0.02 m), ``sigma_control_z`` (0.03 m), ``sigma_image`` (0.005 mm),
    ``image_unit`` ("mm" or "px"), ``pixel_size`` (0.012 mm), ``noise`` (True),
    ``noise_scale`` (1.0), ``image_errors`` (10, on points with >= 3 rays),
    ``two_ray_errors`` (1, additional, on two-ray points), ``control_errors``
    (1), ``error_min`` / ``error_max`` (20 / 60 sigmas), ``error_sizes``
    ("uniform", or "log_uniform" between those bounds), ``error_rate`` (None;
    a fraction of the image observations replaces ``image_errors``),
    ``approx_position_error`` (2 m), ``approx_angle_error`` (0.05 gon),
    ``exact_approximations`` (False), ``write_points`` (False),
    ``overwrite`` (False).

    Independent random streams (derived from ``seed``) drive the geometry, the
    image noise, the control noise, the planted errors and the approximations,
    so e.g. turning the noise off leaves the block and its errors unchanged.
    Returns the truth dict that is also written to ``truth.json``.
    """
    opt, unit = _options(options)
    if not hasattr(seed, "__index__") or operator.index(seed) < 0:
        raise ValueError(f"seed must be a whole number >= 0, got {seed!r}")
    outdir = Path(outdir)
    if outdir.exists() and (
        not outdir.is_dir() or (any(outdir.iterdir()) and not opt["overwrite"])
    ):
        raise FileExistsError(f"{outdir} exists and is not an empty folder (use overwrite=True)")
    streams = np.random.SeedSequence(seed).spawn(6)
    rng_geo, rng_img, rng_ctl, rng_err, rng_apx, rng_pts = (
        np.random.default_rng(s) for s in streams
    )

    # geometry
    c, fmt, height = opt["principal_distance"], opt["format_size"], opt["flying_height"]
    base = (1.0 - opt["forward_overlap"]) * fmt * height / c
    spacing = (1.0 - opt["side_overlap"]) * fmt * height / c
    n, ns = opt["images_per_strip"], opt["strips"]
    extent = (-base, n * base, -spacing / 2.0, (ns - 0.5) * spacing)
    terrain = _terrain(rng_geo, extent, opt["terrain_relief"])
    img_names, strip_of, eo = _orientations(opt, rng_geo, base, spacing)
    xyz, grid = _tie_points(opt, rng_geo, base, spacing, terrain)

    # observations; drop points with fewer than two rays
    obs_img, obs_pt, obs_mm = _observe(opt, eo, xyz)
    if opt["distortion"]:
        obs_mm = obs_mm + distortion(obs_mm, opt["distortion"])
    rays = np.bincount(obs_pt, minlength=len(xyz))
    keep = rays >= 2
    new_index = np.cumsum(keep) - 1
    sel = keep[obs_pt]
    obs_img, obs_pt, obs_mm = obs_img[sel], new_index[obs_pt[sel]], obs_mm[sel]
    xyz, grid, rays = xyz[keep], grid[keep], rays[keep]
    order = np.lexsort((obs_pt, obs_img))
    obs_img, obs_pt, obs_mm = obs_img[order], obs_pt[order], obs_mm[order]
    pt_names = [str(1001 + i) for i in range(len(xyz))]

    role = _pick_control(opt, rng_geo, grid, rays, xyz, base, spacing)
    xy_count = sum(r == "full" for r in role.values())
    z_count = sum(r in ("full", "height") for r in role.values())
    if xy_count < 2 or z_count < 3:
        raise ValueError(f"block has no datum: {xy_count} XY and {z_count} Z control points")

    # image observations in the output unit, with noise and planted errors
    sigma_img = opt["sigma_image"]
    true_obs = obs_mm * unit
    observed = true_obs.copy()
    if opt["noise_scale"] > 0:
        observed += rng_img.normal(0.0, sigma_img * opt["noise_scale"], observed.shape)
    planted, obs_delta, ctrl_delta = _plant_errors(
        opt, rng_err, obs_pt, rays, role, pt_names, sigma_img, (obs_img, eo)
    )
    for i, delta in obs_delta.items():
        observed[i] += delta
    for err in planted:
        if err["kind"] == "image":
            err["image"] = img_names[obs_img[err.pop("obs")]]
    planted = [
        {
            key: e[key]
            for key in (
                "kind",
                "image",
                "point",
                "rays",
                "error",
                "size_sigma",
                "sigma",
            )
        }
        for e in planted
    ]

    # control
    ctrl = sorted(role)
    given = xyz[ctrl].copy()
    sxy, sz = opt["sigma_control_xy"], opt["sigma_control_z"]
    if opt["noise_scale"] > 0:
        given[:, :2] += rng_ctl.normal(0.0, sxy * opt["noise_scale"], (len(ctrl), 2))
        given[:, 2] += rng_ctl.normal(0.0, sz * opt["noise_scale"], len(ctrl))
    for row, p in enumerate(ctrl):
        if p in ctrl_delta:
            kind, vec = ctrl_delta[p]
            if kind == "control_xy":
                given[row, :2] += vec
            else:
                given[row, 2] += vec[0]

    # approximations
    approx = eo.copy()
    if not opt["exact_approximations"]:
        approx[:, :3] += rng_apx.normal(0.0, opt["approx_position_error"], (len(eo), 3))
        approx[:, 3:] += rng_apx.normal(0.0, opt["approx_angle_error"], (len(eo), 3))

    # truth summary
    hist = np.bincount(rays)
    ray_histogram = {str(r): int(hist[r]) for r in range(2, len(hist)) if hist[r]}
    counts = {
        "images": len(img_names),
        "points": len(xyz),
        "observations": len(obs_pt),
        "control_full": xy_count,
        "control_height": z_count - xy_count,
        "check_points": sum(r == "check" for r in role.values()),
        # each count is planted exactly, or _plant_errors raised ValueError
        "image_errors": sum(e["kind"] == "image" for e in planted) - opt["two_ray_errors"],
        "two_ray_errors": opt["two_ray_errors"],
        "control_errors": opt["control_errors"],
    }
    counts["planted_errors"] = len(planted)
    truth = {
        "seed": seed,
        "options": {k: v for k, v in opt.items() if k != "overwrite"},
        "counts": counts,
        "ray_histogram": ray_histogram,
        "errors": planted,
        "image_unit": opt["image_unit"],
        "sigma_image": sigma_img,
        "camera": {
            "id": opt["camera_id"],
            "principal_distance": c * unit,
            "principal_point": [0.0, 0.0],
            "format_size": fmt * unit,
            "pixel_size": opt["pixel_size"] if unit != 1.0 else None,
            "distortion": opt["distortion"],
        },
        "base_length": base,
        "strip_spacing": spacing,
        "strip_directions": (
            "alternating: odd strips +X (kappa 0 gon), even strips -X (kappa 200 gon)"
        )
        if opt["alternate_strips"]
        else "all +X (kappa 0 gon)",
    }

    # write everything into a temporary folder beside outdir, then move it
    outdir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{outdir.name}.", suffix=".tmp", dir=outdir.parent))
    umask = os.umask(0o22)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)  # mkdtemp makes it private; the project is not
    try:
        files = {
            "images": "images.csv",
            "observations": "observations.csv",
            "control": "control.csv",
        }
        if opt["write_points"]:
            files["points"] = "points.csv"
        (tmp / "project.toml").write_text(_project_toml(opt, unit, files))
        cam = [opt["camera_id"]] * len(img_names)
        eo_cols = ["image", "camera", "X0", "Y0", "Z0", "omega", "phi", "kappa"]
        _csv(
            tmp / "images.csv",
            eo_cols,
            [img_names, cam, *approx.T],
            ["%s", "%s"] + ["%.4f"] * 3 + ["%.6f"] * 3,
        )
        _csv(
            tmp / "truth_images.csv",
            eo_cols + ["strip"],
            [img_names, cam, *eo.T, strip_of],
            ["%s", "%s"] + ["%.6f"] * 3 + ["%.9f"] * 3 + ["%d"],
        )
        xy_fmt = "%.6f" if unit == 1.0 else "%.4f"
        _csv(
            tmp / "observations.csv",
            ["image", "point", "x", "y"],
            [
                [img_names[i] for i in obs_img],
                [pt_names[p] for p in obs_pt],
                *observed.T,
            ],
            ["%s", "%s", xy_fmt, xy_fmt],
        )
        roles = [role.get(p, "tie") for p in ctrl]
        _csv(
            tmp / "control.csv",
            ["point", "X", "Y", "Z", "sigma_xy", "sigma_z", "check"],
            [
                [pt_names[p] for p in ctrl],
                *given.T,
                ["" if r == "height" else f"{sxy:g}" for r in roles],
                [f"{sz:g}"] * len(ctrl),
                [int(r == "check") for r in roles],
            ],
            ["%s", "%.4f", "%.4f", "%.4f", "%s", "%s", "%d"],
        )
        point_role = [
            {"full": "control_xyz", "height": "control_z"}.get(role.get(p), role.get(p, "tie"))
            for p in range(len(xyz))
        ]
        _csv(
            tmp / "truth_points.csv",
            ["point", "X", "Y", "Z", "rays", "role"],
            [pt_names, *xyz.T, rays, point_role],
            ["%s", "%.6f", "%.6f", "%.6f", "%d", "%s"],
        )
        if opt["write_points"]:
            approx_xyz = xyz + rng_pts.normal(0.0, opt["approx_point_error"], xyz.shape)
            _csv(
                tmp / "points.csv",
                ["point", "X", "Y", "Z"],
                [pt_names, *approx_xyz.T],
                ["%s"] + ["%.4f"] * 3,
            )
        (tmp / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
        _install(tmp, outdir, opt["overwrite"])
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return truth


# ---------------------------------------------------------------------------
# command line


_FLAGS = SIMULATE_FLAGS
add_arguments = simulate_arguments


def run_from_args(args: argparse.Namespace) -> int:
    """Run ``simulate`` from parsed arguments; print a two-line summary."""
    options = {}
    for flag, _, _ in _FLAGS + [("--image-unit", None, None)]:
        key = flag[2:].replace("-", "_")
        if getattr(args, key, None) is not None:
            options[key] = getattr(args, key)
    for key in ("exact_approximations", "write_points", "overwrite"):
        if getattr(args, key, False):
            options[key] = True
    if getattr(args, "no_noise", False):
        options["noise"] = False
    try:
        truth = simulate(args.outdir, seed=args.seed, **options)
    except (FileExistsError, ValueError) as exc:
        # the library's keyword is the command's flag
        text = str(exc).replace("use overwrite=True", "use --overwrite")
        print(f"krarup simulate: error: {text}", file=sys.stderr)
        return 2
    k = truth["counts"]
    print(
        f"simulated {k['images']} images, {k['points']} points, "
        f"{k['observations']} image observations, {k['control_full']} XYZ + "
        f"{k['control_height']} Z control, {k['check_points']} check points"
    )
    print(
        f"planted {k['image_errors']} image + {k['two_ray_errors']} two-ray + "
        f"{k['control_errors']} control errors; written to {args.outdir} (truth in truth.json)"
    )
    return 0


def main(argv=None) -> int:
    """``python -m krarup.simulate OUTDIR --seed N ...``"""
    parser = argparse.ArgumentParser(prog="krarup simulate", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
