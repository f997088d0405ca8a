"""The results folder is written whole or not at all, and every output path is checked before
any work: kill -9 at each step of the write, leftovers, reused and refused --out / --export,
Ctrl-C during the write."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

import krarup
from krarup import cli
from krarup.simulate import simulate

DEMO = cli.DEMO
BAL = Path(__file__).parent / "data" / "dubrovnik-3-7-pre.txt"
ADJUST_FILES = {
    "summary.json",
    "observations.csv",
    "gross_errors.csv",
    "images.csv",
    "points.csv",
    "check_points.csv",
}
DEAD_PID = 4_294_967  # above Linux's largest pid_max (2**22): never a live process


def krarup_cmd(*args, env=None, **kwargs):
    return subprocess.Popen(
        [sys.executable, "-m", "krarup", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
        **kwargs,
    )


def run(*args, env=None):
    p = krarup_cmd(*args, env=env)
    out, err = p.communicate(timeout=120)
    return p.returncode, out, err


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def without_timings(summary: bytes) -> dict:
    s = json.loads(summary)
    s.pop("timings")
    return s


def leftovers(parent: Path, name: str) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith(f".{name}.krarup-"))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The old set (a relative orientation: other file names) and the new one (the demo)."""
    base = tmp_path_factory.mktemp("runs")
    code, _, err = run("orient", "relative", DEMO, "--images", "101", "102", "--out", base / "old")
    assert code == 0, err
    code, _, err = run("adjust", DEMO, "--out", base / "new", "--quiet")
    assert code == 0, err
    return snapshot(base / "old"), snapshot(base / "new")


def is_new(files: dict[str, bytes], new: dict[str, bytes]) -> bool:
    """This run's complete set: the same files, the same bytes (summary.json but its
    timings)."""
    if set(files) != set(new):
        return False
    same = all(files[n] == new[n] for n in new if n != "summary.json")
    return same and without_timings(files["summary.json"]) == without_timings(new["summary.json"])


def paused(step: str, out: Path, no_exchange: bool = False, seconds: int = 120):
    hook = step + (",no_exchange" if no_exchange else "") + f",seconds={seconds}"
    p = krarup_cmd("adjust", DEMO, "--out", out, "--quiet", env={"KRARUP_TEST_WRITE_PAUSE": hook})
    line = p.stderr.readline()
    assert line == f"krarup-test: write paused at {step}\n", line + p.stderr.read()
    return p


STEPS = [
    ("folder", False),
    ("file", False),
    ("files", False),
    ("swapped", False),
    ("files", True),
    ("moved", True),
    ("swapped", True),
]


@pytest.mark.parametrize(("step", "no_exchange"), STEPS)
def test_kill_9_at_any_step_leaves_the_old_set_or_the_new_one(runs, tmp_path, step, no_exchange):
    old, new = runs
    out = tmp_path / "out"
    out.mkdir()
    for name, data in old.items():
        (out / name).write_bytes(data)
    p = paused(step, out, no_exchange)
    p.send_signal(signal.SIGKILL)
    p.communicate(timeout=30)
    assert p.returncode == -signal.SIGKILL
    left = leftovers(tmp_path, "out")
    if step == "moved":
        # Without an exchange, between the two renames there is no folder; the old set
        # waits whole beside it.
        assert not out.exists()
        assert len(left) == 2, left
        aside = [n for n in left if ".krarup-old-" in n]
        assert len(aside) == 1 and snapshot(tmp_path / aside[0]) == old
    else:
        files = snapshot(out)
        assert files == old if step in ("folder", "file", "files") else is_new(files, new)
        assert left, "the killed writer's folder is left for the next run to remove"
    # The next run removes the dead writer's leftovers and writes exactly its own set.
    code, _, err = run("adjust", DEMO, "--out", out, "--quiet")
    assert code == 0, err
    assert leftovers(tmp_path, "out") == []
    assert is_new(snapshot(out), new)


