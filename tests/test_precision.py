"""Posterior precision and reliability (option `precision`): standard deviations against the
spread of many noise draws, redundancy numbers against n - u, the result files."""

from __future__ import annotations

import csv
import json
import math
import shutil

import numpy as np
import pytest
from helpers import make_exact, planted_many_rays, rows, small_block, truth_of

import krarup
from krarup.cli import main

DRAWS = 100


@pytest.fixture(scope="module")
def exact_small(tmp_path_factory):
    folder = tmp_path_factory.mktemp("precision") / "exact"
    small_block(folder, noise=False, image_errors=0, two_ray_errors=0, control_errors=0)
    make_exact(folder)
    return folder


def _noisy_copy(src, dst, rng, sigma_image):
    shutil.copytree(src, dst)
    obs = rows(src / "observations.csv")
    with open(dst / "observations.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "point", "x", "y"])
        for o in obs:
            dx, dy = rng.normal(0.0, sigma_image, 2)
            w.writerow([o["image"], o["point"], float(o["x"]) + dx, float(o["y"]) + dy])
    ctl = rows(src / "control.csv")
    with open(dst / "control.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["point", "X", "Y", "Z", "sigma_xy", "sigma_z", "check"])
        for c in ctl:
            # An empty sigma: that part is not observed (height-only or planimetric control).
            sxy, sz = (float(c[k]) if c[k] else 0.0 for k in ("sigma_xy", "sigma_z"))
            x, y, z = (float(c[k]) for k in "XYZ")
            w.writerow(
                [
                    c["point"],
                    x + rng.normal(0.0, sxy),
                    y + rng.normal(0.0, sxy),
                    z + rng.normal(0.0, sz),
                    c["sigma_xy"],
                    c["sigma_z"],
                    c["check"],
                ]
            )


def _wilson_hilferty(dof, z):
    """Quantile of chi2(dof)/dof at the standard normal quantile z."""
    a = 2.0 / (9.0 * dof)
    return (1.0 - a + z * math.sqrt(a)) ** 3


def test_standard_deviations_match_the_spread_over_noise_draws(exact_small, tmp_path):
    sigma_image = truth_of(exact_small)["sigma_image"]
    rng = np.random.default_rng(11)
    coords, predicted, names = [], [], None
    for k in range(DRAWS):
        folder = tmp_path / f"draw{k}"
        _noisy_copy(exact_small, folder, rng, sigma_image)
        res = krarup.adjust(
            krarup.read_project(folder),
            method="least_squares",
            settings={"precision": "true"},
        )
        assert res.status == "converged"
        pts = res.points
        names = names or pts["point"]
        assert pts["point"] == names
        coords.append(pts["xyz"])
        # A priori standard deviations: the cofactors scaled by sigma_ref, not the draw's sigma0.
        predicted.append(pts["sd"] * (sigma_image / res.sigma0))
    coords, predicted = np.array(coords), np.array(predicted)
    # The a priori prediction is the same in every draw up to the linearisation point.
    assert np.allclose(predicted, predicted[0], rtol=1e-3)
    ratio = coords.var(axis=0, ddof=1) / predicted[0] ** 2  # each ~ chi2(DRAWS-1)/(DRAWS-1)
    dof = DRAWS - 1
    # The pooled ratio: even for fully correlated coordinates its sd is sqrt(2/dof).
    assert abs(ratio.mean() - 1.0) < 3.0 * math.sqrt(2.0 / dof), ratio.mean()
    # Every coordinate within its chi2 bounds at z = 5 (a false alarm is ~1e-6 per coordinate).
    lo, hi = _wilson_hilferty(dof, -5.0), _wilson_hilferty(dof, 5.0)
    assert lo < ratio.min() and ratio.max() < hi, (ratio.min(), ratio.max(), lo, hi)


def test_redundancy_numbers_sum_to_n_minus_u(clean_block):
    res = krarup.adjust(
        krarup.read_project(clean_block), method="least_squares", settings={"precision": "true"}
    )
    pr = res.precision
    assert pr["computed"]
    assert pr["redundancy_sum"] == pytest.approx(res.redundancy, abs=1e-6)
    comps = np.array([1 if k == "control_z" else 2 for k in res.groups["kind"]])
    red = pr["redundancy"]
    assert np.all(red > -1e-9) and np.all(red < comps + 1e-9)
    assert red.sum() == pytest.approx(res.redundancy, abs=1e-6)
    # w and tau differ only by the sigma used.
    assert np.allclose(pr["w"] * truth_of(clean_block)["sigma_image"], pr["tau"] * res.sigma0)


def test_the_largest_w_test_of_least_squares_is_a_planted_error(standard_block):
    res = krarup.adjust(
        krarup.read_project(standard_block),
        method="least_squares",
        settings={"precision": "true"},
    )
    w = res.precision["w"]
    g = int(np.nanargmax(w))
    kind, image, point = (res.groups[k][g] for k in ("kind", "image", "point"))
    truth = truth_of(standard_block)
    assert w[g] > 3.29
    assert (kind, image or "", point) in {
        (e["kind"], e["image"] or "", str(e["point"])) for e in truth["errors"]
    }
    assert planted_many_rays(truth)  # the block has errors on >= 3-ray points to find


def test_results_folder_gets_standard_deviations_and_reliability(standard_block, tmp_path):
    out = tmp_path / "out"
    assert main(["adjust", str(standard_block), "--out", str(out), "--quiet", "--precision"]) == 0
    obs = rows(out / "observations.csv")
    assert {"redundancy", "w", "tau", "mdb", "mdb_effect"} <= set(obs[0])
    images = rows(out / "images.csv")
    assert {"sX0", "sY0", "sZ0", "somega", "sphi", "skappa"} <= set(images[0])
    assert all(float(im["sZ0"]) > 0 for im in images)
    points = rows(out / "points.csv")
    assert {"sX", "sY", "sZ"} <= set(points[0])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["precision"]["computed"] is True
    # Without the option the files keep exactly FORMAT.md's columns.
    plain = tmp_path / "plain"
    assert main(["adjust", str(standard_block), "--out", str(plain), "--quiet"]) == 0
    with open(plain / "points.csv") as f:
        assert f.readline().strip() == "point,X,Y,Z,rays,resolved"
    assert "precision" not in json.loads((plain / "summary.json").read_text())


def test_structure_from_motion_precision_is_refused_with_a_reason(tmp_path):
    from test_colmap import synthetic_model, write_text

    folder = tmp_path / "sparse"
    write_text(folder, synthetic_model(seed=2)[0])
    res = krarup.adjust(krarup.read_project(folder), settings={"precision": "true"})
    assert res.status in ("converged", "not_converged")
    assert res.precision["computed"] is False
    assert "datum" in res.precision["message"]
