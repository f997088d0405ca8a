"""The `krarup` command: adjust, orient, simulate, demo, evaluate, options."""

from __future__ import annotations

# Little at import: the `krarup` command enters main() through this module, and everything
# heavier (argparse, the compiled core, numpy, the simulator) loads inside main(), where
# Ctrl-C is handled.
import math
import os
import sys

import krarup

TYPE_CHECKING = False
if TYPE_CHECKING:
    from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report it
METHOD_HELP = (
    "danish (default) | danish_redundancy | snooping | huber | tukey | cauchy | igg3 | l1 | "
    "lp | least_squares"
)
SET_HELP = "set an option (repeatable); `krarup options` lists them"


def __getattr__(name: str):
    if name == "DEMO":  # the bundled demo block; pathlib is loaded only when it is asked for
        from pathlib import Path

        return Path(__file__).parent / "examples" / "demo"
    raise AttributeError(f"module 'krarup.cli' has no attribute '{name}'")


def _settings(pairs: list[str]) -> dict[str, str]:
    out = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name.strip():
            raise krarup.OptionsError(f"--set expects name=value, got '{pair}'")
        out[name.strip()] = value.strip()
    return out


def _progress_printer(quiet: bool):
    if quiet:
        return None
    columns = f"{'phase':<14}{'iter':>5}{'sigma0':>14}{'reduced':>9}{'rejected':>9}"
    header = [columns + f"{'max corr.':>12}"]

    def show(t: dict) -> None:
        if header:  # printed with the first iteration, not before an input error
            print(header.pop())
        damped = "  (damped)" if t["damped"] else ""
        print(
            f"{t['phase']:<14}{t['iteration']:>5}{t['sigma0']:>14.6g}{t['reduced']:>9}"
            f"{t['rejected']:>9}{t['max_correction']:>12.3g}{damped}",
            flush=True,
        )

    return show


def _summary(result: krarup.Result, out: Path | None, limit: int = 20) -> None:
    gross = result.gross_errors
    print(
        f"status: {result.status}   method: {result.method}   sigma0: {result.sigma0:.6g}"
        f"   redundancy: {result.redundancy}"
    )
    if result.message:
        print(f"message: {result.message}")
    if result.status == "not_converged" and result.trace:
        print(_not_converged_note(result))
    print(f"gross errors: {len(gross)}   unresolved points: {len(result.unresolved)}")
    for g in gross[:limit]:
        if g["kind"] == "camera":
            where = f"camera {g['image']} {g['point']}"
        elif g["image"]:
            where = f"image {g['image']} point {g['point']}"
        else:
            where = f"point {g['point']}"
        print(f"  {g['kind']:<11} {where:<28} u = {g['u']:9.2f}   p = {g['p']:.2e}")
    if len(gross) > limit:
        print(f"  ... and {len(gross) - limit} more (see gross_errors.csv)")
    if result.unresolved:
        names = ", ".join(result.unresolved[:limit])
        print(f"unresolved: {names}{' ...' if len(result.unresolved) > limit else ''}")
    if out is not None:
        print(f"results: {out}")


def _not_converged_note(result: krarup.Result) -> str:
    """Where the iterations stopped, and the option that lets them go on."""
    last = result.trace[-1]
    limit_option = {
        "least_squares": "ls_max_iterations=N",
        "snooping": "ls_max_iterations=N or snooping_max_rounds=N",
    }.get(last["phase"], "soft_max_iterations=N")
    ratio = result.options["convergence_ratio"]
    bound = ratio * result.length_scale
    note = f"not converged after {last['phase']} iteration {last['iteration']}"
    if last["max_correction"] > bound:
        note += (
            f": the largest point correction {last['max_correction']:.3g} is above "
            f"{bound:.3g} (convergence_ratio {ratio:g} x length {result.length_scale:.6g})"
        )
    return f"{note}; every result is written; --set {limit_option} lets it go on"


class _Interrupted(KeyboardInterrupt):
    """Ctrl-C, with what it left on disk: the message main() prints after `krarup: `."""


def _out_path(value: str, option: str) -> Path:
    from pathlib import Path

    if not value.strip():
        raise krarup.OptionsError(f"{option} is empty: name a folder or file to write")
    return Path(value)


