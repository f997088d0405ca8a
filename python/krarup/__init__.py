"""krarup: bundle adjustment with automatic gross error detection by the Danish method.

>>> import krarup
>>> project = krarup.read_project("demo")  # made by `krarup demo --copy demo`
>>> result = krarup.adjust(project)            # method from project.toml, default danish
>>> result.status, result.sigma0, len(result.gross_errors)
>>> result.write("results")
"""

from __future__ import annotations

TYPE_CHECKING = False  # typing and pathlib cost start-up time: loaded where they are used
if TYPE_CHECKING:
    from collections.abc import Callable, Mapping
    from pathlib import Path
    from typing import Any

    from krarup._krarup import Project, Result

# The compiled core and the Python modules are loaded when a name of theirs is first used:
# `import krarup` (and so the `krarup` command's start-up) stays cheap, and Ctrl-C while they
# load reaches the command's own handler.
_CORE_NAMES = (
    "OPTION_NAMES",
    "GeometryError",
    "InputError",
    "InternalError",
    "KrarupError",
    "NetworkError",
    "NetworkResult",
    "OptionsError",
    "OutputError",
    "Project",
    "Result",
    "__version__",
    "default_options",
    "option_table",
)
_FROM_MODULES = {
    "adjust_network": "krarup.network",
    "adjust_nonlinear": "krarup.network",
    "orient_absolute": "krarup.orient",
    "orient_relative": "krarup.orient",
    "orient_resection": "krarup.orient",
}
_SUBMODULES = ("simulate", "evaluate", "network", "orient", "cli")


def __getattr__(name: str) -> Any:
    import importlib

    if name in _CORE_NAMES:
        value = getattr(importlib.import_module("krarup._krarup"), name)
    elif name in _FROM_MODULES:
        value = getattr(importlib.import_module(_FROM_MODULES[name]), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"krarup.{name}")
    else:
        raise AttributeError(f"module 'krarup' has no attribute '{name}'")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__) | set(_SUBMODULES))


__all__ = sorted(
    [
        *_CORE_NAMES,
        *_FROM_MODULES,
        "adjust",
        "evaluate",
        "read_bal",
        "read_colmap",
        "read_project",
        "simulate",
    ]
)


_COLMAP_FILES = {
    f"{stem}.{ext}" for stem in ("cameras", "images", "points3D") for ext in ("bin", "txt")
}


def _is_colmap_folder(path: Path) -> bool:
    return (
        path.is_dir()
        and not (path / "project.toml").exists()
        and ((path / "cameras.bin").is_file() or (path / "cameras.txt").is_file())
    )


def read_project(path: str | Path) -> Project:
    """Read the input at `path`, detected from the path: a folder holding project.toml or a
    `.toml` file is a photogrammetric project; a folder holding `cameras.bin` or `cameras.txt`
    (such as COLMAP's `sparse/0`), or one of a COLMAP model's files, a COLMAP model; any other
    file (`.txt`, `.bz2`) a BAL problem."""
    from pathlib import Path

    from krarup._krarup import read_project as _read_project

    path = Path(path)
    if _is_colmap_folder(path):
        return read_colmap(path)
    if path.is_file() and path.name in _COLMAP_FILES and _is_colmap_folder(path.parent):
        return read_colmap(path.parent)
    if path.is_file() and path.suffix != ".toml":
        return read_bal(path)
    return _read_project(path)


def read_bal(path: str | Path) -> Project:
    """Read a BAL problem ("Bundle Adjustment in the Large"), plain text or bzip2."""
    from pathlib import Path

    from krarup._krarup import read_bal as _read_bal

    return _read_bal(Path(path))


def read_colmap(path: str | Path) -> Project:
    """Read a COLMAP sparse model: a folder holding cameras, images and points3D, binary
    (`.bin`, read first when all three are there) or text (`.txt`). The intrinsics are held
    fixed in the adjustment; the poses and points are adjusted."""
    from pathlib import Path

    from krarup._krarup import read_colmap as _read_colmap

    return _read_colmap(Path(path))


def _option_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def adjust(
    project: Project | str | Path,
    *,
    method: str | None = None,
    settings: Mapping[str, Any] | None = None,
    threads: int | None = None,
    progress: Callable[[dict], None] | None = None,
) -> Result:
    """Adjust a project and return its result.

    `method` and `settings` (option name to value, as `--set` takes them) apply over the
    options of project.toml; `threads` defaults to all cores; `progress` is called with a
    dict (phase, iteration, sigma0, reduced, rejected, max_correction) after each iteration;
    if it raises, or on Ctrl-C, the adjustment stops after that iteration and the exception is
    raised.
    Not converging is a status of the result, not an exception; bad input raises InputError,
    a block without datum or with undetermined points GeometryError.
    """
    from krarup._krarup import Project
    from krarup._krarup import adjust as _adjust

    if not isinstance(project, Project):
        project = read_project(project)
    pairs = [(k, _option_text(v)) for k, v in (settings or {}).items()]
    if method is not None:
        pairs.insert(0, ("method", method))
    return _adjust(project, pairs, threads, progress)
