"""Hostile input (issue 17, items 1 and 11): header counts beyond the file, a bzip2 bomb,
/dev/zero, a FIFO or a folder named as input, multi-stream bzip2, byte order marks, an
incomplete COLMAP folder, negative COLMAP ids. Each is refused with exit code 2 and a message
naming the file (and line and field where there is one), in memory proportional to the real
content; or read whole where it is valid.

The reads that used to abort the interpreter or grow without bound run in a child process
with its address space limited (`RLIMIT_AS`), so a regression fails the test instead of
taking the test run down."""

from __future__ import annotations

import bz2
import json
import os
import resource
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest

import krarup

DATA = Path(__file__).parent / "data"
DEMO = Path(krarup.__file__).parent / "examples" / "demo"
#: the address space a child may use: far below what the old readers asked for (72 GB for
#: the header, 4 GB for the bomb), well above what Python, numpy and krarup need
LIMIT_AS = 1 << 30

CHILD = """
import json, resource, sys
import krarup
try:
    getattr(krarup, sys.argv[1])(sys.argv[2])
    out = {"error": None}
except krarup.InputError as e:
    out = {"error": str(e), "file": e.file, "line": e.line, "field": e.field}
out["maxrss_kb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps(out))
"""


def _limit():
    resource.setrlimit(resource.RLIMIT_AS, (LIMIT_AS, LIMIT_AS))


