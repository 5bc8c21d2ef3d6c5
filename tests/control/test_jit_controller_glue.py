"""The controller's per-decision glue: compiled and shortcut paths against the numpy code, bit for bit.

The capped ``link`` bounds of a topology in one call (``link_caps`` against
``Budget.capped(topology_caps(...))``), the capped ``link`` repair (``repair_link_capped``
against the numpy operations, with ties at the bounds and signed zeros), the unreachable
nodes (``unreached`` against the breadth-first ``unreachable``), the reverse edges of a
``link`` budget (against a dictionary of the edges written out here), the dense Jacobian
pattern's shortcut (against the general construction) and whole decisions of a moving team
with the kernels on and off.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rhcast.comms import _jit
from rhcast.control import Budget, RecedingHorizonController, Topology
from rhcast.control._program import hop_mask
from rhcast.control._validate import check_state, unreachable
from rhcast.control.policy import topology_caps
from rhcast.errors import InputError
from tests.conftest import assert_same_bits as _same_bits
from tests.conftest import on_numpy_path as _numpy

needs_kernels = pytest.mark.skipif(not _jit.jit_available(), reason="needs the compiled kernels")


@pytest.fixture(autouse=True)
def _kernels_on(kernels_on):
    """Every test here starts with the kernels on (``kernels_on`` in tests/conftest.py)."""


def _link_budget(rng, n, p=0.5, mu=None):
    A = np.triu(rng.random((n, n)) < p, 1)
    A = A | A.T
    mu = rng.uniform(0.5, 3.0, n) if mu is None else mu
    return Budget.build(A, mu=mu, kind="link")


def _topology(rng, bud, n):
    """Candidates on part of ``bud``'s edges (some listed twice, some outside it), caps with ties."""
    pick = rng.random(bud.n_edges) < 0.7
    rows, cols = list(bud.rows[pick]), list(bud.cols[pick])
    ub = list(rng.choice([0.0, -0.0, 0.3, 1.0, 5.0, 1e300], size=len(rows)) * rng.uniform(0.5, 1.5, len(rows)))
    for e in np.flatnonzero(pick)[:3]:  # listed twice: the smaller bound counts
        rows.append(bud.rows[e])
        cols.append(bud.cols[e])
        ub.append(float(rng.choice([0.0, 0.2, 2.0])))
    for _ in range(2):  # a candidate off the budget's list is ignored
        i, j = rng.integers(0, n, 2)
        if i != j and not np.any((bud.rows == i) & (bud.cols == j)):
            rows.append(i)
            cols.append(j)
            ub.append(1.0)
    return Topology(n=n, rows=np.array(rows), cols=np.array(cols), omega_max=np.array(ub))


@needs_kernels
def test_link_caps_equal_capped_of_topology_caps():
    rng = np.random.default_rng(11)
    kern = _jit.kernel("link_caps")
    for trial in range(60):
        n = int(rng.integers(2, 12))
        bud = _link_budget(rng, n)
        topo = _topology(rng, bud, n)
        omega_min = float(rng.choice([0.0, 0.05, 0.4, 10.0]))
        ref = bud.capped(topology_caps(bud, topo), omega_min)
        index = np.full(n * n, -1, dtype=np.int64)
        index[bud.rows * n + bud.cols] = np.arange(bud.n_edges)
        lb, ub, outside = kern(index, topo.rows, topo.cols, topo.omega_max, n, bud.pair, bud.rows, bud.cols,
                               bud.mu, bud.omega_max, omega_min)
        on_list = np.isin(topo.rows * n + topo.cols, bud.rows * n + bud.cols)
        assert outside == bool(np.any(~on_list & (topo.omega_max > 0)))
        _same_bits(lb, ref.lower)
        _same_bits(ub, ref.upper)
        fast = bud.with_bounds(lb, ub, bud.mu.copy())
        for f in dataclasses.fields(Budget):  # every field, the totals included
            a, b = getattr(fast, f.name), getattr(ref, f.name)
            if isinstance(a, np.ndarray):
                assert a.dtype == b.dtype
                _same_bits(a, b) if a.dtype == np.float64 else np.testing.assert_array_equal(a, b)
            else:
                assert a == b
        assert fast.is_capped and not bud.is_capped


