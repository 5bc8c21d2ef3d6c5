"""The SCP model's sparse paths give the dense paths' arrays bit for bit.

The hop pattern without all-pairs shortest paths for 1 and 2 hops, and the model rows and
Broyden's update computed on the pattern's entries only (``pattern=np.nonzero(mask)``),
against the definitions written out here and the dense code.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from rhcast.control import RecedingHorizonController
from rhcast.control._program import hop_mask


def _bits(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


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
