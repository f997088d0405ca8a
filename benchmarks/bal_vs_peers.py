"""Benchmark: krarup against Ceres and scipy on "Bundle Adjustment in the Large" problems.

For each BAL problem (default: the three real problems found by benchmarks/data.py) and each
thread count (default 1 and 2), the program runs one solver after another, each in a fresh
child process started with ``multiprocessing``'s spawn method, and measures:

* krarup least squares: ``krarup.read_bal(path)``, then ``krarup.adjust(project,
  method="least_squares", threads=T)``, once with the default linear solver and once each with
  ``settings={"linear_solver": "dense"}`` and ``{"linear_solver": "sparse"}``. It reads
  ``result.cost`` (0.5 * sum of squared pixel residuals over all image observations at the
  final estimate), ``len(result.trace)`` (iterations) and ``result.status``.
* Ceres 2.2 through pyceres.solve, on the problem that pycolmap's C++ bundle adjuster builds
  (autodiff reprojection cost, no Python callback), with SPARSE_SCHUR and DENSE_SCHUR and
  ``num_threads = T``. Every BAL camera becomes its own COLMAP camera of model RADIAL with
  params [f, 0, 0, k1, k2] (principal point held constant), and its pose is
  ``diag(1, -1, -1) [R | t]`` with the observed y negated: COLMAP looks down +Z, BAL down -Z
  (p = -P / P.z), so the residuals are BAL's, up to the sign of y. All nine camera parameters
  and all points are free; the rotation is a unit quaternion on Ceres's quaternion manifold
  instead of BAL's angle-axis (same model, different update). Loss: trivial. Solver options:
  Ceres's defaults (Levenberg-Marquardt, function tolerance 1e-6, gradient tolerance 1e-10,
  parameter tolerance 1e-8) with at most 100 iterations.
* scipy.optimize.least_squares (method "trf", sparse finite-difference Jacobian from
  ``jac_sparsity``, ``x_scale="jac"``, ``ftol`` 1e-6 like Ceres's function tolerance, the rest
  default) with the BAL model in numpy, on the problem with the fewest observations only
  (``--skip-scipy`` leaves it out). It runs single-threaded (OPENBLAS_NUM_THREADS=1), once per
  problem, after the others, to its own convergence (about 5 min on Ladybug). A callback notes
  when its cost first falls to 1.001 x the lowest final cost of Ceres and of krarup on that
  problem. It is compared with krarup at every thread count.
* Robust runs: ``krarup.adjust(method="danish")`` (``result.cost_kept``: 0.5 * sum r^2 over the
  observation groups not flagged as gross; ``result.gross.sum()``: flagged groups) against
  Ceres with Cauchy and Huber loss at scales 1 and 2 px (SPARSE_SCHUR by default). For Ceres an
  observation is counted as rejected when the norm of its 2-vector residual at the final
  estimate is at least 3 x scale; the kept cost is 0.5 * sum r^2 over the others. When krarup
  ran, Ceres's rejections are also counted at krarup's own bound: sqrt(2) * u_flag * sigma0
  of krarup's Danish result, where p_soft(u_flag) = flag_below (the norm of a 2-vector is
  sqrt(2) times krarup's group residual).

The final cost of every peer is recomputed here with the BAL model in numpy on ALL
observations. Ceres's own objective differs: COLMAP's cost gives a zero residual to a point
behind the camera (31 observations of Ladybug 49 at the start), and the BAL residual does not.
So on Ladybug Ceres minimises the cost of the observations in front (13308.5 at its end) while
the 31 behind the camera drift to 436.2, and its all-observation cost, 13744.7, is about 3 %
above the least-squares minimum that a solver of the full BAL objective approaches.
krarup's cost is checked the same way: its adjusted cameras and points, written by
``result.export``, are put through this program's BAL model ("check" in the notes: the relative
difference to ``result.cost`` and ``result.cost_kept``). As a check of the model mapping, each
Ceres row also compares Ceres's initial and final
objective with this program's BAL cost (or robust cost) over the observations in front of the
camera; the relative difference should be ~1e-12.

"iter" is the number of accepted steps: ``len(result.trace)`` for krarup, Ceres's successful
steps less its iteration 0, scipy's Jacobian evaluations less the first; the steps tried
(accepted or not) are in the notes and the JSON.

Timings are the wall time of the solve call alone (``krarup.adjust``, ``pyceres.solve``,
``least_squares``), best of ``--repeat`` runs; the set-up (reading the file, building the
COLMAP reconstruction and the Ceres problem, the sparsity pattern) is shown apart. Peak memory
is the increase of the child's resident set during the solve: just before the solve the
kernel's peak mark is reset to the current resident set (``/proc/self/clear_refs`` = 5), and
after it ``VmHWM - VmRSS(before)`` is read from ``/proc/self/status``; where the reset is not
allowed it falls back to ``ru_maxrss - VmRSS(before)``, an upper bound, and says so. Ratios
are to krarup least squares (default linear solver) at the same thread count: time ratio =
solver time / krarup time, cost = solver cost / krarup cost - 1 in %.

Goals, printed as met / not met: krarup reaches Ceres's final cost within 0.1 % (krarup cost
<= 1.001 x Ceres cost) in at most half Ceres's wall time with the same threads (against the
faster of SPARSE_SCHUR and DENSE_SCHUR); krarup is at least 100 x faster than scipy; and the
whole Danish schedule takes at most 1.5 x krarup's own least-squares time (the fastest of its
least-squares rows, which solve the same problem, so that one slow measurement cannot flatter
the ratio).

While krarup has no BAL reader (``hasattr(krarup, "read_bal")`` is False) its rows are shown
as "n/a (krarup has no BAL reader yet)" and the peers still run.

    python benchmarks/bal_vs_peers.py [--problems FILE ...] [--threads 1 2] [--repeat N]
        [--json OUT] [--skip-scipy] [--scipy-ftol 1e-6]
        [--robust-solver SPARSE_SCHUR] [--krarup-set KEY=VALUE ...]
"""

