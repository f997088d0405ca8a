"""Observed projection centres (GNSS): groups of three components, a datum without ground
control, and a GNSS outlier flagged like any other gross error."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import planted_many_rays, rows, small_block, truth_of

import krarup

SIGMA = 0.05  # m


def _with_gnss(folder, rng, error_image=None, keep_control=True):
    truth = rows(folder / "truth_images.csv")
    lines = ["image,X,Y,Z"]
    for im in truth:
        xyz = np.array([float(im[k]) for k in ("X0", "Y0", "Z0")]) + rng.normal(0, SIGMA, 3)
        if im["image"] == error_image:
            xyz += [1.0, -0.8, 1.2]  # about 25 sigma
        lines.append(",".join([im["image"], *(repr(float(v)) for v in xyz)]))
    (folder / "gnss.csv").write_text("\n".join(lines) + "\n")
    toml = (folder / "project.toml").read_text()
    toml = toml.replace("[files]\n", f'sigma_gnss = {SIGMA}\n\n[files]\ngnss = "gnss.csv"\n')
    if not keep_control:
        ctl = rows(folder / "control.csv")
        keep = ["point,X,Y,Z,sigma_xy,sigma_z,check"]
        keep += [",".join(c[k] for k in keep[0].split(",")) for c in ctl if c["check"] == "1"]
        (folder / "control.csv").write_text("\n".join(keep) + "\n")
    (folder / "project.toml").write_text(toml)
    return folder


@pytest.fixture(scope="module")
def gnss_block(tmp_path_factory):
    folder = tmp_path_factory.mktemp("gnss") / "block"
    small_block(folder, seed=5)
    return _with_gnss(folder, np.random.default_rng(1), error_image="202")


def test_a_gnss_outlier_is_flagged_as_its_image(gnss_block):
    res = krarup.adjust(krarup.read_project(gnss_block))
    assert res.status == "converged"
    kinds = res.groups["kind"]
    assert kinds.count("gnss") == len(rows(gnss_block / "images.csv"))
    assert res.v.shape == (len(kinds), 3)
    flagged_gnss = {g["image"] for g in res.gross_errors if g["kind"] == "gnss"}
    assert flagged_gnss == {"202"}
    found = {(g["kind"], g["image"] or "", g["point"]) for g in res.gross_errors}
    assert planted_many_rays(truth_of(gnss_block)) <= found


def test_least_squares_redundancy_counts_three_components_per_centre(gnss_block):
    res = krarup.adjust(
        krarup.read_project(gnss_block), method="least_squares", settings={"precision": "true"}
    )
    g = [k for k, kind in enumerate(res.groups["kind"]) if kind == "gnss"]
    red = res.precision["redundancy"][g]
    assert np.all(red > 0) and np.all(red < 3)
    assert res.precision["redundancy_sum"] == pytest.approx(res.redundancy, abs=1e-6)


def test_gnss_alone_gives_the_datum(tmp_path):
    folder = tmp_path / "block"
    small_block(folder, seed=6, image_errors=0, two_ray_errors=0, control_errors=0)
    _with_gnss(folder, np.random.default_rng(2), keep_control=False)
    project = krarup.read_project(folder)
    res = krarup.adjust(project, method="least_squares")
    assert res.status == "converged"
    truth = {r["point"]: [float(r[k]) for k in "XYZ"] for r in rows(folder / "truth_points.csv")}
    xyz = dict(zip(res.points["point"], res.points["xyz"]))
    err = np.array([np.subtract(xyz[p], truth[p]) for p in xyz if p in truth])
    # A 5 cm centre sigma over ~10 images: the block sits within decimetres of the truth.
    assert np.sqrt((err**2).mean()) < 0.3


def test_gnss_without_a_sigma_names_file_line_and_field(gnss_block, tmp_path):
    import shutil

    folder = shutil.copytree(gnss_block, tmp_path / "bad")
    toml = (folder / "project.toml").read_text().replace(f"sigma_gnss = {SIGMA}\n", "")
    (folder / "project.toml").write_text(toml)
    with pytest.raises(krarup.InputError) as e:
        krarup.read_project(folder)
    msg = str(e.value)
    assert "gnss.csv" in msg and "line 2" in msg and "sigma" in msg, msg