def _check_outputs(out, export, inputs, folder=None) -> None:
    """Every output path checked before any work, as the writers will check it (results.md):
    a bad one is a bad argument (exit 2) naming its option."""
    from krarup import _krarup

    try:
        _krarup._check_results_folder(out, inputs, "--out")
        if export is not None:
            _krarup._check_export(export, inputs, out, folder, "--export")
    except krarup.OutputError as e:
        raise krarup.OptionsError(str(e)) from None


def _write_outputs(result, out: Path, export: Path | None = None) -> None:
    """Write the results folder (and the export) with Ctrl-C held until both are done: each
    is written whole or not at all, so an interrupt meanwhile truly comes after them."""
    import signal
    import threading

    seen = []
    hold = threading.current_thread() is threading.main_thread()
    if hold:
        previous = signal.signal(signal.SIGINT, lambda signum, frame: seen.append(signum))
    try:
        result.write(out)
        if export is not None:
            result.export(export)
    finally:
        if hold:
            signal.signal(signal.SIGINT, previous)  # a pending Ctrl-C is recorded first
    if seen:
        raise _Interrupted(_written(out, export))


def _written(out: Path, export: Path | None) -> str:
    also = f" and the export to {export}" if export is not None else ""
    return f"interrupted after the results were written to {out}{also}"


def _run_adjust(project_path, out, method, settings, threads, quiet, export=None):
    _check_outputs(out, export, [project_path])
    project = krarup.read_project(project_path)
    if export is not None and project.format == "project":
        raise krarup.OptionsError(
            "--export writes BAL and COLMAP models; a project's adjusted values are the "
            "results folder"
        )
    _check_outputs(out, export, project.files, project.format == "colmap")
    for w in project.warnings:
        print(f"warning: {w}", file=sys.stderr)
    try:
        result = krarup.adjust(
            project,
            method=method,
            settings=settings,
            threads=threads,
            progress=_progress_printer(quiet),
        )
    except KeyboardInterrupt:
        raise _Interrupted(f"interrupted; no results were written to {out}") from None
    _write_outputs(result, out, export)
    try:
        _report(result, project, out)
    except KeyboardInterrupt:
        raise _Interrupted(_written(out, export)) from None
    ran = result.status in ("converged", "not_converged")
    return (EXIT_OK if ran else EXIT_FAILED), result


def _report(result, project, out) -> None:
    _summary(result, out)
    for e in result.cameras:
        print(f"camera {e['camera']} {e['parameter']}: {e['value']:.6g} +- {e['sd']:.2g}")
    if result.datum:
        print(f"datum: {result.datum}")
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if result.precision is not None:
        pr = result.precision
        if pr["computed"]:
            print(
                f"precision ({pr['method']}): redundancy numbers sum to "
                f"{pr['redundancy_sum']:.6g} ({pr['seconds']:.3g} s)"
            )
            error = pr.get("approximation", {}).get("redundancy_error")
            if error:
                print(
                    f"precision: redundancy numbers overstated by {error['mean']:.3g} on "
                    f"average, at most {error['max']:.3g} ({error['count']} groups sampled); "
                    "standard deviations are lower bounds"
                )
        else:
            print(f"precision: not computed: {pr['message']}")
    if project.format != "project":
        print(
            f"image cost 0.5*sum(r^2): {result.cost:.6g}; over the kept observations: "
            f"{result.cost_kept:.6g}"
        )
    if not math.isnan(result.rms):
        what = "image residual RMS" if project.format == "project" else "reprojection RMS"
        unit = project.image_unit
        print(
            f"{what}: {result.rms:.4g} {unit}; over the kept observations: "
            f"{result.rms_kept:.4g} {unit}"
        )


def cmd_adjust(args) -> int:
    from pathlib import Path

    settings = _settings(args.set)
    if args.precision:
        settings["precision"] = "true"
    code, _ = _run_adjust(
        Path(args.project),
        _out_path(args.out, "--out"),
        args.method,
        settings,
        args.threads,
        args.quiet,
        _out_path(args.export, "--export") if args.export is not None else None,
    )
    return code


