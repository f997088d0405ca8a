"""krarup against DBAT's own reports on the DBAT projects (benchmarks/README.md, "Data").

Reads the PhotoModeler text export (camera, images, 2D measurements in pixels) and the
control-point file of a project, writes it as a krarup project (image coordinates converted to
photo coordinates in mm, orientations left empty so that krarup computes them by resection from
the control, as DBAT's "no-orient" runs do), adjusts it by least squares with the precision
option, and prints krarup's figures next to those of DBAT's report: sigma0 (pixels),
redundancy, numbers of observations and parameters, and the standard deviations of every
projection centre and angle.

    python benchmarks/dbat_compare.py [--data DIR] [--markdown]
"""

from __future__ import annotations

import argparse
import re
import sys
import tarfile
import tempfile
from pathlib import Path

import krarup

sys.path.insert(0, str(Path(__file__).parent))
from data import SOURCES, data_dir  # noqa: E402

PROJECTS = [
    # (name, PhotoModeler export, control file, DBAT report), paths inside the archives
    # and where the approximate orientations come from: krarup's resection from the control
    # (the export's are in another frame), or the export (a planar target: no DLT).
    (
        "sxb w-op0 (Strasbourg aerial, 5 images, control points only)",
        "dbat/data/prague2016/sxb/pmexports/w-op0-no-orient-pmexport.txt",
        "dbat/data/prague2016/sxb/ref/ctrlpts-weighted.txt",
        "dbat/data/prague2016/sxb/dbatexports/w-op0-no-orient-dbatreport.txt",
        "resection",
    ),
    (
        "cam (calibration sheet, 21 images, fixed distortion)",
        "dbat/data/prague2016/cam/pmexports/weighted-no-orient-pmexport.txt",
        "dbat/data/prague2016/cam/ref/ctrlpts-weighted.txt",
        "dbat/data/prague2016/cam/dbatexports/weighted-no-orient-dbatreport.txt",
        "export",
    ),
]


def read_pmexport(path: Path) -> dict:
    """The parts of a PhotoModeler export that the comparison needs."""
    lines = path.read_text().splitlines()
    fields = lines[3].split()
    camera = {
        "c": float(fields[0]),
        "px": float(fields[1]),
        "py": float(fields[2]),
        "width_mm": float(fields[3]),
        "height_mm": float(fields[4]),
        "distortion": [float(v) for v in fields[5:10]],
    }
    width_px = int(lines[1].split()[2])
    camera["pixel"] = camera["width_mm"] / width_px
    images, measurements, orientations = {}, [], {}
    last = None
    for line in lines[5:]:
        f = line.split()
        if len(f) == 2 and f[0].isdigit() and not f[1][0].isdigit():
            images[f[0]] = Path(f[1]).stem
            last = f[0]
        elif len(f) == 7 and f[0] == last and last not in orientations:
            # X0 Y0 Z0 kappa phi omega (degrees), the line after the image's name.
            x, y, z, kappa, phi, omega = (float(v) for v in f[1:])
            orientations[last] = (x, y, z, omega, phi, kappa)
        elif len(f) == 6 and f[0].isdigit() and f[1].isdigit():
            measurements.append((f[0], f[1], float(f[2]), float(f[3]), float(f[4])))
    return {
        "camera": camera,
        "images": images,
        "measurements": measurements,
        "orientations": orientations,
    }


def read_control(path: Path) -> list[tuple[str, float, float, float, float, float, float]]:
    rows = []
    for line in path.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        f = [x.strip() for x in line.split(",")]
        rows.append((f[0], *(float(v) for v in f[2:8])))
    return rows


