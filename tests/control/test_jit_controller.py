"""The controller's compiled and sparse paths give the numpy and dense results bit for bit.

The live columns and rows of the Jacobian (``rmc_live`` against ``_reached``), the hop
pattern without all-pairs shortest paths for 1 and 2 hops (against a breadth-first search
written out here), the model rows and Broyden's update on the pattern's entries only
(``pattern=np.nonzero(mask)``, against the dense code), and whole decisions of a moving
team with the kernels on and off.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from rhcast.comms import _jit
from rhcast.control import RecedingHorizonController
from rhcast.control._program import hop_mask
from tests.conftest import assert_same_bits as _same_bits
from tests.conftest import float_bits as _bits
from tests.conftest import on_numpy_path as _numpy

needs_kernels = pytest.mark.skipif(not _jit.jit_available(), reason="needs the compiled kernels")


@pytest.fixture(autouse=True)
def _kernels_on(kernels_on):
    """Every test here starts with the kernels on (``kernels_on`` in tests/conftest.py)."""


def _hops_from(n, rows, cols, on, a):
    """Hop counts from node ``a`` along the edges ``cols[e] -> rows[e]`` with ``on[e]`` (BFS)."""
    dist = np.full(n, np.inf)
    dist[a] = 0
    todo = deque([a])
    while todo:
        u = todo.popleft()
        for e in np.flatnonzero(on & (cols == u)):
            v = rows[e]
            if dist[v] == np.inf:
                dist[v] = dist[u] + 1
                todo.append(v)
    return dist


@pytest.mark.parametrize("hops", [1, 2, 3])
def test_hop_mask_is_the_hop_distance_from_the_receiver(hops):
    rng = np.random.default_rng(hops)
    for trial in range(30):
        n = int(rng.integers(1, 16))
        A = rng.random((n, n)) < rng.uniform(0.05, 0.5)
        np.fill_diagonal(A, False)
        rows, cols = (v.astype(np.int64) for v in np.nonzero(A))
        on = rng.random(rows.size) < 0.7 if trial % 2 else None
        m = hop_mask(n, rows, cols, hops, on)
        onb = np.ones(rows.size, dtype=bool) if on is None else on
        ref = np.zeros((n, rows.size), dtype=bool)
        for e in range(rows.size):
            ref[:, e] = _hops_from(n, rows, cols, onb, rows[e]) <= hops - 1
        np.testing.assert_array_equal(m, ref)
        # every hop count returns the same memory layout (what the model rows are cut from)
        assert m.flags.f_contiguous and m.shape == (n, rows.size)


def _controller(constraint):
    A = np.ones((6, 6)) - np.eye(6)
    return RecedingHorizonController(A, mu=2.0, r=0.5, dt=0.5, predictor="rmc", constraint=constraint,
                                     jacobian_hops=1)


@pytest.mark.parametrize("constraint", ["per-node", "network"])
def test_model_rows_and_broyden_on_the_pattern_equal_the_dense_arrays(constraint):
    ctrl = _controller(constraint)
    prog, bud = ctrl._fixed, ctrl.budget
    rng = np.random.default_rng(5)
    for trial in range(20):
        x = rng.random(6) < 0.4
        x[0] = True
        mask, rows = ctrl._model_rows(prog, bud, x)
        assert mask.flags.c_contiguous
        pattern = np.nonzero(mask)
        J = rng.normal(size=(6, bud.n_edges))
        J[rng.random(J.shape) < 0.2] = 0.0
        J[rng.random(J.shape) < 0.1] = -0.0
        Jm = ctrl._model_jacobian(J, x, mask, rows)
        Jp = ctrl._model_jacobian(J, x, mask, rows, pattern)
        np.testing.assert_array_equal(_bits(Jp), _bits(Jm))
        for _ in range(3):
            s = rng.normal(size=bud.n_edges)
            s[rng.random(s.size) < 0.3] = 0.0
            dq = rng.normal(size=6)
            dense = ctrl._broyden(Jm, mask, rows, s, dq, x)
            sparse = ctrl._broyden(Jm, mask, rows, s, dq, x, pattern)
            np.testing.assert_array_equal(_bits(sparse), _bits(dense))
            assert sparse.flags.c_contiguous == dense.flags.c_contiguous
            Jm = dense


@needs_kernels
def test_live_columns_and_rows_equal_the_numpy_sets():
    from rhcast.control._program import _Base
    from rhcast.control.budget import Budget

    rng = np.random.default_rng(11)

    class _Prog(_Base):
        pass

    for trial in range(40):
        n = int(rng.integers(2, 25))
        A = np.triu(rng.random((n, n)) < rng.uniform(0.1, 0.5), 1)
        A = A | A.T
        if not A.any():
            continue
        bud = Budget.build(A, mu=2.0, kind="link")
        caps = np.where(rng.random(bud.n_edges) < 0.8, rng.uniform(0.0, 2.0, bud.n_edges), 0.0)
        bud = bud.capped(caps)
        omega = np.where(rng.random(bud.n_edges) < 0.6, rng.uniform(0.0, 1.0, bud.n_edges), 0.0)
        x = rng.random(n) < 0.25
        x[rng.integers(n)] = True
        prog = _Prog()
        prog.n = n
        got = prog._live(bud, omega, x)
        ref = _numpy(prog._live, bud, omega, x)
        for a, b in zip(got, ref):
            assert a.dtype == np.int64
            np.testing.assert_array_equal(a, b)


@needs_kernels
def test_controller_decisions_are_the_same_with_and_without_the_kernels():
    # a moving team (a new topology at every step, link budget, rmc predictor, pair
    # columns): every decision equal bit for bit with the kernels on and off
    from rhcast.comms.stochastic import broadcast_times
    from rhcast.control import RecedingHorizonController
    from rhcast.tools.bench_controller import moving_team

    n = 12
    topologies = moving_team(n, 5.0, rng=np.random.default_rng(4), steps=6, cap=2.0)
    runs = {}
    for on in (True, False):
        _jit.use_jit(on)
        try:
            ctrl = RecedingHorizonController(np.zeros((n, n)), mu=2.0, r=0.22, dt=1.0, predictor="rmc",
                                             budget="link")
            rng = np.random.default_rng(7)
            x = np.eye(n, dtype=bool)[0]
            out = []
            for k, topo in enumerate(topologies):
                d = ctrl.decide(float(k), x, topology=topo)
                out.append(d)
                x = x | (broadcast_times(d.W, x, rng=rng) <= 1.0)
            runs[on] = out
        finally:
            _jit.use_jit(True)
    assert len(runs[True]) == len(runs[False])
    for a, b in zip(runs[True], runs[False]):
        _same_bits(a.omega, b.omega)
        _same_bits(a.q, b.q)
        assert (a.status, a.iterations, a.message) == (b.status, b.iterations, b.message)
    assert sum(d.iterations for d in runs[True]) > len(runs[True])  # SCP iterated (Broyden, merits)