def test_a_reused_out_holds_exactly_this_runs_files(tmp_path):
    block = tmp_path / "cal"
    simulate(block, seed=4, distortion={"K1": 1.5e-8}, estimate=["K1"], **_small())
    out = tmp_path / "out"
    krarup.adjust(block, method="least_squares").write(out)
    assert (out / "cameras.csv").is_file()
    (out / ".points.csv.tmp-123").write_text("an earlier version's leftover")
    written = krarup.adjust(DEMO, method="least_squares").write(out)
    assert {p.name for p in out.iterdir()} == ADJUST_FILES
    assert sorted(Path(w).name for w in written) == sorted(ADJUST_FILES)
    assert leftovers(tmp_path, "out") == []


def _small():
    return {"strips": 2, "images_per_strip": 4, "image_errors": 0, "two_ray_errors": 0}


def test_leftovers_of_dead_writers_are_removed_and_live_ones_kept(tmp_path):
    out = tmp_path / "out"
    dead = [tmp_path / f".out.krarup-tmp-{DEAD_PID}-0", tmp_path / f".out.krarup-old-{DEAD_PID}-3"]
    live = tmp_path / f".out.krarup-tmp-{os.getppid()}-0"  # the parent of pytest: alive
    other = tmp_path / f".other.krarup-tmp-{DEAD_PID}-0"  # another folder's: not ours
    for d in [*dead, live, other]:
        d.mkdir()
        (d / "summary.json").write_text("{}")
    krarup.adjust(DEMO, method="least_squares").write(out)
    assert leftovers(tmp_path, "out") == [live.name]
    assert other.is_dir()


def test_a_symlinked_out_keeps_the_link_and_replaces_its_target(tmp_path):
    real = tmp_path / "real"
    krarup.adjust(DEMO, method="least_squares").write(real)
    link = tmp_path / "link"
    link.symlink_to(real, target_is_directory=True)
    krarup.adjust(DEMO).write(link)
    assert link.is_symlink() and json.loads((real / "summary.json").read_text())["method"] == (
        "danish"
    )


# --------------------------------------------------------------------------- refused paths


def refused(args, *parts, code=2):
    """Run the CLI; it must stop before any iteration with exit `code` and a message holding
    `parts`."""
    rc, out, err = run(*args)
    assert rc == code, (rc, out, err)
    assert err.startswith("krarup: error: "), err
    assert "Traceback" not in err
    for part in parts:
        assert str(part) in err, (part, err)
    assert "least_squares" not in out and "status:" not in out  # no iteration ran
    return err