from __future__ import annotations

import os

# the peers' BLAS (numpy, scipy) single-threaded; set before numpy is imported (the spawned
# children inherit the environment)
os.environ["OPENBLAS_NUM_THREADS"] = "1"

import argparse
import bz2
import datetime
import gc
import gzip
import json
import math
import multiprocessing
import platform
import resource
import shlex
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).parent))
from data import SOURCES, data_dir  # noqa: E402

DATA_DIR = data_dir("bal")
NICKNAMES = {
    "problem-49-7776-pre": "Ladybug",
    "problem-21-11315-pre": "Trafalgar",
    "problem-16-22106-pre": "Dubrovnik",
}
CERES_SOLVERS = ("SPARSE_SCHUR", "DENSE_SCHUR")
CERES_MAX_ITERATIONS = 100
ROBUST_LOSSES = (("cauchy", 1.0), ("cauchy", 2.0), ("huber", 1.0), ("huber", 2.0))
REJECT_FACTOR = 3.0  # a Ceres observation counts as rejected when |r| >= 3 x loss scale
KRARUP_SOLVERS = ("auto", "dense", "sparse")
GOAL_COST = 0.001  # krarup within 0.1 % of Ceres's final cost ...
GOAL_TIME = 0.5  # ... in at most half of Ceres's time
GOAL_SCIPY = 100.0  # krarup at least 100 x faster than scipy
GOAL_DANISH = 1.5  # whole Danish schedule <= 1.5 x krarup's least squares
NO_READER = "n/a (krarup has no BAL reader yet)"
FLIP = np.diag([1.0, -1.0, -1.0])  # BAL camera frame (looks down -Z) <-> COLMAP's (+Z)


# --------------------------------------------------------------------------------------------
# BAL problems and the BAL camera model in numpy


@dataclass
class BalProblem:
    """A BAL problem as arrays: cameras (n, 9), points (m, 3), observations (k, 2)."""

    path: str
    cameras: np.ndarray  # rx ry rz (angle-axis), tx ty tz, f, k1, k2
    points: np.ndarray
    camera_index: np.ndarray
    point_index: np.ndarray
    observed: np.ndarray  # pixels, BAL's image frame

    @property
    def name(self) -> str:
        stem = Path(self.path).name
        for suffix in (".bz2", ".gz", ".txt"):
            stem = stem.removesuffix(suffix)
        return stem

    @property
    def label(self) -> str:
        nick = NICKNAMES.get(self.name)
        return f"{self.name} ({nick})" if nick else self.name

    @property
    def counts(self) -> dict:
        return {
            "cameras": len(self.cameras),
            "points": len(self.points),
            "observations": len(self.observed),
        }


def load_bal(path: str | Path) -> BalProblem:
    """Read a BAL text file (plain, .bz2 or .gz)."""
    path = str(path)
    opener = bz2.open if path.endswith(".bz2") else gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as fh:
        header = fh.readline().split()
        n_cam, n_pt, n_obs = (int(v) for v in header[:3])
        values = np.array(fh.read().split(), dtype=np.float64)
    expected = 4 * n_obs + 9 * n_cam + 3 * n_pt
    if values.size != expected:
        raise ValueError(f"{path}: {values.size} numbers after the header, expected {expected}")
    obs = values[: 4 * n_obs].reshape(n_obs, 4)
    cams = values[4 * n_obs : 4 * n_obs + 9 * n_cam].reshape(n_cam, 9)
    pts = values[4 * n_obs + 9 * n_cam :].reshape(n_pt, 3)
    return BalProblem(
        path=path,
        cameras=cams.copy(),
        points=pts.copy(),
        camera_index=obs[:, 0].astype(np.int64),
        point_index=obs[:, 1].astype(np.int64),
        observed=obs[:, 2:4].copy(),
    )


def bal_residuals(
    prob: BalProblem, cameras: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel residuals (computed - observed, (k, 2)) and the camera-frame z of each observation.

    BAL: P = R X + t, p = -P.xy / P.z, pixel = f (1 + k1 |p|^2 + k2 |p|^4) p. The point is in
    front of the camera when P.z < 0.
    """
    rot = Rotation.from_rotvec(cameras[:, :3]).as_matrix()
    ci = prob.camera_index
    cam_pts = np.einsum("kij,kj->ki", rot[ci], points[prob.point_index]) + cameras[ci, 3:6]
    z = cam_pts[:, 2]
    p = -cam_pts[:, :2] / z[:, None]
    r2 = np.einsum("ki,ki->k", p, p)
    f, k1, k2 = cameras[ci, 6], cameras[ci, 7], cameras[ci, 8]
    pixel = (f * (1.0 + r2 * (k1 + k2 * r2)))[:, None] * p
    return pixel - prob.observed, z


def squared_norms(res: np.ndarray) -> np.ndarray:
    return np.einsum("ki,ki->k", res, res)


def robust_rho(s: np.ndarray, loss: str, scale: float) -> np.ndarray:
    """Ceres's loss rho(s) of a squared residual norm s (Ceres's cost is 0.5 sum rho)."""
    b = scale * scale
    if loss == "trivial":
        return s
    if loss == "cauchy":
        return b * np.log1p(s / b)
    if loss == "huber":
        root = np.sqrt(s)
        return np.where(s <= b, s, 2.0 * scale * root - b)
    raise ValueError(f"unknown loss {loss!r}")


def cost_summary(prob: BalProblem, cameras: np.ndarray, points: np.ndarray) -> dict:
    """BAL cost on all observations, and the facts about points behind the camera."""
    res, z = bal_residuals(prob, cameras, points)
    s = squared_norms(res)
    behind = z >= 0.0
    return {
        "cost": 0.5 * float(s.sum()),
        "rms_px": math.sqrt(float(s.mean())),
        "median_px": float(np.median(np.sqrt(s))),
        "behind_camera": int(behind.sum()),
        "cost_behind_camera": 0.5 * float(s[behind].sum()),
    }


# --------------------------------------------------------------------------------------------
# measuring in a child process


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


class PeakWindow:
    """Peak resident-set increase over a stretch of code, MiB (Linux)."""

    def __enter__(self) -> PeakWindow:
        gc.collect()
        try:
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")  # reset VmHWM to the current VmRSS
            self.method = "VmHWM after reset - VmRSS before"
        except OSError:
            self.method = "ru_maxrss - VmRSS before (upper bound: no peak reset)"
        self.start_kib = _status_kib("VmRSS")
        return self

    def __exit__(self, *exc) -> None:
        if self.method.startswith("VmHWM"):
            peak = _status_kib("VmHWM")
        else:
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        self.mib = max(0, peak - self.start_kib) / 1024


def timed_runs(repeat: int, run) -> tuple[object, float, float, str]:
    """Call ``run()`` ``repeat`` times; its value and best seconds, the largest peak MiB."""
    best, value, peak, method = math.inf, None, 0.0, ""
    for _ in range(repeat):
        with PeakWindow() as window:
            start = time.perf_counter()
            value = run()
            seconds = time.perf_counter() - start
        best, peak, method = min(best, seconds), max(peak, window.mib), window.method
    return value, best, peak, method


def child_peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def in_child(fn, *args) -> dict:
    """Run ``fn(*args)`` in a fresh spawned process; its dict, or {"error": ...}."""
    context = multiprocessing.get_context("spawn")
    load = os.getloadavg()[0]
    try:
        with ProcessPoolExecutor(max_workers=1, mp_context=context) as pool:
            out = pool.submit(fn, *args).result()
    except Exception as exc:  # a failing solver must not stop the other rows
        out = {"error": f"{type(exc).__name__}: {exc}"}
    out["load_average_start"] = load
    return out


# --------------------------------------------------------------------------------------------
# krarup


def krarup_state() -> tuple[str | None, str | None]:
    """krarup's version (None if not importable) and why its rows are n/a (None if they run)."""
    try:
        import krarup
    except ImportError as exc:
        return None, f"n/a (krarup not importable: {exc})"
    if not hasattr(krarup, "read_bal"):
        return krarup.__version__, NO_READER
    return krarup.__version__, None


