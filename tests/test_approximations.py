"""Images without an approximate orientation (all six cells empty in images.csv) get one by
resection from the points of known coordinates they observe."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest
from helpers import rows, small_block, truth_images

import krarup

GON = np.pi / 200


def _blank(folder, names):
    table = rows(folder / "images.csv")
    with open(folder / "images.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        for r in table:
            if r["image"] in names:
                r.update({k: "" for k in ("X0", "Y0", "Z0", "omega", "phi", "kappa")})
            w.writerow(r)


@pytest.fixture(scope="module")
def with_points(tmp_path_factory):
    folder = tmp_path_factory.mktemp("approx") / "block"
    small_block(folder, seed=12, write_points=True)
    return folder


def test_a_blank_orientation_is_found_by_resection(with_points, tmp_path):
    folder = shutil.copytree(with_points, tmp_path / "blank")
    names = [r["image"] for r in rows(folder / "images.csv")][:3]
    _blank(folder, names)
    project = krarup.read_project(folder)
    truth = truth_images(folder)
    res = krarup.adjust(project)
    assert res.status == "converged"
    reference = krarup.adjust(krarup.read_project(with_points))
    adjusted = dict(zip(res.images["image"], res.images["orientation"]))
    expected = dict(zip(reference.images["image"], reference.images["orientation"]))
    for n in names:
        # The bundle from resection starts converges to the same adjustment.
        np.testing.assert_allclose(adjusted[n], expected[n], atol=1e-6)
        assert np.linalg.norm(adjusted[n][:3] - truth[n][:3]) < 2.0
    assert [g["point"] for g in res.gross_errors] == [g["point"] for g in reference.gross_errors]


def test_too_few_known_points_name_the_image_line(tmp_path):
    folder = tmp_path / "few"
    small_block(folder, seed=12)  # no points.csv: only control has coordinates
    table = rows(folder / "images.csv")
    control = {r["point"] for r in rows(folder / "control.csv")}
    seen = {}
    for o in rows(folder / "observations.csv"):
        seen.setdefault(o["image"], set()).add(o["point"])
    poor = [r["image"] for r in table if len(seen.get(r["image"], set()) & control) < 4]
    assert poor, "the block has an image that sees fewer than 4 control points"
    _blank(folder, [poor[0]])
    line = 2 + [r["image"] for r in table].index(poor[0])
    with pytest.raises(krarup.InputError) as e:
        krarup.read_project(folder)
    msg = str(e.value)
    assert "images.csv" in msg and f"line {line}" in msg and poor[0] in msg, msg
    assert "resection" in msg


def test_a_partly_empty_orientation_is_refused(with_points, tmp_path):
    folder = shutil.copytree(with_points, tmp_path / "partial")
    table = rows(folder / "images.csv")
    table[0]["phi"] = ""
    with open(folder / "images.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    with pytest.raises(krarup.InputError) as e:
        krarup.read_project(folder)
    assert "phi" in str(e.value) and "empty" in str(e.value)
