"""Self-calibration: distortion simulated in the block is recovered, the Danish method still
finds the planted errors, correlations are reported, bad camera keys are refused."""

from __future__ import annotations

import json

import pytest
from helpers import false_flags, flagged, planted_many_rays, truth_of

import krarup
from krarup.cli import main
from krarup.simulate import simulate

DISTORTION = {"K1": 1.5e-8, "P1": 3e-7}


@pytest.fixture(scope="module")
def distorted(tmp_path_factory):
    folder = tmp_path_factory.mktemp("calibration") / "block"
    simulate(folder, seed=4, distortion=DISTORTION, estimate=["K1", "P1"])
    return folder


def _without_estimate(folder, dst):
    dst.mkdir()
    for f in folder.iterdir():
        if f.is_file():
            text = f.read_text()
            if f.name == "project.toml":
                text = "\n".join(x for x in text.splitlines() if not x.startswith("estimate"))
            (dst / f.name).write_text(text)
    return dst


def test_distortion_is_recovered_and_gross_errors_still_found(distorted):
    truth = truth_of(distorted)
    res = krarup.adjust(krarup.read_project(distorted))
    assert res.status == "converged"
    est = {e["parameter"]: e for e in res.cameras}
    assert set(est) == {"K1", "P1"}
    for name, value in DISTORTION.items():
        e = est[name]
        assert abs(e["value"] - value) < 4 * e["sd"], (name, e, value)
        assert e["sd"] < 0.5 * abs(value)  # the block determines it
    assert res.sigma0 == pytest.approx(truth["sigma_image"], rel=0.1)
    assert planted_many_rays(truth) <= flagged(res)
    assert len(false_flags(res, truth)) <= 1


def test_ignoring_the_distortion_inflates_sigma0(distorted, tmp_path):
    plain = _without_estimate(distorted, tmp_path / "plain")
    with_cal = krarup.adjust(krarup.read_project(distorted), method="least_squares")
    without = krarup.adjust(krarup.read_project(plain), method="least_squares")
    assert without.cameras == []
    # Least squares: the planted errors inflate both; the distortion adds to the one without.
    assert without.sigma0 > with_cal.sigma0
    danish_with = krarup.adjust(krarup.read_project(distorted))
    danish_without = krarup.adjust(krarup.read_project(plain))
    assert danish_without.sigma0 > 1.15 * danish_with.sigma0


def test_results_folder_has_the_camera_estimates(distorted, tmp_path):
    out = tmp_path / "out"
    assert main(["adjust", str(distorted), "--out", str(out), "--quiet"]) == 0
    lines = (out / "cameras.csv").read_text().splitlines()
    assert lines[0] == "camera,parameter,value,sd"
    assert [x.split(",")[1] for x in lines[1:]] == ["K1", "P1"]
    assert json.loads((out / "summary.json").read_text())["warnings"] == []


def test_correlated_parameters_are_warned_about(distorted, tmp_path):
    folder = _without_estimate(distorted, tmp_path / "k123")
    lines = (folder / "project.toml").read_text().splitlines()
    at = lines.index("[[camera]]")
    lines.insert(at + 1, 'estimate = ["K1", "K2", "K3"]')
    (folder / "project.toml").write_text("\n".join(lines) + "\n")
    res = krarup.adjust(krarup.read_project(folder), method="least_squares")
    assert any("correlated" in w and "K1" in w for w in res.warnings), res.warnings


def test_an_a_priori_sigma_holds_a_parameter_to_its_value(distorted, tmp_path):
    folder = _without_estimate(distorted, tmp_path / "prior")
    lines = (folder / "project.toml").read_text().splitlines()
    at = lines.index("[[camera]]")
    lines[at + 1 : at + 1] = ['estimate = ["K1", "P1"]', "sigmas = { K1 = 1e-12 }"]
    (folder / "project.toml").write_text("\n".join(lines) + "\n")
    res = krarup.adjust(krarup.read_project(folder))
    est = {e["parameter"]: e for e in res.cameras}
    assert abs(est["K1"]["value"]) < 1e-11  # held at the input value 0
    assert est["K1"]["sd"] < 2e-12
    # The prior is one observation group, labelled by camera and parameter.
    g = res.groups["kind"].index("camera")
    assert (res.groups["image"][g], res.groups["point"][g]) == ("cam1", "K1")
    assert res.groups["kind"].count("camera") == 1
    out = tmp_path / "out"
    res.write(out)
    assert "camera,cam1,K1," in (out / "observations.csv").read_text()


@pytest.mark.parametrize(
    "line, field, words",
    [
        ('estimate = ["K9"]', "camera[0].estimate", "unknown camera parameter 'K9'"),
        ('estimate = ["K1", "K1"]', "camera[0].estimate", "named twice"),
        ("sigmas = { K1 = 1e-6 }", "camera[0].sigmas", "not in estimate"),
        ('estimate = ["E1"]', "camera[0].ebner_base", "ebner_base"),
        ('K1 = "big"', "camera[0].K1", "expected a finite number"),
    ],
)
def test_bad_camera_keys_name_the_field(distorted, tmp_path, line, field, words):
    folder = _without_estimate(distorted, tmp_path / "bad")
    lines = (folder / "project.toml").read_text().splitlines()
    at = lines.index("[[camera]]")
    lines.insert(at + 1, line)
    (folder / "project.toml").write_text("\n".join(lines) + "\n")
    with pytest.raises(krarup.InputError) as e:
        krarup.read_project(folder)
    msg = str(e.value)
    assert "project.toml" in msg and field in msg and words in msg, msg


def test_inexact_reweighting_steps_with_self_calibration(distorted):
    """Projects factorise every step by default; asked for inexact reweighting steps, a block
    with self-calibration solves them by conjugate gradients over the images' and the camera
    parameters (with a datum: Gauss-Newton steps). Same flags, sigma0 and estimates as the
    formed steps, and the same standard deviations (formed once more after the last step)."""
    project = krarup.read_project(distorted)
    formed = krarup.adjust(project)
    inexact = krarup.adjust(project, settings={"reweighting_tolerance": 0.1})
    assert formed.timings["inexact_steps"] == 0
    assert inexact.timings["inexact_steps"] > 0
    assert inexact.status == formed.status == "converged"
    assert flagged(inexact) == flagged(formed)
    assert inexact.sigma0 == pytest.approx(formed.sigma0, rel=1e-3)
    for a, b in zip(inexact.cameras, formed.cameras, strict=True):
        assert a["parameter"] == b["parameter"]
        assert abs(a["value"] - b["value"]) < 0.01 * b["sd"], (a, b)
        assert a["sd"] == pytest.approx(b["sd"], rel=1e-3), (a, b)
