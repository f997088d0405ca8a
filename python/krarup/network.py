"""Gauss-Markov networks on the Danish schedule: linear (a design matrix) or nonlinear (a
Python function returning residuals and their Jacobian). See docs/network.md."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from krarup._krarup import NetworkError, NetworkResult
from krarup._krarup import adjust_linear as _adjust_linear
from krarup._krarup import adjust_nonlinear as _adjust_nonlinear


def _option_pairs(method: str | None, settings: Mapping[str, Any] | None) -> list[tuple[str, str]]:
    def text(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        return str(v)

    pairs = [(k, text(v)) for k, v in (settings or {}).items()]
    if method is not None:
        pairs.insert(0, ("method", method))
    return pairs


def _triplets(
    matrix: Any, rows: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(rows, cols, values, columns) of a dense array, a scipy.sparse matrix (anything with
    `tocoo()`) or a (rows, cols, values) triplet."""
    if hasattr(matrix, "tocoo"):
        coo = matrix.tocoo()
        return (
            np.asarray(coo.row, dtype=np.int64),
            np.asarray(coo.col, dtype=np.int64),
            np.asarray(coo.data, dtype=float),
            int(coo.shape[1]),
        )
    if isinstance(matrix, tuple) and len(matrix) == 3:
        r, c, v = (np.asarray(a).ravel() for a in matrix)
        if not (len(r) == len(c) == len(v)):
            raise NetworkError("the triplet (rows, cols, values) has arrays of different lengths")
        if len(r) and (r.min() < 0 or c.min() < 0):
            raise NetworkError("the triplet has negative indices")
        for what, idx in (("row", r), ("column", c)):
            bad = np.flatnonzero(np.asarray(idx, dtype=float) % 1 != 0)
            if bad.size:  # astype(int64) would truncate it
                raise NetworkError(f"the triplet has {what} index {float(idx[bad[0]])}: not whole")
        cols = int(c.max()) + 1 if len(c) else 0
        return r.astype(np.int64), c.astype(np.int64), v.astype(float), cols
    a = np.asarray(matrix, dtype=float)
    if a.ndim != 2:
        raise NetworkError(f"the matrix must be 2-dimensional, got shape {a.shape}")
    if rows is not None and a.shape[0] != rows:
        raise NetworkError(f"the matrix has {a.shape[0]} rows, expected {rows}")
    r, c = np.nonzero(a)
    return r.astype(np.int64), c.astype(np.int64), a[r, c], a.shape[1]


def _groups(groups: Sequence[Any] | None, n: int) -> tuple[list[int], list[int]]:
    """Group sizes and, per component, its group, from group ids per component."""
    if groups is None:
        return [1] * n, list(range(n))
    ids = list(groups)
    if len(ids) != n:
        raise NetworkError(f"groups has {len(ids)} entries, the observations {n}")
    sizes: list[int] = []
    of: list[int] = []
    seen: set = set()
    for k, g in enumerate(ids):
        if k > 0 and g == ids[k - 1]:
            sizes[-1] += 1
        else:
            if g in seen:
                raise NetworkError(f"the components of group {g!r} are not consecutive")
            seen.add(g)
            sizes.append(1)
        of.append(len(sizes) - 1)
    return sizes, of


def _group_sigmas(sigmas: Any, sizes: list[int], of: list[int]) -> list[float]:
    s = np.atleast_1d(np.asarray(sigmas, dtype=float))
    n = len(of)
    if s.size == 1:
        return [float(s[0])] * len(sizes)
    if s.size == n:  # per component: the group's RMS
        acc = np.zeros(len(sizes))
        np.add.at(acc, np.asarray(of), s**2)
        return [float(v) for v in np.sqrt(acc / np.asarray(sizes))]
    if s.size == len(sizes):
        return [float(v) for v in s]
    raise NetworkError(
        f"sigmas has {s.size} entries: give one, one per observation ({n}) or one per group "
        f"({len(sizes)})"
    )


def _index(item: Any) -> int:
    """An unknown's index: a whole number, never a truncated fraction."""
    try:
        value = float(item)
    except (TypeError, ValueError):
        raise NetworkError(f"fixed holds {item!r}: not an index or a name") from None
    if isinstance(item, bool) or not value.is_integer():
        raise NetworkError(f"fixed index {item} is not a whole number")
    return int(value)


def _fixed_count(fixed: Any) -> int:
    """How many unknowns `fixed` can hold at most, without building its mask."""
    if fixed is None:
        return 0
    arr = np.asarray(fixed)
    return int(arr.sum()) if arr.dtype == bool else arr.size


def _fixed(fixed: Any, u: int, names: list[str]) -> list[bool]:
    if fixed is None:
        return [False] * u
    arr = np.asarray(fixed)
    if arr.dtype == bool:
        if arr.size != u:
            raise NetworkError(f"fixed has {arr.size} flags, the unknowns {u}")
        return [bool(v) for v in arr.ravel()]
    mask = [False] * u
    for item in list(fixed):
        if isinstance(item, str):
            if item not in names:
                raise NetworkError(f"fixed names an unknown '{item}' that is not in names")
            mask[names.index(item)] = True
        else:
            k = _index(item)
            if not 0 <= k < u:
                raise NetworkError(f"fixed index {k} is outside the {u} unknowns")
            mask[k] = True
    return mask


