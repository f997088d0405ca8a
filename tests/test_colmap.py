"""COLMAP sparse models: reading text and binary, least squares, the Danish method, export,
errors. The models are written here by the test's own writer, independently of the engine."""

import math
import struct
from pathlib import Path

import numpy as np
import pytest

import krarup
from krarup.cli import main

NO_POINT = 2**64 - 1


def quat_matrix(q):
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def project(camera, q, t, x):
    """COLMAP's projection (camera looks down +z) for the models used here."""
    model, params = camera["model"], camera["params"]
    p = quat_matrix(q) @ x + t
    u, v = p[0] / p[2], p[1] / p[2]
    r2 = u * u + v * v
    if model == "SIMPLE_RADIAL":
        f, cx, cy, k = params
        d = 1 + k * r2
        return np.array([f * u * d + cx, f * v * d + cy])
    fx, fy, cx, cy = params
    return np.array([fx * u + cx, fy * v + cy])


def synthetic_model(seed=0, noise=0.5, outliers=(), points=150):
    """8 images (two cameras) around `points` points; every point seen in every image; one 2D point
    per image without a 3D point. Returns the model (perturbed starting values) as dicts and
    the list of observations (image index, point index) in group order."""
    rng = np.random.default_rng(seed)
    cameras = [
        {
            "id": 1,
            "model": "SIMPLE_RADIAL",
            "width": 800,
            "height": 600,
            "params": [800.0, 400.0, 300.0, -0.03],
        },
        {
            "id": 5,
            "model": "PINHOLE",
            "width": 640,
            "height": 480,
            "params": [700.0, 705.0, 320.0, 240.0],
        },
    ]
    pts = rng.uniform(-1, 1, (points, 3))
    images, obs = [], []
    for i in range(8):
        a = -0.4 + 0.8 * i / 7
        # rotation about y by a; camera centre 6 units from the origin on its optical axis
        q = np.array([math.cos(a / 2), 0.0, math.sin(a / 2), 0.0])
        if i == 3:
            q = -q  # the same rotation: the other hemisphere must survive export
        t = np.array([0.0, 0.0, 6.0])
        camera = cameras[i % 2]
        points2d = [([1.5, 2.5], None)]
        for j, x in enumerate(pts):
            xy = project(camera, q, t, x) + rng.normal(0, noise, 2)
            obs.append((i, j))
            points2d.append((list(xy), 1000 + 3 * j))
        images.append(
            {
                "id": 20 + i,
                "q": q,
                "t": t,
                "camera": camera["id"],
                "name": f"img_{i:02d}.jpg",
                "points2d": points2d,
            }
        )
    for k, size in outliers:
        i, j = obs[k]
        xy, pid = images[i]["points2d"][1 + j]
        images[i]["points2d"][1 + j] = ([xy[0] + size, xy[1] - size], pid)
    # Starting values: perturbed poses and points.
    for im in images:
        w = rng.normal(0, 2e-3, 3)
        dq = np.r_[1.0, 0.5 * w]
        q = im["q"]
        im["q"] = np.array(
            [
                dq[0] * q[0] - dq[1:] @ q[1:],
                *(dq[0] * q[1:] + q[0] * dq[1:] + np.cross(dq[1:], q[1:])),
            ]
        )
        im["q"] /= np.linalg.norm(im["q"])
        im["t"] = im["t"] + rng.normal(0, 0.01, 3)
    points = []
    for j, x in enumerate(pts + rng.normal(0, 0.02, pts.shape)):
        track = [(images[i]["id"], 1 + j) for i in range(8)]
        points.append(
            {"id": 1000 + 3 * j, "xyz": x, "rgb": (j % 256, 7, 200), "error": 0.5, "track": track}
        )
    return {"cameras": cameras, "images": images, "points": points}, obs


def write_text(folder: Path, m):
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list"]
    for c in m["cameras"]:
        lines.append(
            " ".join(
                [str(c["id"]), c["model"], str(c["width"]), str(c["height"])]
                + [repr(float(v)) for v in c["params"]]
            )
        )
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, ..."]
    for im in m["images"]:
        vals = [repr(float(v)) for v in [*im["q"], *im["t"]]]
        lines.append(" ".join([str(im["id"]), *vals, str(im["camera"]), im["name"]]))
        lines.append(
            " ".join(
                f"{float(x)!r} {float(y)!r} {-1 if p is None else p}"
                for (x, y), p in im["points2d"]
            )
        )
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    lines = ["# 3D point list"]
    for p in m["points"]:
        lines.append(
            " ".join(
                [
                    str(p["id"]),
                    *(repr(float(v)) for v in p["xyz"]),
                    *(str(c) for c in p["rgb"]),
                    repr(float(p["error"])),
                    *(f"{i} {k}" for i, k in p["track"]),
                ]
            )
        )
    (folder / "points3D.txt").write_text("\n".join(lines) + "\n")
    return folder


