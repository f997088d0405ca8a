"""The methods beside the Danish one (docs/method.md): M-estimators, danish_redundancy and
data snooping, through the Python API and the command line, on small simulated blocks."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from helpers import false_flags, flagged, planted_many_rays, small_block, truth_of

import krarup
from krarup.cli import main
from krarup.simulate import simulate

ESTIMATORS = ("huber", "tukey", "cauchy", "igg3", "l1")
DETECTORS = ("danish", "danish_redundancy", "snooping", *ESTIMATORS, "lp")
ALL = (*DETECTORS, "least_squares")


@pytest.fixture(scope="module")
def block(tmp_path_factory):
    """2 x 4 images, two planted image errors of 20-60 sigma on >= 3-ray points."""
    folder = tmp_path_factory.mktemp("est") / "small"
    small_block(folder)
    return folder


def weight(method: str, u: np.ndarray, o: dict) -> np.ndarray:
    """The weight functions of docs/method.md, written out independently."""
    u = np.abs(u)
    if method == "huber":
        return np.where(u <= o["huber_k"], 1.0, o["huber_k"] / np.maximum(u, 1e-300))
    if method == "tukey":
        return np.where(u < o["tukey_c"], (1 - (u / o["tukey_c"]) ** 2) ** 2, 0.0)
    if method == "cauchy":
        return 1.0 / (1.0 + (u / o["cauchy_c"]) ** 2)
    if method == "igg3":
        k0, k1 = o["igg3_k0"], o["igg3_k1"]
        mid = (k0 / np.maximum(u, 1e-300)) * ((k1 - u) / (k1 - k0)) ** 2
        return np.where(u <= k0, 1.0, np.where(u <= k1, mid, 0.0))
    assert method == "l1"
    return 1.0 / np.maximum(u, o["l1_floor"])


@pytest.mark.parametrize("method", DETECTORS)
def test_every_method_finds_the_planted_errors(block, method):
    truth = truth_of(block)
    result = krarup.adjust(block, method=method)
    assert result.method == method
    assert result.status == "converged", result.message
    assert planted_many_rays(truth) <= flagged(result)
    assert np.isfinite(result.sigma0) and result.redundancy > 0
    phases = [t["phase"] for t in result.trace]
    assert phases[0] == "least_squares"
    if method in ESTIMATORS:
        n_ls = phases.count("least_squares")
        assert 1 <= n_ls <= 3 and phases == ["least_squares"] * n_ls + [method] * (
            len(phases) - n_ls
        )
    assert not false_flags(result, truth), sorted(false_flags(result, truth))


@pytest.mark.parametrize("method", ESTIMATORS)
def test_estimator_weights_and_flags_recomputed(block, method):
    result = krarup.adjust(block, method=method)
    o = result.options
    kinds = np.array(result.groups["kind"])
    image = kinds == "image"  # ap = 1: u = r / sigma0 of the last iteration
    last = result.trace[-1]["sigma0"]
    assert np.allclose(result.u[image], result.r[image] / last, rtol=1e-12, atol=0)
    assert np.allclose(result.p, weight(method, result.u, o), rtol=1e-12, atol=1e-300)
    if method == "tukey":
        gross = result.p < o["flag_below"]
    elif method == "igg3":
        gross = result.u > o["igg3_k1"]
    else:
        gross = result.u > o["flag_u_above"]
    assert np.array_equal(result.gross, gross)
    # sigma0: unweighted over the groups not flagged (a trimmed least-squares scale)
    t = truth_of(block)["options"]
    sigma = {"control_xy": t["sigma_control_xy"], "control_z": t["sigma_control_z"]}
    ap = np.array([(t["sigma_image"] / sigma.get(k, t["sigma_image"])) ** 2 for k in kinds])
    ss = np.nansum(result.v**2, axis=1)
    expect = math.sqrt(float((ap * ss)[~gross].sum()) / result.redundancy)
    assert result.sigma0 == pytest.approx(expect, rel=1e-9)


def test_snooping_reports_the_w_test_and_removes_the_flagged(block):
    result = krarup.adjust(block, method="snooping")
    o = result.options
    assert set(result.p) <= {0.0, 1.0}
    assert np.array_equal(result.gross, result.p == 0.0)
    kept = ~result.gross
    assert (result.u[kept] <= o["snooping_critical"]).all()
    assert (result.u[result.gross] > o["snooping_critical"]).all()
    # one removal per round: `rejected` grows by one from round to round
    steps = sorted({t["rejected"] for t in result.trace})
    assert steps == list(range(int(result.gross.sum()) + 1))
    phases = {t["phase"] for t in result.trace}
    assert phases == {"least_squares", "snooping"}


def test_danish_redundancy_runs_the_danish_phases(block):
    result = krarup.adjust(block, method="danish_redundancy")
    phases = [t["phase"] for t in result.trace]
    assert set(phases) == {"least_squares", "drastic", "soft"}
    assert phases.index("drastic") < phases.index("soft")
    literal = krarup.adjust(block)
    # u is not the literal sqrt(ap) r / sigma0: the groups' redundancies differ in a bundle block
    ratio = result.u / result.r
    assert np.nanstd(ratio[result.p > 0.5]) > 0.05 * np.nanmedian(ratio)
    assert not np.allclose(result.u, literal.u)


def test_clean_block_is_left_alone(clean_block):
    for method in ("danish", "snooping", "huber", "tukey", "cauchy", "igg3", "l1"):
        result = krarup.adjust(clean_block, method=method)
        assert result.status == "converged", method
        assert not result.gross_errors, (method, result.gross_errors)


def test_new_options_have_defaults_and_are_validated(block):
    o = krarup.default_options()
    expect = {
        "huber_k": 1.5,
        "tukey_c": 4.685,
        "cauchy_c": 2.385,
        "igg3_k0": 1.5,
        "igg3_k1": 3.0,
        "l1_floor": 0.01,
        "flag_u_above": 3.29,
        "redundancy_floor": 0.1,
        "testable_share": 0.1,
        "snooping_critical": 3.29,
        "snooping_max_rounds": 100,
    }
    for name, value in expect.items():
        assert o[name] == value, name
        assert name in krarup.OPTION_NAMES
    project = krarup.read_project(block)
    with pytest.raises(krarup.OptionsError, match="igg3_k0"):
        krarup.adjust(project, method="igg3", settings={"igg3_k0": 3.5})
    with pytest.raises(krarup.OptionsError, match="redundancy_floor"):
        krarup.adjust(project, settings={"redundancy_floor": 0})
    with pytest.raises(krarup.OptionsError, match="testable_share"):
        krarup.adjust(project, method="danish_redundancy", settings={"testable_share": 1.5})
    with pytest.raises(krarup.OptionsError, match="tukey_c"):
        krarup.adjust(project, settings={"tukey_c": -1})
    with pytest.raises(krarup.OptionsError, match="unknown method"):
        krarup.adjust(project, method="tuckey")


def test_snooping_round_limit_gives_not_converged(block):
    result = krarup.adjust(block, method="snooping", settings={"snooping_max_rounds": 1})
    assert result.status == "not_converged"
    assert int(result.gross.sum()) == 1


@pytest.mark.parametrize("method", ALL)
def test_every_method_through_the_command_line(block, tmp_path, method, capsys):
    out = tmp_path / "out"
    code = main(["adjust", str(block), "--out", str(out), "--method", method, "--quiet"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == method
    assert summary["status"] == "converged"
    assert f"method: {method}" in capsys.readouterr().out
    if method != "least_squares":
        assert summary["gross_errors"] >= 2


def test_method_help_names_every_method(capsys):
    with pytest.raises(SystemExit):
        main(["adjust", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for method in ALL:
        assert method in text


# ---------------------------------------------------------------------------
# issue 5: a good control height rejected by the literal method


def _clean_high_overlap(folder):
    simulate(
        folder,
        seed=12,
        forward_overlap=0.8,
        side_overlap=0.6,
        image_errors=0,
        two_ray_errors=0,
        control_errors=0,
    )
    return folder


GOOD_HEIGHT = ("control_z", "", "1075")  # an interior height control point, 10 rays


def test_literal_danish_rejects_a_good_control_height(tmp_path):
    """Found by scanning 230 clean blocks (docs/evaluation.md): the literal method rejected a
    good control height in 2 of them, both times this one (not at the block edge)."""
    folder = _clean_high_overlap(tmp_path / "b")
    assert GOOD_HEIGHT in flagged(krarup.adjust(folder))
    assert GOOD_HEIGHT not in flagged(krarup.adjust(folder, method="snooping"))


def test_danish_redundancy_keeps_the_good_control_height(tmp_path):
    """The block the literal method rejects the good height in: the variant flags nothing."""
    folder = _clean_high_overlap(tmp_path / "b")
    result = krarup.adjust(folder, method="danish_redundancy")
    assert result.status == "converged"
    assert not result.gross_errors, result.gross_errors


def test_danish_redundancy_keeps_the_height_and_finds_the_planted_errors(tmp_path):
    """The same geometry and seed with planted errors: every planted error on a point of three
    or more rays, and on control, is flagged, and the good height stays."""
    folder = tmp_path / "dirty"
    truth = simulate(folder, seed=12, forward_overlap=0.8, side_overlap=0.6)
    result = krarup.adjust(folder, method="danish_redundancy")
    assert result.status == "converged"
    assert planted_many_rays(truth) <= flagged(result)
    assert GOOD_HEIGHT not in flagged(result)
    assert not false_flags(result, truth), sorted(false_flags(result, truth))
    # the literal method finds the errors too, but rejects the good height here as well
    assert GOOD_HEIGHT in flagged(krarup.adjust(folder))


def test_literal_danish_rejects_good_edge_planimetry_that_the_variant_keeps(tmp_path):
    """Found by scanning 150 more clean blocks: at the block edge, the literal method rejected a
    good control point only once, the planimetry of full control point 1097 on the perimeter
    (80 % / 60 % overlap, 1 cm height sigma, seed 25). The variant keeps it."""
    folder = tmp_path / "b"
    simulate(
        folder,
        seed=25,
        forward_overlap=0.8,
        side_overlap=0.6,
        sigma_control_z=0.01,
        image_errors=0,
        two_ray_errors=0,
        control_errors=0,
    )
    edge = ("control_xy", "", "1097")
    assert edge in flagged(krarup.adjust(folder))
    result = krarup.adjust(folder, method="danish_redundancy")
    assert result.status == "converged"
    assert not result.gross_errors, result.gross_errors


def test_danish_redundancy_on_the_local_approximation(block):
    """With precision_method = approximate the variant takes its redundancy numbers from the
    local approximation (image numbers are upper bounds): it still finds the planted errors and
    flags nothing else, and its u differ from the exact run's."""
    truth = truth_of(block)
    exact = krarup.adjust(block, method="danish_redundancy")
    approx = krarup.adjust(
        block, method="danish_redundancy", settings={"precision_method": "approximate"}
    )
    assert approx.status == "converged"
    assert planted_many_rays(truth) <= flagged(approx)
    assert not false_flags(approx, truth), sorted(false_flags(approx, truth))
    assert not np.allclose(approx.u, exact.u)
