"""Orientations on the Danish schedule: absolute (similarity), relative (y-parallaxes) and
resection, each with planted errors, exact data and bad input; the `krarup orient` command."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import rows

import krarup
from krarup.simulate import project_points

GON = np.pi / 200.0
CAMERA = (153.0, 0.01, -0.02)
SIGMA_IMAGE = 0.005  # mm
TRUTH = {
    "A": np.array([0.0, 0.0, 1000.0, 0.5, -0.3, 1.0]),
    "B": np.array([600.0, 10.0, 1005.0, -0.4, 0.6, -0.8]),
}


def ground_points(seed=0, relief=30.0):
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.linspace(100, 500, 5), np.linspace(-300, 300, 4))
    z = rng.uniform(0, relief, xs.size)
    return {
        f"P{i}": np.array([x, y, zz]) for i, (x, y, zz) in enumerate(zip(xs.ravel(), ys.ravel(), z))
    }


def write_project(folder: Path, noise=True, mismatch=None, seed=1, truth=None, relief=30.0):
    """A two-image project with every point as full control; `mismatch`: (image, point, dy)."""
    folder.mkdir(parents=True, exist_ok=True)
    pts = ground_points(relief=relief)
    truth = truth or TRUTH
    rng = np.random.default_rng(seed)
    (folder / "project.toml").write_text(
        'name = "pair"\nangle_unit = "gon"\nimage_unit = "mm"\n'
        f"sigma_image = {SIGMA_IMAGE}\n\n"
        '[files]\nimages = "images.csv"\nobservations = "observations.csv"\n'
        'control = "control.csv"\n\n'
        f'[[camera]]\nid = "cam"\nprincipal_distance = {CAMERA[0]}\n'
        f"principal_point = [{CAMERA[1]}, {CAMERA[2]}]\n"
    )
    lines = ["image,camera,X0,Y0,Z0,omega,phi,kappa"]
    for name, eo in truth.items():
        approx = eo + np.array([5.0, -4.0, 3.0, 0.2, -0.2, 0.3])
        lines.append(f"{name},cam," + ",".join(repr(float(v)) for v in approx))
    (folder / "images.csv").write_text("\n".join(lines) + "\n")
    lines = ["image,point,x,y"]
    for image, eo in truth.items():
        for p, xyz in pts.items():
            x, y = project_points(eo, CAMERA, xyz)
            if noise:
                x, y = x + rng.normal(0, SIGMA_IMAGE), y + rng.normal(0, SIGMA_IMAGE)
            if mismatch and mismatch[:2] == (image, p):
                y += mismatch[2]
            lines.append(f"{image},{p},{float(x)!r},{float(y)!r}")
    (folder / "observations.csv").write_text("\n".join(lines) + "\n")
    lines = ["point,X,Y,Z,sigma_xy,sigma_z"]
    lines += [
        f"{p}," + ",".join(repr(float(v)) for v in xyz) + ",0.02,0.03" for p, xyz in pts.items()
    ]
    (folder / "control.csv").write_text("\n".join(lines) + "\n")
    return pts


def opk(omega, phi, kappa):
    sw, cw, sf, cf, sk, ck = (f(a) for a in (omega, phi, kappa) for f in (np.sin, np.cos))
    rw = np.array([[1, 0, 0], [0, cw, -sw], [0, sw, cw]])
    rf = np.array([[cf, 0, sf], [0, 1, 0], [-sf, 0, cf]])
    rk = np.array([[ck, -sk, 0], [sk, ck, 0], [0, 0, 1]])
    return rw @ rf @ rk


SIMILARITY = {"scale": 4.0, "omega": 3.0, "phi": -2.0, "kappa": 55.0}
SHIFT = np.array([5000.0, 3000.0, 120.0])


def write_absolute(folder: Path, noise=True, blunder=None, collinear=False, seed=2):
    """MODEL.csv (the ground points through the inverse similarity) and control.csv."""
    folder.mkdir(parents=True, exist_ok=True)
    pts = ground_points()
    if collinear:
        pts = {f"L{i}": np.array([10.0 * i, 5.0 * i, 2.0 * i]) for i in range(5)}
    s = SIMILARITY
    r = opk(s["omega"] * GON, s["phi"] * GON, s["kappa"] * GON)
    lines = ["point,X,Y,Z"]
    for p, g in pts.items():
        m = r.T @ (g - SHIFT) / s["scale"]
        lines.append(f"{p}," + ",".join(repr(float(v)) for v in m))
    (folder / "model.csv").write_text("\n".join(lines) + "\n")
    rng = np.random.default_rng(seed)
    lines = ["point,X,Y,Z,sigma_xy,sigma_z"]
    for p, g in pts.items():
        g = g + (rng.normal(0, [0.01, 0.01, 0.015]) if noise else 0.0)
        if blunder and blunder[0] == p:
            g = g + np.asarray(blunder[1])
        lines.append(f"{p}," + ",".join(repr(float(v)) for v in g) + ",0.01,0.015")
    (folder / "control.csv").write_text("\n".join(lines) + "\n")
    return folder / "model.csv", folder / "control.csv"


# ---------------------------------------------------------------------------- absolute


def test_absolute_orientation_finds_the_wrong_control_point(tmp_path):
    model, control = write_absolute(tmp_path, blunder=("P6", [0.0, 0.25, 0.0]))
    res = krarup.orient_absolute(model, control)
    assert res.kind == "absolute" and res.status == "converged" and res.method == "danish"
    assert [(g["kind"], g["label"]) for g in res.gross_errors] == [("control_xy", "P6")]
    assert res.gross_errors[0]["v"][1] == pytest.approx(0.25, abs=0.05)
    par = res.parameters
    for name, value in SIMILARITY.items():
        assert abs(par[name]["value"] - value) < 4 * par[name]["sd"], name
    ls = krarup.orient_absolute(model, control, method="least_squares")
    assert not ls.gross.any()


def _rounding_only(res):
    """Exact data: every residual is rounding (sigma0 too, so the schedule's u = r / sigma0
    may still flag some of them: the weights of rounding noise mean nothing)."""
    assert res.sigma0 < 1e-9
    assert np.nanmax(np.abs(res.v)) < 1e-9


def test_absolute_orientation_of_exact_data_is_exact(tmp_path):
    model, control = write_absolute(tmp_path, noise=False)
    res = krarup.orient_absolute(model, control)
    assert res.status == "converged"
    _rounding_only(res)
    for name, value in SIMILARITY.items():
        assert res.parameters[name]["value"] == pytest.approx(value, abs=1e-9)
    for k, c in enumerate("XYZ"):
        assert res.parameters[f"t{c}"]["value"] == pytest.approx(SHIFT[k], abs=1e-6)
    truth = ground_points()
    got = dict(zip(res.points["point"], res.points["xyz"]))
    for p, g in truth.items():
        np.testing.assert_allclose(got[p], g, atol=1e-6)
    n = 3 * len(truth)
    ls = krarup.orient_absolute(model, control, method="least_squares")
    assert ls.redundancy == n - 7
    assert ls.redundancy_numbers.sum() == pytest.approx(n - 7, abs=1e-8)


def test_collinear_and_too_few_control_points_are_refused(tmp_path):
    model, control = write_absolute(tmp_path / "line", collinear=True)
    with pytest.raises(krarup.GeometryError, match="collinear"):
        krarup.orient_absolute(model, control)
    model, control = write_absolute(tmp_path / "few")
    lines = control.read_text().splitlines()
    control.write_text("\n".join(lines[:3]) + "\n")
    with pytest.raises(krarup.GeometryError, match="at least 3"):
        krarup.orient_absolute(model, control)


def test_absolute_bad_input_names_file_line_and_field(tmp_path):
    model, control = write_absolute(tmp_path)
    lines = model.read_text().splitlines()
    lines[2] = lines[2].split(",")[0] + ",abc,1,2"
    model.write_text("\n".join(lines) + "\n")
    with pytest.raises(krarup.InputError) as e:
        krarup.orient_absolute(model, control)
    assert (e.value.line, e.value.field) == (3, "X") and "model.csv" in e.value.file
    model, control = write_absolute(tmp_path / "nosigma")
    text = [",".join(r.split(",")[:4]) for r in control.read_text().splitlines()]
    control.write_text("\n".join(text) + "\n")
    with pytest.raises(krarup.InputError) as e:
        krarup.orient_absolute(model, control)
    assert e.value.field == "sigma_xy" and e.value.line == 2
    res = krarup.orient_absolute(model, control, sigma_xy=0.01, sigma_z=0.015)
    assert res.status == "converged"


# ---------------------------------------------------------------------------- relative


def test_relative_orientation_finds_the_planted_mismatch(tmp_path):
    write_project(tmp_path, mismatch=("B", "P7", 0.08))
    res = krarup.orient_relative(tmp_path, "A", "B")
    assert res.kind == "relative" and res.status == "converged"
    assert [(g["kind"], g["label"]) for g in res.gross_errors] == [("y_parallax", "P7")]
    assert res.parameters["bx"]["fixed"] and res.parameters["bx"]["sd"] == 0.0
    assert res.redundancy == 20 - 1 - 5
    ls = krarup.orient_relative(tmp_path, "A", "B", method="least_squares")
    assert not ls.gross.any()


def _relative_truth():
    ra, rb = (opk(*(TRUTH[i][3:] * GON)) for i in "AB")
    base = ra.T @ (TRUTH["B"][:3] - TRUTH["A"][:3])
    rel = ra.T @ rb
    omega = np.arctan2(-rel[1, 2], rel[2, 2]) / GON
    phi = np.arcsin(rel[0, 2]) / GON
    kappa = np.arctan2(-rel[0, 1], rel[0, 0]) / GON
    return base, (omega, phi, kappa), ra


def test_relative_orientation_of_exact_data_is_exact(tmp_path):
    pts = write_project(tmp_path, noise=False)
    res = krarup.orient_relative(tmp_path, "A", "B")
    assert res.status == "converged"
    _rounding_only(res)
    base, angles, ra = _relative_truth()
    par = res.parameters
    # bx is held at its approximation (from images.csv): it sets the model's scale.
    scale = par["bx"]["value"] / base[0]
    assert abs(scale - 1) < 1e-3
    assert par["by"]["value"] == pytest.approx(scale * base[1], abs=1e-8)
    assert par["bz"]["value"] == pytest.approx(scale * base[2], abs=1e-8)
    for name, value in zip(("omega", "phi", "kappa"), angles):
        assert par[name]["value"] == pytest.approx(value, abs=1e-8)
    assert np.nanmax(np.abs(res.v)) < 1e-9
    # The model: object space in A's camera frame, at the scale that bx sets.
    model = dict(zip(res.points["point"], res.points["xyz"]))
    for p, g in pts.items():
        np.testing.assert_allclose(model[p], scale * ra.T @ (g - TRUTH["A"][:3]), atol=1e-8)


def test_relative_orientation_refuses_what_it_cannot_do(tmp_path):
    write_project(tmp_path)
    with pytest.raises(krarup.GeometryError, match="'C' is not in"):
        krarup.orient_relative(tmp_path, "A", "C")
    obs = tmp_path / "observations.csv"
    keep = [r for r in obs.read_text().splitlines() if r.startswith(("image", "A,")) or
            r.split(",")[1] in {"P0", "P1", "P2", "P3", "P4"}]  # fmt: skip
    obs.write_text("\n".join(keep) + "\n")
    with pytest.raises(krarup.GeometryError, match="at least 6 points"):
        krarup.orient_relative(tmp_path, "A", "B")


# ---------------------------------------------------------------------------- resection


def test_resection_recovers_the_simulated_orientation(tmp_path):
    write_project(tmp_path)
    res = krarup.orient_resection(tmp_path, "A")
    assert res.kind == "resection" and res.status == "converged"
    assert not res.gross.any()
    for name, true in zip(("X0", "Y0", "Z0", "omega", "phi", "kappa"), TRUTH["A"]):
        p = res.parameters[name]
        assert 0 < p["sd"] and abs(p["value"] - true) < 4 * p["sd"], (name, p, true)
    # sigma0 estimates the simulated image noise (in units of sigma_image).
    assert 0.6 < res.sigma0 / SIGMA_IMAGE < 1.5
    assert res.redundancy_numbers.sum() == pytest.approx(2 * 20 - 6, abs=1e-8)


def test_resection_of_an_oblique_image_starts_from_the_dlt(tmp_path):
    oblique = {**TRUTH, "A": np.array([-300.0, -900.0, 700.0, 45.0, -12.0, 20.0])}
    write_project(tmp_path, truth=oblique, relief=150.0)
    res = krarup.orient_resection(tmp_path, "A")
    assert res.status == "converged" and res.summary["start_method"] == "dlt"
    for name, true in zip(("X0", "Y0", "Z0", "omega", "phi", "kappa"), oblique["A"]):
        p = res.parameters[name]
        assert abs(p["value"] - true) < 4 * p["sd"], (name, p, true)


def test_resection_flags_a_wrong_image_measurement(tmp_path):
    write_project(tmp_path, mismatch=("A", "P12", 0.06))
    res = krarup.orient_resection(tmp_path, "A")
    assert [(g["kind"], g["label"]) for g in res.gross_errors] == [("image", "P12")]


def test_resection_refuses_too_few_points_and_bad_projects(tmp_path):
    write_project(tmp_path)
    ctl = tmp_path / "control.csv"
    ctl.write_text("\n".join(ctl.read_text().splitlines()[:4]) + "\n")
    with pytest.raises(krarup.GeometryError, match="at least 4 control points"):
        krarup.orient_resection(tmp_path, "A")
    images = tmp_path / "images.csv"
    lines = images.read_text().splitlines()
    lines[1] = lines[1].replace(",cam,", ",nocam,")
    images.write_text("\n".join(lines) + "\n")
    with pytest.raises(krarup.InputError) as e:
        krarup.orient_resection(tmp_path, "A")
    assert (e.value.line, e.value.field) == (2, "camera")


# ---------------------------------------------------------------------------- command line


def run(*args):
    cmd = [sys.executable, "-m", "krarup", "orient", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def test_cli_orient_commands_write_their_results(tmp_path):
    write_project(tmp_path / "p", mismatch=("B", "P7", 0.08))
    done = run("relative", tmp_path / "p", "--images", "A", "B", "--out", tmp_path / "rel")
    assert done.returncode == 0, done.stderr
    assert "y_parallax  point P7" in done.stdout
    summary = json.loads((tmp_path / "rel" / "summary.json").read_text())
    assert summary["orientation"] == "relative" and summary["gross_errors"] == 1
    assert len(rows(tmp_path / "rel" / "points.csv")) == 20
    gross = rows(tmp_path / "rel" / "gross_errors.csv")
    assert [(g["kind"], g["point"]) for g in gross] == [("y_parallax", "P7")]

    done = run("resection", tmp_path / "p", "--image", "A", "--out", tmp_path / "res",
               "--method", "least_squares", "--set", "ls_max_iterations=8")  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads((tmp_path / "res" / "summary.json").read_text())
    assert summary["method"] == "least_squares" and summary["options"]["ls_max_iterations"] == 8
    params = {r["parameter"]: r for r in rows(tmp_path / "res" / "parameters.csv")}
    assert abs(float(params["Z0"]["value"]) - 1000.0) < 1.0

    model, control = write_absolute(tmp_path / "abs", blunder=("P6", [0.0, 0.25, 0.0]))
    out = tmp_path / "absout"
    done = run("absolute", "--model", model, "--control", control, "--out", out)
    assert done.returncode == 0, done.stderr
    obs = rows(out / "observations.csv")
    assert [(r["kind"], r["point"]) for r in obs if r["gross"] == "1"] == [("control_xy", "P6")]
    assert {"summary.json", "parameters.csv", "observations.csv", "gross_errors.csv",
            "points.csv"} <= {p.name for p in out.iterdir()}  # fmt: skip
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_cli_bad_input_exits_2_without_traceback(tmp_path):
    model, control = write_absolute(tmp_path)
    lines = model.read_text().splitlines()
    lines[2] = lines[2].split(",")[0] + ",abc,1,2"
    model.write_text("\n".join(lines) + "\n")
    done = run("absolute", "--model", model, "--control", control, "--out", tmp_path / "o")
    assert done.returncode == 2
    assert "line 3" in done.stderr and "field 'X'" in done.stderr
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "o").exists()
    model, control = write_absolute(tmp_path / "line", collinear=True)
    done = run("absolute", "--model", model, "--control", control, "--out", tmp_path / "o")
    assert done.returncode == 2 and "collinear" in done.stderr
    assert "Traceback" not in done.stderr
    write_project(tmp_path / "p")
    done = run("relative", tmp_path / "p", "--images", "A", "Z", "--out", tmp_path / "o")
    assert done.returncode == 2 and "'Z'" in done.stderr and "Traceback" not in done.stderr
    done = run("resection", tmp_path / "p", "--image", "A", "--set", "bogus=1", "--out", "o")
    assert done.returncode == 2 and "Traceback" not in done.stderr