MODEL_IDS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "RADIAL": 3, "OPENCV": 4}


def write_binary(folder: Path, m):
    folder.mkdir(parents=True, exist_ok=True)
    b = struct.pack("<Q", len(m["cameras"]))
    for c in m["cameras"]:
        b += struct.pack("<IiQQ", c["id"], MODEL_IDS[c["model"]], c["width"], c["height"])
        b += struct.pack(f"<{len(c['params'])}d", *c["params"])
    (folder / "cameras.bin").write_bytes(b)
    b = struct.pack("<Q", len(m["images"]))
    for im in m["images"]:
        b += struct.pack("<I4d3dI", im["id"], *im["q"], *im["t"], im["camera"])
        b += im["name"].encode() + b"\0" + struct.pack("<Q", len(im["points2d"]))
        for (x, y), p in im["points2d"]:
            b += struct.pack("<ddQ", x, y, NO_POINT if p is None else p)
    (folder / "images.bin").write_bytes(b)
    b = struct.pack("<Q", len(m["points"]))
    for p in m["points"]:
        b += struct.pack("<Q3d3BdQ", p["id"], *p["xyz"], *p["rgb"], p["error"], len(p["track"]))
        for i, k in p["track"]:
            b += struct.pack("<II", i, k)
    (folder / "points3D.bin").write_bytes(b)
    return folder


def read_text(folder: Path):
    """The test's own reader of the text files krarup exports."""

    def data(name):
        return [ln for ln in (folder / name).read_text().splitlines() if not ln.startswith("#")]

    cams = []
    for ln in data("cameras.txt"):
        f = ln.split()
        cams.append(
            {
                "id": int(f[0]),
                "model": f[1],
                "width": int(f[2]),
                "height": int(f[3]),
                "params": [float(v) for v in f[4:]],
            }
        )
    lines = data("images.txt")
    images = []
    for head, pts in zip(lines[0::2], lines[1::2], strict=True):
        f = head.split()
        tok = pts.split()
        p2d = [((float(tok[k]), float(tok[k + 1])), int(tok[k + 2])) for k in range(0, len(tok), 3)]
        images.append(
            {
                "id": int(f[0]),
                "qt": [float(v) for v in f[1:8]],
                "camera": int(f[8]),
                "name": " ".join(f[9:]),
                "points2d": p2d,
            }
        )
    points = []
    for ln in data("points3D.txt"):
        f = ln.split()
        points.append(
            {
                "id": int(f[0]),
                "xyz": [float(v) for v in f[1:4]],
                "rgb": tuple(int(v) for v in f[4:7]),
                "error": float(f[7]),
                "track": [(int(f[k]), int(f[k + 1])) for k in range(8, len(f), 2)],
            }
        )
    return cams, images, points


