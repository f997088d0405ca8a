"""BAL problems: reading, least squares, the Danish method, export, errors."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

import krarup

DATA = Path(__file__).parent / "data"


def rodrigues(w, x):
    """R(w) x for angle-axis w, written independently of the engine."""
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        return x + np.cross(w, x)
    k = w / theta
    return (
        x * math.cos(theta)
        + np.cross(k, x) * math.sin(theta)
        + k * np.dot(k, x) * (1 - math.cos(theta))
    )


def bal_project(cam, x):
    p = rodrigues(cam[:3], x) + cam[3:6]
    q = -p[:2] / p[2]
    r2 = q @ q
    return cam[6] * (1 + cam[7] * r2 + cam[8] * r2 * r2) * q


def write_bal(path, cams, pts, obs):
    lines = [f"{len(cams)} {len(pts)} {len(obs)}"]
    lines += [f"{c} {p} {float(x)!r} {float(y)!r}" for c, p, (x, y) in obs]
    lines += [repr(float(v)) for cam in cams for v in cam]
    lines += [repr(float(v)) for pt in pts for v in pt]
    path.write_text("\n".join(lines) + "\n")


def synthetic(tmp_path, seed=0, noise=0.5, outliers=(), points=150):
    """A ring of 8 cameras looking at a cloud of points, BAL conventions (camera looks down -z)."""
    rng = np.random.default_rng(seed)
    cams, pts, obs = [], rng.uniform(-1, 1, (points, 3)), []
    for i in range(8):
        a = 2 * math.pi * i / 8 * 0.25
        # rotation about y by a, camera 6 units away on its +z axis
        w = np.array([0.0, a, 0.0])
        centre = np.array([6 * math.sin(-a), 0.0, 6 * math.cos(-a)])
        t = -rodrigues(w, centre)
        cams.append(np.r_[w, t, 800.0, -0.02, 0.001])
    for j, x in enumerate(pts):
        for i, cam in enumerate(cams):
            obs.append((i, j, bal_project(cam, x) + rng.normal(0, noise, 2)))
    for k, size in outliers:
        i, j, xy = obs[k]
        obs[k] = (i, j, xy + size)
    start_cams = [c + np.r_[rng.normal(0, 1e-3, 6), 5.0, 0.0, 0.0] for c in cams]
    start_pts = pts + rng.normal(0, 0.02, pts.shape)
    path = tmp_path / "synthetic.txt"
    write_bal(path, start_cams, start_pts, obs)
    return path, obs


def read_bal_text(path):
    """Cameras, points and observations of a plain BAL file, parsed independently."""
    tokens = path.read_text().split()
    n_cams, n_pts, n_obs = map(int, tokens[:3])
    rows = [tokens[3 + 4 * k : 7 + 4 * k] for k in range(n_obs)]
    obs = [(int(c), int(p), np.array([x, y], float)) for c, p, x, y in rows]
    values = np.array(tokens[3 + 4 * n_obs :], float)
    return values[: 9 * n_cams].reshape(n_cams, 9), values[9 * n_cams :].reshape(n_pts, 3), obs


@pytest.mark.parametrize(
    "name, images, observations, redundancy",
    # 2 x observations coordinates for 27 camera + 21 point unknowns less the 7 of the gauge
    [("dubrovnik-3-7-pre.txt", 3, 19, -3), ("dubrovnik-3-7-18-pre.txt", 3, 18, -5)],
)
def test_tiny_files_are_reported_as_underdetermined_and_left_as_read(
    name, images, observations, redundancy
):
    project = krarup.read_project(DATA / name)
    assert project.format == "bal"
    assert project.counts["images"] == images
    assert project.counts["image_observations"] == observations
    cams, pts, obs = read_bal_text(DATA / name)
    # The BAL camera on real data: the cost of the file as read, by the independent model.
    expected = 0.5 * sum(((bal_project(cams[c], pts[j]) - xy) ** 2).sum() for c, j, xy in obs)
    for method in ("least_squares", "danish"):
        result = krarup.adjust(project, method=method)
        assert result.status == "no_redundancy"
        assert f"n - u = {redundancy} " in result.message
        assert f"{2 * observations} observation components for 41 free unknowns" in result.message
        # Refused before any step: no trace, the estimate untouched.
        assert result.trace == []
        assert result.cost == pytest.approx(expected, rel=1e-12)
        assert np.array_equal(result.images["orientation"], cams)
        assert np.array_equal(result.points["xyz"], pts)


def test_tiny_file_with_a_point_seen_once_names_it_and_the_file():
    path = DATA / "dubrovnik-1-1-pre.txt"
    with pytest.raises(krarup.GeometryError) as e:
        krarup.adjust(path, method="least_squares")
    assert str(e.value) == f"{path}: point 0 is observed in one image only: nothing fixes its depth"


def test_least_squares_reaches_the_noise_level_and_exports(tmp_path):
    path, obs = synthetic(tmp_path)
    result = krarup.adjust(path, method="least_squares")
    assert result.status == "converged"
    n = 2 * len(obs)
    u = 8 * 9 + 150 * 3 - 7
    # E[2 cost] = (n - u) sigma^2 for sigma = 0.5 px
    assert result.cost == pytest.approx(0.5 * (n - u) * 0.25, rel=0.15)
    assert result.sigma0 == pytest.approx(0.5, rel=0.1)
    assert result.redundancy == n - u
    out = tmp_path / "adjusted.txt"
    result.export(out)
    again = krarup.adjust(out, method="least_squares")
    assert again.cost == pytest.approx(result.cost, rel=1e-6)
    assert len(again.trace) <= 2


def test_danish_method_flags_the_outliers(tmp_path):
    planted = [(5, 25.0), (40, -30.0), (333, 20.0), (700, 40.0)]
    path, obs = synthetic(tmp_path, seed=1, outliers=planted)
    ls = krarup.adjust(path, method="least_squares")
    danish = krarup.adjust(path, method="danish")
    assert danish.status == "converged"
    assert ls.sigma0 > 2 * danish.sigma0
    assert danish.sigma0 == pytest.approx(0.5, rel=0.15)
    flagged = set(np.flatnonzero(danish.gross))
    assert {k for k, _ in planted} <= flagged
    assert len(flagged) <= len(planted) + 2
    assert danish.cost_kept < danish.cost
    # Reprojection RMS: sqrt(mean |v|^2) per observation, from the residuals themselves.
    squares = (danish.v**2).sum(axis=1)
    assert danish.rms == pytest.approx(np.sqrt(squares.mean()), rel=1e-12)
    assert danish.rms_kept == pytest.approx(np.sqrt(squares[~danish.gross].mean()), rel=1e-12)
    # The kept observations carry the simulated noise alone (0.5 px per coordinate).
    assert danish.rms_kept == pytest.approx(0.5 * np.sqrt(2.0), rel=0.15)
    assert danish.rms > 2 * danish.rms_kept
    written = danish.write(tmp_path / "results")
    summary = json.loads((tmp_path / "results" / "summary.json").read_text())
    assert any(str(f).endswith("summary.json") for f in written)
    assert summary["image_rms"] == pytest.approx(danish.rms, rel=1e-12)
    assert summary["image_rms_kept"] == pytest.approx(danish.rms_kept, rel=1e-12)


def test_danish_schedule_starts_after_specs_three_least_squares_iterations(tmp_path):
    """BAL keeps the method's ls_iterations = 3 for the Danish schedule (plain least squares runs
    to convergence): the reweighting steps go on converging the estimate, so the same planted
    errors are found as from a least-squares phase run to its end, and the kept observations
    carry the noise alone."""
    planted = [(5, 25.0), (40, -30.0), (333, 20.0), (700, 40.0)]
    path, _ = synthetic(tmp_path, seed=2, outliers=planted)
    project = krarup.read_project(path)
    assert project.options["ls_iterations"] == 3
    assert project.options["ls_max_iterations"] == 100
    ls = krarup.adjust(project, method="least_squares")
    assert ls.status == "converged" and len(ls.trace) > 3
    short = krarup.adjust(project, method="danish")
    full = krarup.adjust(project, method="danish", settings={"ls_iterations": 100})
    phases = [t["phase"] for t in short.trace]
    assert phases[:3] == ["least_squares"] * 3 and phases[3] == "drastic"
    assert phases.count("least_squares") == 3
    assert full.trace[len(ls.trace)]["phase"] == "drastic"  # least squares ran to its end
    assert short.status == full.status == "converged"
    assert np.array_equal(short.gross, full.gross)
    assert {k for k, _ in planted} <= set(np.flatnonzero(short.gross))
    assert short.sigma0 == pytest.approx(full.sigma0, rel=1e-3)
    assert short.rms_kept == pytest.approx(0.5 * np.sqrt(2.0), rel=0.15)


def test_inexact_reweighting_steps_find_what_exact_steps_find(tmp_path):
    """BAL input solves the steps of the reweighting phases inexactly (reweighting_tolerance
    0.1, docs/method.md); least squares is always exact. Factorising every step instead must
    flag the same observations and end at the same residuals to well below the noise (the
    estimates themselves may differ by a similarity: BAL has no datum)."""
    planted = [(5, 25.0), (40, -30.0), (333, 20.0), (700, 40.0)]
    path, _ = synthetic(tmp_path, seed=1, outliers=planted)
    project = krarup.read_project(path)
    assert project.options["reweighting_tolerance"] == 0.1
    ls = krarup.adjust(project, method="least_squares")
    assert ls.timings["inexact_steps"] == 0
    inexact = krarup.adjust(project, method="danish")
    exact = krarup.adjust(project, method="danish", settings={"reweighting_tolerance": 0.0})
    reweighting = sum(t["phase"] != "least_squares" for t in inexact.trace)
    assert 0 < inexact.timings["inexact_steps"] <= reweighting
    assert exact.timings["inexact_steps"] == 0
    assert inexact.status == exact.status == "converged"
    assert len(inexact.trace) == len(exact.trace)
    assert np.array_equal(inexact.gross, exact.gross)
    assert {k for k, _ in planted} <= set(np.flatnonzero(inexact.gross))
    assert inexact.sigma0 == pytest.approx(exact.sigma0, rel=1e-3)
    assert inexact.cost == pytest.approx(exact.cost, rel=1e-6)
    assert np.abs(np.asarray(inexact.v) - np.asarray(exact.v)).max() < 0.01  # px


def test_bad_bal_names_the_line(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 2\n0 0 1.0 2.0\n0 5 1.0 2.0\n")
    with pytest.raises(krarup.InputError) as info:
        krarup.read_project(bad)
    assert info.value.line == 3 and info.value.field == "point_index"
    assert "bad.txt" in str(info.value)


def test_runs_are_identical(tmp_path):
    path, _ = synthetic(tmp_path, seed=2, outliers=[(11, 30.0)])
    runs = [krarup.adjust(path, method="danish", threads=2) for _ in range(3)]
    for other in runs[1:]:
        assert other.cost == runs[0].cost
        assert np.array_equal(other.p, runs[0].p)
        assert np.array_equal(other.points["xyz"], runs[0].points["xyz"])


def test_results_do_not_depend_on_the_thread_count(tmp_path):
    # 1,000 points seen by all 8 cameras: 36,000 pairs of observations, so the Schur
    # complement is summed in several chunks of points.
    path, _ = synthetic(tmp_path, seed=3, outliers=[(17, 30.0), (4000, -25.0)], points=1000)
    one, two = (krarup.adjust(path, method="danish", threads=t) for t in (1, 2))
    # The reweighting steps are inexact (their sums over points also run in chunks).
    assert one.timings["inexact_steps"] > 0
    assert one.cost == two.cost
    assert np.array_equal(one.p, two.p)
    assert np.array_equal(one.points["xyz"], two.points["xyz"])


def test_poor_starting_depths_are_recovered_exactly_without_extra_solves(tmp_path):
    """Noise-free observations, every point started at three times its depth and the cameras
    turned by about 0.1 rad: least squares must come back exactly. A step that overshoots is
    shortened along its direction (residuals only) instead of solved again with more damping,
    so there are no more solves than iterations (docs/method.md)."""
    rng = np.random.default_rng(0)
    cams = [
        np.r_[rng.normal(0, 0.05, 3), i * 0.5 - 1.5, rng.normal(0, 0.1), 0.0, 500.0, 0.0, 0.0]
        for i in range(6)
    ]
    pts = np.c_[rng.uniform(-2, 2, 60), rng.uniform(-2, 2, 60), rng.uniform(-12, -8, 60)]
    obs = [(i, j, bal_project(c, x)) for j, x in enumerate(pts) for i, c in enumerate(cams)]
    start_pts = pts * np.array([1.0, 1.0, 3.0])
    start_cams = [np.r_[c[:3] + rng.normal(0, 0.1, 3), c[3:]] for c in cams]
    path = tmp_path / "poor.txt"
    write_bal(path, start_cams, start_pts, obs)
    result = krarup.adjust(path, method="least_squares", threads=1)
    assert result.status == "converged"
    assert result.cost < 1e-9
    damped = sum(t["damped"] for t in result.trace)
    assert damped >= 1  # some step did overshoot
    assert result.timings["solves"] == len(result.trace)
