"""Gauss-Markov networks on the Danish schedule: a levelling network with a blunder, exact data,
the forms of the design matrix, a nonlinear callable, datum defects and bad input."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import krarup

DOCS = Path(__file__).resolve().parents[1] / "docs" / "network.md"

HEIGHTS = {"A": 100.0, "B": 101.234, "C": 99.876, "D": 102.5, "E": 100.75, "F": 98.9, "G": 101.1}
LINES = [
    ("A", "B"), ("B", "C"), ("C", "D"), ("D", "E"), ("E", "F"), ("F", "G"), ("G", "A"),
    ("A", "C"), ("B", "D"), ("C", "E"), ("D", "F"), ("E", "G"), ("F", "A"), ("G", "B"),
    ("A", "D"), ("B", "E"), ("C", "F"),
]  # fmt: skip
SIGMA = 0.002  # m


def levelling(noise=True, blunder=None, seed=4):
    """Design matrix, observed height differences and names; heights[to] - heights[from]."""
    names = list(HEIGHTS)
    a = np.zeros((len(LINES), len(names)))
    for k, (f, t) in enumerate(LINES):
        a[k, names.index(t)] = 1.0
        a[k, names.index(f)] = -1.0
    truth = np.array([HEIGHTS[n] for n in names])
    rng = np.random.default_rng(seed)
    dh = a @ truth + (rng.normal(0.0, SIGMA, len(LINES)) if noise else 0.0)
    if blunder is not None:
        dh[blunder[0]] += blunder[1]
    x0 = np.full(len(names), 100.0)
    x0[0] = HEIGHTS["A"]
    return a, dh, names, x0, truth


def run(a, dh, names, x0, **kw):
    labels = [f"{f}-{t}" for f, t in LINES]
    return krarup.adjust_network(a, dh, SIGMA, fixed=["A"], names=names, x0=x0, labels=labels, **kw)


def test_levelling_blunder_is_flagged_by_danish_only():
    a, dh, names, x0, truth = levelling(blunder=(9, 0.03))
    res = run(a, dh, names, x0)
    assert res.status == "converged" and res.method == "danish"
    phases = [t["phase"] for t in res.trace]
    assert phases[0] == "least_squares" and "drastic" in phases and phases[-1] == "soft"
    assert set(res.trace[0]) >= {"iteration", "sigma0", "reduced", "rejected", "max_correction"}
    assert [g["label"] for g in res.gross_errors] == ["C-E"]
    assert res.gross_errors[0]["v"][0] == pytest.approx(0.03, abs=4 * SIGMA)
    assert np.all(np.abs(res.x - truth) < 4 * res.sd_x + 1e-12)
    assert 0.4 < res.sigma0 / SIGMA < 2.0
    ls = run(a, dh, names, x0, method="least_squares")
    assert ls.status == "converged" and not ls.gross.any()
    assert ls.sigma0 > 2 * res.sigma0


def test_redundancy_numbers_sum_to_n_minus_u():
    a, dh, names, x0, _ = levelling()
    res = run(a, dh, names, x0, method="least_squares")
    n, u = len(LINES), len(names) - 1
    assert res.redundancy == n - u
    assert res.redundancy_numbers.sum() == pytest.approx(n - u, abs=1e-9)
    assert np.all((res.redundancy_numbers > 0) & (res.redundancy_numbers < 1))
    assert res.sd_x[0] == 0.0 and res.fixed[0] and not res.fixed[1:].any()


def test_noise_free_levelling_is_exact():
    a, dh, names, x0, truth = levelling(noise=False)
    res = run(a, dh, names, x0, method="least_squares")
    assert res.status == "converged"
    np.testing.assert_allclose(res.x, truth, atol=1e-10)
    assert not res.gross.any()
    assert np.nanmax(np.abs(res.v)) < 1e-10


def test_noise_free_levelling_is_exact_with_the_danish_method():
    a, dh, names, x0, truth = levelling(noise=False)
    res = run(a, dh, names, x0)
    assert res.status == "converged"
    np.testing.assert_allclose(res.x, truth, atol=1e-10)


class _Coo:
    """A scipy.sparse-like matrix: anything with tocoo()."""

    def __init__(self, a):
        r, c = np.nonzero(a)
        self.row, self.col, self.data, self.shape = r, c, a[r, c], a.shape

    def tocoo(self):
        return self


def test_dense_triplet_and_sparse_like_designs_agree():
    a, dh, names, x0, _ = levelling(blunder=(3, -0.02))
    dense = run(a, dh, names, x0)
    r, c = np.nonzero(a)
    trip = run((r, c, a[r, c]), dh, names, x0)
    coo = run(_Coo(a), dh, names, x0)
    sparse = run(a, dh, names, x0, settings={"linear_solver": "sparse"})
    for other in (trip, coo, sparse):
        np.testing.assert_allclose(other.x, dense.x, atol=1e-10)
        np.testing.assert_array_equal(other.gross, dense.gross)
        np.testing.assert_allclose(other.sd_x, dense.sd_x, rtol=1e-8)


def test_datum_defect_is_reported_as_singular():
    a, dh, names, x0, _ = levelling()
    res = krarup.adjust_network(a, dh, SIGMA, names=names, x0=x0)
    assert res.status == "singular"
    assert "datum defect" in res.message and "A" in res.message


def test_nonlinear_distance_network_flags_its_blunder():
    fixed_pts = np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 1000.0], [1000.0, 1000.0]])
    truth = np.array([420.0, 380.0, 610.0, 720.0])  # two new points P, Q
    pairs = [(i, 4) for i in range(4)] + [(i, 5) for i in range(4)] + [(4, 5)]

    def coords(x):
        return np.vstack([fixed_pts, x.reshape(2, 2)])

    def distances(x):
        p = coords(x)
        return np.array([np.linalg.norm(p[i] - p[j]) for i, j in pairs])

    rng = np.random.default_rng(1)
    observed = distances(truth) + rng.normal(0, 0.005, len(pairs))
    observed[5] += 0.2

    def f(x):
        p = coords(x)
        v = observed - distances(x)
        jac = np.zeros((len(pairs), 4))
        for k, (i, j) in enumerate(pairs):
            d = p[i] - p[j]
            e = d / np.linalg.norm(d)
            jac[k, 2 * (j - 4) : 2 * (j - 4) + 2] = e  # v = l - |p_i - p_j|: dv/dp_j = +e
            if i >= 4:
                jac[k, 2 * (i - 4) : 2 * (i - 4) + 2] = -e
        return v, jac

    res = krarup.adjust_nonlinear(f, truth + 3.0, 0.005, names=["Px", "Py", "Qx", "Qy"])
    assert res.status == "converged"
    assert [g["group"] for g in res.gross_errors] == [5]
    np.testing.assert_allclose(res.x, truth, atol=0.05)


def test_exception_in_the_callable_is_raised_cleanly():
    calls = []

    def f(x):
        calls.append(1)
        if len(calls) > 2:
            raise ZeroDivisionError("boom in the model")
        return np.array([1.0 - x[0], 2.0 - x[0], 1.5 - x[0]]), -np.ones((3, 1))

    with pytest.raises(ZeroDivisionError, match="boom in the model"):
        krarup.adjust_nonlinear(f, [0.0], 1.0)


def test_bad_network_input_is_refused():
    a, dh, names, x0, _ = levelling()
    with pytest.raises(krarup.NetworkError, match="rows"):
        krarup.adjust_network(a[:-1], dh, SIGMA, fixed=[0])
    with pytest.raises(krarup.NetworkError, match="sigmas"):
        krarup.adjust_network(a, dh, [SIGMA, SIGMA], fixed=[0])
    with pytest.raises(krarup.NetworkError, match="sigma must be positive"):
        krarup.adjust_network(a, dh, -1.0, fixed=[0])
    with pytest.raises(krarup.NetworkError, match="not consecutive"):
        krarup.adjust_network(a, dh, SIGMA, fixed=[0], groups=[0, 1, 0] + list(range(2, 16)))
    with pytest.raises(krarup.NetworkError, match="components"):
        krarup.adjust_network(a, dh, SIGMA, fixed=[0], groups=[0] * 4 + list(range(1, 14)))
    with pytest.raises(krarup.OptionsError):
        krarup.adjust_network(a, dh, SIGMA, fixed=[0], settings={"no_such_option": 1})


def test_network_results_folder(tmp_path):
    a, dh, names, x0, _ = levelling(blunder=(9, 0.03))
    res = run(a, dh, names, x0)
    written = res.write(tmp_path / "out")
    assert {Path(p).name for p in written} >= {"summary.json", "parameters.csv"}
    text = (tmp_path / "out" / "gross_errors.csv").read_text().splitlines()
    assert len(text) == 2 and ",C-E," in text[1]
    assert res.summary["gross_errors"] == 1


def test_docs_example_runs():
    code = re.search(r"```python\n(.*?)```", DOCS.read_text(), re.S).group(1)
    namespace: dict = {}
    exec(compile(code, str(DOCS), "exec"), namespace)
    assert [g["label"] for g in namespace["result"].gross_errors] == ["B-C"]


def test_stub_lists_every_member_of_network_result():
    from test_stubs import _stub_names

    _, members = _stub_names()
    public = {n for n in dir(krarup.NetworkResult) if not n.startswith("_")}
    assert members["NetworkResult"] == public
