"""The results folder (docs/results.md): summary.json and the CSV tables, and safe writing."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from helpers import planted_many_rays, rows, truth_of, truth_points

import krarup

FILES = {
    "summary.json",
    "observations.csv",
    "gross_errors.csv",
    "images.csv",
    "points.csv",
    "check_points.csv",
}
OBS_COLUMNS = ["kind", "image", "point", "v1", "v2", "r", "u", "p", "gross"]


def header(path):
    return path.read_text().splitlines()[0].split(",")


@pytest.fixture(scope="module")
def written(standard_block, tmp_path_factory):
    out = tmp_path_factory.mktemp("results") / "out"
    result = krarup.adjust(standard_block, method="danish")
    paths = result.write(out)
    return result, out, paths


def test_files_and_no_temporary_files(written):
    result, out, paths = written
    assert {os.path.basename(p) for p in paths} == FILES
    assert {p.name for p in out.iterdir()} == FILES


def test_summary(written):
    result, out, _ = written
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == result.status == "converged"
    assert s["method"] == "danish"
    assert s["sigma0"] == result.sigma0
    assert s["redundancy"] == result.redundancy
    assert s["gross_errors"] == len(result.gross_errors) == int(result.gross.sum()) > 0
    assert s["unresolved"] == len(result.unresolved) > 0
    keys = {"phase", "iteration", "sigma0", "reduced", "rejected", "max_correction"}
    assert len(s["iterations"]) == len(result.trace) > 0
    for entry, t in zip(s["iterations"], result.trace):
        assert keys <= set(entry)
        assert {k: entry[k] for k in keys} == {k: t[k] for k in keys}


def test_observations_csv(written, standard_block):
    result, out, _ = written
    assert header(out / "observations.csv") == OBS_COLUMNS
    table = rows(out / "observations.csv")
    g = result.groups
    assert len(table) == len(g["kind"]) == len(result.p)
    n_obs = len(rows(standard_block / "observations.csv"))
    assert sum(r["kind"] == "image" for r in table) == n_obs
    assert {r["kind"] for r in table} == {"image", "control_xy", "control_z"}
    for i, r in enumerate(table):
        assert (r["kind"], r["image"], r["point"]) == (g["kind"][i], g["image"][i], g["point"][i])
        assert float(r["v1"]) == result.v[i, 0]
        if r["kind"] == "control_z":
            assert r["v2"] == "" and r["image"] == ""
        else:
            assert float(r["v2"]) == result.v[i, 1]
        assert float(r["r"]) == result.r[i]
        assert float(r["u"]) == result.u[i]
        assert float(r["p"]) == result.p[i]
        assert r["gross"] == ("1" if result.gross[i] else "0")
        assert (r["gross"] == "1") == (float(r["p"]) < 0.1)


def test_gross_errors_csv(written, standard_block):
    result, out, _ = written
    assert header(out / "gross_errors.csv") == OBS_COLUMNS
    table = rows(out / "gross_errors.csv")
    every = [r for r in rows(out / "observations.csv") if r["gross"] == "1"]
    assert sorted(map(tuple, (r.values() for r in table))) == sorted(
        map(tuple, (r.values() for r in every))
    )
    u = [float(r["u"]) for r in table]
    assert u == sorted(u, reverse=True)
    assert [(r["kind"], r["image"], r["point"]) for r in table] == [
        (e["kind"], e["image"] or "", e["point"]) for e in result.gross_errors
    ]
    found = {(r["kind"], r["image"], r["point"]) for r in table}
    assert planted_many_rays(truth_of(standard_block)) <= found


def test_images_csv(written, standard_block):
    result, out, _ = written
    given = rows(standard_block / "images.csv")
    columns = header(standard_block / "images.csv")
    assert set(columns) <= set(header(out / "images.csv"))
    table = rows(out / "images.csv")
    assert [r["image"] for r in table] == [r["image"] for r in given]
    assert [r["camera"] for r in table] == [r["camera"] for r in given]
    got = np.array([[float(r[k]) for k in columns[2:]] for r in table])
    assert np.array_equal(got, result.images["orientation"])
    truth = {r["image"]: r for r in rows(standard_block / "truth_images.csv")}
    for r in table:  # adjusted, in gon, near the truth (seen: 0.31 m, 0.012 gon at most)
        t = truth[r["image"]]
        assert all(abs(float(r[k]) - float(t[k])) < 0.5 for k in ("X0", "Y0", "Z0"))
        assert all(abs(float(r[k]) - float(t[k])) < 0.02 for k in ("omega", "phi", "kappa"))


def test_points_csv(written, standard_block):
    result, out, _ = written
    assert header(out / "points.csv")[:6] == ["point", "X", "Y", "Z", "rays", "resolved"]
    table = rows(out / "points.csv")
    obs = rows(standard_block / "observations.csv")
    rays = {}
    for o in obs:
        rays[o["point"]] = rays.get(o["point"], 0) + 1
    assert {r["point"] for r in table} == set(rays)
    assert [r["point"] for r in table] == list(result.points["point"])
    got = np.array([[float(r[k]) for k in "XYZ"] for r in table])
    assert np.array_equal(got, result.points["xyz"])
    for r in table:
        assert int(r["rays"]) == rays[r["point"]]
        assert r["resolved"] == ("0" if r["point"] in result.unresolved else "1")
    assert sum(r["resolved"] == "0" for r in table) == len(result.unresolved) > 0
    truth = truth_points(standard_block)
    resolved = [r for r in table if r["resolved"] == "1"]
    d = np.array([[float(r[k]) for k in "XYZ"] - truth[r["point"]] for r in resolved])
    assert np.abs(d).max() < 0.5  # m, at 1500 m flying height


def test_check_points_csv(written, standard_block):
    result, out, _ = written
    assert header(out / "check_points.csv") == ["point", "dX", "dY", "dZ"]
    table = rows(out / "check_points.csv")
    given = {r["point"]: r for r in rows(standard_block / "control.csv") if r["check"] == "1"}
    assert len(given) == 4
    assert {r["point"] for r in table} == set(given)
    pts = dict(zip(result.points["point"], result.points["xyz"]))
    for r in table:
        d = np.array([float(r[k]) for k in ("dX", "dY", "dZ")])
        expect = pts[r["point"]] - np.array([float(given[r["point"]][k]) for k in "XYZ"])
        assert np.allclose(d, expect, rtol=0, atol=1e-9)
        assert np.abs(d).max() < 0.3  # check coordinates carry simulated noise (2 / 3 cm)


def test_check_points_of_a_noise_free_block(exact_block, tmp_path):
    result = krarup.adjust(exact_block)
    result.write(tmp_path / "out")
    table = rows(tmp_path / "out" / "check_points.csv")
    assert len(table) == 4
    for r in table:
        assert max(abs(float(r[k])) for k in ("dX", "dY", "dZ")) < 1e-6


def test_least_squares_results(standard_block, tmp_path):
    result = krarup.adjust(standard_block, method="least_squares")
    result.write(tmp_path / "out")
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["method"] == "least_squares" and s["gross_errors"] == 0 and s["unresolved"] == 0
    assert rows(tmp_path / "out" / "gross_errors.csv") == []
    assert header(tmp_path / "out" / "gross_errors.csv") == OBS_COLUMNS
    assert {r["p"] for r in rows(tmp_path / "out" / "observations.csv")} == {"1"}


def _snapshot(folder):
    return {p.name: p.read_bytes() if p.is_file() else None for p in folder.iterdir()}


@pytest.mark.parametrize("spelling", ["same", "dot", "symlink", "toml"])
def test_refuses_to_write_into_the_project_folder(standard_block, tmp_path, spelling):
    folder = tmp_path / "project"
    folder.mkdir()
    for f in standard_block.iterdir():
        (folder / f.name).write_bytes(f.read_bytes())
    result = krarup.adjust(folder)
    before = _snapshot(folder)
    out = {
        "same": folder,
        "dot": folder / ".",
        "symlink": tmp_path / "link",
        "toml": folder / "sub" / "..",
    }[spelling]
    if spelling == "symlink":
        out.symlink_to(folder, target_is_directory=True)
    if spelling == "toml":
        (folder / "sub").mkdir()
        before = _snapshot(folder)
    with pytest.raises(krarup.OutputError, match="input file"):
        result.write(out)
    assert _snapshot(folder) == before  # no input touched, nothing added, no temporary file


def test_writing_twice_replaces_the_results(standard_block, tmp_path):
    out = tmp_path / "out"
    krarup.adjust(standard_block, method="least_squares").write(out)
    krarup.adjust(standard_block, method="danish").write(out)
    assert {p.name for p in out.iterdir()} == FILES
    assert json.loads((out / "summary.json").read_text())["method"] == "danish"
