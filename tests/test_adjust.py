"""End to end: simulated blocks through krarup.adjust, compared with the simulator's truth."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import (
    STANDARD_SEEDS,
    false_flags,
    flagged,
    images_by_name,
    planted,
    planted_many_rays,
    planted_two_ray_points,
    points_by_name,
    rows,
    truth_images,
    truth_of,
    truth_points,
)

import krarup
from krarup.simulate import simulate

# ---------------------------------------------------------------------------
# 1. a noise-free block comes back exactly


@pytest.mark.parametrize(
    "method",
    [
        "least_squares",
        "danish",
        "danish_redundancy",
        "snooping",
        "huber",
        "tukey",
        "cauchy",
        "igg3",
        "l1",
        "lp",
    ],
)
def test_noise_free_block_comes_back_exactly(exact_block, method):
    truth = truth_of(exact_block)
    result = krarup.adjust(exact_block, method=method)
    assert result.status == "converged"
    assert result.method == method
    assert result.sigma0 < 1e-6 * truth["sigma_image"]
    assert result.gross_errors == [] and not result.gross.any()
    assert result.unresolved == []
    tp, ti = truth_points(exact_block), truth_images(exact_block)
    pts = points_by_name(result)
    assert set(pts) == set(tp)
    assert max(np.abs(pts[n] - tp[n]).max() for n in tp) < 1e-6  # m
    ims = images_by_name(result)
    assert set(ims) == set(ti)
    d = np.array([ims[n] - ti[n] for n in ti])
    assert np.abs(d[:, :3]).max() < 1e-6  # m
    assert np.abs(d[:, 3:]).max() < 1e-7  # gon
    # the approximations were not the truth: the adjustment moved them
    approx = {
        r["image"]: np.array([float(r[k]) for k in ("X0", "Y0", "Z0")])
        for r in rows(exact_block / "images.csv")
    }
    assert max(np.abs(approx[n] - ti[n][:3]).max() for n in ti) > 0.5
    assert result.trace[0]["max_correction"] > 0.5


def test_noise_free_block_as_printed_by_the_simulator(tmp_path):
    """The simulator's own files round control to 0.1 mm: least squares still lands on the
    truth to well under a millimetre."""
    folder = tmp_path / "b"
    simulate(
        folder,
        seed=7,
        strips=2,
        images_per_strip=6,
        noise=False,
        image_errors=0,
        two_ray_errors=0,
        control_errors=0,
    )
    result = krarup.adjust(folder, method="least_squares")
    assert result.status == "converged"
    tp = truth_points(folder)
    pts = points_by_name(result)
    assert max(np.abs(pts[n] - tp[n]).max() for n in tp) < 5e-4
    assert result.sigma0 < 1e-3 * truth_of(folder)["sigma_image"]


# ---------------------------------------------------------------------------
# 2. least squares against the Danish method on blocks with planted errors


@pytest.mark.parametrize("seed", STANDARD_SEEDS)
def test_least_squares_is_inflated_and_flags_nothing(standard_blocks, seed):
    folder = standard_blocks[seed]
    truth = truth_of(folder)
    result = krarup.adjust(folder, method="least_squares")
    assert result.status == "converged"
    assert result.method == "least_squares"
    assert result.sigma0 > 2.0 * truth["sigma_image"]
    assert result.gross_errors == []
    assert not result.gross.any()
    assert np.all(result.p == 1.0)
    assert {t["phase"] for t in result.trace} == {"least_squares"}


def check_danish(result, truth, max_false=1):
    """The checks of a Danish run on a block with planted errors."""
    assert result.status == "converged"
    assert result.method == "danish"
    sigma = truth["sigma_image"]
    assert 0.75 * sigma <= result.sigma0 <= 1.25 * sigma
    found = flagged(result)
    missed = planted_many_rays(truth) - found
    assert not missed, f"planted errors not flagged: {sorted(missed)}"
    unresolved = set(result.unresolved)
    for point in planted_two_ray_points(truth):
        assert point in unresolved or any(k[2] == point for k in found & planted(truth)), point
    # an unresolved point is one whose rays were flagged: here only points with planted errors
    assert unresolved <= {str(e["point"]) for e in truth["errors"]}
    # seen on seeds 1, 2, 3: one false flag (u = 3.5), one (u = 4.2), none
    extra = false_flags(result, truth)
    assert len(extra) <= max_false, sorted(extra)


@pytest.mark.parametrize("seed", STANDARD_SEEDS)
def test_danish_finds_the_planted_errors(standard_blocks, seed):
    folder = standard_blocks[seed]
    truth = truth_of(folder)
    assert len(truth["errors"]) == 12
    check_danish(krarup.adjust(folder, method="danish"), truth)


def test_danish_is_the_default_method(standard_block):
    result = krarup.adjust(standard_block)
    assert result.method == "danish"
    assert flagged(result) == flagged(krarup.adjust(standard_block, method="danish"))


def test_danish_on_a_clean_block_flags_nothing(clean_block):
    truth = truth_of(clean_block)
    result = krarup.adjust(clean_block, method="danish")
    assert result.status == "converged"
    assert result.gross_errors == [] and result.unresolved == []
    assert 0.75 * truth["sigma_image"] <= result.sigma0 <= 1.25 * truth["sigma_image"]


def test_simulated_two_ray_error_is_detectable(tmp_path):
    folder = tmp_path / "b"
    truth = simulate(folder, seed=12)
    (err,) = [e for e in truth["errors"] if e["rays"] == 2]
    images = [r["image"] for r in rows(folder / "observations.csv") if r["point"] == err["point"]]
    strips = {im[0] for im in images}
    # an error across the base: x for a point seen across strips, y within a strip
    across = err["error"][0] if len(strips) > 1 else err["error"][1]
    assert abs(across) > 0
    result = krarup.adjust(folder)
    assert err["point"] in result.unresolved or err["point"] in {k[2] for k in flagged(result)}


# ---------------------------------------------------------------------------
# 3. pixel units


def test_pixel_block(pixel_block, standard_blocks):
    truth = truth_of(pixel_block)
    assert truth["image_unit"] == "px"
    project = krarup.read_project(pixel_block)
    assert project.image_unit == "px"
    ls = krarup.adjust(project, method="least_squares")
    assert ls.status == "converged" and ls.gross_errors == []
    assert ls.sigma0 > 2.0 * truth["sigma_image"]
    result = krarup.adjust(project, method="danish")
    check_danish(result, truth)
    # the same block in millimetres gives the same answer
    mm = krarup.adjust(standard_blocks[1], method="danish")
    assert flagged(mm) == flagged(result)
    assert np.isclose(result.sigma0 * 0.012, mm.sigma0, rtol=1e-3)
    a, b = points_by_name(result), points_by_name(mm)
    assert max(np.abs(a[n] - b[n]).max() for n in a) < 1e-3
    assert sorted(result.unresolved) == sorted(mm.unresolved)


# ---------------------------------------------------------------------------
# 4. determinism


def _same(a, b):
    assert a.status == b.status
    assert a.sigma0 == b.sigma0
    assert a.redundancy == b.redundancy
    assert np.array_equal(a.p, b.p)
    assert np.array_equal(a.u, b.u)
    assert np.array_equal(a.v, b.v, equal_nan=True)
    assert np.array_equal(a.points["xyz"], b.points["xyz"])
    assert np.array_equal(a.images["orientation"], b.images["orientation"])
    assert a.trace == b.trace


@pytest.mark.parametrize("method", ["danish", "least_squares", "lp"])
def test_runs_are_bit_identical(standard_block, method):
    project = krarup.read_project(standard_block)
    first = krarup.adjust(project, method=method)
    _same(first, krarup.adjust(project, method=method))
    _same(
        krarup.adjust(project, method=method, threads=1),
        krarup.adjust(project, method=method, threads=2),
    )
    _same(first, krarup.adjust(project, method=method, threads=1))


def test_a_project_read_twice_gives_the_same_result(standard_block):
    _same(krarup.adjust(standard_block), krarup.adjust(krarup.read_project(standard_block)))


# ---------------------------------------------------------------------------
# angle units: the same block with angles in degrees


def test_angles_in_degrees(standard_block, tmp_path):
    folder = tmp_path / "deg"
    folder.mkdir()
    for f in standard_block.iterdir():
        (folder / f.name).write_bytes(f.read_bytes())
    toml = (folder / "project.toml").read_text()
    (folder / "project.toml").write_text(toml.replace('angle_unit = "gon"', 'angle_unit = "deg"'))
    images = rows(folder / "images.csv")
    lines = ["image,camera,X0,Y0,Z0,omega,phi,kappa"]
    for r in images:
        ang = [float(r[k]) * 0.9 for k in ("omega", "phi", "kappa")]
        lines.append(
            ",".join([r["image"], r["camera"], r["X0"], r["Y0"], r["Z0"]] + [repr(a) for a in ang])
        )
    (folder / "images.csv").write_text("\n".join(lines) + "\n")
    gon = krarup.adjust(standard_block)
    deg = krarup.adjust(folder)
    assert krarup.read_project(folder).angle_unit == "deg"
    assert flagged(deg) == flagged(gon)
    a, b = images_by_name(deg), images_by_name(gon)
    for n in a:
        assert np.allclose(a[n][:3], b[n][:3], atol=1e-5)
        assert np.allclose(a[n][3:], b[n][3:] * 0.9, atol=1e-7)


def test_dense_and_sparse_solvers_agree(standard_block):
    project = krarup.read_project(standard_block)
    dense = krarup.adjust(project, settings={"linear_solver": "dense"})
    sparse = krarup.adjust(project, settings={"linear_solver": "sparse"})
    assert dense.timings["sparse"] is False and sparse.timings["sparse"] is True
    assert flagged(dense) == flagged(sparse)
    assert sparse.sigma0 == pytest.approx(dense.sigma0, rel=1e-9)
    assert np.abs(dense.points["xyz"] - sparse.points["xyz"]).max() < 1e-6
    _same(
        krarup.adjust(project, settings={"linear_solver": "sparse"}, threads=1),
        krarup.adjust(project, settings={"linear_solver": "sparse"}, threads=2),
    )