def time_krarup(
    project, method: str, threads: int, settings: dict, repeat: int, setup_s: float
) -> tuple[object, dict]:
    """krarup.adjust on a project already read, best of ``repeat``: the result and the numbers
    every krarup row has (also used by colmap_vs_peers.py)."""
    import krarup

    result, seconds, peak, method_mem = timed_runs(
        repeat,
        lambda: krarup.adjust(project, method=method, threads=threads, settings=settings),
    )
    return result, {
        "solver": "krarup",
        "method": method,
        "threads": threads,
        "settings": settings,
        "setup_s": setup_s,
        "solve_s": seconds,
        "peak_mib": peak,
        "memory_method": method_mem,
        "child_peak_mib": child_peak_mib(),
        "cost": float(result.cost),
        "iterations": len(result.trace),
        "status": result.status,
        "sigma0": float(result.sigma0),
    }


def run_krarup(path: str, method: str, threads: int, settings: dict, repeat: int) -> dict:
    """krarup.read_bal, then krarup.adjust; the numbers of the result (child process)."""
    import krarup

    start = time.perf_counter()
    project = krarup.read_bal(path)
    read_s = time.perf_counter() - start
    result, out = time_krarup(project, method, threads, settings, repeat, read_s)
    if method == "danish":
        gross = np.asarray(result.gross, dtype=bool)
        out["cost_kept"] = float(result.cost_kept)
        if hasattr(result, "rms_kept"):
            out["rms_kept_px"] = float(result.rms_kept)
        out["rejected"] = int(gross.sum())
        out["groups"] = int(gross.size)
        out["phases"] = [e.get("phase") for e in result.trace]
        options = dict(result.options)
        out["u_flag"] = soft_flag_bound(options)
    timings = getattr(result, "timings", None)
    if timings:
        out["timings"] = {k: float(v) for k, v in dict(timings).items()}
    out["check"] = krarup_cost_check(path, result)
    return out


def krarup_cost_check(path: str, result) -> dict | None:
    """krarup's final cost recomputed with this program's BAL model, from ``result.export``.

    The exported cameras and points are applied to the observations of the input file; the
    kept cost uses ``result.gross`` as one flag per observation, in file order.
    """
    if not hasattr(result, "export"):
        return None
    with tempfile.TemporaryDirectory(prefix="bal-vs-peers-") as tmp:
        exported = Path(tmp) / "adjusted.txt"
        result.export(exported)
        adjusted = load_bal(exported)
    original = load_bal(path)
    res, z = bal_residuals(original, adjusted.cameras, adjusted.points)
    s = squared_norms(res)
    cost = 0.5 * float(s.sum())
    out = {
        "same_observations": bool(
            np.array_equal(original.camera_index, adjusted.camera_index)
            and np.array_equal(original.point_index, adjusted.point_index)
        ),
        "cost": cost,
        "rel_diff": abs(cost - float(result.cost)) / max(cost, 1.0),
        "behind_camera": int((z >= 0.0).sum()),
    }
    gross = np.asarray(result.gross, dtype=bool)
    if gross.size == s.size and hasattr(result, "cost_kept"):
        kept = 0.5 * float(s[~gross].sum())
        out["cost_kept"] = kept
        out["kept_rel_diff"] = abs(kept - float(result.cost_kept)) / max(kept, 1.0)
    return out


def soft_flag_bound(options: dict) -> float | None:
    """The standardized residual u at which the soft weight function falls to flag_below."""
    try:
        c, k, a = options["exp_coefficient"], options["soft_k"], options["soft_a"]
        flag, one, poly = options["flag_below"], options["weight_one_below"], options["soft_poly"]
    except KeyError:
        return None
    u = (math.log(1.0 / flag) / c) ** (1.0 / a) / k
    return u if one <= u <= poly else None


# --------------------------------------------------------------------------------------------
# Ceres through pyceres and pycolmap's C++ bundle adjuster