def _common(u: int, names, labels, x0, fixed, sigmas, groups, n):
    names = [str(v) for v in names] if names is not None else [f"x{i}" for i in range(u)]
    if len(names) != u:
        raise NetworkError(f"names has {len(names)} entries, the unknowns {u}")
    x0 = [0.0] * u if x0 is None else [float(v) for v in np.asarray(x0, dtype=float).ravel()]
    if len(x0) != u:
        raise NetworkError(f"x0 has {len(x0)} values, the unknowns {u}")
    sizes, of = _groups(groups, n)
    sig = _group_sigmas(sigmas, sizes, of)
    labels = [str(v) for v in labels] if labels is not None else None
    return names, x0, _fixed(fixed, u, names), sizes, sig, labels


def adjust_network(
    design: Any,
    observed: Any,
    sigmas: Any = 1.0,
    *,
    groups: Sequence[Any] | None = None,
    fixed: Any = None,
    x0: Any = None,
    names: Sequence[str] | None = None,
    labels: Sequence[str] | None = None,
    unknowns: int | None = None,
    method: str | None = None,
    settings: Mapping[str, Any] | None = None,
    sigma_ref: float | None = None,
    length_scale: float = 1.0,
) -> NetworkResult:
    """Adjust the linear Gauss-Markov model l + v = A x (v = l - A x, observed minus computed).

    `design` is A: a dense 2-D array, a scipy.sparse matrix, or a (rows, cols, values)
    triplet. `observed` is l. `groups` gives a group id per observation (consecutive
    components with the same id form one group of 1-3 components; default: one group per
    observation); `sigmas` is one value, one per observation (a group takes their RMS) or one
    per group. `fixed`: a boolean mask, or indices or names of unknowns held at `x0`.
    `method` and `settings` as for `krarup.adjust` (default: the Danish method).
    """
    observed = np.asarray(observed, dtype=float).ravel()
    n = observed.size
    r, c, v, cols = _triplets(design, n)
    dense = not (hasattr(design, "tocoo") or isinstance(design, tuple))
    if unknowns is not None and (unknowns < 0 or unknowns != int(unknowns)):
        raise NetworkError(f"unknowns must be a whole number >= 0, got {unknowns!r}")
    if unknowns is None and not dense and len(c):
        # The unknowns are numbered by the largest column: a stray index such as 1e8 would
        # make that many unknowns (and allocate for them) although no observation has them.
        used = np.unique(c).size
        declared = max(len(names) if names is not None else 0, np.size(x0) if x0 is not None else 0)
        if declared < cols and cols - used > _fixed_count(fixed):
            raise NetworkError(
                f"the design matrix has column {cols - 1}, which makes {cols} unknowns, but "
                f"only {used} columns have entries: the others cannot be determined (number "
                "the unknowns from 0, or give `unknowns` and fix the unused ones)"
            )
    u = unknowns or max(
        cols,
        len(names) if names is not None else 0,
        np.asarray(x0).size if x0 is not None else 0,
    )
    if len(c) and c.max() >= u:
        raise NetworkError(f"the design matrix has column {int(c.max())}, the unknowns {u}")
    names, x0, mask, sizes, sig, labels = _common(u, names, labels, x0, fixed, sigmas, groups, n)
    return _adjust_linear(
        r.tolist(),
        c.tolist(),
        v.tolist(),
        u,
        observed.tolist(),
        sizes,
        sig,
        mask,
        x0,
        names,
        labels,
        sigma_ref,
        length_scale,
        _option_pairs(method, settings),
    )


def adjust_nonlinear(
    f: Callable[[np.ndarray], tuple[Any, Any]],
    x0: Any,
    sigmas: Any = 1.0,
    *,
    groups: Sequence[Any] | None = None,
    fixed: Any = None,
    names: Sequence[str] | None = None,
    labels: Sequence[str] | None = None,
    method: str | None = None,
    settings: Mapping[str, Any] | None = None,
    sigma_ref: float | None = None,
    length_scale: float = 1.0,
) -> NetworkResult:
    """Adjust a nonlinear Gauss-Markov model. `f(x)` returns `(v, J)`: the residuals
    v = observed - computed at x and their Jacobian dv/dx (dense (n, u) array, scipy.sparse
    matrix or (rows, cols, values) triplet). An exception raised by `f` is raised from here.
    Other arguments as for `adjust_network`."""
    x0 = np.asarray(x0, dtype=float).ravel()
    u = x0.size
    v0, _ = f(x0.copy())
    n = np.asarray(v0, dtype=float).size

    def evaluate(x):
        v, jac = f(np.array(x, dtype=float))
        v = np.asarray(v, dtype=float).ravel()
        r, c, vals, _ = _triplets(jac, v.size)
        return v.tolist(), r.tolist(), c.tolist(), vals.tolist()

    names, x0l, mask, sizes, sig, labels = _common(u, names, labels, x0, fixed, sigmas, groups, n)
    return _adjust_nonlinear(
        evaluate,
        n,
        sizes,
        sig,
        mask,
        x0l,
        names,
        labels,
        sigma_ref,
        length_scale,
        _option_pairs(method, settings),
    )
