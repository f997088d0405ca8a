"""The `krarup` command: adjust, demo, simulate, --version."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import planted_many_rays, rows, truth_of

import krarup

ITERATION = re.compile(r"^(least_squares|drastic|soft|lp)\s+(\d+)\s+\S+\s+(\d+)\s+(\d+)\s+\S+")
DEMO = Path(krarup.__file__).parent / "examples" / "demo"


def run(*args, script=False):
    exe = Path(sys.executable).parent / "krarup"
    cmd = [str(exe)] if script else [sys.executable, "-m", "krarup"]
    return subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True, timeout=120)


def iteration_lines(stdout):
    return [m for m in map(ITERATION.match, stdout.splitlines()) if m]


def test_adjust(standard_block, tmp_path):
    out = tmp_path / "out"
    done = run(
        "adjust",
        standard_block,
        "--out",
        out,
        "--method",
        "danish",
        "--set",
        "soft_max_iterations=10",
        "--threads",
        "2",
        script=True,
    )
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "converged" and summary["method"] == "danish"
    assert summary["options"]["soft_max_iterations"] == 10
    lines = iteration_lines(done.stdout)
    assert [(m[1], int(m[2]), int(m[3]), int(m[4])) for m in lines] == [
        (t["phase"], t["iteration"], t["reduced"], t["rejected"]) for t in summary["iterations"]
    ]
    assert re.search(r"^status: converged\s+method: danish\s+sigma0: ", done.stdout, re.M)
    assert "not converged" not in done.stdout
    m = re.search(r"^gross errors: (\d+)\s+unresolved points: (\d+)", done.stdout, re.M)
    assert m and int(m[1]) == summary["gross_errors"] and int(m[2]) == summary["unresolved"]
    for g in rows(out / "gross_errors.csv"):
        where = f"image {g['image']} point {g['point']}" if g["image"] else f"point {g['point']}"
        assert re.search(rf"^\s+{g['kind']}\s+{where}\s+u =", done.stdout, re.M), where
    for name in summary["unresolved_points"]:
        assert name in done.stdout.split("unresolved:")[-1]
    m = re.search(
        r"^image residual RMS: (\S+) mm; over the kept observations: (\S+) mm$", done.stdout, re.M
    )
    assert m, done.stdout
    assert float(m[1]) == pytest.approx(summary["image_rms"], rel=1e-3)
    assert float(m[2]) == pytest.approx(summary["image_rms_kept"], rel=1e-3)
    found = {(g["kind"], g["image"], g["point"]) for g in rows(out / "gross_errors.csv")}
    assert planted_many_rays(truth_of(standard_block)) <= found


def test_adjust_quiet(standard_block, tmp_path):
    done = run("adjust", standard_block, "--out", tmp_path / "out", "--quiet")
    assert done.returncode == 0, done.stderr
    assert iteration_lines(done.stdout) == []
    assert "phase" not in done.stdout.splitlines()[0]
    assert done.stdout.startswith("status: converged")
    assert "gross errors:" in done.stdout
    assert (tmp_path / "out" / "summary.json").exists()


def test_adjust_method_and_set(standard_block, tmp_path):
    done = run(
        "adjust",
        standard_block,
        "--out",
        tmp_path / "out",
        "--method",
        "least_squares",
        "--set",
        "ls_max_iterations=2",
    )
    assert done.returncode == 0, done.stderr
    lines = iteration_lines(done.stdout)
    assert [m[1] for m in lines] == ["least_squares", "least_squares"]
    assert "status: not_converged" in done.stdout and "method: least_squares" in done.stdout
    assert "gross errors: 0" in done.stdout
    assert "not converged after least_squares iteration 2" in done.stdout
    assert "--set ls_max_iterations=N lets it go on" in done.stdout


def test_not_converged_says_where_it_stopped_and_which_option_goes_on(tmp_path):
    out = tmp_path / "out"
    done = run("adjust", DEMO, "--out", out, "--quiet", "--set", "soft_max_iterations=1")
    assert done.returncode == 0, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "not_converged"
    last = summary["iterations"][-1]
    assert (last["phase"], last["iteration"]) == ("soft", 1)
    bound = summary["options"]["convergence_ratio"] * summary["length_scale"]
    assert last["max_correction"] > bound
    m = re.search(
        r"^not converged after soft iteration 1: the largest point correction (\S+) is above "
        r"(\S+) \(convergence_ratio 1e-05 x length 1500\); every result is written; "
        r"--set soft_max_iterations=N lets it go on$",
        done.stdout,
        re.M,
    )
    assert m, done.stdout
    assert float(m[1]) == pytest.approx(last["max_correction"], rel=1e-2)
    assert float(m[2]) == pytest.approx(bound, rel=1e-2)


def test_adjust_into_the_project_folder_is_refused(standard_block, tmp_path):
    folder = tmp_path / "project"
    shutil.copytree(standard_block, folder)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    done = run("adjust", folder, "--out", folder, "--quiet")
    assert done.returncode != 0  # seen: 1 (an OutputError), not 2
    assert done.stderr.startswith("krarup: error:")
    assert "input file" in done.stderr and str(folder) in done.stderr
    assert "Traceback" not in done.stderr
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before


def test_demo(tmp_path):
    out = tmp_path / "demo"
    done = run("demo", "--out", out, script=True)
    assert done.returncode == 0, done.stderr
    truth = json.loads((DEMO / "truth.json").read_text())
    n = len(truth["errors"])
    m = re.search(
        r"planted gross errors: (\d+); found by danish: (\d+); "
        r"flagged beyond the planted ones: (\d+)",
        done.stdout,
    )
    assert m, done.stdout
    assert int(m[1]) == n == 10
    assert int(m[2]) == n
    assert "not flagged" not in done.stdout
    assert iteration_lines(done.stdout)
    assert json.loads((out / "summary.json").read_text())["status"] == "converged"


def test_version():
    done = run("--version")
    assert done.returncode == 0
    assert done.stdout.strip() == krarup.__version__
    assert re.fullmatch(r"\d+\.\d+\.\d+\S*", krarup.__version__)


def test_simulate_then_adjust(tmp_path):
    folder = tmp_path / "sim"
    done = run(
        "simulate",
        folder,
        "--seed",
        "5",
        "--strips",
        "2",
        "--images-per-strip",
        "5",
        "--image-errors",
        "3",
        "--two-ray-errors",
        "0",
        "--control-errors",
        "1",
    )
    assert done.returncode == 0, done.stderr
    truth = truth_of(folder)
    done = run("adjust", folder, "--out", tmp_path / "out", "--quiet")
    assert done.returncode == 0, done.stderr
    table = rows(tmp_path / "out" / "gross_errors.csv")
    found = {(g["kind"], g["image"], g["point"]) for g in table}
    assert planted_many_rays(truth) <= found


def test_degenerate_geometry_names_the_input(tmp_path):
    tiny = Path(__file__).parent / "data" / "dubrovnik-1-1-pre.txt"
    done = run("adjust", tiny, "--out", tmp_path / "out")
    assert done.returncode == 2
    assert f"krarup: error: {tiny}: point 0 is observed in one image only" in done.stderr
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "out").exists()
