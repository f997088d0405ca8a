"""The convergence rule sees every unknown: a block whose object points are all near-fixed
control (no point correction to look at) runs until its orientations stop moving, and ends at
the minimum that a run restarted from its own result confirms (docs/method.md, "Convergence
and resolved points")."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from helpers import EO, rows, truth_points

import krarup
from krarup.simulate import simulate

#: 0.01 rad in gon, the simulator's angle unit
RAD_IN_GON = 200.0 / math.pi


def _all_control_block(folder: Path) -> Path:
    """A small noisy block without gross errors, every observed point control with sigma
    1e-6 m (at its true position), the starting orientations about 1 m and 0.01 rad off."""
    simulate(
        folder,
        seed=5,
        strips=2,
        images_per_strip=4,
        check_points=0,
        image_errors=0,
        two_ray_errors=0,
        control_errors=0,
        approx_position_error=1.0,
        approx_angle_error=0.01 * RAD_IN_GON,
    )
    lines = ["point,X,Y,Z,sigma_xy,sigma_z"]
    for name, xyz in truth_points(folder).items():
        x, y, z = (float(v) for v in xyz)
        lines.append(f"{name},{x!r},{y!r},{z!r},1e-6,1e-6")
    (folder / "control.csv").write_text("\n".join(lines) + "\n")
    return folder


def _restart(folder: Path, result, to: Path) -> Path:
    """A copy of the project whose images.csv holds the adjusted orientations of `result`."""
    to.mkdir()
    for f in folder.iterdir():
        if f.is_file():
            (to / f.name).write_bytes(f.read_bytes())
    images = result.images
    assert list(images["columns"]) == list(EO)
    adjusted = dict(zip(images["image"], images["orientation"]))
    old = rows(folder / "images.csv")
    lines = [",".join(old[0].keys())]
    for r in old:
        values = adjusted[r["image"]]
        lines.append(",".join([r["image"], r["camera"], *(repr(float(v)) for v in values)]))
    (to / "images.csv").write_text("\n".join(lines) + "\n")
    return to


@pytest.fixture(scope="module")
def all_control(tmp_path_factory) -> Path:
    return _all_control_block(tmp_path_factory.mktemp("all_control") / "block")


@pytest.mark.parametrize("method", ["least_squares", "danish"])
def test_block_without_free_points_converges_to_the_minimum(all_control, tmp_path, method):
    first = krarup.adjust(all_control, method=method)
    assert first.status == "converged", first.message
    # The points are held: their corrections vanish from the first step on, so the old rule
    # (points only) stopped after one least-squares iteration with the orientations moving.
    trace = first.trace
    ls = [t for t in trace if t["phase"] == "least_squares"]
    assert ls[0]["max_correction"] < 1e-5 * 1500.0
    assert len(ls) > 1
    if method == "least_squares":
        assert len(ls) >= 3
    second = krarup.adjust(_restart(all_control, first, tmp_path / "restart"), method=method)
    assert second.status == "converged", second.message
    assert second.sigma0 == pytest.approx(first.sigma0, rel=1e-9)
    # metres and gon: the old rule stopped about 1 m and 1 gon away from the minimum
    np.testing.assert_allclose(
        second.images["orientation"], first.images["orientation"], rtol=1e-9, atol=1e-7
    )
    assert int(np.sum(second.gross)) == int(np.sum(first.gross))