def colmap_reconstruction(prob: BalProblem):
    """The BAL problem as a pycolmap Reconstruction; also the point3D id of each BAL point."""
    import pycolmap

    n_cam, n_obs = len(prob.cameras), len(prob.observed)
    rec = pycolmap.Reconstruction()
    rot = Rotation.from_rotvec(prob.cameras[:, :3]).as_matrix()
    # the observations of each camera, in file order, become that image's keypoints
    by_camera = np.argsort(prob.camera_index, kind="stable")
    bounds = np.searchsorted(prob.camera_index[by_camera], np.arange(n_cam + 1))
    keypoint = np.empty(n_obs, dtype=np.int64)
    keypoint[by_camera] = np.arange(n_obs) - bounds[prob.camera_index[by_camera]]
    for i in range(n_cam):
        kp = prob.observed[by_camera[bounds[i] : bounds[i + 1]]] * np.array([1.0, -1.0])
        half = int(np.ceil(np.abs(kp).max())) + 1 if len(kp) else 1
        f, k1, k2 = prob.cameras[i, 6:9]
        rec.add_camera_with_trivial_rig(
            pycolmap.Camera(
                model="RADIAL",
                width=2 * half,
                height=2 * half,
                params=[f, 0.0, 0.0, k1, k2],
                camera_id=i + 1,
            )
        )
        pose = np.column_stack([FLIP @ rot[i], FLIP @ prob.cameras[i, 3:6]])
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"bal{i}", keypoints=kp, camera_id=i + 1, image_id=i + 1),
            pycolmap.Rigid3d(pose),
        )
    by_point = np.argsort(prob.point_index, kind="stable")
    pbounds = np.searchsorted(prob.point_index[by_point], np.arange(len(prob.points) + 1))
    image_ids = (prob.camera_index + 1).tolist()
    keypoints = keypoint.tolist()
    ids = []
    for j, xyz in enumerate(prob.points):
        track = pycolmap.Track(
            [
                pycolmap.TrackElement(image_ids[k], keypoints[k])
                for k in by_point[pbounds[j] : pbounds[j + 1]].tolist()
            ]
        )
        ids.append(rec.add_point3D(xyz, track))
    return rec, ids


def bal_from_colmap(rec, ids: list[int], n_cam: int) -> tuple[np.ndarray, np.ndarray]:
    """BAL cameras (n, 9) and points (m, 3) of a solved Reconstruction."""
    cams = np.empty((n_cam, 9))
    for i in range(n_cam):
        pose = rec.image(i + 1).cam_from_world().matrix()
        cams[i, :3] = Rotation.from_matrix(FLIP @ pose[:, :3]).as_rotvec()
        cams[i, 3:6] = FLIP @ pose[:, 3]
        params = rec.camera(i + 1).params
        cams[i, 6:9] = params[0], params[3], params[4]
    points = np.array([rec.point3D(pid).xyz for pid in ids])
    return cams, points


def ceres_problem(prob: BalProblem, loss: str, scale: float):
    """Reconstruction, point ids, adjuster (keeps the problem alive) and pyceres problem."""

    rec, ids = colmap_reconstruction(prob)
    # focal length and k1, k2 free; BAL has no principal point (held at 0); nothing held for
    # the gauge, as in BAL
    image_ids = range(1, len(prob.cameras) + 1)
    adjuster = ceres_adjuster(rec, image_ids, (True, False, True), loss, scale, "UNSPECIFIED")
    return rec, ids, adjuster, adjuster.problem


def ceres_adjuster(rec, image_ids, refine: tuple, loss: str, scale: float, gauge: str):
    """pycolmap's default Ceres bundle adjuster for ``rec``: points and poses of ``image_ids``
    free, the intrinsics as ``refine`` = (focal length, principal point, extra parameters)
    says, a ``loss`` at ``scale``, the ``gauge`` (a BundleAdjustmentGauge name) held (also used
    by colmap_vs_peers.py)."""
    import pycolmap

    options = pycolmap.BundleAdjustmentOptions()
    (
        options.refine_focal_length,
        options.refine_principal_point,
        options.refine_extra_params,
    ) = refine
    options.refine_points3D = True
    options.refine_rig_from_world = True
    options.min_track_length = 0
    options.print_summary = False
    options.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, loss.upper())
    options.ceres.loss_function_scale = scale
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in image_ids:
        config.add_image(image_id)
    config.fix_gauge(getattr(pycolmap.BundleAdjustmentGauge, gauge))
    return pycolmap.create_default_ceres_bundle_adjuster(options, config, rec)


def time_ceres(problem, linear_solver: str, threads: int):
    """One pyceres.solve of ``problem`` with Ceres's defaults but the linear solver, the threads
    and the iteration limit: its summary, seconds, peak MiB and how the peak was measured (also
    used by colmap_vs_peers.py)."""
    import pyceres

    options = pyceres.SolverOptions()
    options.linear_solver_type = getattr(pyceres.LinearSolverType, linear_solver)
    options.num_threads = threads
    options.max_num_iterations = CERES_MAX_ITERATIONS
    options.minimizer_progress_to_stdout = False
    summary = pyceres.SolverSummary()
    _, seconds, mib, method = timed_runs(1, lambda: pyceres.solve(options, problem, summary))
    return summary, seconds, mib, method


