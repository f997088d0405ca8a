"""Benchmark: the whole `krarup adjust --method least_squares` process against Ceres's solve.

A user runs a command, not a solve: what they wait for is the interpreter's start, the imports,
reading the file, the solve and writing the results folder. This program measures, on one BAL
problem (default: Trafalgar, problem-21-11315-pre.txt.bz2) and each thread count:

* whole: the wall time of the command ``krarup adjust FILE --out DIR --method least_squares
  --quiet --threads T`` as a user runs it (the ``krarup`` script next to this Python, with
  Python's bytecode cache on as after ``pip install``), best of ``--repeat`` runs after one
  that warms the caches, each into a fresh results folder;
* its split, each best of ``--repeat``: start-up (the wall time of the process ``krarup
  --version``: the interpreter, the imports and the argument parser), read
  (``krarup.read_bal``), solve (``krarup.adjust``) and write (``result.write``), the last three
  in one child process; "other" is whole less the four;
* Ceres's solve: ``pyceres.solve`` alone (SPARSE_SCHUR and DENSE_SCHUR, the faster one), on the
  problem that ``bal_vs_peers.py`` builds (the same BAL model, Ceres's defaults, the same
  threads), best of ``--repeat``.

Goal, printed as met / not met: the whole krarup process takes at most half of Ceres's solve.

    python benchmarks/process_split.py [--problem FILE] [--threads 1 2] [--repeat 5]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import math
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bal_vs_peers import CERES_SOLVERS, available, in_child, load_bal, run_ceres  # noqa: E402
from data import require  # noqa: E402

GOAL = 0.5  # the whole process at most half of Ceres's solve


def krarup_command() -> list[str]:
    """The `krarup` script installed beside this interpreter (the user's command)."""
    script = Path(sys.executable).parent / "krarup"
    if not script.exists():
        sys.exit(f"no `krarup` command beside {sys.executable}: pip install . first")
    return [str(script)]


# As a user's Python: bytecode cached (pip compiles it on install; an editable install or
# PYTHONDONTWRITEBYTECODE would compile every module at every start)
USER_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def best_wall(command: list[str], repeat: int, fresh_out: Path | None = None) -> float:
    """Best wall time of ``repeat`` runs, after one run that warms the caches."""
    best = math.inf
    for k in range(repeat + 1):
        if fresh_out is not None and fresh_out.exists():
            shutil.rmtree(fresh_out)
        start = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True, env=USER_ENV)
        seconds = time.perf_counter() - start
        if done.returncode != 0:
            sys.exit(f"{' '.join(command)} exited {done.returncode}: {done.stderr.strip()}")
        best = min(best, seconds) if k else best
    return best


def split_in_child(path: str, threads: int, repeat: int, out: str) -> dict:
    """read, solve and write, each best of ``repeat``, in one fresh process."""
    import krarup

    read = solve = write = math.inf
    for _ in range(repeat):
        start = time.perf_counter()
        project = krarup.read_bal(path)
        read = min(read, time.perf_counter() - start)
        start = time.perf_counter()
        result = krarup.adjust(project, method="least_squares", threads=threads)
        solve = min(solve, time.perf_counter() - start)
        target = Path(out) / "r"
        if target.exists():
            shutil.rmtree(target)
        start = time.perf_counter()
        result.write(target)
        write = min(write, time.perf_counter() - start)
    return {"read": read, "solve": solve, "write": write, "status": result.status}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", type=Path, default=None, help="a BAL file (Trafalgar)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="(1 2)")
    parser.add_argument("--repeat", type=int, default=5, help="keep the best of N (5)")
    args = parser.parse_args(argv)
    if min(args.threads) < 1 or args.repeat < 1:
        parser.error("--threads and --repeat must be >= 1")
    path = args.problem or require("bal/problem-21-11315-pre.txt.bz2")
    with_ceres = available("pyceres") is not None and available("pycolmap") is not None
    if not with_ceres:
        print("pyceres/pycolmap not importable (pip install pyceres pycolmap): no Ceres column")
    prob = load_bal(path) if with_ceres else None
    command = krarup_command()
    startup = best_wall([*command, "--version"], args.repeat)
    print(f"{path.name}: start-up (`krarup --version`) {startup:.3f} s")
    print(
        f"{'threads':>7} {'whole':>7} {'start':>7} {'read':>7} {'solve':>7} {'write':>7}"
        f" {'other':>7} {'ceres':>7} {'ratio':>6}  goal <= {GOAL:g}"
    )
    with tempfile.TemporaryDirectory(prefix="krarup-split-") as tmp:
        for threads in args.threads:
            out = Path(tmp) / "whole"
            adjust = [*command, "adjust", str(path), "--out", str(out)]
            adjust += ["--method", "least_squares", "--quiet", "--threads", str(threads)]
            whole = best_wall(adjust, args.repeat, fresh_out=out)
            part = in_child(split_in_child, str(path), threads, args.repeat, tmp)
            if "error" in part:
                sys.exit(f"krarup split failed: {part['error']}")
            other = whole - startup - part["read"] - part["solve"] - part["write"]
            ceres = math.inf
            if with_ceres:
                for solver in CERES_SOLVERS:
                    row = in_child(run_ceres, prob, threads, solver, "trivial", 1.0, args.repeat)
                    ceres = min(ceres, row.get("solve_s", math.inf))
            ratio = whole / ceres
            verdict = "met" if ratio <= GOAL else "not met"
            print(
                f"{threads:>7} {whole:7.3f} {startup:7.3f} {part['read']:7.3f} "
                f"{part['solve']:7.3f} {part['write']:7.3f} {other:7.3f} {ceres:7.3f} "
                f"{ratio:6.2f}  {verdict if with_ceres else 'n/a'}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