def _child(*args, timeout=60):
    return subprocess.run(
        [sys.executable, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=_limit,
    )


def api(function: str, path: Path) -> dict:
    """`krarup.<function>(path)` in a limited child: the error's fields and the peak RSS."""
    run = _child("-c", CHILD, function, path)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


def cli(*args) -> subprocess.CompletedProcess:
    return _child("-m", "krarup", *args)


def assert_refused(path: Path, run: subprocess.CompletedProcess, *parts: str) -> None:
    assert run.returncode == 2, run.stderr
    assert run.stderr.startswith(f"krarup: error: {path}"), run.stderr
    assert "Traceback" not in run.stderr + run.stdout
    for part in parts:
        assert part in run.stderr, run.stderr


def demo_copy(tmp_path: Path, **files: str) -> Path:
    """The demo project with `[files]` entries replaced."""
    folder = tmp_path / "demo"
    shutil.copytree(DEMO, folder)
    toml = (folder / "project.toml").read_text()
    for key, value in files.items():
        old = next(x for x in toml.splitlines() if x.startswith(f"{key} ="))
        toml = toml.replace(old, f"{key} = {json.dumps(value)}")
    (folder / "project.toml").write_text(toml)
    return folder


# --- item 1: counts beyond the file, bombs, things that are not files


def test_header_counts_beyond_the_file(tmp_path):
    path = tmp_path / "counts.txt"
    path.write_text("5 30 3000000000\n0 0 1 2\n")
    got = api("read_bal", path)
    assert got["file"] == str(path)
    assert (got["line"], got["field"]) == (3, "camera_index")
    assert "the file ends early" in got["error"]
    assert got["maxrss_kb"] < 400_000
    with pytest.raises(krarup.InputError) as info:
        krarup.read_bal(path)
    assert str(info.value) == got["error"]
    run = cli("adjust", path, "--out", tmp_path / "out")
    assert_refused(path, run, "line 3", "'camera_index'", "ends early")
    assert not (tmp_path / "out").exists()


def _bomb(path: Path, head: bytes, megabytes: int, streams: bool) -> None:
    """`head` and then `megabytes` MB of blanks: one bzip2 stream, or a stream per MB."""
    blank = b" " * (1 << 20)
    with open(path, "wb") as f:
        if streams:
            f.write(bz2.compress(head))
            mega = bz2.compress(blank)
            for _ in range(megabytes):
                f.write(mega)
        else:
            c = bz2.BZ2Compressor()
            f.write(c.compress(head))
            for _ in range(megabytes):
                f.write(c.compress(blank))
            f.write(c.flush())


@pytest.mark.parametrize(
    "head, megabytes, streams",
    [(b"", 64, False), (b"1 1 1\n0 0 1 2\n", 64, False), (b"1 1 1\n", 2048, True)],
    ids=["blanks", "after-header", "2GB-in-streams"],
)
def test_bzip2_bomb_is_refused_early(tmp_path, head, megabytes, streams):
    path = tmp_path / "bomb.txt.bz2"
    _bomb(path, head, megabytes, streams)
    assert path.stat().st_size < 200_000
    got = api("read_bal", path)
    assert got["file"] == str(path)
    assert "bytes of decompressed text hold only" in got["error"]
    assert "not a BAL file" in got["error"]
    # Refused after a few hundred kB of blanks: nowhere near the 64 MB or 2 GB.
    assert got["maxrss_kb"] < 400_000
    run = cli("adjust", path, "--out", tmp_path / "out")
    assert_refused(path, run, "not a BAL file")


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero")
@pytest.mark.parametrize("key", ["control", "images", "observations"])
def test_dev_zero_in_files_is_refused(tmp_path, key):
    folder = demo_copy(tmp_path, **{key: "/dev/zero"})
    got = api("read_project", folder)
    assert got["file"] == "/dev/zero"
    assert "it is a character device, not a regular file" in got["error"]
    assert got["maxrss_kb"] < 400_000
    run = cli("adjust", folder, "--out", tmp_path / "out")
    assert_refused(Path("/dev/zero"), run, "character device")
    # And as the input itself.
    run = cli("adjust", "/dev/zero", "--out", tmp_path / "out")
    assert_refused(Path("/dev/zero"), run, "character device")
    with pytest.raises(krarup.InputError, match="character device"):
        krarup.read_bal("/dev/zero")


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")
def test_a_fifo_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    folder = demo_copy(tmp_path, control=str(fifo))
    # A read that opened the FIFO would wait for a writer: the timeout fails the test.
    got = api("read_project", folder)
    assert got["file"] == str(fifo)
    assert "it is a named pipe (FIFO), not a regular file" in got["error"]
    run = cli("adjust", folder, "--out", tmp_path / "out")
    assert_refused(fifo, run, "named pipe (FIFO)")
    for function in ("read_bal", "read_project"):
        got = api(function, fifo)
        assert got["file"] == str(fifo) and "FIFO" in got["error"], function
    run = cli("adjust", fifo, "--out", tmp_path / "out")
    assert_refused(fifo, run, "FIFO")
    # A COLMAP file that is a FIFO.
    model = _colmap_text(tmp_path / "model")
    (model / "points3D.txt").unlink()
    os.mkfifo(model / "points3D.txt")
    got = api("read_colmap", model)
    assert got["file"] == str(model / "points3D.txt") and "FIFO" in got["error"]


def test_a_folder_named_as_a_table_is_refused(tmp_path):
    sub = tmp_path / "sub"
    sub.mkdir()
    folder = demo_copy(tmp_path, images=str(sub))
    with pytest.raises(krarup.InputError) as info:
        krarup.read_project(folder)
    assert info.value.file == str(sub)
    assert "it is a directory, not a regular file" in str(info.value)
    run = cli("adjust", folder, "--out", tmp_path / "out")
    assert_refused(sub, run, "directory")


# --- item 11: multi-stream bzip2, byte order marks, COLMAP folders and ids


def test_multi_stream_bzip2_is_read_whole(tmp_path):
    text = (DATA / "dubrovnik-3-7-pre.txt").read_bytes()
    expected = krarup.read_bal(DATA / "dubrovnik-3-7-pre.txt").counts
    cut = text.index(b"\n", len(text) // 2) + 3  # inside a number
    path = tmp_path / "multi.txt.bz2"
    path.write_bytes(bz2.compress(text[:cut]) + bz2.compress(text[cut:]))
    assert krarup.read_bal(path).counts == expected
    assert krarup.read_project(path).counts == expected


def test_byte_order_marks_are_accepted(tmp_path):
    text = (DATA / "dubrovnik-3-7-pre.txt").read_bytes()
    expected = krarup.read_bal(DATA / "dubrovnik-3-7-pre.txt").counts
    bom = "\ufeff".encode()
    (tmp_path / "bom.txt").write_bytes(bom + text)
    (tmp_path / "bom.txt.bz2").write_bytes(bz2.compress(bom + text))
    for name in ("bom.txt", "bom.txt.bz2"):
        assert krarup.read_bal(tmp_path / name).counts == expected, name
    model = _colmap_text(tmp_path / "model")
    for f in model.iterdir():
        f.write_bytes(bom + f.read_bytes())
    assert krarup.read_project(model).counts == _colmap_counts(tmp_path)


CAMERAS = "# c\n1 PINHOLE 100 100 50 50 50 50\n"
IMAGES = "# i\n1 1 0 0 0 0 0 1 1 a.jpg\n1 2 7 3 4 -1\n2 1 0 0 0 0 0 2 1 b.jpg\n1 2 7\n"
POINTS = "7 0 0 5 1 2 3 0.5 1 0 2 0\n"


def _colmap_text(folder: Path, images: str = IMAGES, points: str = POINTS) -> Path:
    folder.mkdir(parents=True)
    (folder / "cameras.txt").write_text(CAMERAS)
    (folder / "images.txt").write_text(images)
    (folder / "points3D.txt").write_text(points)
    return folder


def _colmap_counts(tmp_path: Path) -> dict:
    return krarup.read_colmap(_colmap_text(tmp_path / "reference")).counts


def _colmap_binary(folder: Path, point3d_id: int) -> Path:
    """The model of the text files above, binary, with the first 2D point observing
    `point3d_id` (a signed 64-bit id as COLMAP's writers would store it)."""
    folder.mkdir(parents=True)
    cams = struct.pack("<QIiQQ4d", 1, 1, 1, 100, 100, 50, 50, 50, 50)
    (folder / "cameras.bin").write_bytes(cams)
    images = struct.pack("<Q", 2)
    for image_id, points2d in ((1, [(2, 7, point3d_id), (3, 4, -1)]), (2, [(2, 7, 7)])):
        images += struct.pack("<I7dI", image_id, 1, 0, 0, 0, 0, 0, image_id, 1)
        images += f"{'ab'[image_id - 1]}.jpg".encode() + b"\0"
        images += struct.pack("<Q", len(points2d))
        images += b"".join(struct.pack("<2dq", *p) for p in points2d)
    (folder / "images.bin").write_bytes(images)
    points = struct.pack("<QQ3d3Bd", 1, 7, 0, 0, 5, 1, 2, 3, 0.5)
    points += struct.pack("<Q4I", 2, 1, 0, 2, 0)
    (folder / "points3D.bin").write_bytes(points)
    return folder


@pytest.mark.parametrize("ext", ["bin", "txt"])
def test_colmap_folder_without_cameras_names_the_missing_file(tmp_path, ext):
    model = tmp_path / "sparse"
    if ext == "txt":
        _colmap_text(model)
    else:
        _colmap_binary(model, 7)
    assert krarup.read_project(model).counts == _colmap_counts(tmp_path)
    (model / f"cameras.{ext}").unlink()
    for read in (krarup.read_project, krarup.read_colmap):
        with pytest.raises(krarup.InputError) as info:
            read(model)
        assert info.value.file == str(model)
        assert "taken as a COLMAP model" in str(info.value)
        assert f"cameras.{ext} missing" in str(info.value)
        assert "project file" not in str(info.value)
    run = cli("adjust", model, "--out", tmp_path / "out")
    assert_refused(model, run, "taken as a COLMAP model", f"cameras.{ext} missing")


def test_negative_colmap_point_ids_are_reported_as_written(tmp_path):
    # images.txt: the first 2D point of image 1 observes -5 (line 3 of the file).
    model = _colmap_text(tmp_path / "text", images=IMAGES.replace("1 2 7 3", "1 2 -5 3"))
    with pytest.raises(krarup.InputError) as info:
        krarup.read_colmap(model)
    e = info.value
    assert (Path(e.file).name, e.line, e.field) == ("images.txt", 3, "POINTS2D[0].POINT3D_ID")
    assert "the 3D point id -5 is negative" in str(e)
    run = cli("adjust", model, "--out", tmp_path / "out")
    assert_refused(model / "images.txt", run, "line 3", "POINTS2D[0].POINT3D_ID", "-5")
    # points3D.txt: the point's own id.
    model = _colmap_text(tmp_path / "points", points=POINTS.replace("7 0 0 5", "-5 0 0 5"))
    with pytest.raises(krarup.InputError) as info:
        krarup.read_colmap(model)
    e = info.value
    assert (Path(e.file).name, e.line, e.field) == ("points3D.txt", 1, "POINT3D_ID")
    assert "-5 is negative" in str(e)
    # images.bin: the u64 of -5, reported as -5 with its record.
    model = _colmap_binary(tmp_path / "binary", -5)
    with pytest.raises(krarup.InputError) as info:
        krarup.read_colmap(model)
    e = info.value
    assert (Path(e.file).name, e.field) == ("images.bin", "POINTS2D[0].POINT3D_ID")
    assert "record 1 (byte 8)" in str(e) and "-5 is negative" in str(e)
    assert "18446744073709551611" not in str(e)
    run = cli("adjust", model, "--out", tmp_path / "out")
    assert_refused(model / "images.bin", run, "record 1", "-5 is negative")
