"""Bad input gives a clear error naming file, line and field, from the API and the CLI."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import krarup


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _write(path: Path, lines: list[str]) -> None:
    path.write_text("\n".join(lines) + "\n")


def set_field(path: Path, line: int, column: str, value: str) -> None:
    """Set `column` of file line `line` (1-based; 1 is the header)."""
    lines = _lines(path)
    header = lines[0].split(",")
    fields = lines[line - 1].split(",")
    fields[header.index(column)] = value
    lines[line - 1] = ",".join(fields)
    _write(path, lines)


def drop_column(path: Path, column: str) -> None:
    lines = [x.split(",") for x in _lines(path)]
    k = lines[0].index(column)
    _write(path, [",".join(f[:k] + f[k + 1 :]) for f in lines])


def add_column(path: Path, column: str, values: dict[int, str]) -> None:
    lines = _lines(path)
    out = [lines[0] + "," + column]
    out += [x + "," + values.get(i, "") for i, x in enumerate(lines[1:], start=2)]
    _write(path, out)


def copy_line(path: Path, src: int, dst: int) -> None:
    lines = _lines(path)
    lines[dst - 1] = lines[src - 1]
    _write(path, lines)


def edit_toml(folder: Path, old: str, new: str) -> None:
    path = folder / "project.toml"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def toml_line(folder: Path, start: str) -> int:
    return next(
        i for i, x in enumerate(_lines(folder / "project.toml"), start=1) if x.startswith(start)
    )


def _first_control_line(folder: Path, full: bool) -> int:
    """A control line (not a check point) with sigma_xy set (full) or empty (height only)."""
    lines = _lines(folder / "control.csv")
    header = lines[0].split(",")
    for i, x in enumerate(lines[1:], start=2):
        f = dict(zip(header, x.split(",")))
        if f["check"] == "0" and (f["sigma_xy"] != "") == full:
            return i
    raise AssertionError("no such control line")


# name: (mutate(folder) -> (file, line, field, message part))
def _unknown_image(d):
    set_field(d / "observations.csv", 4, "image", "999")
    return "observations.csv", 4, "image", "unknown image '999'"


def _unknown_camera(d):
    set_field(d / "images.csv", 3, "camera", "cam9")
    return "images.csv", 3, "camera", "unknown camera 'cam9'"


def _duplicate_image(d):
    copy_line(d / "images.csv", 2, 3)
    return "images.csv", 3, "image", "duplicate image id"


def _duplicate_observation(d):
    copy_line(d / "observations.csv", 2, 3)
    return "observations.csv", 3, "point", "twice"


def _missing_column(d):
    drop_column(d / "observations.csv", "y")
    return "observations.csv", 1, "y", "required column"


def _missing_control_column(d):
    drop_column(d / "control.csv", "Z")
    return "control.csv", 1, "Z", "required column"


def _missing_images_column(d):
    drop_column(d / "images.csv", "kappa")
    return "images.csv", 1, "kappa", "required column"


def _not_a_number(d):
    set_field(d / "images.csv", 4, "X0", "12.5m")
    return "images.csv", 4, "X0", "'12.5m' is not a number"


def _not_a_number_observation(d):
    set_field(d / "observations.csv", 5, "x", "1.2.3")
    return "observations.csv", 5, "x", "is not a number"


def _nan(d):
    set_field(d / "observations.csv", 5, "y", "NaN")
    return "observations.csv", 5, "y", "not a finite number"


def _inf(d):
    set_field(d / "control.csv", 3, "X", "inf")
    return "control.csv", 3, "X", "not a finite number"


def _empty_value(d):
    set_field(d / "observations.csv", 6, "x", "")
    return "observations.csv", 6, "x", "empty"


def _empty_identifier(d):
    set_field(d / "observations.csv", 6, "point", "")
    return "observations.csv", 6, "point", "empty"


def _zero_sigma(d):
    add_column(d / "observations.csv", "sigma", {4: "0.004", 6: "0"})
    return "observations.csv", 6, "sigma", "must be positive"


def _negative_sigma(d):
    add_column(d / "observations.csv", "sigma", {7: "-0.005"})
    return "observations.csv", 7, "sigma", "must be positive"


def _negative_sigma_z(d):
    line = _first_control_line(d, full=True)
    set_field(d / "control.csv", line, "sigma_z", "-0.03")
    return "control.csv", line, "sigma_z", "must be positive"


def _zero_sigma_xy(d):
    line = _first_control_line(d, full=True)
    set_field(d / "control.csv", line, "sigma_xy", "0")
    return "control.csv", line, "sigma_xy", "must be positive"


def _no_sigma_z_column(d):
    drop_column(d / "control.csv", "sigma_z")
    return "control.csv", 2, "sigma_z", "sigma_control_z"


def _no_sigma_xy_column(d):
    drop_column(d / "control.csv", "sigma_xy")
    return "control.csv", 2, "sigma_xy", "sigma_control_xy"


def _ragged_row(d):
    lines = _lines(d / "observations.csv")
    lines[7] += ",1"
    _write(d / "observations.csv", lines)
    return "observations.csv", 8, None, "fields"


def _unknown_key(d):
    edit_toml(d, "flying_height", "flying_hieght = 1500.0\nflying_height")
    return "project.toml", toml_line(d, "flying_hieght"), "flying_hieght", "unknown key"


def _unknown_camera_key(d):
    edit_toml(d, "principal_point", "focal = 153.0\nprincipal_point")
    return "project.toml", toml_line(d, "focal"), "camera[0].focal", "unknown key"


def _bad_angle_unit(d):
    edit_toml(d, 'angle_unit = "gon"', 'angle_unit = "grad"')
    return "project.toml", toml_line(d, "angle_unit"), "angle_unit", "grad"


def _bad_image_unit(d):
    edit_toml(d, 'image_unit = "mm"', 'image_unit = "inch"')
    return "project.toml", toml_line(d, "image_unit"), "image_unit", "inch"


def _negative_sigma_image(d):
    edit_toml(d, "sigma_image = 0.005", "sigma_image = -0.005")
    return "project.toml", toml_line(d, "sigma_image"), "sigma_image", "positive"


def _unknown_option(d):
    with open(d / "project.toml", "a") as f:
        f.write("\n[adjustment]\nsoft_iterations = 4\n")
    return (
        "project.toml",
        toml_line(d, "soft_iterations"),
        "adjustment.soft_iterations",
        ("unknown option"),
    )


def _toml_syntax(d):
    edit_toml(d, "flying_height = 1500.0", "flying_height = = 1500.0")
    return "project.toml", toml_line(d, "flying_height"), None, ""


CASES = {
    f.__name__[1:]: f
    for f in (
        _unknown_image,
        _unknown_camera,
        _duplicate_image,
        _duplicate_observation,
        _missing_column,
        _missing_control_column,
        _missing_images_column,
        _not_a_number,
        _not_a_number_observation,
        _nan,
        _inf,
        _empty_value,
        _empty_identifier,
        _zero_sigma,
        _negative_sigma,
        _negative_sigma_z,
        _zero_sigma_xy,
        _no_sigma_z_column,
        _no_sigma_xy_column,
        _ragged_row,
        _unknown_key,
        _unknown_camera_key,
        _bad_angle_unit,
        _bad_image_unit,
        _negative_sigma_image,
        _unknown_option,
        _toml_syntax,
    )
}


@pytest.fixture
def bad(small_src, tmp_path, request):
    folder = tmp_path / "project"
    shutil.copytree(small_src, folder)
    return folder, request.param(folder)


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "krarup", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize("bad", list(CASES.values()), ids=list(CASES), indirect=True)
def test_input_error_names_file_line_and_field(bad):
    folder, (name, line, field, part) = bad
    with pytest.raises(krarup.InputError) as info:
        krarup.read_project(folder)
    e = info.value
    assert isinstance(e, krarup.KrarupError)
    assert Path(e.file) == folder / name
    assert e.line == line
    assert e.field == field
    text = str(e)
    assert str(folder / name) in text
    assert f"line {line}" in text
    if field is not None:
        assert f"'{field}'" in text
    assert part in text


@pytest.mark.parametrize("bad", list(CASES.values()), ids=list(CASES), indirect=True)
def test_cli_reports_bad_input(bad, tmp_path):
    folder, (name, line, _, _) = bad
    out = tmp_path / "out"
    run = _cli("adjust", folder, "--out", out, "--quiet")
    assert run.returncode == 2, run.stderr
    assert run.stderr.startswith("krarup: error:")
    assert str(folder / name) in run.stderr and f"line {line}" in run.stderr
    assert "Traceback" not in run.stderr + run.stdout
    assert not out.exists()


def test_valid_variants_are_accepted(small_src, tmp_path):
    """The counterparts of the cases above that are valid: defaults from project.toml for a
    missing control sigma column, a sigma column with empty cells."""
    folder = tmp_path / "p"
    shutil.copytree(small_src, folder)
    drop_column(folder / "control.csv", "sigma_z")
    edit_toml(folder, "flying_height", "sigma_control_z = 0.03\nflying_height")
    add_column(folder / "observations.csv", "sigma", {3: "0.004"})
    result = krarup.adjust(folder)
    assert result.status == "converged"


# --- determinacy of points and of the datum: not tied to one line


def _one_ray_point(d):
    lines = _lines(d / "observations.csv")
    image = lines[1].split(",")[0]
    lines.append(f"{image},9999,1.5,-2.5")
    _write(d / "observations.csv", lines)


def _one_ray_point_with_approximation(d):
    _one_ray_point(d)
    _write(d / "points.csv", ["point,X,Y,Z", "9999,10.0,20.0,0.0"])
    edit_toml(d, 'control = "control.csv"', 'control = "control.csv"\npoints = "points.csv"')


def _no_datum(d):
    # keep two control points: two planimetric, two height points, no fixed image
    lines = _lines(d / "control.csv")
    _write(d / "control.csv", lines[:3])


@pytest.mark.parametrize(
    "mutate, words",
    [
        (_one_ray_point, ["'9999'", "1 image"]),
        (_one_ray_point_with_approximation, ["'9999'", "1 image"]),
        (_no_datum, ["datum"]),
    ],
)
def test_undetermined_point_and_no_datum(small_src, tmp_path, mutate, words):
    folder = tmp_path / "p"
    shutil.copytree(small_src, folder)
    mutate(folder)
    # seen: read_project raises InputError (file set, line and field None), not GeometryError
    with pytest.raises((krarup.InputError, krarup.GeometryError)) as info:
        krarup.adjust(folder)
    text = str(info.value)
    for w in words:
        assert w in text
    run = _cli("adjust", folder, "--out", tmp_path / "out")
    assert run.returncode == 2
    assert run.stderr.startswith("krarup: error:")
    assert "project.toml" in run.stderr or "observations.csv" in run.stderr
    assert all(w in run.stderr for w in words)
    assert "Traceback" not in run.stderr + run.stdout


def test_missing_project_file(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    for path, name in ((empty, str(empty / "project.toml")), (tmp_path / "nothing", "nothing")):
        with pytest.raises(krarup.InputError) as info:
            krarup.read_project(path)
        assert name in str(info.value) and "cannot read" in str(info.value)
        run = _cli("adjust", path, "--out", tmp_path / "out")
        assert run.returncode == 2 and "Traceback" not in run.stderr
        assert run.stderr.startswith("krarup: error:") and name in run.stderr


def test_missing_table_file(small_src, tmp_path):
    folder = tmp_path / "p"
    shutil.copytree(small_src, folder)
    (folder / "control.csv").unlink()
    with pytest.raises(krarup.InputError) as info:
        krarup.read_project(folder)
    assert Path(info.value.file) == folder / "control.csv"
    run = _cli("adjust", folder, "--out", tmp_path / "out")
    assert run.returncode == 2 and "control.csv" in run.stderr
    assert "Traceback" not in run.stderr


def test_cli_bad_option(small_src, tmp_path):
    for args in (["--set", "no_such=1"], ["--set", "nonsense"], ["--method", "no_such_method"]):
        run = _cli("adjust", small_src, "--out", tmp_path / "out", "--quiet", *args)
        assert run.returncode == 2, args
        assert run.stderr.startswith("krarup: error:"), args
        assert "Traceback" not in run.stderr, args