def cmd_demo(args) -> int:
    import json
    import tempfile
    from pathlib import Path

    demo = __getattr__("DEMO")
    if args.copy is not None:
        return _copy_demo(demo, Path(args.copy))
    if args.out is not None:
        out = _out_path(args.out, "--out")
    else:
        out = Path(tempfile.mkdtemp(prefix="krarup-demo-"))
    print(f"krarup demo: adjusting the bundled block {demo}")
    code, result = _run_adjust(demo, out, args.method, {}, args.threads, args.quiet)
    truth = json.loads((demo / "truth.json").read_text())
    planted = {(e["kind"], e["image"] or "", str(e["point"])) for e in truth["errors"]}
    found = {(g["kind"], g["image"] or "", g["point"]) for g in result.gross_errors}
    print(
        f"planted gross errors: {len(planted)}; found by {result.method}: "
        f"{len(planted & found)}; flagged beyond the planted ones: {len(found - planted)}"
    )
    for kind, image, point in sorted(planted - found):
        print(f"  not flagged: {kind} image {image or '-'} point {point}")
    return code


def _copy_demo(demo: Path, target: Path) -> int:
    """Write the bundled block as a project folder of the user's own (a real copy: a link
    into the installed package would break when moved)."""
    import shutil

    if str(target) == "" or target.exists():
        raise krarup.OptionsError(
            f"--copy: '{target}' already exists; give a new folder"
            if str(target)
            else "--copy: the folder name is empty"
        )
    if not target.parent.is_dir():
        raise krarup.OptionsError(f"--copy: the parent folder of '{target}' does not exist")
    shutil.copytree(demo, target)
    print(f"the demo block is in {target}: krarup adjust {target} --out RESULTS adjusts it")
    return EXIT_OK


def _orient_summary(result: krarup.NetworkResult, out: Path, limit: int = 20) -> None:
    print(
        f"{result.kind} orientation   status: {result.status}   method: {result.method}   "
        f"sigma0: {result.sigma0:.6g}   redundancy: {result.redundancy}"
    )
    if result.message:
        print(f"message: {result.message}")
    for name, p in result.parameters.items():
        sd = "fixed" if p["fixed"] else f"sd {p['sd']:.6g}"
        print(f"  {name:<8}{p['value']:>18.8g}   {sd}")
    gross = result.gross_errors
    print(f"gross errors: {len(gross)}")
    for g in gross[:limit]:
        print(f"  {g['kind']:<11} point {g['label']:<20} u = {g['u']:9.2f}   p = {g['p']:.2e}")
    if len(gross) > limit:
        print(f"  ... and {len(gross) - limit} more (see gross_errors.csv)")
    print(f"results: {out}")


def cmd_orient(args) -> int:

    settings = _settings(args.set)
    if args.method:
        settings = {"method": args.method, **settings}
    out = _out_path(args.out, "--out")
    absolute = args.orientation == "absolute"
    _check_outputs(out, None, [args.model, args.control] if absolute else [args.project])
    if args.orientation == "absolute":
        result = krarup.orient_absolute(
            args.model,
            args.control,
            sigma_xy=args.sigma_xy,
            sigma_z=args.sigma_z,
            angle_unit=args.angle_unit,
            settings=settings,
        )
    elif args.orientation == "relative":
        result = krarup.orient_relative(args.project, *args.images, settings=settings)
    else:
        result = krarup.orient_resection(args.project, args.image, settings=settings)
    _write_outputs(result, out)
    try:
        _orient_summary(result, out)
    except KeyboardInterrupt:
        raise _Interrupted(_written(out, None)) from None
    return EXIT_OK if result.status in ("converged", "not_converged") else EXIT_FAILED


def cmd_options(args) -> int:
    """Every option of `--set` and project.toml `[adjustment]`, as the core declares them."""
    rows = [("option", "default", "values", "meaning")] + [
        tuple(row) for row in krarup.option_table()
    ]
    widths = [max(len(r[k]) for r in rows) for k in range(3)]
    for r in rows:
        print(f"{r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[2]:<{widths[2]}}  {r[3]}")
    return EXIT_OK


def _threads(text: str) -> int:
    """--threads: a whole number >= 0 (0: one per core; the core caps large counts)."""
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a whole number") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 (one per core) or more, got {value}")
    return value


