"""`krarup evaluate` and the simulator options it needs, on a tiny configuration."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from krarup import evaluate
from krarup.cli import main
from krarup.simulate import simulate

TINY = {"seeds": 2, "geometries": ["small"], "error_rate": 0.02}


def read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_evaluate_writes_its_tables(tmp_path):
    methods = ["danish", "snooping", "huber", "least_squares", "danish+flag_below=0.05"]
    rows = evaluate.evaluate(tmp_path, methods=methods, plot=False, **TINY)
    assert [r["method"] for r in rows] == methods
    summary = read(tmp_path / "summary.csv")
    assert tuple(summary[0]) == evaluate.COLUMNS
    assert [r["method"] for r in summary] == methods
    assert {r["geometry"] for r in summary} == {"small"}
    for r in summary:
        assert r["blocks"] == "2"
        assert 0.0 <= float(r["recall"]) <= 1.0
        assert float(r["time_s"]) > 0
        assert float(r["rmse_check"]) > 0
    ls = rows[methods.index("least_squares")]
    assert ls["recall"] == 0 and ls["clean_false"] == 0
    md = (tmp_path / "summary.md").read_text().splitlines()
    assert md[0] == "| " + " | ".join(evaluate.COLUMNS) + " |"
    assert len(md) == 2 + len(methods)
    errors = read(tmp_path / "errors.csv")
    assert tuple(errors[0]) == evaluate.ERROR_COLUMNS
    assert len(errors) == rows[0]["planted"] * len(methods)
    assert {e["found"] for e in errors} <= {"0", "1"}
    assert not list(tmp_path.glob("*.png"))


def test_evaluate_command_line(tmp_path, capsys):
    out = tmp_path / "ev"
    args = ["evaluate", "--out", str(out), "--seeds", "2", "--geometries", "small"]
    code = main([*args, "--methods", "danish,tukey", "--no-plot"])
    assert code == 0
    assert "| small | tukey |" in capsys.readouterr().out
    assert (out / "summary.csv").is_file() and (out / "summary.md").is_file()
    assert main([*args, "--methods", "danish,no_such"]) == 2
    assert "no_such" in capsys.readouterr().err
    assert main([*args, "--geometries", "nowhere"]) == 2


def test_evaluate_plots_when_matplotlib_is_there(tmp_path):
    pytest.importorskip("matplotlib")
    evaluate.evaluate(tmp_path, methods=["danish", "l1"], plot=True, **TINY)
    for name in ("recall_by_size.png", "recall_by_rays.png"):
        assert (tmp_path / name).stat().st_size > 1000


def test_simulate_error_rate_and_log_uniform_sizes(tmp_path):
    truth = simulate(
        tmp_path / "a",
        seed=5,
        error_rate=0.02,
        error_min=3,
        error_max=100,
        error_sizes="log_uniform",
    )
    n = truth["counts"]["observations"]
    image = [e for e in truth["errors"] if e["kind"] == "image" and e["rays"] >= 3]
    assert len(image) == round(0.02 * n) == truth["counts"]["image_errors"]
    sizes = np.array([e["size_sigma"] for e in truth["errors"]])
    assert ((sizes >= 3) & (sizes <= 100)).all()
    with pytest.raises(ValueError, match="error_sizes"):
        simulate(tmp_path / "b", seed=5, error_sizes="normal")
    with pytest.raises(ValueError, match="error_rate"):
        simulate(tmp_path / "c", seed=5, error_rate=1.5)


def test_simulate_defaults_are_unchanged(tmp_path):
    """error_rate=None and uniform sizes are the old behaviour, draw for draw."""
    a = simulate(tmp_path / "a", seed=3)
    b = simulate(tmp_path / "b", seed=3, error_rate=None, error_sizes="uniform")
    assert a["errors"] == b["errors"] and a["counts"] == b["counts"]
    assert a["counts"]["image_errors"] == 10
    for name in ("observations.csv", "control.csv"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()
