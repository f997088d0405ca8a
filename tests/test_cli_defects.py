"""Issue 17, the front end: exit codes that depend on the run alone, messages instead of
tracebacks, refused nonsense, `krarup options`, cheap start-up."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import krarup

DEMO = Path(krarup.__file__).parent / "examples" / "demo"
ROOT = os.geteuid() == 0 if hasattr(os, "geteuid") else False


def run(*args, **kwargs):
    cmd = [sys.executable, "-m", "krarup", *map(str, args)]
    kwargs.setdefault("capture_output", True)
    return subprocess.run(cmd, text=True, timeout=120, **kwargs)


def assert_message(done, code, *parts):
    assert done.returncode == code, (done.returncode, done.stdout, done.stderr)
    assert "Traceback" not in done.stderr, done.stderr
    for part in parts:
        assert part in done.stderr, done.stderr


def lp_failure(tmp_path) -> Path:
    """The demo with one control X set to 0: Lp with norm 2 (least squares) flags every
    group relative to sigma_image, which leaves no redundancy."""
    block = tmp_path / "demo"
    shutil.copytree(DEMO, block)
    lines = (block / "control.csv").read_text().splitlines()
    far = max(range(1, len(lines)), key=lambda k: abs(float(lines[k].split(",")[1])))
    cells = lines[far].split(",")
    cells[1] = "0"
    lines[far] = ",".join(cells)
    (block / "control.csv").write_text("\n".join(lines) + "\n")
    return block


LP2 = ("--method", "lp", "--set", "lp_norm=2")


# ------------------------------------------------------------- 5: no redundancy is a failure


def test_lp_run_without_redundancy_fails_with_exit_1(tmp_path):
    done = run("adjust", lp_failure(tmp_path), "--out", tmp_path / "out", "--quiet", *LP2)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "status: no_redundancy" in done.stdout
    assert "the final weights leave redundancy n' - u = -" in done.stdout
    assert "not converged" not in done.stdout and "soft_max_iterations" not in done.stdout
    assert "gross errors: 0" in done.stdout


def test_lp_run_without_redundancy_in_python(tmp_path):
    result = krarup.adjust(lp_failure(tmp_path), method="lp", settings={"lp_norm": 2})
    assert result.status == "no_redundancy"
    assert result.redundancy > 0 and math.isfinite(result.sigma0)
    assert not result.gross.any()


# ---------------------------------------------------------- 4: the exit code is the run's


def _with_closed_stdout_reader(args):
    p = subprocess.Popen(
        [sys.executable, "-m", "krarup", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    p.stdout.close()  # the reader has gone, as in `krarup ... | true`
    err = p.stderr.read()
    p.stderr.close()
    return p.wait(timeout=120), err


def test_failed_run_with_a_gone_reader_exits_1(tmp_path):
    args = ("adjust", lp_failure(tmp_path), "--out", tmp_path / "out", "--quiet", *LP2)
    code, err = _with_closed_stdout_reader(args)
    assert code == 1, err
    assert "Traceback" not in err and "BrokenPipe" not in err
    assert (tmp_path / "out" / "summary.json").is_file()


def test_run_with_a_gone_reader_exits_0(tmp_path):
    code, err = _with_closed_stdout_reader(("adjust", DEMO, "--out", tmp_path / "out"))
    assert code == 0, err
    assert "Traceback" not in err and "Exception ignored" not in err


def test_bad_input_with_a_closed_stderr_exits_2(tmp_path):
    done = run("adjust", tmp_path / "missing", "--out", tmp_path / "out", preexec_fn=_close2)
    assert done.returncode == 2
    done = run("adjust", DEMO, "--out", tmp_path / "o", "--threads", "-1", preexec_fn=_close2)
    assert done.returncode == 2
    # standard error a pipe whose reader has gone
    p = subprocess.Popen(
        [sys.executable, "-m", "krarup", "adjust", str(tmp_path / "missing"), "--out", "o"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    p.stderr.close()
    assert p.wait(timeout=120) == 2


def _close2():
    os.close(2)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_stdout_on_a_full_disk_exits_1_with_a_message(tmp_path):
    with open("/dev/full", "w") as full:
        done = run(
            "adjust",
            DEMO,
            "--out",
            tmp_path / "out",
            stdout=full,
            stderr=subprocess.PIPE,
            capture_output=False,
        )
    assert_message(done, 1, "krarup: error: cannot write to standard output: No space left")
    assert "Exception ignored" not in done.stderr
    with open("/dev/full", "w") as full:
        done = run("options", stdout=full, stderr=subprocess.PIPE, capture_output=False)
    assert_message(done, 1, "cannot write to standard output")


# ------------------------------------------------------------ 7: messages, not tracebacks


def test_negative_threads_are_refused_naming_the_flag(tmp_path):
    done = run("adjust", DEMO, "--out", tmp_path / "out", "--threads", "-1")
    assert_message(done, 2, "argument --threads: must be 0 (one per core) or more, got -1")
    with pytest.raises(krarup.OptionsError, match="threads must be a whole number >= 0"):
        krarup.adjust(DEMO, threads=-1)


def test_too_long_a_path_is_a_message(tmp_path):
    long = tmp_path / ("a" * 300)
    done = run("adjust", long, "--out", tmp_path / "out")
    assert_message(done, 2, "krarup: error: ", "a" * 300, "File name too long")


@pytest.mark.skipif(ROOT, reason="root reads every folder")
def test_a_folder_without_read_permission_is_a_message(tmp_path):
    folder = tmp_path / "locked"
    shutil.copytree(DEMO, folder)
    folder.chmod(0)
    try:
        done = run("adjust", folder, "--out", tmp_path / "out")
    finally:
        folder.chmod(0o755)
    assert_message(done, 2, "krarup: error: ", str(folder))


def test_an_unreadable_input_is_a_message_also_as_root(tmp_path, monkeypatch, capsys):
    import pathlib

    from krarup import cli

    def denied(self, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(pathlib.Path, "is_dir", denied)
    locked = tmp_path / "locked"
    assert cli.main(["adjust", str(locked), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"krarup: error: {locked}: Permission denied" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "args, flag",
    [
        (("--pixel-size", "0", "--image-unit", "px"), "--pixel-size"),
        (("--flying-height", "0"), "--flying-height"),
        (("--error-max", "inf"), "--error-max"),
        (("--sigma-image", "nan"), "--sigma-image"),
        (("--sigma-image", "inf"), "--sigma-image"),
        (("--strips", "0"), "--strips"),
    ],
)
def test_simulate_refuses_nonsense_naming_the_flag(tmp_path, args, flag):
    done = run("simulate", tmp_path / "b", "--seed", "1", *args)
    assert_message(done, 2, f"argument {flag}:")
    assert not (tmp_path / "b").exists()


def test_simulate_library_refuses_nonsense(tmp_path):
    from krarup.simulate import simulate

    for options, text in [
        ({"pixel_size": 0.0, "image_unit": "px"}, "pixel_size must be a finite number > 0"),
        ({"flying_height": 0.0}, "flying_height must be a finite number > 0"),
        ({"error_max": math.inf}, "error_max must be finite"),
        ({"sigma_image": math.nan}, "sigma_image must be a finite number > 0"),
    ]:
        with pytest.raises(ValueError, match=text):
            simulate(tmp_path / "b", seed=1, **options)
    with pytest.raises(ValueError, match="seed must be a whole number >= 0"):
        simulate(tmp_path / "b", seed=-5)


def test_simulate_names_its_flags(tmp_path):
    done = run("simulate", tmp_path / "b", "--seed", "-5")
    assert_message(done, 2, "argument --seed: must be at least 0, got -5")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "x.txt").write_text("x")
    done = run("simulate", tmp_path / "b", "--seed", "1", "--strips", "1")
    assert_message(done, 2, "use --overwrite")
    assert "overwrite=True" not in done.stderr


def test_evaluate_refuses_nonsense(tmp_path):
    existing = tmp_path / "file.txt"
    existing.write_text("x")
    done = run("evaluate", "--out", existing, "--seeds", "1", "--geometries", "small")
    assert_message(done, 2, "krarup evaluate: error: the output", "is not a folder")
    done = run("evaluate", "--out", tmp_path / "e", "--seeds", "0")
    assert_message(done, 2, "argument --seeds: must be at least 1, got 0")
    assert "tables written" not in done.stdout
    done = run("evaluate", "--out", tmp_path / "e", "--error-max", "inf")
    assert_message(done, 2, "argument --error-max: must be a finite number > 0, got inf")
    from krarup.evaluate import evaluate

    with pytest.raises(ValueError, match="seeds must be at least 1"):
        evaluate(tmp_path / "e", seeds=0)
    with pytest.raises(ValueError, match="both finite"):
        evaluate(tmp_path / "e", seeds=1, error_max=math.inf)


def test_ctrl_c_during_start_up_is_exit_130_without_a_traceback(tmp_path):
    # Ctrl-C while the compiled core loads: an import hook raises it there.
    code = (
        "import sys\n"
        "class Hook:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'krarup._krarup':\n"
        "            raise KeyboardInterrupt\n"
        "sys.meta_path.insert(0, Hook())\n"
        "from krarup.cli import main\n"
        f"sys.exit(main(['adjust', {str(DEMO)!r}, '--out', {str(tmp_path / 'o')!r}]))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert_message(done, 130, "krarup: interrupted")
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- 8: threads


def test_threads_are_capped_with_a_warning(tmp_path):
    done = run("adjust", DEMO, "--out", tmp_path / "out", "--threads", "100000", "--quiet")
    assert_message(done, 0, "krarup: warning: threads = 100000 is more than 4 per core")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = krarup.adjust(DEMO, threads=100000)
    assert result.status == "converged"
    assert any("more than 4 per core" in str(w.message) for w in caught)


def test_zero_threads_means_one_per_core(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert krarup.adjust(DEMO, threads=0).status == "converged"


# ------------------------------------------------------------------- 6: a mirrored model


def _mirrored_model(tmp_path, mirror=True):
    rng = np.random.default_rng(3)
    ground = rng.uniform([0, 0, 0], [500, 400, 60], size=(12, 3))
    model = (ground - [250, 200, 30]) / 50.0
    if mirror:
        model[:, 0] = -model[:, 0]
    lines = ["point,X,Y,Z"] + [
        f"P{i},{m[0]:.9f},{m[1]:.9f},{m[2]:.9f}" for i, m in enumerate(model)
    ]
    (tmp_path / "model.csv").write_text("\n".join(lines) + "\n")
    lines = ["point,X,Y,Z,sigma_xy,sigma_z"] + [
        f"P{i},{g[0]:.9f},{g[1]:.9f},{g[2]:.9f},0.01,0.01" for i, g in enumerate(ground)
    ]
    (tmp_path / "control.csv").write_text("\n".join(lines) + "\n")
    return tmp_path / "model.csv", tmp_path / "control.csv"


def test_a_mirrored_model_is_refused(tmp_path):
    model, control = _mirrored_model(tmp_path)
    done = run(
        "orient", "absolute", "--model", model, "--control", control, "--out", tmp_path / "out"
    )
    assert_message(done, 2, "the model is mirrored relative to the control (reflection, det -1)")
    assert "converged" not in done.stdout
    with pytest.raises(krarup.GeometryError, match="mirrored"):
        krarup.orient_absolute(model, control)
    (tmp_path / "ok").mkdir()
    model, control = _mirrored_model(tmp_path / "ok", mirror=False)
    assert krarup.orient_absolute(model, control).status == "converged"


# ---------------------------------------------------------------- 10: accepted nonsense


def test_a_misspelt_column_is_warned_about(tmp_path):
    block = tmp_path / "demo"
    shutil.copytree(DEMO, block)
    text = (block / "control.csv").read_text()
    (block / "control.csv").write_text(text.replace(",check\n", ",Check\n", 1))
    project = krarup.read_project(block)
    assert any("column 'Check'" in w and "did you mean 'check'" in w for w in project.warnings)
    done = run("adjust", block, "--out", tmp_path / "out", "--quiet")
    assert done.returncode == 0
    assert "column 'Check' is not a column of this file" in done.stderr


def _levelling():
    a = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, -1.0], [1.0, 1.0]])
    return a, np.array([1.0, 2.0, -1.0, 3.0])


def test_fractional_fixed_indices_are_refused():
    a, obs = _levelling()
    with pytest.raises(krarup.NetworkError, match=r"fixed index 0\.7 is not a whole number"):
        krarup.adjust_network(a, obs, 0.01, fixed=[0.7])
    with pytest.raises(krarup.NetworkError, match="not a whole number"):
        krarup.adjust_network(a, obs, 0.01, fixed=np.array([1.5]))
    assert krarup.adjust_network(a, obs, 0.01, fixed=[1.0]).fixed.tolist() == [False, True]
    rows, cols = np.nonzero(a)
    triplet = (rows, cols + 0.5 * (cols == 1), a[rows, cols])
    with pytest.raises(krarup.NetworkError, match="column index 1.5: not whole"):
        krarup.adjust_network(triplet, obs, 0.01)


@pytest.mark.parametrize("scale", [0.0, -1.0, math.nan, math.inf])
def test_length_scale_must_be_positive(scale):
    a, obs = _levelling()
    with pytest.raises(krarup.NetworkError, match="length_scale must be a positive number"):
        krarup.adjust_network(a, obs, 0.01, length_scale=scale)
    with pytest.raises(krarup.NetworkError, match="length_scale must be a positive number"):
        krarup.adjust_nonlinear(lambda x: (obs - a @ x, -a), [0.0, 0.0], 0.01, length_scale=scale)


def test_a_stray_column_index_is_refused_before_allocating():
    rows, cols = np.array([0, 1, 2]), np.array([0, 1, 100_000_000])
    with pytest.raises(krarup.NetworkError, match="column 100000000, which makes 100000001"):
        krarup.adjust_network((rows, cols, np.ones(3)), [1.0, 2.0, 3.0], 0.01)
    with pytest.raises(krarup.NetworkError, match="column 100000000 is outside the 2 unknowns"):
        args = ([0], [100_000_000], [1.0], 2, [1.0], [1], [0.01], [False] * 2, [0.0] * 2)
        krarup._krarup.adjust_linear(*args, ["a", "b"])


# ---------------------------------------------------------- 13: krarup options, --help


def test_options_lists_every_option_with_default_range_and_meaning():
    done = run("options")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].split() == ["option", "default", "values", "meaning"]
    names = [line.split()[0] for line in lines[1:]]
    assert names == list(krarup.OPTION_NAMES)
    soft = next(line for line in lines if line.startswith("soft_max_iterations "))
    assert soft.split()[1:3] == ["10", "whole"]
    start = lines[0].index("meaning")
    assert all(len(line) > start and line[start - 2 : start] == "  " for line in lines[1:])
    table = {row[0]: row for row in krarup.option_table()}
    assert table["lp_norm"][1] == "1.0" and table["method"][1] == "danish"


def test_help_texts_list_the_methods_and_point_at_krarup_options():
    done = run("orient", "absolute", "--help")
    assert done.returncode == 0
    text = " ".join(done.stdout.split())
    assert "igg3" in text and "danish_redundancy" in text and "`krarup options`" in text
    done = run("orient", "relative", "--help")
    assert "A is held fixed" in " ".join(done.stdout.split())
    done = run("orient", "resection", "--help")
    assert "the image to orient" in done.stdout
    for command in ("adjust", "orient absolute", "evaluate"):
        done = run(*command.split(), "--help")
        assert "docs/method.md" not in done.stdout


# ------------------------------------------------------------- 15, 16: imports, start-up


def test_import_krarup_exposes_the_simulator_and_the_evaluation():
    code = (
        "import krarup\n"
        "print(callable(krarup.simulate.simulate), callable(krarup.evaluate.evaluate))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.stdout.split() == ["True", "True"], done.stderr


def test_the_command_loads_nothing_heavy_before_main():
    code = (
        "import sys\n"
        "import krarup.cli\n"
        "heavy = ['numpy', 'krarup._krarup', 'krarup.simulate', 'krarup.evaluate', "
        "'krarup.network', 'argparse', 'json', 'tempfile']\n"
        "print([m for m in heavy if m in sys.modules])\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.stdout.strip() == "[]", done.stdout + done.stderr


def test_version_and_adjust_do_not_load_the_simulator(tmp_path):
    code = (
        "import sys\n"
        "from krarup.cli import main\n"
        f"main(['adjust', {str(DEMO)!r}, '--out', {str(tmp_path / 'o')!r}, '--quiet'])\n"
        "print([m for m in ('krarup.simulate', 'krarup.evaluate') if m in sys.modules])\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.stdout.strip().splitlines()[-1] == "[]", done.stdout + done.stderr
    done = run("--version")
    assert done.returncode == 0 and done.stdout.strip() == krarup.__version__


def test_demo_copy_writes_the_bundled_block_as_a_project_of_ones_own(tmp_path, capsys):
    from krarup import cli

    target = tmp_path / "demo"
    assert cli.main(["demo", "--copy", str(target)]) == 0
    bundled = cli.DEMO
    names = sorted(f.name for f in bundled.iterdir())
    assert sorted(f.name for f in target.iterdir()) == names
    assert all(not (target / n).is_symlink() for n in names)
    for n in names:
        assert (target / n).read_bytes() == (bundled / n).read_bytes()
    assert krarup.read_project(target).counts["images"] == 24
    # an existing folder is refused, and nothing in it changes
    (target / "note.txt").write_text("mine")
    assert cli.main(["demo", "--copy", str(target)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (target / "note.txt").read_text() == "mine"


def test_each_command_parses_the_same_with_its_own_parser_alone():
    from krarup import cli

    cases = [
        ["adjust", "p", "--out", "o", "--set", "a=1", "--threads", "2", "--quiet"],
        ["demo", "--copy", "d"],
        ["orient", "relative", "p", "--images", "a", "b", "--out", "o"],
        ["simulate", "s", "--seed", "3"],
        ["evaluate", "--out", "e", "--seeds", "2"],
        ["options"],
    ]
    assert sorted(c[0] for c in cases) == sorted(cli.COMMANDS)
    for argv in cases:
        whole = vars(cli.build_parser().parse_args(argv))
        alone = vars(cli.build_parser(argv[0]).parse_args(argv))
        # the lazy loaders of simulate and evaluate are new closures each time
        assert whole.pop("func").__name__ == alone.pop("func").__name__, argv
        assert whole == alone, argv


def test_the_top_level_help_still_lists_every_command(capsys):
    from krarup import cli

    with pytest.raises(SystemExit):
        cli.main(["--help"])
    out = capsys.readouterr().out
    assert all(c in out for c in cli.COMMANDS)