def _lazy(module: str, function: str):
    """A command that lives in `module`, imported only when that command runs."""

    def run(args) -> int:
        import importlib

        return getattr(importlib.import_module(module), function)(args)

    return run


def _add_orient(sub) -> None:
    p = sub.add_parser("orient", help="absolute, relative or resection orientation")
    kinds = p.add_subparsers(dest="orientation", required=True)

    def common(q):
        q.add_argument("--out", required=True, help="results folder")
        q.add_argument("--method", help=METHOD_HELP)
        q.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help=SET_HELP)
        q.set_defaults(func=cmd_orient)

    q = kinds.add_parser("absolute", help="7-parameter similarity from model to ground")
    q.add_argument("--model", required=True, help="MODEL.csv: point,X,Y,Z")
    q.add_argument("--control", required=True, help="control.csv (docs/format.md)")
    q.add_argument("--sigma-xy", type=float, help="sigma of X, Y where control.csv has none")
    q.add_argument("--sigma-z", type=float, help="sigma of Z where control.csv has none")
    q.add_argument("--angle-unit", default="gon", help="gon | deg | rad (output)")
    common(q)
    q = kinds.add_parser("relative", help="dependent relative orientation of two images")
    q.add_argument("project", help="a folder holding project.toml, or the file")
    q.add_argument(
        "--images",
        nargs=2,
        required=True,
        metavar=("A", "B"),
        help="the two images (labels of images.csv): A is held fixed, B is oriented to it",
    )
    common(q)
    q = kinds.add_parser("resection", help="one image's exterior orientation from control")
    q.add_argument("project", help="a folder holding project.toml, or the file")
    q.add_argument("--image", required=True, help="the image to orient (its label in images.csv)")
    common(q)


COMMANDS = ("adjust", "simulate", "demo", "orient", "evaluate", "options")


def build_parser(only: str | None = None):
    """The argument parser; with `only`, just that command's (a start-up of milliseconds:
    the `krarup` command names its subcommand first)."""
    import argparse

    from krarup._arguments import evaluate_arguments, simulate_arguments

    class Version(argparse.Action):
        """--version, loading the core (which knows it) only when asked."""

        def __call__(self, parser, namespace, values, option_string=None):
            print(krarup.__version__)
            parser.exit()

    parser = argparse.ArgumentParser(prog="krarup", description=__doc__)
    parser.add_argument(
        "--version", action=Version, nargs=0, help="show the version number and exit"
    )
    sub = parser.add_subparsers(dest="command", required=True)

    def wanted(name: str) -> bool:
        return only is None or only == name

    if wanted("adjust"):
        _add_adjust(sub)
    if wanted("simulate"):
        p = sub.add_parser("simulate", help="write a synthetic aerial block with planted errors")
        simulate_arguments(p)
        p.set_defaults(func=_lazy("krarup.simulate", "run_from_args"))
    if wanted("demo"):
        _add_demo(sub)
    if wanted("orient"):
        _add_orient(sub)
    if wanted("evaluate"):
        p = sub.add_parser(
            "evaluate",
            help="compare the methods on simulated blocks (Monte-Carlo; docs/evaluation.md)",
        )
        evaluate_arguments(p)
        p.set_defaults(func=_lazy("krarup.evaluate", "run_from_args"))
    if wanted("options"):
        p = sub.add_parser(
            "options", help="list every option of --set and project.toml: default, values, meaning"
        )
        p.set_defaults(func=cmd_options)
    return parser


def _add_adjust(sub) -> None:
    p = sub.add_parser("adjust", help="adjust a project and write the results folder")
    p.add_argument(
        "project",
        help="a folder holding project.toml, the file itself, a BAL file (.txt, .bz2), or a "
        "COLMAP model folder (sparse/0: cameras, images, points3D as .bin or .txt)",
    )
    p.add_argument("--out", required=True, help="results folder")
    p.add_argument("--method", help=METHOD_HELP)
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help=SET_HELP)
    p.add_argument(
        "--threads",
        type=_threads,
        help="worker threads (default and 0: one per core; at most 4 per core)",
    )
    p.add_argument("--quiet", action="store_true", help="no per-iteration lines")
    p.add_argument(
        "--precision",
        action="store_true",
        help="also compute standard deviations, redundancy numbers and reliability "
        "(the same as --set precision=true)",
    )
    p.add_argument(
        "--export",
        help="also write the adjusted model in its own format (BAL: a file; COLMAP: a folder, "
        "text or binary as read)",
    )
    p.set_defaults(func=cmd_adjust)


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="adjust the bundled example block and report")
    p.add_argument("--out", help="results folder (default: a new temporary folder)")
    p.add_argument("--method", help=METHOD_HELP)
    p.add_argument("--threads", type=_threads, help="worker threads (as for adjust)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument(
        "--copy",
        metavar="DIR",
        help="only copy the bundled block into the new folder DIR (a project to look at, edit "
        "and adjust), adjusting nothing",
    )
    p.set_defaults(func=cmd_demo)


