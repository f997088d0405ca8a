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
    # Without the option the files keep exactly docs/format.md's columns.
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


def _least_squares(project, **settings):
    return krarup.adjust(
        project, method="least_squares", settings={"precision": "true", **settings}
    )


def _nearest_rank(x: np.ndarray, q: float) -> float:
    s = np.sort(x)
    return float(s[max(int(math.ceil(q * len(s))), 1) - 1])


def test_the_local_approximation_bounds_the_exact_precision(clean_block):
    project = krarup.read_project(clean_block)
    exact = _least_squares(project)
    approx = _least_squares(project, precision_method="approximate", precision_sample="100000")
    pe, pa = exact.precision, approx.precision
    assert pe["method"] == "exact" and "approximation" not in pe
    assert pa["method"] == "approximate"
    kind = np.asarray(exact.groups["kind"])
    local = np.isin(kind, ["image", "control_xy", "control_z"])
    assert local.all()  # the block has no GNSS centres or camera priors
    # Redundancy numbers: upper bounds, so |w| and the MDB are too small.
    assert np.all(pa["redundancy"] >= pe["redundancy"] - 1e-12)
    assert np.all(np.abs(pa["w"]) <= np.abs(pe["w"]) * (1 + 1e-9))
    assert np.all(pa["mdb"] <= pe["mdb"] * (1 + 1e-9))
    # Standard deviations: lower bounds.
    for table in ("images", "points"):
        sa, se = getattr(approx, table)["sd"], getattr(exact, table)["sd"]
        ok = np.isfinite(se)
        assert ok.any() and np.array_equal(ok, np.isfinite(sa))
        assert np.all(sa[ok] <= se[ok] * (1 + 1e-12))
    # The image and control groups sum to n - 3 * points: the overstatement is known exactly.
    components = np.where(kind == "control_z", 1, 2)
    n_points = len(exact.points["point"])
    assert pa["redundancy"].sum() == pytest.approx(components.sum() - 3 * n_points, abs=1e-8)
    a = pa["approximation"]
    assert a["redundancy_exact_sum"] == pytest.approx(exact.redundancy, abs=1e-9)
    assert a["redundancy_overstatement_total"] == pytest.approx(
        pa["redundancy_sum"] - pe["redundancy_sum"], abs=1e-8
    )


def test_the_stated_error_is_the_true_error_on_the_sample(clean_block):
    project = krarup.read_project(clean_block)
    exact = _least_squares(project)
    approx = _least_squares(project, precision_method="approximate", precision_sample="40")
    a = approx.precision["approximation"]
    groups = a["sample_groups"]
    assert a["sample"] == len(groups) == 40 and len(set(groups)) == 40
    assert np.all(np.asarray(approx.groups["kind"])[groups] == "image")
    assert np.allclose(a["sample_exact_redundancy"], exact.precision["redundancy"][groups])
    error = approx.precision["redundancy"][groups] - exact.precision["redundancy"][groups]
    stated = a["redundancy_error"]
    assert stated["count"] == 40
    assert stated["mean"] == pytest.approx(error.mean(), abs=1e-9)
    assert stated["p95"] == pytest.approx(_nearest_rank(error, 0.95), abs=1e-9)
    assert stated["max"] == pytest.approx(error.max(), abs=1e-9)
    assert 0 < stated["mean"] <= stated["p95"] <= stated["max"]
    control = a["control_groups"]
    assert 0 < len(control) <= 10
    assert np.all(np.isin(np.asarray(approx.groups["kind"])[control], ["control_xy", "control_z"]))
    error = approx.precision["redundancy"][control] - exact.precision["redundancy"][control]
    assert a["control_redundancy_error"]["mean"] == pytest.approx(error.mean(), abs=1e-9)
    assert a["control_redundancy_error"]["max"] == pytest.approx(error.max(), abs=1e-9)
    assert 0 <= a["point_sd_error"]["mean"] <= a["point_sd_error"]["max"] < 1
    # The same sample on every run.
    again = _least_squares(project, precision_method="approximate", precision_sample="40")
    assert np.array_equal(again.precision["approximation"]["sample_groups"], groups)


def test_auto_precision_is_exact_on_a_small_block(clean_block, tmp_path):
    out = tmp_path / "out"
    assert main(["adjust", str(clean_block), "--out", str(out), "--quiet", "--precision"]) == 0
    summary = json.loads((out / "summary.json").read_text())["precision"]
    assert summary["method"] == "exact" and "approximation" not in summary
    assert json.loads((out / "summary.json").read_text())["options"]["precision_method"] == "auto"
    forced = tmp_path / "forced"
    args = ["--precision", "--set", "precision_method=approximate", "--set", "precision_sample=16"]
    assert main(["adjust", str(clean_block), "--out", str(forced), "--quiet", *args]) == 0
    summary = json.loads((forced / "summary.json").read_text())["precision"]
    assert summary["method"] == "approximate"
    approximation = summary["approximation"]
    assert approximation["sample"] == 16
    assert set(approximation["redundancy_error"]) == {"count", "mean", "p95", "max"}
    assert approximation["redundancy_overstatement_total"] > 0
    assert {"redundancy", "w", "mdb"} <= set(rows(forced / "observations.csv")[0])


def test_an_unknown_precision_method_is_refused(clean_block):
    with pytest.raises(krarup.OptionsError, match="precision_method.*exact, approximate or auto"):
        krarup.adjust(krarup.read_project(clean_block), settings={"precision_method": "fast"})
    with pytest.raises(krarup.OptionsError, match="precision_sample"):
        krarup.adjust(krarup.read_project(clean_block), settings={"precision_sample": "-1"})


def test_project_toml_sets_the_approximation_and_a_free_datum_keeps_its_bounds(
    clean_block, tmp_path
):
    folder = tmp_path / "free"
    shutil.copytree(clean_block, folder)
    toml = folder / "project.toml"
    toml.write_text(
        toml.read_text()
        + '\n[adjustment]\ndatum = "free"\nprecision = true\n'
        + 'precision_method = "approximate"\nprecision_sample = 8\n'
    )
    project = krarup.read_project(folder)
    approx = krarup.adjust(project, method="least_squares")
    pa = approx.precision
    assert pa["method"] == "approximate" and pa["approximation"]["sample"] == 8
    exact = _least_squares(project, precision_method="exact")
    pe = exact.precision
    assert pe["method"] == "exact"
    # Seven held parameters: the overstatement is the free image unknowns less them.
    n_images = len(exact.images["image"])
    assert pa["approximation"]["redundancy_overstatement_total"] == pytest.approx(
        6 * n_images - 7, abs=1e-6
    )
    assert np.all(pa["redundancy"] >= pe["redundancy"] - 1e-12)
    sa, se = approx.points["sd"], exact.points["sd"]
    assert np.all(sa <= se * (1 + 1e-12))
    groups = pa["approximation"]["sample_groups"]
    assert np.allclose(pa["approximation"]["sample_exact_redundancy"], pe["redundancy"][groups])
