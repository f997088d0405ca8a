"""Tests of the block simulator (krarup.simulate); pure Python, a few seconds."""

import argparse
import csv
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import tomllib

from krarup.simulate import (
    add_arguments,
    project_points,
    rotation_matrix,
    run_from_args,
    simulate,
)

SMALL = {"strips": 2, "images_per_strip": 4, "image_errors": 3, "two_ray_errors": 1}


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def read_block(folder):
    """Truth orientations and points, observations and control of a folder."""
    eo = {
        r["image"]: [float(r[k]) for k in ("X0", "Y0", "Z0", "omega", "phi", "kappa")]
        for r in rows(folder / "truth_images.csv")
    }
    pts = {r["point"]: [float(r[k]) for k in "XYZ"] for r in rows(folder / "truth_points.csv")}
    obs = rows(folder / "observations.csv")
    project = tomllib.loads((folder / "project.toml").read_text())
    cam = project["camera"][0]
    c, pp = cam["principal_distance"], cam["principal_point"]
    computed = project_points(
        np.array([eo[o["image"]] for o in obs]),
        (c, *pp),
        np.array([pts[o["point"]] for o in obs]),
    )
    observed = np.array([[float(o["x"]), float(o["y"])] for o in obs])
    return obs, observed, computed, pts, rows(folder / "control.csv"), project


def test_format_test_vectors():
    xy = project_points((0, 0, 1000, 0, 0, 0), (150.0, 0.0, 0.0), [100, 50, 0])
    assert np.allclose(xy, [15.0, 7.5], atol=1e-12)
    eo = {"X0": 500, "Y0": 300, "Z0": 1200, "omega": 2, "phi": -1.5, "kappa": 30}
    cam = {"principal_distance": 153.0, "principal_point": [0.01, -0.02]}
    xy = project_points(eo, cam, [[620, 250, 35]])
    assert np.allclose(xy, [[5.678989, -15.664436]], atol=1e-6)


def test_rotation_is_the_product_and_orthonormal():
    w, p, k = 0.1, -0.2, 0.3
    rw = np.array([[1, 0, 0], [0, np.cos(w), -np.sin(w)], [0, np.sin(w), np.cos(w)]])
    rp = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rk = np.array([[np.cos(k), -np.sin(k), 0], [np.sin(k), np.cos(k), 0], [0, 0, 1]])
    r = rotation_matrix(w, p, k)
    assert np.allclose(r, rw @ rp @ rk)
    assert np.allclose(r @ r.T, np.eye(3))


def test_noise_free_block_is_the_projection_of_the_truth(tmp_path):
    out = tmp_path / "b"
    truth = simulate(
        out,
        seed=5,
        noise=False,
        image_errors=0,
        two_ray_errors=0,
        control_errors=0,
        **{k: v for k, v in SMALL.items() if "errors" not in k},
    )
    _, observed, computed, pts, control, project = read_block(out)
    assert truth["errors"] == []
    assert np.abs(observed - computed).max() < 2e-6
    for r in control:
        assert np.allclose([float(r[k]) for k in "XYZ"], pts[r["point"]], atol=1e-4)
    assert project["angle_unit"] == "gon" and project["image_unit"] == "mm"
    assert project["sigma_image"] == 0.005 and project["flying_height"] == 1500.0
    assert "points" not in project["files"] and not (out / "points.csv").exists()


def test_planted_errors_are_the_only_differences(tmp_path):
    truth = simulate(tmp_path / "b", seed=11, noise=False, **SMALL)
    noisy = simulate(tmp_path / "n", seed=11, **SMALL)
    assert noisy["errors"] == truth["errors"]
    obs, observed, computed, pts, control, _ = read_block(tmp_path / "b")
    diff = observed - computed
    errors = {(e["image"], e["point"]): e for e in truth["errors"] if e["kind"] == "image"}
    assert len(errors) == SMALL["image_errors"] + SMALL["two_ray_errors"]
    for o, d in zip(obs, diff):
        e = errors.get((o["image"], o["point"]))
        assert np.allclose(d, e["error"] if e else [0, 0], atol=2e-6)
    rays = Counter(o["point"] for o in obs)
    for e in truth["errors"]:
        assert e["rays"] == rays[e["point"]]
        assert 20 <= e["size_sigma"] <= 60
        size = e["size_sigma"] * e["sigma"]
        if e["rays"] == 2:  # across the base: r = sqrt((ex^2 + ey^2) / 2) is the size
            assert np.isclose(np.sqrt(np.mean(np.square(e["error"]))), size)
        else:
            assert np.isclose(np.abs(e["error"]).max(), size)
    assert sorted(e["rays"] == 2 for e in errors.values()) == [False] * 3 + [True]
    assert min(e["rays"] for e in errors.values() if e["rays"] != 2) >= 3
    assert len({e["point"] for e in truth["errors"]}) == len(truth["errors"])  # one per point
    (ctrl_err,) = [e for e in truth["errors"] if e["kind"] != "image"]
    (row,) = [r for r in control if r["point"] == ctrl_err["point"]]
    delta = np.array([float(row[k]) for k in "XYZ"]) - pts[row["point"]]
    expect = (
        ctrl_err["error"] + [0.0]
        if ctrl_err["kind"] == "control_xy"
        else [0, 0, *ctrl_err["error"]]
    )
    assert np.allclose(delta, expect, atol=1e-4)
    assert row["check"] == "0"