def _error(text: str) -> None:
    """A line on standard error, if there is one: without it the exit code still tells."""
    stream = sys.stderr
    if stream is None:
        return
    try:
        stream.write(text + "\n")
        stream.flush()
    except (OSError, ValueError):
        pass


class _Stdout:
    """Standard output for one command. When the reader has gone (`| head`) the rest of the
    output is dropped; when a write fails otherwise (a full disk) that is remembered. Neither
    stops the run, so the exit code is the run's own (a failed write turns 0 into 1)."""

    def __init__(self, stream) -> None:
        self._stream = stream
        self._dropped = False
        self.error: OSError | None = None

    def write(self, text: str) -> int:
        if not self._dropped:
            try:
                return self._stream.write(text)
            except OSError as e:
                self._failed(e)
        return len(text)

    def flush(self) -> None:
        if not self._dropped:
            try:
                self._stream.flush()
            except OSError as e:
                self._failed(e)

    def _failed(self, e: OSError) -> None:
        self._dropped = True
        if not isinstance(e, BrokenPipeError) and self.error is None:
            self.error = e
        # The interpreter flushes stdout once more at exit: let that go to /dev/null.
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, self._stream.fileno())
            os.close(null)
        except (OSError, ValueError, AttributeError):
            pass

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    _error(f"krarup: warning: {message}")


def _run(argv: list[str] | None) -> int:
    try:
        given = sys.argv[1:] if argv is None else argv
        only = given[0] if given and given[0] in COMMANDS else None
        args = build_parser(only).parse_args(argv)
        return args.func(args)
    except KeyboardInterrupt as e:  # the core stops after the iteration it is in
        _error(f"krarup: {e}" if isinstance(e, _Interrupted) else "krarup: interrupted")
        return EXIT_INTERRUPTED
    except (
        krarup.InputError,
        krarup.GeometryError,
        krarup.OptionsError,
        krarup.NetworkError,
    ) as e:
        _error(f"krarup: error: {e}")
        return EXIT_BAD_INPUT
    except krarup.OutputError as e:
        _error(f"krarup: error: {e}")
        return EXIT_FAILED
    except krarup.InternalError as e:
        _error(f"krarup: {e}")
        return EXIT_FAILED
    except OSError as e:  # reading an input: no permission, a name too long, ...
        where = f"{e.filename}: " if e.filename else ""
        _error(f"krarup: error: {where}{e.strerror or e}")
        return EXIT_BAD_INPUT


def main(argv: list[str] | None = None) -> int:
    import warnings

    real_stdout = sys.stdout
    out = _Stdout(real_stdout) if real_stdout is not None else None
    if out is not None:
        sys.stdout = out
    shown = warnings.showwarning
    warnings.showwarning = _show_warning
    try:
        exiting = False
        try:
            code = _run(argv)
        except SystemExit as e:  # argparse: --help, --version, bad arguments; raised on below
            exiting = True
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
            if isinstance(e.code, str):
                _error(e.code)
        if out is not None:
            out.flush()
            if out.error is not None:
                _error(f"krarup: error: cannot write to standard output: {out.error.strerror}")
                code = EXIT_FAILED if code == EXIT_OK else code
        if exiting:
            raise SystemExit(code)
        return code
    except KeyboardInterrupt:  # Ctrl-C while loading or parsing
        _error("krarup: interrupted")
        return EXIT_INTERRUPTED
    finally:
        warnings.showwarning = shown
        if out is not None:
            sys.stdout = real_stdout


if __name__ == "__main__":
    sys.exit(main())