def run_ceres(
    prob: BalProblem, threads: int, linear_solver: str, loss: str, scale: float, repeat: int
) -> dict:
    """Build the problem and solve it with pyceres.solve (child process)."""
    setup_s, best, peak, method_mem = math.inf, math.inf, 0.0, ""
    for _ in range(repeat):  # a solve changes the reconstruction: rebuild for every run
        start = time.perf_counter()
        rec, ids, adjuster, problem = ceres_problem(prob, loss, scale)
        setup_s = min(setup_s, time.perf_counter() - start)
        summary, seconds, mib, method_mem = time_ceres(problem, linear_solver, threads)
        best, peak = min(best, seconds), max(peak, mib)
    cams, points = bal_from_colmap(rec, ids, len(prob.cameras))
    final = cost_summary(prob, cams, points)
    initial = cost_summary(prob, prob.cameras, prob.points)
    out = {
        "solver": "ceres",
        "linear_solver": linear_solver,
        "loss": loss,
        "scale": scale,
        "threads": threads,
        "threads_used": summary.num_threads_used,
        "setup_s": setup_s,
        "solve_s": best,
        "ceres_total_s": summary.total_time_in_seconds,
        "peak_mib": peak,
        "memory_method": method_mem,
        "child_peak_mib": child_peak_mib(),
        "cost": final["cost"],
        "final": final,
        "initial": initial,
        # Ceres counts its iteration 0 (the initial evaluation) as a successful step
        "iterations": summary.num_successful_steps - 1,
        "steps_tried": summary.num_successful_steps + summary.num_unsuccessful_steps - 1,
        "linear_solves": summary.num_linear_solves,
        "termination": str(summary.termination_type).rsplit(".", 1)[-1],
        "message": summary.message,
        "sparse_library": str(summary.sparse_linear_algebra_library_type).rsplit(".", 1)[-1],
        "linear_solver_used": str(summary.linear_solver_type_used).rsplit(".", 1)[-1],
        "num_residual_blocks": summary.num_residual_blocks,
        "num_effective_parameters": summary.num_effective_parameters,
        "free_parameters_expected": 9 * len(prob.cameras) + 3 * len(prob.points),
        "ceres_initial_cost": summary.initial_cost,
        "ceres_final_cost": summary.final_cost,
        "model_check": model_check(prob, summary, cams, points, loss, scale),
    }
    res, _ = bal_residuals(prob, cams, points)
    norms = np.sqrt(squared_norms(res))
    if loss != "trivial":
        kept = norms < REJECT_FACTOR * scale
        out["rejected"] = int((~kept).sum())
        out["cost_kept"] = 0.5 * float((norms[kept] ** 2).sum())
        out["rejected_rule"] = f"|r| >= {REJECT_FACTOR:g} x {scale:g} px"
    out["residual_norms"] = norms  # for counting at krarup's bound; removed before JSON
    return out


def model_check(prob, summary, cams, points, loss: str, scale: float) -> dict:
    """Ceres's own objective against this program's, over the observations in front."""

    def ours(c, p):
        res, z = bal_residuals(prob, c, p)
        front = z < 0.0
        return 0.5 * float(robust_rho(squared_norms(res)[front], loss, scale).sum())

    initial, final = ours(prob.cameras, prob.points), ours(cams, points)
    return {  # relative, floored at 1 px^2 (a final cost near 0 has no relative precision)
        "initial_rel_diff": abs(summary.initial_cost - initial) / max(initial, 1.0),
        "final_rel_diff": abs(summary.final_cost - final) / max(final, 1.0),
    }


# --------------------------------------------------------------------------------------------
# scipy


def jacobian_pattern(prob: BalProblem):
    from scipy.sparse import csr_matrix

    n_cam, n_obs = len(prob.cameras), len(prob.observed)
    cols = np.hstack(
        [
            9 * prob.camera_index[:, None] + np.arange(9),
            9 * n_cam + 3 * prob.point_index[:, None] + np.arange(3),
        ]
    )  # (k, 12): the unknowns of an observation
    cols = np.repeat(cols, 2, axis=0)  # rows 2k (x) and 2k + 1 (y)
    rows = np.repeat(np.arange(2 * n_obs), 12)
    data = np.ones(rows.size, dtype=np.int8)
    shape = (2 * n_obs, 9 * n_cam + 3 * len(prob.points))
    return csr_matrix((data, (rows, cols.ravel())), shape=shape)


def run_scipy(prob: BalProblem, ftol: float, targets: dict[str, float]) -> dict:
    """scipy.optimize.least_squares with the BAL model in numpy (child process).

    It runs to its own convergence; a callback notes, for each named target cost, the time and
    iteration at which the cost first fell to it.
    """
    import scipy
    from scipy.optimize import least_squares

    n_cam = len(prob.cameras)
    start = time.perf_counter()
    pattern = jacobian_pattern(prob)
    x0 = np.concatenate([prob.cameras.ravel(), prob.points.ravel()])
    setup_s = time.perf_counter() - start

    def fun(x: np.ndarray) -> np.ndarray:
        cams = x[: 9 * n_cam].reshape(n_cam, 9)
        return bal_residuals(prob, cams, x[9 * n_cam :].reshape(-1, 3))[0].ravel()

    trace, reached = [], {}
    clock = {"start": 0.0}

    def callback(intermediate_result) -> None:
        seconds = time.perf_counter() - clock["start"]
        cost = float(intermediate_result.cost)
        trace.append((seconds, cost))
        for name, target in targets.items():
            if name not in reached and cost <= target:
                reached[name] = {
                    "target": target,
                    "seconds": seconds,
                    "iteration": int(intermediate_result.nit),
                }

    def solve():
        clock["start"] = time.perf_counter()
        return least_squares(
            fun,
            x0,
            jac_sparsity=pattern,
            method="trf",
            x_scale="jac",
            ftol=ftol,
            callback=callback,
        )

    res, seconds, peak, method_mem = timed_runs(1, solve)
    cams = res.x[: 9 * n_cam].reshape(n_cam, 9)
    final = cost_summary(prob, cams, res.x[9 * n_cam :].reshape(-1, 3))
    return {
        "solver": "scipy",
        "scipy": scipy.__version__,
        "threads": 1,
        "ftol": ftol,
        "targets": targets,
        "reached": reached,
        "setup_s": setup_s,
        "solve_s": seconds,
        "peak_mib": peak,
        "memory_method": method_mem,
        "child_peak_mib": child_peak_mib(),
        "cost": final["cost"],
        "final": final,
        "iterations": int(res.njev) - 1,  # accepted steps (njev counts the initial Jacobian)
        "steps_tried": int(res.nfev) - 1,
        "status": int(res.status),
        "message": res.message,
        "trace_seconds_cost": trace,
    }