def read_binary(folder: Path):
    """The test's own reader of the binary files krarup exports."""
    names = {v: k for k, v in MODEL_IDS.items()}
    sizes = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}

    def take(buf, fmt):
        vals = struct.unpack_from(fmt, buf[0], buf[1])
        buf[1] += struct.calcsize(fmt)
        return vals

    buf = [(folder / "cameras.bin").read_bytes(), 0]
    cams = []
    for _ in range(take(buf, "<Q")[0]):
        cid, mid, w, h = take(buf, "<IiQQ")
        model = names[mid]
        cams.append(
            {
                "id": cid,
                "model": model,
                "width": w,
                "height": h,
                "params": list(take(buf, f"<{sizes[model]}d")),
            }
        )
    assert buf[1] == len(buf[0])
    buf = [(folder / "images.bin").read_bytes(), 0]
    images = []
    for _ in range(take(buf, "<Q")[0]):
        iid, *qt, cam = take(buf, "<I7dI")
        end = buf[0].index(b"\0", buf[1])
        name = buf[0][buf[1] : end].decode()
        buf[1] = end + 1
        p2d = []
        for _ in range(take(buf, "<Q")[0]):
            x, y, pid = take(buf, "<ddQ")
            p2d.append(((x, y), -1 if pid == NO_POINT else pid))
        images.append({"id": iid, "qt": qt, "camera": cam, "name": name, "points2d": p2d})
    assert buf[1] == len(buf[0])
    buf = [(folder / "points3D.bin").read_bytes(), 0]
    points = []
    for _ in range(take(buf, "<Q")[0]):
        pid, x, y, z, r, g, b, err, n = take(buf, "<Q3d3BdQ")
        track = [take(buf, "<II") for _ in range(n)]
        points.append({"id": pid, "xyz": [x, y, z], "rgb": (r, g, b), "error": err, "track": track})
    assert buf[1] == len(buf[0])
    return cams, images, points


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The clean model in text and binary."""
    m, obs = synthetic_model()
    root = tmp_path_factory.mktemp("colmap")
    return m, obs, write_text(root / "text" / "sparse" / "0", m), write_binary(root / "bin", m)


def test_read_detects_text_and_binary(clean):
    m, obs, text, binary = clean
    for folder in (text, binary):
        project = krarup.read_project(folder)
        assert project.format == "colmap"
        assert project.counts["images"] == 8 and project.counts["points"] == 150
        assert project.counts["image_observations"] == len(obs) == 1200
        assert project.counts["cameras"] == 2
    assert krarup.read_project(text).name == "sparse/0"
    assert krarup.read_project(binary / "images.bin").format == "colmap"


def test_least_squares_reaches_the_noise_level_text_and_binary_agree(clean):
    m, obs, text, binary = clean
    results = [krarup.adjust(f, method="least_squares") for f in (text, binary)]
    r = results[0]
    assert r.status == "converged"
    n = 2 * len(obs)
    u = 8 * 6 + 150 * 3 - 7
    assert r.redundancy == n - u
    # E[2 cost] = (n - u) sigma^2 for sigma = 0.5 px
    assert r.cost == pytest.approx(0.5 * (n - u) * 0.25, rel=0.15)
    assert r.sigma0 == pytest.approx(0.5, rel=0.1)
    b = results[1]
    assert b.cost == pytest.approx(r.cost, rel=1e-9)
    assert b.sigma0 == pytest.approx(r.sigma0, rel=1e-9)
    assert len(b.trace) == len(r.trace)
    np.testing.assert_allclose(b.images["orientation"], r.images["orientation"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.points["xyz"], r.points["xyz"], rtol=0, atol=1e-9)
    assert r.groups["image"][1] == "img_00.jpg" and r.groups["point"][1] == "1003"
    assert r.images["columns"] == ["qw", "qx", "qy", "qz", "tx", "ty", "tz"]
    assert r.images["image"] == [f"img_{i:02d}.jpg" for i in range(8)]
    assert r.points["point"][:2] == ["1000", "1003"]


def test_danish_method_flags_the_outliers_in_both_formats(tmp_path):
    planted = [(5, 25.0), (170, -30.0), (333, 20.0), (700, 40.0), (1111, 15.0)]
    m, obs = synthetic_model(seed=1, outliers=planted)
    flags = []
    for folder in (write_text(tmp_path / "t", m), write_binary(tmp_path / "b", m)):
        ls = krarup.adjust(folder, method="least_squares")
        danish = krarup.adjust(folder, method="danish")
        assert danish.status == "converged"
        assert ls.sigma0 > 2 * danish.sigma0
        assert danish.sigma0 == pytest.approx(0.5, rel=0.15)
        flagged = set(np.flatnonzero(danish.gross))
        assert {k for k, _ in planted} <= flagged
        assert len(flagged) <= len(planted) + 2
        assert danish.cost_kept < danish.cost
        # Reprojection RMS of the kept observations: the simulated 0.5 px per coordinate.
        kept = (danish.v[~danish.gross] ** 2).sum(axis=1)
        assert danish.rms_kept == pytest.approx(np.sqrt(kept.mean()), rel=1e-12)
        assert danish.rms_kept == pytest.approx(0.5 * np.sqrt(2.0), rel=0.15)
        g = danish.gross_errors[0]
        assert g["image"].startswith("img_") and int(g["point"]) % 3 == 1
        flags.append(flagged)
    assert flags[0] == flags[1]


@pytest.mark.parametrize("fmt", ["text", "binary"])
def test_export_round_trip_is_lossless(clean, tmp_path, fmt):
    m, obs, text, binary = clean
    folder = text if fmt == "text" else binary
    result = krarup.adjust(folder, method="least_squares")
    out = tmp_path / "adjusted"
    result.export(out)
    ext = "txt" if fmt == "text" else "bin"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        f"{s}.{ext}" for s in ("cameras", "images", "points3D")
    )
    # Never over the input files.
    with pytest.raises(krarup.OutputError):
        result.export(folder)
    cams, images, points = (read_text if fmt == "text" else read_binary)(out)
    assert [c["id"] for c in cams] == [1, 5]
    assert [(c["model"], c["width"], c["height"], c["params"]) for c in cams] == [
        (c["model"], c["width"], c["height"], c["params"]) for c in m["cameras"]
    ]
    for im, src in zip(images, m["images"], strict=True):
        assert (im["id"], im["camera"], im["name"]) == (src["id"], src["camera"], src["name"])
        assert im["points2d"] == [
            ((float(x), float(y)), -1 if p is None else p) for (x, y), p in src["points2d"]
        ]
        # the quaternion keeps the hemisphere of the input
        assert np.dot(im["qt"][:4], src["q"]) > 0
    for p, src in zip(points, m["points"], strict=True):
        assert (p["id"], p["rgb"], p["track"]) == (src["id"], src["rgb"], src["track"])
        assert 0 < p["error"] < 3  # the mean reprojection error of the adjusted track
    # The adjusted values to the last bit.
    assert np.array_equal(np.array([im["qt"] for im in images]), result.images["orientation"])
    assert np.array_equal(np.array([p["xyz"] for p in points]), result.points["xyz"])
    # Adjusting the export again changes nothing.
    again = krarup.adjust(out, method="least_squares")
    assert again.cost == pytest.approx(result.cost, rel=1e-6)
    assert len(again.trace) <= 2


def test_command_line_adjusts_and_exports(clean, tmp_path, capsys):
    m, obs, text, binary = clean
    code = main(
        [
            "adjust",
            str(binary),
            "--out",
            str(tmp_path / "res"),
            "--method",
            "danish",
            "--export",
            str(tmp_path / "exp"),
            "--quiet",
        ]
    )
    assert code == 0
    assert (tmp_path / "res" / "summary.json").is_file()
    assert (tmp_path / "exp" / "images.bin").is_file()
    assert krarup.read_project(tmp_path / "exp").counts["image_observations"] == 1200
    assert "status: converged" in capsys.readouterr().out


def test_bad_text_names_file_and_line(clean, tmp_path):
    m, obs, text, binary = clean
    bad = write_text(tmp_path / "bad", m)
    lines = (bad / "images.txt").read_text().splitlines()
    # line 4 is the POINTS2D line of the first image: break its second 2D point's y
    tok = lines[3].split()
    tok[4] = "oops"
    lines[3] = " ".join(tok)
    (bad / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(krarup.InputError) as info:
        krarup.read_project(bad)
    assert info.value.line == 4 and info.value.field == "POINTS2D[1].Y"
    assert "images.txt" in str(info.value) and info.value.file.endswith("images.txt")
    # an unsupported camera model names the camera
    (bad / "cameras.txt").write_text("# c\n1 FULL_OPENCV 8 8 1 1 1 1 0 0 0 0 0 0 0 0\n")
    with pytest.raises(krarup.InputError) as info:
        krarup.read_project(bad)
    assert (
        info.value.line == 2 and "camera 1" in str(info.value) and "FULL_OPENCV" in str(info.value)
    )


def test_bad_binary_names_file_and_record(clean, tmp_path):
    m, obs, text, binary = clean
    bad = write_binary(tmp_path / "bad", m)
    data = (bad / "points3D.bin").read_bytes()
    (bad / "points3D.bin").write_bytes(data[:-5])
    with pytest.raises(krarup.InputError) as info:
        krarup.read_project(bad)
    msg = str(info.value)
    assert "points3D.bin" in msg and "record 150" in msg and "ends early" in msg
    assert info.value.field == "TRACK[7].IMAGE_ID" or info.value.field == "TRACK[7].POINT2D_IDX"
    # a track that disagrees with the images
    p = m["points"][0]
    p2 = dict(p, track=p["track"][:-1])
    m2 = dict(m, points=[p2, *m["points"][1:]])
    bad2 = write_binary(tmp_path / "bad2", m2)
    with pytest.raises(krarup.InputError) as info:
        krarup.read_project(bad2)
    assert "record 1 " in str(info.value) and info.value.field == "TRACK"


def test_intrinsics_results_do_not_depend_on_the_thread_count(tmp_path):
    # 2,500 points: the border of the free intrinsics is summed in several chunks of points.
    m, _ = synthetic_model(seed=6, points=2500, outliers=[(10, 40.0), (9000, -30.0)])
    m["cameras"][0]["params"] = [816.0, 400.0, 300.0, -0.01]
    folder = write_text(tmp_path / "sparse", m)
    settings = {"intrinsics": "all"}
    one, two = (
        krarup.adjust(folder, method="danish", settings=settings, threads=t) for t in (1, 2)
    )
    assert one.status == two.status
    assert one.cost == two.cost
    assert np.array_equal(one.p, two.p)
    assert np.array_equal(one.points["xyz"], two.points["xyz"])
    assert [c["value"] for c in one.cameras] == [c["value"] for c in two.cameras]


def test_intrinsics_on_request_are_estimated(tmp_path):
    m, obs = synthetic_model(seed=4)
    m["cameras"][0]["params"] = [816.0, 400.0, 300.0, -0.01]  # f +2 %, k off
    m["cameras"][1]["params"] = [690.0, 712.0, 320.0, 240.0]
    folder = write_text(tmp_path / "sparse", m)
    fixed = krarup.adjust(folder, method="least_squares")
    free = krarup.adjust(
        folder, method="least_squares", settings={"intrinsics": "focal_and_distortion"}
    )
    assert free.status == "converged"
    assert fixed.sigma0 > 1.3 * free.sigma0
    assert free.sigma0 == pytest.approx(0.5, rel=0.1)
    # Two cameras: f, k of SIMPLE_RADIAL and fx, fy of PINHOLE are four more unknowns.
    assert free.redundancy == fixed.redundancy - 4
    est = {(e["camera"], e["parameter"]): e for e in free.cameras}
    assert set(est) == {("1", "f"), ("1", "k"), ("5", "fx"), ("5", "fy")}
    for key, want in {
        ("1", "f"): 800.0,
        ("1", "k"): -0.03,
        ("5", "fx"): 700.0,
        ("5", "fy"): 705.0,
    }.items():
        e = est[key]
        assert abs(e["value"] - want) < 5 * e["sd"] + 1e-9, (key, e)
    # The export carries the estimated intrinsics.
    out = tmp_path / "exported"
    free.export(out)
    cams, _, _ = read_text(out)
    assert cams[0]["params"][0] == pytest.approx(est[("1", "f")]["value"], rel=1e-12)


def test_intrinsics_inexact_reweighting_steps_find_what_exact_steps_find(tmp_path):
    """With intrinsics free the reduced system has a border; the reweighting steps still run
    inexactly (conjugate gradients over the images' and the shared parameters). Forming every
    step instead must flag the same observations, give the same sigma0 and the same
    intrinsics to well within their standard deviations, and the same standard deviations
    (formed once more for the last step's weights). Focal lengths and distortion: this
    geometry determines them well (the principal points it hardly does, and the standard
    deviations of such near-singular parameters follow the damping of the last step)."""
    planted = [(5, 25.0), (170, -30.0), (333, 20.0), (700, 40.0)]
    m, _ = synthetic_model(seed=3, outliers=planted)
    m["cameras"][0]["params"] = [816.0, 400.0, 300.0, -0.01]
    folder = write_text(tmp_path / "sparse", m)
    settings = {"intrinsics": "focal_and_distortion"}
    inexact = krarup.adjust(folder, method="danish", settings=settings)
    exact = krarup.adjust(
        folder, method="danish", settings={**settings, "reweighting_tolerance": 0.0}
    )
    reweighting = sum(t["phase"] != "least_squares" for t in inexact.trace)
    assert 0 < inexact.timings["inexact_steps"] <= reweighting
    assert exact.timings["inexact_steps"] == 0
    assert inexact.status == exact.status == "converged"
    assert np.array_equal(inexact.gross, exact.gross)
    assert {k for k, _ in planted} <= set(np.flatnonzero(inexact.gross))
    assert inexact.sigma0 == pytest.approx(exact.sigma0, rel=1e-3)
    assert len(inexact.cameras) == len(exact.cameras) == 4
    for a, b in zip(inexact.cameras, exact.cameras):
        assert (a["camera"], a["parameter"]) == (b["camera"], b["parameter"])
        assert abs(a["value"] - b["value"]) < 0.01 * b["sd"], (a, b)
        assert a["sd"] == pytest.approx(b["sd"], rel=1e-3), (a, b)


def test_a_point_seen_once_names_the_point_and_the_model(tmp_path):
    m, _ = synthetic_model(seed=3)
    first = m["points"][0]
    first["track"] = first["track"][:1]
    for im in m["images"][1:]:
        xy, _ = im["points2d"][1]
        im["points2d"][1] = (xy, None)
    folder = write_text(tmp_path / "one_ray", m)
    with pytest.raises(krarup.GeometryError) as e:
        krarup.adjust(folder, method="least_squares")
    assert str(e.value).startswith(f"{folder}: point {first['id']} is observed in one image only")