def test_an_existing_file_as_out_is_refused_before_any_work(tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("mine")
    for args in (
        ["adjust", DEMO, "--out", f],
        ["demo", "--out", f],
        ["orient", "relative", DEMO, "--images", "101", "102", "--out", f],
    ):
        refused(args, f"--out {f} exists and is not a folder")
    assert f.read_text() == "mine"


def test_a_folder_that_is_not_a_results_folder_is_refused_and_kept(tmp_path):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("keep me")
    (folder / "points.csv").write_text("x")
    err = refused(["adjust", DEMO, "--out", folder], f"--out {folder} is not a krarup results")
    assert "it holds notes.txt" in err
    assert snapshot(folder) == {"notes.txt": b"keep me", "points.csv": b"x"}
    (folder / "notes.txt").unlink()
    refused(["adjust", DEMO, "--out", folder], "it has no summary.json")
    sub = tmp_path / "withsub"
    krarup.adjust(DEMO, method="least_squares").write(sub)
    (sub / "plots").mkdir()
    refused(["adjust", DEMO, "--out", sub], "it holds plots")
    # The Python API names its argument.
    with pytest.raises(krarup.OutputError, match=r"^path .* is not a krarup results folder"):
        krarup.adjust(DEMO, method="least_squares").write(sub)
    assert (sub / "plots").is_dir()


def test_an_empty_out_or_export_is_refused(tmp_path):
    refused(["adjust", DEMO, "--out", ""], "--out is empty")
    refused(["demo", "--out", ""], "--out is empty")
    refused(["adjust", BAL, "--out", tmp_path / "o", "--export", ""], "--export is empty")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(krarup.OutputError, match="^path is empty"):
        krarup.adjust(DEMO, method="least_squares").write("")


def test_out_equal_to_or_holding_the_input_is_refused(tmp_path):
    project = tmp_path / "project"
    shutil.copytree(DEMO, project)
    before = snapshot(project)
    refused(
        ["adjust", project, "--out", project],
        f"--out {project} is the input folder {project}, which holds the input files",
    )
    refused(["adjust", project / "project.toml", "--out", project], "holds the input file")
    refused(["adjust", project, "--out", tmp_path], f"--out {tmp_path} holds the input file")
    bal = tmp_path / "bal"
    bal.mkdir()
    shutil.copy(BAL, bal / BAL.name)
    refused(["adjust", bal / BAL.name, "--out", bal], "holds the input file")
    refused(["adjust", bal / BAL.name, "--out", bal / BAL.name], "is the input")
    assert snapshot(project) == before
    # A project whose table lies in the results folder: found after reading, before adjusting.
    res = tmp_path / "res"
    krarup.adjust(DEMO, method="least_squares").write(res)
    shutil.copy(project / "control.csv", res / "control.csv")
    toml = (project / "project.toml").read_text()
    (project / "project.toml").write_text(toml.replace('"control.csv"', f'"{res}/control.csv"'))
    refused(["adjust", project, "--out", res], "it holds control.csv")  # before reading
    result = krarup.adjust(project, method="least_squares")
    with pytest.raises(krarup.OutputError, match=f"^path {res} holds the input file {res}/control"):
        result.write(res)


def test_out_in_a_missing_folder_is_refused(tmp_path):
    out = tmp_path / "missing" / "out"
    refused(["adjust", DEMO, "--out", out], f"the folder {out.parent} does not exist")
    with pytest.raises(krarup.OutputError, match="^path .* does not exist"):
        krarup.adjust(DEMO, method="least_squares").write(out)


def test_the_current_folder_as_out_is_refused(tmp_path):
    p = krarup_cmd("adjust", DEMO, "--out", ".", "--quiet", cwd=tmp_path)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 2 and "--out . is the current folder" in err, err


def test_export_paths_are_checked_before_any_work(tmp_path):
    out = tmp_path / "out"
    for export, part in (
        (out / "summary.json", f"--export {out / 'summary.json'} is inside the results folder"),
        (out, "is inside the results folder"),
        (BAL, f"--export {BAL} is the input file {BAL}"),
        (tmp_path / "missing" / "x.txt", "does not exist"),
        (tmp_path, f"--export {tmp_path} is a folder: a BAL problem is exported as a file"),
    ):
        refused(["adjust", BAL, "--out", out, "--export", export], part)
    assert not out.exists()
    # A project has no export: refused before any work, exit 2, nothing written.
    refused(["adjust", DEMO, "--out", out, "--export", tmp_path / "x"], "--export writes BAL")
    assert not out.exists()
    # The Python API names its argument.
    result = krarup.adjust(BAL, method="least_squares")
    with pytest.raises(krarup.OutputError, match=f"^path {BAL} is the input"):
        result.export(BAL)
    with pytest.raises(krarup.OutputError, match="^path .* is a folder"):
        result.export(tmp_path)


def test_the_export_is_written_beside_the_results(tmp_path):
    out, export = tmp_path / "out", tmp_path / "adjusted.txt"
    rc, stdout, err = run("adjust", BAL, "--out", out, "--export", export, "--quiet")
    assert rc == 1 and "status: no_redundancy" in stdout, err  # the tiny problem: still written
    assert {p.name for p in out.iterdir()} == ADJUST_FILES
    assert export.read_text().split()[:3] == BAL.read_text().split()[:3]


# ---------------------------------------------------------------------------------- Ctrl-C


def test_ctrl_c_during_the_write_says_the_results_were_written(runs, tmp_path):
    _, new = runs
    out = tmp_path / "out"
    p = paused("files", out, seconds=2)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert f"krarup: interrupted after the results were written to {out}\n" in err
    assert is_new(snapshot(out), new)


def test_ctrl_c_before_the_write_says_nothing_was_written(runs, tmp_path, monkeypatch, capsys):
    old, _ = runs
    out = tmp_path / "out"
    out.mkdir()
    for name, data in old.items():
        (out / name).write_bytes(data)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(krarup, "adjust", interrupted)
    assert cli.main(["adjust", str(DEMO), "--out", str(out), "--quiet"]) == 130
    assert f"krarup: interrupted; no results were written to {out}" in capsys.readouterr().err
    assert snapshot(out) == old
