"""A free network (datum = "free"): a block without control adjusts with a minimal set of
seven held parameters, stated in the result; its shape is the controlled block's."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import make_exact, planted_many_rays, rows, small_block, truth_of

import krarup
from krarup.cli import main


def _similarity_rms(a, b):
    """RMS of b minus the best similarity transformation of a onto b (Umeyama)."""
    ma, mb = a.mean(0), b.mean(0)
    a0, b0 = a - ma, b - mb
    u, s, vt = np.linalg.svd(b0.T @ a0)
    d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    r = u @ d @ vt
    scale = np.trace(np.diag(s) @ d) / (a0**2).sum()
    fit = scale * a0 @ r.T + mb
    return float(np.sqrt(((fit - b) ** 2).sum(1).mean()))


@pytest.fixture(scope="module")
def uncontrolled(tmp_path_factory):
    folder = tmp_path_factory.mktemp("free") / "block"
    small_block(folder, seed=8, control_errors=0)
    ctl = rows(folder / "control.csv")
    header = "point,X,Y,Z,sigma_xy,sigma_z,check"
    keep = [",".join(c[k] for k in header.split(",")) for c in ctl if c["check"] == "1"]
    (folder / "control.csv").write_text("\n".join([header, *keep]) + "\n")
    return folder


def test_without_control_the_block_is_refused_with_a_hint(uncontrolled):
    with pytest.raises(krarup.GeometryError) as e:
        krarup.read_project(uncontrolled)
    assert "no datum" in str(e.value) and 'datum = "free"' in str(e.value)


def test_a_free_network_adjusts_and_states_its_datum(uncontrolled, tmp_path):
    toml = uncontrolled / "project.toml"
    toml.write_text(toml.read_text() + '\n[adjustment]\ndatum = "free"\n')
    project = krarup.read_project(uncontrolled)
    res = krarup.adjust(project, settings={"precision": "true"})
    assert res.status == "converged"
    assert res.datum.startswith("free network: image")
    truth = truth_of(uncontrolled)
    # The Danish method still names the planted image errors.
    found = {(g["kind"], g["image"] or "", g["point"]) for g in res.gross_errors}
    assert planted_many_rays(truth) <= found
    # Shape: after a similarity transformation the points match the truth to the noise level.
    tp = {r["point"]: [float(r[k]) for k in "XYZ"] for r in rows(uncontrolled / "truth_points.csv")}
    ok = [i for i, r in enumerate(res.points["resolved"]) if r]
    names = [res.points["point"][i] for i in ok]
    a = res.points["xyz"][ok]
    b = np.array([tp[n] for n in names])
    # The datum's own uncertainty includes the similarity, so the shape error is smaller
    # than the standard deviations relative to the datum.
    sd_rms = float(np.sqrt((res.points["sd"][ok] ** 2).sum(1).mean()))
    assert _similarity_rms(a, b) < sd_rms, (_similarity_rms(a, b), sd_rms)
    # Seven held parameters: the redundancy is n' - (u - 7); the precision has a datum.
    least = krarup.adjust(project, method="least_squares", settings={"precision": "true"})
    n = 2 * res.groups["kind"].count("image")
    u = 6 * len(res.images["image"]) + 3 * len(res.points["point"]) - 7
    assert least.redundancy == n - u
    assert least.precision["redundancy_sum"] == pytest.approx(n - u, abs=1e-6)
    sd = least.images["sd"]
    assert np.sum(sd == 0.0) == 7  # the held parameters have no variance
    out = tmp_path / "out"
    assert main(["adjust", str(uncontrolled), "--out", str(out), "--quiet"]) == 0
    assert json.loads((out / "summary.json").read_text())["datum"] == res.datum


def test_a_noise_free_free_network_keeps_the_exact_shape(tmp_path):
    folder = tmp_path / "exact"
    small_block(folder, seed=9, noise=False, image_errors=0, two_ray_errors=0, control_errors=0)
    make_exact(folder)
    toml = folder / "project.toml"
    toml.write_text(toml.read_text() + '\n[adjustment]\ndatum = "free"\n')
    res = krarup.adjust(krarup.read_project(folder), method="least_squares")
    assert res.status == "converged"
    tp = {r["point"]: [float(r[k]) for k in "XYZ"] for r in rows(folder / "truth_points.csv")}
    b = np.array([tp[n] for n in res.points["point"]])
    assert _similarity_rms(res.points["xyz"], b) < 1e-6