def _repair_numpy(bud: Budget, w: np.ndarray) -> np.ndarray:
    """The capped link repair written out with numpy (docs/controller.md, capped budgets)."""
    lb, ub = bud.lower, bud.upper
    w = np.clip(w, lb, ub)
    w = 0.5 * (w + w[bud.pair])
    excess = w - lb
    tot = np.bincount(bud.rows, weights=excess, minlength=bud.n)
    room = bud.mu - np.bincount(bud.rows, weights=lb, minlength=bud.n)
    f = np.where(tot > room, np.maximum(room, 0.0) / np.maximum(tot, 1e-300), 1.0)
    return np.clip(lb + excess * np.minimum(f[bud.rows], f[bud.cols]), lb, ub)


@needs_kernels
def test_capped_link_repair_equals_the_numpy_operations():
    rng = np.random.default_rng(12)
    for trial in range(80):
        n = int(rng.integers(2, 12))
        bud = _link_budget(rng, n, mu=rng.choice([0.1, 1.0, 2.5], n))
        capped = bud.capped(rng.choice([0.0, 0.5, 1.0, 3.0], bud.n_edges), float(rng.choice([0.0, 0.1])))
        # at, below and above the bounds, signed zeros, rows far over budget, NaN
        w = np.where(rng.random(bud.n_edges) < 0.3, capped.lower, rng.uniform(-0.5, 4.0, bud.n_edges))
        w[rng.random(bud.n_edges) < 0.2] = -0.0
        w[rng.random(bud.n_edges) < 0.1] = capped.upper[rng.random(bud.n_edges) < 0.1][:1].sum()
        if trial % 10 == 0 and w.size:
            w[0] = np.nan
        with np.errstate(invalid="ignore"):
            _same_bits(capped.repair(w), _repair_numpy(capped, w))
            _same_bits(capped.repair(w), _numpy(capped.repair, w))


@needs_kernels
def test_unreached_equals_unreachable():
    rng = np.random.default_rng(13)
    kern = _jit.kernel("unreached")
    for trial in range(60):
        n = int(rng.integers(1, 14))
        A = rng.random((n, n)) < rng.uniform(0.05, 0.4)
        np.fill_diagonal(A, False)
        rows, cols = (v.astype(np.int64) for v in np.nonzero(A))
        act = rng.random(rows.size) < 0.6
        x = rng.random(n) < 0.3
        x[rng.integers(n)] = True
        got = tuple(kern(rows, cols, act, x).tolist())
        assert got == unreachable(rows[act], cols[act], x)
        # and against its definition: no path from x along the active edges
        reach = set(np.flatnonzero(x).tolist())
        for _ in range(n):
            reach |= {int(rows[e]) for e in np.flatnonzero(act) if cols[e] in reach}
        assert got == tuple(i for i in range(n) if i not in reach)


def test_link_pairs_are_the_reverse_edges():
    rng = np.random.default_rng(14)
    for trial in range(30):
        n = int(rng.integers(2, 20))
        bud = _link_budget(rng, n, p=rng.uniform(0.1, 0.9))
        index = {(int(i), int(j)): e for e, (i, j) in enumerate(zip(bud.rows, bud.cols))}
        expected = [index[(int(j), int(i))] for i, j in zip(bud.rows, bud.cols)]
        assert bud.pair.dtype == np.int64 and bud.pair.tolist() == expected


@pytest.mark.parametrize("kind", ["link", "receiver"])
def test_dense_pattern_shortcut_equals_the_general_mask(kind):
    rng = np.random.default_rng(15)
    A = np.triu(rng.random((9, 9)) < 0.5, 1)
    A = A | A.T
    ctrl = RecedingHorizonController(A, mu=1.0, r=0.5, dt=1.0, budget=kind, predictor="rmc", jacobian_hops=None)
    prog, bud = ctrl._fixed, ctrl.budget
    for trial in range(20):
        capped = bud.capped(rng.choice([0.0, 1.0], bud.n_edges))
        act = capped.active
        ref = hop_mask(bud.n, bud.rows, bud.cols, None, act)
        ref[:, ~act] = False
        if prog._pair_columns(capped):
            lead = np.flatnonzero(np.arange(bud.n_edges) < bud.pair)
            ref[:, lead] |= ref[:, bud.pair[lead]]
        got = prog.pattern_mask(capped)
        np.testing.assert_array_equal(got, ref)
        assert got.flags.c_contiguous == ref.flags.c_contiguous