# --------------------------------------------------------------------------------------------
# printing


def ratio_text(row: dict, base: dict | None) -> tuple[str, str]:
    """Time ratio and cost difference in % to the krarup least-squares row."""
    if base is None or "cost" not in base or "cost" not in row or row is base:
        return "-", "-"
    return (
        f"{row['solve_s'] / base['solve_s']:.2f}",
        f"{100.0 * (row['cost'] / base['cost'] - 1.0):+.3f}",
    )


def missing_text(r: dict) -> str:
    return r.get("na") or "error: " + r.get("error", "?")


def print_rows(title: str, rows: list[tuple[str, dict]], base: dict | None) -> None:
    print(f"\n  {title}")
    print(
        f"    {'solver':<32} {'final cost':>13} {'iter':>5} {'solve s':>8} {'setup s':>8} "
        f"{'peak MiB':>9} {'t/krarup':>9} {'cost vs krarup %':>17}  notes"
    )
    for name, r in rows:
        if "cost" not in r:
            print(f"    {name:<32} {missing_text(r)}")
            continue
        t_ratio, c_ratio = ratio_text(r, base)
        print(
            f"    {name:<32} {r['cost']:>13.4f} {r['iterations']:>5} {r['solve_s']:>8.3f} "
            f"{r['setup_s']:>8.2f} {r['peak_mib']:>9.1f} {t_ratio:>9} {c_ratio:>17}  "
            f"{row_notes(r)}"
        )


def row_notes(r: dict) -> str:
    if r["solver"] == "krarup":
        return f"status {r['status']}, sigma0 {r['sigma0']:.4g}, {krarup_check_text(r)}"
    if r["solver"] == "scipy":
        parts = [f"status {r['status']}", f"{r['steps_tried']} tried"]
        for name, target in r["targets"].items():
            hit = r["reached"].get(name)
            parts.append(
                f"{name} x {1 + GOAL_COST:g} = {target:.1f} "
                + (f"at {hit['seconds']:.2f} s (iter {hit['iteration']})" if hit else "never")
            )
        return ", ".join(parts)
    check = r["model_check"]
    return (
        f"{r['termination']}, {r['steps_tried']} tried, {r['threads_used']} thr, "
        f"{r['sparse_library']}, behind {r['final']['behind_camera']} "
        f"(cost {r['final']['cost_behind_camera']:.1f}), Ceres own {r['ceres_final_cost']:.2f}, "
        f"check {max(check['initial_rel_diff'], check['final_rel_diff']):.0e}"
    )


def krarup_check_text(r: dict) -> str:
    c = r.get("check")
    if not c:
        return "not checked (no result.export)"
    diff = max(c["rel_diff"], c.get("kept_rel_diff", 0.0))
    same = "" if c["same_observations"] else ", export reorders the observations!"
    return f"behind {c['behind_camera']}, check {diff:.0e}{same}"


def print_robust(rows: list[tuple[str, dict]], base: dict | None) -> None:
    """The robust rows; the first is krarup's Danish run. Time ratios to krarup's LS and
    Danish runs."""
    danish = rows[0][1] if "cost" in rows[0][1] else None
    print("\n  robust")
    print(
        f"    {'solver':<32} {'kept cost':>13} {'rejected':>8} {'all-obs cost':>13} "
        f"{'iter':>5} {'solve s':>8} {'peak MiB':>9} {'t/krarup LS':>11} {'t/danish':>8}  "
        "rule / notes"
    )
    for name, r in rows:
        if "cost" not in r:
            print(f"    {name:<32} {missing_text(r)}")
            continue
        t_ratio = f"{r['solve_s'] / base['solve_s']:.2f}" if base else "-"
        d_ratio = f"{r['solve_s'] / danish['solve_s']:.2f}" if danish and r is not danish else "-"
        if r["solver"] == "krarup":
            note = (
                f"flagged: p < flag_below; {r['status']}, sigma0 {r['sigma0']:.4g}, "
                f"{krarup_check_text(r)}"
            )
            if "rms_kept_px" in r:
                note += f", RMS kept {r['rms_kept_px']:.4g} px"

        else:
            note = f"{r['rejected_rule']}; {r['termination']}"
            if "rejected_at_krarup_bound" in r:
                note += (
                    f"; {r['rejected_at_krarup_bound']} at |r| >= krarup's bound "
                    f"{r['krarup_bound_px']:.2f} px"
                )
        print(
            f"    {name:<32} {r['cost_kept']:>13.4f} {r['rejected']:>8} {r['cost']:>13.4f} "
            f"{r['iterations']:>5} {r['solve_s']:>8.3f} {r['peak_mib']:>9.1f} {t_ratio:>11} "
            f"{d_ratio:>8}  {note}"
        )


def verdict(ok: bool | None) -> str:
    return {True: "MET", False: "NOT MET", None: "n/a"}[ok]


# --------------------------------------------------------------------------------------------
# the benchmark


def available(module: str) -> str | None:
    try:
        mod = __import__(module)
    except ImportError:
        return None
    return getattr(mod, "__version__", "?")


def log(text: str) -> None:
    """Progress on stderr (stdout is flushed first, so the two interleave in order)."""
    sys.stdout.flush()
    print(f"  .. {text}", file=sys.stderr, flush=True)


def krarup_runs(path: str, threads: int, na: str | None, args) -> tuple[list, dict]:
    """The three least-squares rows (default, dense, sparse solver) and the Danish row."""
    rows = []
    for solver in KRARUP_SOLVERS:
        name = f"krarup least_squares {solver}"
        if na:
            rows.append((name, {"solver": "krarup", "na": na}))
            continue
        settings = dict(args.krarup_set)
        if solver != "auto":
            settings["linear_solver"] = solver
        log(f"{name}, {threads} threads")
        rows.append(
            (name, in_child(run_krarup, path, "least_squares", threads, settings, args.repeat))
        )
    if na:
        return rows, {"solver": "krarup", "na": na}
    # As many fresh processes for the Danish row as there are least-squares rows, of which the
    # Danish goal takes the fastest: both sides of its ratio are the best of as many runs.
    log(f"krarup danish, {threads} threads")
    tries = [
        in_child(run_krarup, path, "danish", threads, dict(args.krarup_set), args.repeat)
        for _ in KRARUP_SOLVERS
    ]
    timed = [t for t in tries if "solve_s" in t]
    danish = min(timed, key=lambda t: t["solve_s"]) if timed else tries[0]
    return rows, danish