def test_rays_control_and_datum(tmp_path):
    truth = simulate(tmp_path / "b", seed=2, **SMALL)
    obs, *_, control, _ = read_block(tmp_path / "b")
    rays = Counter(o["point"] for o in obs)
    hist = Counter(rays.values())
    assert truth["ray_histogram"] == {str(k): v for k, v in sorted(hist.items())}
    assert hist[2] > 0 and sum(v for k, v in hist.items() if k >= 3) > 0 and min(hist) >= 2
    assert all(rays[r["point"]] >= 2 for r in control)
    used = [r for r in control if r["check"] == "0"]
    assert sum(r["sigma_xy"] != "" for r in used) >= 4  # corners at least
    assert sum(r["sigma_z"] != "" for r in used) >= 3
    assert any(r["sigma_xy"] == "" for r in used)  # some height-only control
    assert sum(r["check"] == "1" for r in control) == 4
    counts = truth["counts"]
    assert counts["images"] == 8 and counts["observations"] == len(obs)
    assert counts["points"] == len(rays)


def test_refuses_non_empty_folder_and_overwrites_on_request(tmp_path):
    out = tmp_path / "b"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError):
        simulate(out, seed=1, **SMALL)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]  # no half folder left
    simulate(out, seed=1, overwrite=True, **SMALL)
    assert (out / "notes.txt").read_text() == "keep me"
    assert (out / "truth.json").exists()
    simulate(tmp_path / "empty_ok", seed=1, **SMALL)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "empty_ok"]


def test_pixel_units_scale_the_millimetre_block(tmp_path):
    mm = simulate(tmp_path / "mm", seed=4, noise=False, **SMALL)
    px = simulate(tmp_path / "px", seed=4, noise=False, image_unit="px", **SMALL)
    assert np.isclose(px["sigma_image"] * 0.012, mm["sigma_image"])
    a, b = (
        rows(tmp_path / "mm" / "observations.csv"),
        rows(tmp_path / "px" / "observations.csv"),
    )
    xa = np.array([[float(r["x"]), float(r["y"])] for r in a])
    xb = np.array([[float(r["x"]), float(r["y"])] for r in b])
    assert np.allclose(xb * 0.012, xa, atol=2e-6)
    _, observed, computed, *_ = read_block(tmp_path / "px")
    err = {(e["image"], e["point"]) for e in px["errors"] if e["kind"] == "image"}
    ok = [(o["image"], o["point"]) not in err for o in b]
    assert np.abs(observed - computed)[ok].max() < 1e-4
    toml = tomllib.loads((tmp_path / "px" / "project.toml").read_text())
    assert toml["image_unit"] == "px" and np.isclose(
        toml["camera"][0]["principal_distance"], 12750.0
    )


def test_approximations_and_points(tmp_path):
    simulate(tmp_path / "a", seed=3, exact_approximations=True, write_points=True, **SMALL)
    simulate(tmp_path / "b", seed=3, **SMALL)
    truth = rows(tmp_path / "a" / "truth_images.csv")
    cols = ("X0", "Y0", "Z0", "omega", "phi", "kappa")
    for name, atol in (("a", 1e-4), ("b", 20.0)):
        approx = rows(tmp_path / name / "images.csv")
        d = np.array([[float(r[k]) - float(t[k]) for k in cols] for r, t in zip(approx, truth)])
        assert np.abs(d).max() < atol
        assert name == "a" or np.abs(d[:, :3]).max() > 0.1
    assert (
        tomllib.loads((tmp_path / "a" / "project.toml").read_text())["files"]["points"]
        == "points.csv"
    )
    assert len(rows(tmp_path / "a" / "points.csv")) == len(
        rows(tmp_path / "a" / "truth_points.csv")
    )


def test_command_line(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(
        [
            str(tmp_path / "c"),
            "--seed",
            "7",
            "--strips",
            "2",
            "--images-per-strip",
            "4",
            "--image-errors",
            "2",
            "--no-noise",
        ]
    )
    assert run_from_args(args) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and "8 images" in lines[0] and str(tmp_path / "c") in lines[1]
    truth = json.loads((tmp_path / "c" / "truth.json").read_text())
    assert truth["seed"] == 7 and truth["options"]["noise"] is False
    assert truth["counts"]["image_errors"] == 2
    assert run_from_args(args) == 2  # folder now not empty


def test_the_demo_readme_command_regenerates_the_bundled_demo_byte_for_byte(tmp_path):
    from krarup import cli

    demo = Path(cli.__file__).parent / "examples" / "demo"
    lines = (demo / "README.md").read_text().splitlines()
    (command,) = [s.strip() for s in lines if s.strip().startswith("krarup simulate DEMO")]
    out = tmp_path / "demo"
    argv = [str(out) if a == "DEMO" else a for a in command.split()[1:]]
    assert cli.main(argv) == 0
    written = sorted(f.name for f in out.iterdir())
    bundled = sorted(f.name for f in demo.iterdir() if f.name != "README.md")
    assert written == bundled
    for name in written:
        assert (out / name).read_bytes() == (demo / name).read_bytes(), name