@pytest.mark.parametrize("x", [np.array([1, 0, 0]), np.array([1.0, 0.0, 1.0]), np.array([True, False, False]),
                               np.array([1, 0, 0], dtype=np.uint8), np.array([1, 0, 0], dtype="m8[s]")])
def test_check_state_accepts_numeric_zero_one_vectors(x):
    np.testing.assert_array_equal(check_state(x, 3), x.astype(bool))


@pytest.mark.parametrize("x", [np.array(["1", "0", "0"]), np.array([1, 0, None], dtype=object),
                               np.array([1, 2, 0]), np.array([1.0, 0.5, 0.0])])
def test_check_state_rejects_other_vectors(x):
    with pytest.raises(InputError, match="x must hold only 0 and 1"):
        check_state(x, 3)


@needs_kernels
def test_moving_team_decisions_with_kernels_on_and_off():
    n = 8
    A = np.ones((n, n)) - np.eye(n)

    def run():
        ctrl = RecedingHorizonController(A, mu=2.0, r=0.7, dt=1.0, budget="link", predictor="rmc", omega_min=0.01)
        out = []
        r2 = np.random.default_rng(17)
        x = np.zeros(n, dtype=bool)
        x[0] = True
        for k in range(8):
            P = r2.random((n, n)) < 0.6
            P = np.triu(P, 1)
            P = P | P.T
            rows, cols = np.nonzero(P)
            ub = np.round(r2.uniform(0.0, 3.0, rows.size), 1)
            ub = np.minimum(ub, ub[np.argsort(cols * n + rows)])  # symmetric caps, some 0
            out.append(ctrl.decide(float(k), x, topology=Topology(n=n, rows=rows, cols=cols, omega_max=ub)))
            x = x | (r2.random(n) < 0.2)
        return out

    on = run()
    off = _numpy(run)
    for a, b in zip(on, off):
        for f in ("W", "omega", "q", "target"):
            _same_bits(getattr(a, f), getattr(b, f))
        for f in ("status", "iterations", "message", "unreachable", "slack", "cost"):
            assert getattr(a, f) == getattr(b, f)


@needs_kernels
@pytest.mark.parametrize("constraint", ["per-node", "network"])
def test_broyden_on_the_pattern_with_kernels_on_and_off(constraint):
    A = np.ones((7, 7)) - np.eye(7)
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.5, dt=0.5, budget="link", predictor="rmc",
                                     constraint=constraint)
    prog, bud = ctrl._fixed, ctrl.budget
    rng = np.random.default_rng(18)
    for trial in range(20):
        x = rng.random(7) < 0.4
        x[0] = True
        mask, rows = ctrl._model_rows(prog, bud, x)
        pr, pc = np.nonzero(mask)
        pattern = (pr, pc, pr * mask.shape[1] + pc)
        Jm = np.zeros(mask.shape)
        Jm[pr, pc] = rng.normal(size=pr.size)
        Jm[rng.random(Jm.shape) < 0.1] = 0.0
        s = rng.normal(size=bud.n_edges)
        s[rng.random(s.size) < 0.3] = 0.0
        s[rng.random(s.size) < 0.1] = -0.0
        dq = rng.normal(size=7)
        got = ctrl._broyden(Jm, mask, rows, s, dq, x, pattern)
        _same_bits(got, _numpy(ctrl._broyden, Jm, mask, rows, s, dq, x, pattern))
        _same_bits(got, ctrl._broyden(Jm, mask, rows, s, dq, x))  # the dense update


@pytest.mark.skipif(_jit.kernel("model_merit") is None, reason="needs the compiled kernels and numpy's BLAS")
def test_model_merit_equals_the_numpy_expressions():
    rng = np.random.default_rng(19)
    kern = _jit.kernel("model_merit")
    for trial in range(60):
        k, E = int(rng.integers(0, 16)), int(rng.integers(1, 200))
        jac = rng.normal(size=(k, E)) * (rng.random((k, E)) < 0.4)
        off = rng.normal(size=k)
        w = rng.uniform(0.0, 2.0, E) * (rng.random(E) < 0.8)
        viol, cost = kern(jac, off, w)
        assert float_bits_equal(viol, float(np.maximum(jac @ w + off, 0.0).sum()))
        assert float_bits_equal(cost, float(np.dot(w, w)))


