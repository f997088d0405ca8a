"""Orientations on the Danish schedule: absolute (7-parameter similarity), dependent relative
orientation of two images, resection of one image. See docs/orientation.md."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from krarup._krarup import NetworkResult
from krarup._krarup import orient_absolute as _orient_absolute
from krarup._krarup import orient_relative as _orient_relative
from krarup._krarup import orient_resection as _orient_resection
from krarup.network import _option_pairs


def orient_absolute(
    model: str | Path,
    control: str | Path,
    *,
    sigma_xy: float | None = None,
    sigma_z: float | None = None,
    angle_unit: str = "gon",
    method: str | None = None,
    settings: Mapping[str, Any] | None = None,
) -> NetworkResult:
    """Absolute orientation of MODEL.csv (`point,X,Y,Z`) to control.csv (docs/format.md); the
    sigmas serve for a control.csv without `sigma_xy` / `sigma_z` columns."""
    return _orient_absolute(
        Path(model),
        Path(control),
        sigma_xy,
        sigma_z,
        angle_unit,
        _option_pairs(method, settings),
    )


def orient_relative(
    project: str | Path,
    first: str,
    second: str,
    *,
    method: str | None = None,
    settings: Mapping[str, Any] | None = None,
) -> NetworkResult:
    """Dependent relative orientation of images `first` (fixed) and `second` of a project."""
    return _orient_relative(Path(project), first, second, _option_pairs(method, settings))


def orient_resection(
    project: str | Path,
    image: str,
    *,
    method: str | None = None,
    settings: Mapping[str, Any] | None = None,
) -> NetworkResult:
    """Exterior orientation of one image of a project from its control points."""
    return _orient_resection(Path(project), image, _option_pairs(method, settings))