def ceres_runs(prob: BalProblem, threads: int, danish: dict, args) -> tuple[list, list]:
    """Ceres with trivial loss (both linear solvers), and with the robust losses."""
    plain = []
    for solver in CERES_SOLVERS:
        log(f"Ceres {solver}, {threads} threads")
        row = in_child(run_ceres, prob, threads, solver, "trivial", 1.0, args.repeat)
        row.pop("residual_norms", None)
        plain.append((f"Ceres {solver}", row))
    robust = []
    u_flag = danish.get("u_flag")
    for loss, scale in ROBUST_LOSSES:
        log(f"Ceres {loss} {scale:g} px, {threads} threads")
        row = in_child(run_ceres, prob, threads, args.robust_solver, loss, scale, args.repeat)
        norms = row.pop("residual_norms", None)
        if u_flag and norms is not None:
            # krarup flags a group when u = r_group / sigma0 >= u_flag; |r| = sqrt(2) r_group
            bound = math.sqrt(2.0) * u_flag * danish["sigma0"]
            row["krarup_bound_px"] = bound
            row["rejected_at_krarup_bound"] = int((norms >= bound).sum())
        robust.append((f"Ceres {loss} {scale:g} px {args.robust_solver}", row))
    return plain, robust


def run_problem(prob: BalProblem, args, na: str | None, with_scipy: bool) -> dict:
    """Every solver on one problem: first all thread counts, then scipy, then the tables."""
    initial = cost_summary(prob, prob.cameras, prob.points)
    c = prob.counts
    runs = {}
    for threads in args.threads:
        ls_rows, danish = krarup_runs(prob.path, threads, na, args)
        plain, robust = ceres_runs(prob, threads, danish, args)
        runs[threads] = {"ls": ls_rows, "danish": danish, "ceres": plain, "robust": robust}
    scipy_row = None
    if with_scipy:
        targets = {}  # the costs whose first reaching scipy's trace notes
        for name, key in (("Ceres", "ceres"), ("krarup", "ls")):
            costs = [r["cost"] for t in runs.values() for _, r in t[key] if "cost" in r]
            if costs:
                targets[name] = (1.0 + GOAL_COST) * min(costs)
        log(f"scipy on {prob.name}")
        scipy_row = in_child(run_scipy, prob, args.scipy_ftol, targets)

    print(
        f"\n== {prob.label}: {c['cameras']} cameras, {c['points']} points, "
        f"{c['observations']} observations; initial cost {initial['cost']:.2f} "
        f"({initial['behind_camera']} observations behind the camera, cost "
        f"{initial['cost_behind_camera']:.2f}) =="
    )
    record = {"problem": prob.name, "path": prob.path, **c, "initial": initial, "threads": {}}
    if scipy_row is not None:
        record["scipy"] = scipy_row
    for threads, t in runs.items():
        base = t["ls"][0][1] if "cost" in t["ls"][0][1] else None
        rows = t["ls"] + t["ceres"]
        if scipy_row is not None:
            rows = [*rows, ("scipy least_squares trf (1 thread)", scipy_row)]
        print_rows(f"{threads} thread{'s' if threads > 1 else ''}", rows, base)
        print_robust([("krarup danish", t["danish"]), *t["robust"]], base)
        goals = goals_for(base, t["ls"], t["ceres"], scipy_row, t["danish"])
        print_goals(goals)
        record["threads"][str(threads)] = {
            "krarup_least_squares": dict(t["ls"]),
            "ceres": dict(t["ceres"]),
            "krarup_danish": t["danish"],
            "ceres_robust": dict(t["robust"]),
            "goals": goals,
        }
    return record


def goals_for(base: dict | None, ls_rows, ceres_rows, scipy_row: dict | None, danish: dict) -> dict:
    """The three goals at one thread count (met: None when a side is missing). The Danish
    goal is measured against the fastest of krarup's least-squares rows (auto, dense, sparse:
    the same solve), so that one slow measurement of the least squares cannot flatter it."""
    ceres_ok = [r for _, r in ceres_rows if "cost" in r]
    fastest = min(ceres_ok, key=lambda r: r["solve_s"]) if ceres_ok else None
    goals = {}
    if base is None or fastest is None:
        goals["ceres"] = {"met": None}
    else:
        cost_ok = base["cost"] <= (1.0 + GOAL_COST) * fastest["cost"]
        time_ok = base["solve_s"] <= GOAL_TIME * fastest["solve_s"]
        goals["ceres"] = {
            "met": cost_ok and time_ok,
            "cost_met": cost_ok,
            "time_met": time_ok,
            "against": fastest["linear_solver"],
            "cost_ratio_minus_1": base["cost"] / fastest["cost"] - 1.0,
            "time_ratio": base["solve_s"] / fastest["solve_s"],
        }
    if scipy_row is None:
        goals["scipy"] = None
    elif base is None or "cost" not in scipy_row:
        goals["scipy"] = {"met": None}
    else:
        speedup = scipy_row["solve_s"] / base["solve_s"]
        hit = scipy_row["reached"].get("krarup")
        goals["scipy"] = {
            "met": speedup >= GOAL_SCIPY,
            "speedup": speedup,
            "speedup_to_krarup_cost": hit["seconds"] / base["solve_s"] if hit else None,
        }
    ls_ok = [(label, r) for label, r in ls_rows if "cost" in r]
    if not ls_ok or "cost" not in danish:
        goals["danish"] = {"met": None}
    else:
        label, ls_fastest = min(ls_ok, key=lambda lr: lr[1]["solve_s"])
        ratio = danish["solve_s"] / ls_fastest["solve_s"]
        goals["danish"] = {"met": ratio <= GOAL_DANISH, "ratio": ratio, "against": label}
    return goals


