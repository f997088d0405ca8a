"""Options, the iteration trace and its phase rules, the Lp method, and an independent
recomputation of sigma0, r, u, p and the resolved flags from the outputs (docs/method.md)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from helpers import (
    STANDARD_SEEDS,
    false_flags,
    flagged,
    planted_many_rays,
    planted_two_ray_points,
    rows,
    soft_weight,
    truth_images,
    truth_of,
)

import krarup
from krarup.simulate import simulate

# ---------------------------------------------------------------------------
# options


def test_continuous_tail_finds_the_same_planted_errors(standard_blocks):
    for seed, folder in standard_blocks.items():
        truth = truth_of(folder)
        published = krarup.adjust(folder)
        tail = krarup.adjust(folder, settings={"continuous_tail": True})
        assert tail.status == "converged", seed
        assert tail.options["continuous_tail"] is True
        many = planted_many_rays(truth)
        assert many <= flagged(tail) and many <= flagged(published), seed
        # a two-ray point with an error stays unresolved either way; which of its two rays is
        # flagged may differ (seed 3: one ray with the published tail, both with the
        # continuous one, whose p underflows to 0 on both)
        two = planted_two_ray_points(truth)
        assert two <= set(tail.unresolved) and two <= set(published.unresolved), seed
        # seen: on seed 2 the continuous tail also drops the clean ray 107 of point 1090 (its
        # error is in 108), leaving 1090 on one ray, unresolved; the published tail does not
        assert len(false_flags(tail, truth)) <= 1, seed
        # the option is applied: beyond u = 6 the weight is the exponential, not 0.0225/u^4
        for res, cont in ((published, False), (tail, True)):
            u, p = res.u, res.p
            big = u > 6.5
            assert big.sum() >= 8
            expect = np.exp(-0.05 * (0.6 * u[big]) ** 6) if cont else 0.0225 / u[big] ** 4
            assert np.allclose(p[big], expect, rtol=1e-12, atol=0), (seed, cont)


def test_inexact_reweighting_steps_on_projects_find_the_planted_errors(
    standard_blocks, clean_block
):
    """Projects factorise every step by default; with reweighting_tolerance = 0.1 (the BAL and
    COLMAP default, docs/method.md) the reweighting steps are inexact. That is a different path
    through the weights, so a borderline group may end on the other side (seed 1: the exact
    steps keep one false flag at u = 3.8, the inexact ones end at u = 1.2), but the errors
    found, the false flags and sigma0 must be those of a sound Danish result."""
    for seed, folder in [*standard_blocks.items(), ("clean", clean_block)]:
        exact = krarup.adjust(folder)
        inexact = krarup.adjust(folder, settings={"reweighting_tolerance": 0.1})
        assert exact.timings["inexact_steps"] == 0, seed
        assert inexact.timings["inexact_steps"] > 0, seed
        assert inexact.status == "converged", seed
        assert inexact.sigma0 == pytest.approx(exact.sigma0, rel=0.01), seed
        if seed == "clean":
            assert not inexact.gross.any()
            continue
        truth = truth_of(folder)
        assert planted_many_rays(truth) <= flagged(inexact), seed
        assert len(false_flags(inexact, truth)) <= 1, seed


def test_soft_iteration_limit_gives_not_converged_with_every_result(standard_block, tmp_path):
    project = krarup.read_project(standard_block)
    full = krarup.adjust(project)
    assert sum(t["phase"] == "soft" for t in full.trace) > 1  # the limit of 1 does bite
    result = krarup.adjust(project, settings={"soft_max_iterations": 1})
    assert result.status == "not_converged"
    assert [t["phase"] for t in result.trace].count("soft") == 1
    n = len(result.groups["kind"])
    assert n == len(full.groups["kind"])
    for arr in (result.r, result.u, result.p, result.gross):
        assert len(arr) == n
    assert result.v.shape == (n, 2)
    assert np.isfinite(result.sigma0) and result.redundancy > 0
    assert len(result.points["point"]) == len(full.points["point"])
    assert np.isfinite(result.points["xyz"]).all()
    assert np.isfinite(result.images["orientation"]).all()
    assert len(result.gross_errors) == int(result.gross.sum()) > 0
    result.write(tmp_path / "out")
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["status"] == "not_converged"


def test_least_squares_iteration_limit_gives_not_converged(standard_block):
    result = krarup.adjust(
        standard_block, method="least_squares", settings={"ls_max_iterations": 1}
    )
    assert result.status == "not_converged"
    assert len(result.trace) == 1
    assert np.isfinite(result.sigma0)


def test_unknown_option_is_refused(standard_block):
    project = krarup.read_project(standard_block)
    with pytest.raises(krarup.OptionsError, match="no_such_option"):
        krarup.adjust(project, settings={"no_such_option": 1})
    with pytest.raises(krarup.OptionsError, match="no_such_method"):
        krarup.adjust(project, method="no_such_method")
    with pytest.raises(krarup.OptionsError, match="soft_a"):
        krarup.adjust(project, settings={"soft_a": "x"})
    with pytest.raises(krarup.OptionsError, match="flag_below"):
        krarup.adjust(project, settings={"flag_below": 2})
    assert issubclass(krarup.OptionsError, krarup.KrarupError)


def test_every_option_name_is_accepted_with_its_default(standard_block):
    defaults = krarup.default_options()
    assert sorted(defaults) == sorted(krarup.OPTION_NAMES)
    result = krarup.adjust(standard_block, settings=defaults)
    assert result.options == defaults
    assert flagged(result) == flagged(krarup.adjust(standard_block))


def test_settings_override_project_toml(standard_block, tmp_path):
    folder = tmp_path / "b"
    folder.mkdir()
    for f in standard_block.iterdir():
        (folder / f.name).write_bytes(f.read_bytes())
    with open(folder / "project.toml", "a") as f:
        f.write('\n[adjustment]\nmethod = "least_squares"\nls_max_iterations = 7\n')
    project = krarup.read_project(folder)
    assert project.options["method"] == "least_squares"
    assert krarup.adjust(project).method == "least_squares"
    result = krarup.adjust(project, method="danish")
    assert result.method == "danish" and result.options["ls_max_iterations"] == 7


# ---------------------------------------------------------------------------
# the Lp method


@pytest.mark.parametrize("seed", STANDARD_SEEDS)
def test_lp_flags_the_planted_errors(standard_blocks, seed):
    """Seen: all planted errors flagged on seeds 1-3, but with 2-3 extra flags per block, and
    within the 10 iterations of soft_max_iterations only seed 2 converges."""
    folder = standard_blocks[seed]
    truth = truth_of(folder)
    result = krarup.adjust(folder, method="lp")
    assert result.method == "lp"
    assert result.status in ("converged", "not_converged")
    missed = planted_many_rays(truth) - flagged(result)
    assert not missed, sorted(missed)
    phases = [t["phase"] for t in result.trace]
    n_ls = phases.count("least_squares")
    assert 1 <= n_ls <= 3 and phases == ["least_squares"] * n_ls + ["lp"] * (len(phases) - n_ls)
    assert 0.75 * truth["sigma_image"] < result.sigma0 < 1.5 * truth["sigma_image"]


def test_lp_does_not_break_down_on_a_sound_block(tmp_path):
    folder = tmp_path / "b"
    simulate(folder, seed=4)
    assert krarup.adjust(folder, method="least_squares").status == "converged"
    result = krarup.adjust(folder, method="lp")
    assert result.status in ("converged", "not_converged"), result.message


# ---------------------------------------------------------------------------
# the trace


def _tolerance(result):
    return result.options["convergence_ratio"] * result.length_scale


def check_trace(result):
    """docs/method.md, "Phases": phases in order, iterations from 1 within each phase, the limits,
    and the rule of the third drastic iteration. Returns the number of drastic iterations."""
    opts = result.options
    tr = result.trace
    phases = [t["phase"] for t in tr]
    n_ls, n_dr = phases.count("least_squares"), phases.count("drastic")
    n_soft = phases.count("soft")
    assert phases == ["least_squares"] * n_ls + ["drastic"] * n_dr + ["soft"] * n_soft
    for name in ("least_squares", "drastic", "soft"):
        assert [t["iteration"] for t in tr if t["phase"] == name] == list(
            range(1, phases.count(name) + 1)
        )
    assert 1 <= n_ls <= opts["ls_iterations"]
    tol = _tolerance(result)
    if n_ls < opts["ls_iterations"]:  # stopped early: converged
        assert tr[n_ls - 1]["max_correction"] < tol
    assert all(t["max_correction"] >= tol for t in tr[: n_ls - 1])
    assert n_dr in (2, 3)
    entering = tr[n_ls - 1]["sigma0"]
    after_second = tr[n_ls + 1]["sigma0"]
    assert (n_dr == 3) == (after_second < 0.8 * entering), (after_second / entering, n_dr)
    assert 1 <= n_soft <= opts["soft_max_iterations"]
    soft = tr[n_ls + n_dr :]
    assert all(t["max_correction"] >= tol for t in soft[:-1])
    assert (result.status == "converged") == (soft[-1]["max_correction"] < tol)
    for t in tr:
        assert set(t) == {
            "phase",
            "iteration",
            "sigma0",
            "reduced",
            "rejected",
            "max_correction",
            "damped",
        }
        assert t["rejected"] <= t["reduced"] <= len(result.p)
        assert t["sigma0"] > 0 and t["max_correction"] >= 0
    assert all(t["reduced"] == 0 for t in tr[:n_ls])
    return n_dr


def test_trace_phases_and_the_third_drastic_iteration(standard_blocks, clean_block, tmp_path):
    simulate(
        tmp_path / "one",
        seed=22,
        strips=2,
        images_per_strip=6,
        image_errors=1,
        two_ray_errors=0,
        control_errors=0,
        error_min=8,
        error_max=8,
    )
    runs = [(f, {}) for f in standard_blocks.values()]
    runs += [
        (clean_block, {}),
        (clean_block, {"ls_iterations": 1}),
        (tmp_path / "one", {}),
        (standard_blocks[2], {"ls_iterations": 2}),
        (standard_blocks[3], {"continuous_tail": True}),
    ]
    seen = set()
    for folder, settings in runs:
        result = krarup.adjust(folder, settings=settings)
        seen.add(check_trace(result))
    assert seen == {2, 3}  # both branches of the rule were exercised


def test_least_squares_stopping_early_within_danish(tmp_path):
    """Block seed 22: least squares converges after 2 of its 3 iterations."""
    simulate(
        tmp_path / "b",
        seed=22,
        strips=2,
        images_per_strip=6,
        image_errors=1,
        two_ray_errors=0,
        control_errors=0,
        error_min=8,
        error_max=8,
    )
    result = krarup.adjust(tmp_path / "b")
    assert [t["phase"] for t in result.trace].count("least_squares") == 2
    check_trace(result)


def test_progress_callback_sees_the_trace(standard_block):
    seen = []
    result = krarup.adjust(standard_block, progress=seen.append)
    assert seen == result.trace


def test_progress_callback_error_is_raised(standard_block):
    def boom(_):
        raise RuntimeError("stop here")

    with pytest.raises(RuntimeError, match="stop here"):
        krarup.adjust(standard_block, progress=boom)


def test_least_squares_trace(standard_block):
    result = krarup.adjust(standard_block, method="least_squares")
    tr = result.trace
    assert [t["iteration"] for t in tr] == list(range(1, len(tr) + 1))
    assert len(tr) <= result.options["ls_max_iterations"]
    assert tr[-1]["max_correction"] < _tolerance(result)
    assert all(t["max_correction"] >= _tolerance(result) for t in tr[:-1])
    assert all(t["reduced"] == 0 and t["rejected"] == 0 for t in tr)


# ---------------------------------------------------------------------------
# docs/method.md, "sigma0 and the redundancy", recomputed from the outputs


def sigma_ref(folder):
    """sigma_image of project.toml (the simulator writes it as one line)."""
    (line,) = [
        x for x in (folder / "project.toml").read_text().splitlines() if x.startswith("sigma_image")
    ]
    value = float(line.split("=")[1])
    assert value == truth_of(folder)["sigma_image"]
    return value


def _a_priori(folder, result):
    """ap of every group from project.toml, observations.csv and control.csv."""
    sref = sigma_ref(folder)
    obs = rows(folder / "observations.csv")
    ctl = {r["point"]: r for r in rows(folder / "control.csv")}
    g = result.groups
    n_img = sum(k == "image" for k in g["kind"])
    assert n_img == len(obs)
    ap = []
    for i, (kind, image, point) in enumerate(zip(g["kind"], g["image"], g["point"])):
        if kind == "image":
            assert (obs[i]["image"], obs[i]["point"]) == (image, point)
            s = obs[i].get("sigma") or sref
        else:
            assert image == ""
            s = ctl[point]["sigma_xy" if kind == "control_xy" else "sigma_z"]
        ap.append((sref / float(s)) ** 2)
    return np.array(ap)


def _free_images(folder):
    return sum(r.get("fixed", "") != "1" for r in rows(folder / "images.csv"))


def recompute(folder, result):
    opts = result.options
    kinds = np.array(result.groups["kind"])
    ap = _a_priori(folder, result)
    v = result.v
    one = kinds == "control_z"
    assert np.isnan(v[one, 1]).all() and np.isfinite(v[~one]).all()
    comps = np.where(one, 1, 2)
    ss = np.nansum(v**2, axis=1)
    r = np.where(one, np.abs(v[:, 0]), np.sqrt(ss / 2))
    assert np.allclose(result.r, r, rtol=1e-12, atol=0)
    method = result.method
    sigma_last = result.trace[-1]["sigma0"]
    if method == "lp":
        u = np.sqrt(ap) * r / sigma_ref(folder)
    else:
        u = np.sqrt(ap) * r / sigma_last
    assert np.allclose(result.u, u, rtol=1e-12, atol=0)
    if method == "least_squares":
        p = np.ones_like(u)
    elif opts["continuous_tail"]:
        p = np.where(u < 1, 1.0, np.exp(-0.05 * (0.6 * u) ** 6))
    else:
        p = soft_weight(u)
    assert np.allclose(result.p, p, rtol=1e-12, atol=1e-300)
    gross = p < opts["flag_below"] if method != "least_squares" else np.zeros(len(p), bool)
    assert np.array_equal(result.gross, gross)
    # sigma0 and redundancy of the final weights
    if method == "lp":
        keep, w = ~gross, np.ones_like(p)
    else:
        keep = result.p >= opts["sigma0_min_weight"]
        w = result.p if opts["sigma0_weighted"] else np.ones_like(p)
    u_free = 6 * _free_images(folder) + 3 * len(result.points["point"])
    redundancy = int(comps[keep].sum()) - u_free
    assert result.redundancy == redundancy
    sigma0 = math.sqrt(float(np.sum(ap[keep] * w[keep] * ss[keep])) / redundancy)
    assert result.sigma0 == pytest.approx(sigma0, rel=1e-9)
    if method == "least_squares":
        assert result.sigma0 == pytest.approx(sigma_last, rel=1e-9)
    # resolved (docs/method.md, "Convergence and resolved points") with the final weights
    ok = result.p >= opts["sigma0_min_weight"]
    names = list(result.points["point"])
    img = dict.fromkeys(names, 0)
    xy, z = set(), set()
    for kind, point, good in zip(kinds, result.groups["point"], ok):
        if not good:
            continue
        if kind == "image":
            img[point] += 1
        elif kind == "control_xy":
            xy.add(point)
        else:
            z.add(point)
    resolved = [
        img[n] >= 2 or (img[n] == 1 and (n in xy or n in z)) or (n in xy and n in z) for n in names
    ]
    assert list(result.points["resolved"]) == resolved
    assert result.unresolved == [n for n, res in zip(names, resolved) if not res]
    rays = {n: 0 for n in names}
    for kind, point in zip(kinds, result.groups["point"]):
        rays[point] += kind == "image"
    assert list(result.points["rays"]) == [rays[n] for n in names]


@pytest.mark.parametrize("seed", STANDARD_SEEDS)
@pytest.mark.parametrize("method", ["danish", "least_squares", "lp"])
def test_recompute_from_outputs(standard_blocks, seed, method):
    folder = standard_blocks[seed]
    result = krarup.adjust(folder, method=method)
    assert result.status in ("converged", "not_converged")
    recompute(folder, result)


@pytest.mark.parametrize(
    "settings",
    [
        {"sigma0_weighted": False},
        {"flag_below": 0.05},
        {"continuous_tail": True},
        {"sigma0_min_weight": 0.2},
    ],
)
def test_recompute_with_options(standard_block, settings):
    result = krarup.adjust(standard_block, settings=settings)
    assert result.status == "converged"
    recompute(standard_block, result)


def test_recompute_with_fixed_image_and_own_sigmas(standard_block, tmp_path):
    """A fixed image (at its true orientation) is no unknown; a sigma column gives ap != 1."""
    folder = tmp_path / "b"
    folder.mkdir()
    for f in standard_block.iterdir():
        (folder / f.name).write_bytes(f.read_bytes())
    ti = truth_images(folder)
    lines = ["image,camera,X0,Y0,Z0,omega,phi,kappa,fixed"]
    for r in rows(folder / "images.csv"):
        if r["image"] == "203":
            values = [repr(float(x)) for x in ti["203"]]
            lines.append(",".join([r["image"], r["camera"], *values, "1"]))
        else:
            lines.append(
                ",".join(
                    [r[k] for k in ("image", "camera", "X0", "Y0", "Z0", "omega", "phi", "kappa")]
                    + ["0"]
                )
            )
    (folder / "images.csv").write_text("\n".join(lines) + "\n")
    obs = rows(folder / "observations.csv")
    lines = ["image,point,x,y,sigma"]
    for i, o in enumerate(obs):
        sigma = "0.004" if i % 5 == 0 else ("0.006" if i % 5 == 1 else "")
        lines.append(",".join([o["image"], o["point"], o["x"], o["y"], sigma]))
    (folder / "observations.csv").write_text("\n".join(lines) + "\n")
    result = krarup.adjust(folder)
    assert result.status == "converged"
    assert _free_images(folder) == 23
    recompute(folder, result)
    fixed = dict(zip(result.images["image"], result.images["orientation"]))["203"]
    assert np.allclose(fixed, ti["203"], rtol=0, atol=1e-12)  # held fixed
    assert planted_many_rays(truth_of(folder)) <= flagged(result)