def write_project(pm: dict, control: list, folder: Path, approximations: str) -> float:
    """The krarup project; returns the pixel size (mm), the unit of sigma0 in pixels."""
    cam = pm["camera"]
    pix = cam["pixel"]
    k1, k2, k3, p1, p2 = cam["distortion"]
    sigma_ref = sorted(m[4] for m in pm["measurements"])[len(pm["measurements"]) // 2] * pix
    folder.mkdir(parents=True)
    sigmas_xy = {(sx, sy) for _, _, sx, sy, sz in [(c[0], c[1], c[4], c[5], c[6]) for c in control]}
    if len(sigmas_xy) != 1 or any(sx != sy for sx, sy in sigmas_xy):
        raise SystemExit("control sigmas must be the same for X and Y")
    (folder / "project.toml").write_text(
        "\n".join(
            [
                'name = "DBAT comparison"',
                'angle_unit = "deg"',
                'image_unit = "mm"',
                f"sigma_image = {sigma_ref!r}",
                "",
                "[files]",
                'images = "images.csv"',
                'observations = "observations.csv"',
                'control = "control.csv"',
                "",
                "[[camera]]",
                'id = "camera1"',
                f"principal_distance = {cam['c']!r}",
                "principal_point = [0.0, 0.0]",
                "",
            ]
        )
    )
    # Orientations empty: krarup computes them by resection from the control.
    lines = ["image,camera,X0,Y0,Z0,omega,phi,kappa"]
    for key, name in pm["images"].items():
        eo = pm["orientations"][key] if approximations == "export" else ("",) * 6
        lines.append(",".join([name, "camera1", *(str(v) for v in eo)]))
    (folder / "images.csv").write_text("\n".join(lines) + "\n")
    obs = ["image,point,x,y,sigma"]
    for image, point, xp, yp, sigma_px in pm["measurements"]:
        # Pixels (x right, y down from the image corner) to photo coordinates in mm about the
        # principal point (y up), corrected with the export's fixed distortion by DBAT's
        # backward model: the correction is a function of the measured point, so this is
        # exact, not an approximation of DBAT's model.
        x = xp * pix - cam["px"]
        y = cam["py"] - yp * pix
        r2 = x * x + y * y
        radial = k1 * r2 + k2 * r2**2 + k3 * r2**3
        x, y = (
            x + x * radial + p1 * (r2 + 2 * x * x) + 2 * p2 * x * y,
            y + y * radial + p2 * (r2 + 2 * y * y) + 2 * p1 * x * y,
        )
        obs.append(f"{pm['images'][image]},{point},{x!r},{y!r},{sigma_px * pix!r}")
    (folder / "observations.csv").write_text("\n".join(obs) + "\n")
    ctl = ["point,X,Y,Z,sigma_xy,sigma_z"]
    ctl += [f"{c[0]},{c[1]!r},{c[2]!r},{c[3]!r},{c[4]!r},{c[6]!r}" for c in control]
    (folder / "control.csv").write_text("\n".join(ctl) + "\n")
    return pix, sigma_ref


def read_report(path: Path) -> dict:
    text = path.read_text()

    def number(label):
        m = re.search(rf"{re.escape(label)}\s*:?\s*([-0-9.eE+]+)", text)
        return float(m.group(1)) if m else None

    out = {
        "sigma0": number("Sigma0:"),
        "sigma0_px": number("Sigma0 (pixels):"),
        "redundancy": number("Redundancy"),
        "parameters": number("Number of params:"),
        "observations": number("Number of observations:"),
        "photos": {},
    }
    for block in re.split(r"\n\s*Photo \d+: ", text)[1:]:
        name = Path(block.split("\n", 1)[0].strip()).stem
        sd = {}
        for key in ("Omega", "Phi", "Kappa", "Xc", "Yc", "Zc"):
            m = re.search(rf"{key}:\s*\n\s*Value:[^\n]*\n\s*Deviation:\s*([-0-9.eE+]+)", block)
            if m:
                sd[key] = float(m.group(1))
        out["photos"][name] = sd
    m = re.search(r"Overall point RMS:\s*([0-9.]+)", text)
    out["point_rms_px"] = float(m.group(1)) if m else None
    m = re.search(r"Mark point residuals:\s*\n\s*Maximum:\s*([0-9.]+)", text)
    out["max_residual_px"] = float(m.group(1)) if m else None
    # Posterior control-point table: id, x, y, z, stdx, stdy, stdz, rays, label.
    out["points"] = {}
    post = re.search(r"Posterior\s*\n\s*id,[^\n]*\n((?:\s*\d+,[^\n]*\n)+)", text)
    if post:
        for line in post.group(1).splitlines():
            f = [x.strip() for x in line.split(",")]
            out["points"][f[0]] = tuple(float(v) for v in f[4:7])
    return out


ARCHIVES = ("dbat-data-subset.tar.bz2", "dbat-reports-prague2016.tar.bz2")


def compare(data: Path, markdown: bool) -> None:
    missing = [a for a in ARCHIVES if not (data / a).is_file()]
    if missing:
        sys.exit(
            f"missing data: {', '.join(missing)} in {data}; fetch them from "
            f"{SOURCES['photogrammetry']} (benchmarks/README.md, 'Data'), or pass --data DIR"
        )
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for archive in ARCHIVES:
            with tarfile.open(data / archive) as tar:
                tar.extractall(tmp, filter="data")
        for name, export, control, report, approximations in PROJECTS:
            pm = read_pmexport(tmp / export)
            folder = tmp / Path(export).stem
            pix, sigma_ref = write_project(pm, read_control(tmp / control), folder, approximations)
            res = krarup.adjust(
                krarup.read_project(folder),
                method="least_squares",
                settings={"precision": "true", "ls_max_iterations": "20"},
            )
            ref = read_report(tmp / report)
            n_obs = len(res.groups["kind"])
            comps = sum(1 if k == "control_z" else 2 for k in res.groups["kind"])
            print(f"\n{name}: krarup status {res.status}, {n_obs} groups")
            rows = [
                ("sigma0", res.sigma0 / sigma_ref, ref["sigma0"]),
                ("sigma0 (px)", res.sigma0 / pix, ref["sigma0_px"]),
                ("redundancy", res.redundancy, ref["redundancy"]),
                ("observations", comps, ref["observations"]),
                ("parameters", comps - res.redundancy, ref["parameters"]),
            ]
            sd = dict(zip(res.images["image"], res.images["sd"]))
            for photo, ref_sd in ref["photos"].items():
                mine = dict(zip(["X0", "Y0", "Z0", "omega", "phi", "kappa"], sd[photo]))
                for ours, theirs in (
                    ("X0", "Xc"),
                    ("Y0", "Yc"),
                    ("Z0", "Zc"),
                    ("omega", "Omega"),
                    ("phi", "Phi"),
                    ("kappa", "Kappa"),
                ):
                    if theirs in ref_sd:
                        rows.append((f"sd {ours} {photo}", mine[ours], ref_sd[theirs]))
            image = [g for g, k in enumerate(res.groups["kind"]) if k == "image"]
            v = res.v[image, :2] / pix
            norms = (v**2).sum(axis=1) ** 0.5
            rms = float((v**2).sum(axis=1).mean() ** 0.5)
            rows.append(("point RMS (px)", rms, ref["point_rms_px"]))
            rows.append(("largest residual (px)", float(norms.max()), ref["max_residual_px"]))
            psd = dict(zip(res.points["point"], res.points["sd"]))
            for point, ref_sd in ref["points"].items():
                for axis, mine, theirs in zip("XYZ", psd[point], ref_sd):
                    rows.append((f"sd {axis} point {point}", float(mine), theirs))
            sd_ratios = [k / d for label, k, d in rows if label.startswith("sd ") and d]
            danish = krarup.adjust(krarup.read_project(folder))
            print(
                f"  {len(sd_ratios)} standard deviations: krarup / DBAT from "
                f"{min(sd_ratios):.4f} to {max(sd_ratios):.4f} (DBAT prints 3 digits)"
            )
            print(
                f"  krarup danish (not in DBAT): status {danish.status}, sigma0 "
                f"{danish.sigma0 / sigma_ref:.6g}, gross errors {len(danish.gross_errors)}: "
                + ", ".join(
                    f"{g['kind']} {g['image'] or ''} {g['point']} (u {g['u']:.1f})"
                    for g in danish.gross_errors[:6]
                )
            )
            if markdown:
                print("| quantity | krarup | DBAT | krarup / DBAT |")
                print("|---|---:|---:|---:|")
            for label, k, d in rows:
                ratio = k / d if d else float("nan")
                if markdown:
                    print(f"| {label} | {k:.6g} | {d:.6g} | {ratio:.4f} |")
                else:
                    print(f"  {label:<22} krarup {k:12.6g}   DBAT {d:12.6g}   ratio {ratio:.4f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = data_dir("photogrammetry")
    parser.add_argument("--data", type=Path, default=default, help="the two DBAT archives")
    parser.add_argument("--markdown", action="store_true", help="print Markdown tables")
    args = parser.parse_args()
    compare(args.data, args.markdown)


if __name__ == "__main__":
    main()