def print_goals(goals: dict) -> None:
    g = goals["ceres"]
    if g["met"] is None:
        text = "krarup or Ceres missing"
    else:
        text = (
            f"cost {100 * g['cost_ratio_minus_1']:+.3f} % of Ceres {g['against']} "
            f"({verdict(g['cost_met'])}), time ratio {g['time_ratio']:.2f} "
            f"({verdict(g['time_met'])})"
        )
    print(
        f"  goal: krarup least squares within {100 * GOAL_COST:g} % of Ceres's final cost in "
        f"<= {GOAL_TIME:g} x its wall time: {verdict(g['met'])} ({text})"
    )
    g = goals["scipy"]
    if g is not None:
        if g["met"] is None:
            text = "krarup or scipy missing"
        else:
            text = f"{g['speedup']:.0f} x to scipy's convergence; to krarup's cost " + (
                f"{g['speedup_to_krarup_cost']:.0f} x"
                if g["speedup_to_krarup_cost"]
                else "scipy never got there"
            )
        print(f"  goal: krarup >= {GOAL_SCIPY:g} x faster than scipy: {verdict(g['met'])} ({text})")
    g = goals["danish"]
    text = (
        f"{g['ratio']:.2f} against the fastest least-squares row, {g['against']}"
        if g["met"] is not None
        else "krarup missing"
    )
    print(
        f"  goal: whole Danish schedule <= {GOAL_DANISH:g} x krarup's least-squares time: "
        f"{verdict(g['met'])} ({text})"
    )


def header(versions: dict, na: str | None, args) -> str:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            model = next(line.split(":", 1)[1].strip() for line in fh if "model name" in line)
    except (OSError, StopIteration):
        pass
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    krarup_text = versions["krarup"] or "not importable"
    if versions["krarup"] and na:
        krarup_text += " (no read_bal)"
    return (
        f"krarup vs peers on BAL problems, {datetime.datetime.now().isoformat(timespec='seconds')}"
        f"\n  {model}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"load average {load} (1/5/15 min; other processes slow the timings)"
        f"\n  krarup {krarup_text}, numpy {versions['numpy']}, scipy {versions['scipy']}, "
        f"pyceres {versions['pyceres']}, pycolmap {versions['pycolmap']}, "
        f"Ceres {versions['ceres']}, OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}"
        f"\n  threads {' '.join(map(str, args.threads))}, repeat {args.repeat} (best time), "
        f"Ceres max {CERES_MAX_ITERATIONS} iterations, robust Ceres {args.robust_solver}; "
        "each solver in a fresh spawned process; times are the solve call alone; peak MiB is "
        "the resident-set increase during the solve"
    )


def parse_settings(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise argparse.ArgumentTypeError(f"--krarup-set wants KEY=VALUE, got {pair!r}")
        out[key.strip()] = value.strip()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--problems",
        nargs="+",
        type=Path,
        default=sorted(DATA_DIR.glob("*.bz2")),
        help=f"BAL files (default: the *.bz2 in {DATA_DIR})",
    )
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="(1 2)")
    parser.add_argument("--repeat", type=int, default=1, help="keep the best of N solves (1)")
    parser.add_argument("--json", type=Path, default=None, help="write every number here")
    parser.add_argument("--skip-scipy", action="store_true", help="leave scipy out")
    parser.add_argument("--scipy-ftol", type=float, default=1e-6, help="scipy's ftol (1e-6)")
    parser.add_argument(
        "--robust-solver",
        choices=CERES_SOLVERS,
        default="SPARSE_SCHUR",
        help="Ceres's linear solver in the robust runs (SPARSE_SCHUR)",
    )
    parser.add_argument(
        "--krarup-set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="extra krarup settings for every krarup run (e.g. ls_max_iterations=50)",
    )
    args = parser.parse_args(argv)
    if not args.problems:
        parser.error(f"no BAL files given and none in {DATA_DIR}; fetch them from {SOURCES['bal']}")
    if min(args.threads) < 1 or args.repeat < 1:
        parser.error("--threads and --repeat must be >= 1")
    args.krarup_set = parse_settings(args.krarup_set)

    krarup_version, na = krarup_state()
    pyceres_version = available("pyceres")
    if pyceres_version is None or available("pycolmap") is None:
        parser.error("pyceres and pycolmap must be importable (pip install pyceres pycolmap)")
    import pyceres
    import pycolmap
    import scipy

    versions = {
        "krarup": krarup_version,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "pyceres": pyceres.__version__,
        "pycolmap": pycolmap.__version__,
        "ceres": getattr(pyceres, "__ceres_version__", "?"),
    }
    print(header(versions, na, args))
    problems = [load_bal(p) for p in args.problems]
    smallest = min(problems, key=lambda p: len(p.observed))
    records = []
    for prob in problems:
        with_scipy = not args.skip_scipy and prob is smallest
        records.append(run_problem(prob, args, na, with_scipy))
    load_end = os.getloadavg()
    print(f"\nload average at the end {', '.join(f'{v:.2f}' for v in load_end)}")

    if args.json:
        report = {
            "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "command": shlex.join(["python", *sys.argv]),
            "versions": versions,
            "krarup_na": na,
            "machine": platform.machine(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "openblas_num_threads": os.environ["OPENBLAS_NUM_THREADS"],
            "load_average_end": load_end,
            "threads": args.threads,
            "repeat": args.repeat,
            "ceres_max_iterations": CERES_MAX_ITERATIONS,
            "robust_solver": args.robust_solver,
            "reject_factor": REJECT_FACTOR,
            "krarup_settings": args.krarup_set,
            "goals": {
                "cost": GOAL_COST,
                "time": GOAL_TIME,
                "scipy": GOAL_SCIPY,
                "danish": GOAL_DANISH,
            },
            "problems": records,
        }
        args.json.write_text(json.dumps(report, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