@needs_kernels
def test_q_violation_equals_q_and_its_violation():
    from rhcast.comms.closure_sensitivity import DEFAULT_RATE_STEP, MIN_STEPS, q_upper_on_edges

    rng = np.random.default_rng(20)
    kern = _jit.kernel("rmc_q_violation")
    for trial in range(30):
        n = int(rng.integers(2, 12))
        A = rng.random((n, n)) < 0.4
        np.fill_diagonal(A, False)
        rows, cols = (v.astype(np.int64) for v in np.nonzero(A))
        w = rng.uniform(0.0, 3.0, rows.size) * (rng.random(rows.size) < 0.8)
        x = rng.random(n) < 0.3
        x[0] = True
        b = (~x) * np.exp(-0.5) + 0.0
        q, finite, viol = kern(n, rows, cols, w, x, 1.0, DEFAULT_RATE_STEP, MIN_STEPS, b)
        ref = q_upper_on_edges(n, rows, cols, w, x, 1.0)
        _same_bits(q, ref)
        assert finite
        assert float_bits_equal(viol, float(np.maximum(ref - b, 0.0).sum()))
    w[0] = np.nan  # a non-finite q is reported, with no violation
    q, finite, viol = kern(n, rows, cols, w, x, 1.0, DEFAULT_RATE_STEP, MIN_STEPS, b)
    assert finite == bool(np.all(np.isfinite(q))) and (finite or viol == 0.0)


def float_bits_equal(a: float, b: float) -> bool:
    return np.float64(a).tobytes() == np.float64(b).tobytes()


@needs_kernels
def test_water_levels_equal_the_numpy_loop():
    from rhcast.control.budget import _levels

    rng = np.random.default_rng(21)
    for trial in range(60):
        n = int(rng.integers(1, 10))
        E = int(rng.integers(0, 30))
        groups = rng.integers(0, n, E).astype(np.int64)
        caps = rng.choice([0.0, -0.0, 0.5, 1.0, 2.0, np.inf], E) * rng.choice([1.0, 1.0, 0.3], E)
        tot = np.bincount(groups, weights=np.where(np.isinf(caps), 3.0, caps), minlength=n)
        totals = tot * rng.choice([0.0, 0.5, 1.0], n)
        _same_bits(_levels(groups, caps, totals, n), _numpy(_levels, groups, caps, totals, n))


@needs_kernels
def test_compiled_state_check_equals_the_numpy_checks():
    for x in ([1, 0, 0], [0, 1, 1], [1, 1, 1]):
        xa = np.array(x, dtype=np.int64)
        got = check_state(xa, 3, compiled=True)
        assert got.dtype == bool
        np.testing.assert_array_equal(got, check_state(xa, 3))
    for x, match in (([1, 2, 0], "only 0 and 1"), ([0, 0, 0], "at least one informed"), ([1, -1, 0], "only 0")):
        with pytest.raises(InputError, match=match):
            check_state(np.array(x, dtype=np.int64), 3, compiled=True)


@pytest.mark.parametrize("E", [7, 40, 130, 1500])
def test_broyden_with_uniform_rows_equals_the_row_by_row_update(E):
    # a dense pattern: every row keeps the same columns, so one row's norm is every row's
    ctrl = RecedingHorizonController(np.ones((3, 3)) - np.eye(3), mu=1.0, r=0.5, dt=1.0, predictor="rmc")
    rng = np.random.default_rng(22 + E)
    for trial in range(30):
        k = int(rng.integers(1, 15))
        col = rng.random(E) < 0.8
        mask = np.repeat(col[None, :], k, axis=0)
        pr, pc = np.nonzero(mask)
        pattern = (pr, pc, pr * E + pc)
        rows = np.arange(k)
        x = np.zeros(k, dtype=bool)
        Jm = np.zeros((k, E))
        Jm[pr, pc] = rng.normal(size=pr.size)
        s = rng.normal(size=E) * rng.choice([1e-8, 1.0, 1e3], E)
        s[rng.random(E) < 0.1] = -0.0
        dq = rng.normal(size=k)
        ref = ctrl._broyden(Jm, mask, rows, s, dq, x, pattern)
        _same_bits(ctrl._broyden(Jm, mask, rows, s, dq, x, pattern, True), ref)
        _same_bits(_numpy(ctrl._broyden, Jm, mask, rows, s, dq, x, pattern, True), ref)
