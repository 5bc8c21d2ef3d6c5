"""The mapping glue's compiled kernels (candidate pairs, the co-simulation's topology arrays,
the feedback gains, the re-plan solve) against their numpy twins bit for bit, and against
definitions computed here independently: ``cKDTree.query_pairs``, ``np.isin``, and the
feedback's dictionary semantics (docs/cosim.md, "Realised-rate feedback")."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from rhcast.comms import _jit
from rhcast.control import mapping as M
from rhcast.control.mapping import FormationMapping
from rhcast.sim import cosim as C
from tests.conftest import float_bits, on_numpy_path


@pytest.fixture(autouse=True)
def _kernels_on(kernels_on):
    """Every test here starts with the kernels on (``kernels_on`` in tests/conftest.py)."""


def _kdtree_pairs(P, r):
    return np.array(sorted(cKDTree(P).query_pairs(r)), dtype=np.int64).reshape(-1, 2)


@pytest.mark.parametrize("n", [0, 1, 2, 15, 100])
def test_pairs_within_are_the_kdtree_pairs_sorted(n):
    rng = np.random.default_rng(n)
    for _ in range(20):
        P = rng.uniform(0.0, 80.0, (n, 2))
        if n >= 4:  # ties: points on a lattice, pairs exactly at the range
            P[: n // 2] = np.round(P[: n // 2] / 5.0) * 5.0
        for r in (0.0, 5.0, 17.3, 30.0, 200.0):
            want = _kdtree_pairs(P, r)
            fast = M._pairs_within(P, r)
            slow = on_numpy_path(M._pairs_within, P, r)
            assert fast.dtype == slow.dtype == np.int64
            np.testing.assert_array_equal(fast, want)
            np.testing.assert_array_equal(slow, want)


def test_pairs_within_above_the_all_pairs_size_use_the_tree():
    rng = np.random.default_rng(3)
    P = rng.uniform(0.0, 400.0, (M._ALL_PAIRS_MAX + 20, 2))
    np.testing.assert_array_equal(M._pairs_within(P, 12.0), _kdtree_pairs(P, 12.0))


def _topology_reference(P, near, pairs, wmax, n):
    """The co-simulation's former per-sample lines (np.isin of the near-future pairs)."""
    if near is not None:
        far = _kdtree_pairs(P, near)
        extra = far[~np.isin(far[:, 0] * n + far[:, 1], pairs[:, 0] * n + pairs[:, 1])]
        pairs = np.concatenate([pairs, extra])
        wmax = np.concatenate([wmax, np.zeros(extra.shape[0])])
    rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
    return rows, cols, np.concatenate([wmax, wmax])


@pytest.mark.parametrize("n", [1, 4, 15, 100])
def test_topology_arrays_list_candidates_then_the_near_future_in_both_directions(n):
    rng = np.random.default_rng(10 + n)
    for _ in range(10):
        P = rng.uniform(0.0, 60.0, (n, 2))
        pairs = _kdtree_pairs(P, 14.0)
        if pairs.shape[0] > 2:  # any candidate list, not only a subset of the near pairs
            pairs = pairs[rng.random(pairs.shape[0]) < 0.8]
        wmax = rng.uniform(0.0, 2.0, pairs.shape[0])
        for near in (None, 21.0):
            rows, cols, ub = _topology_reference(P, near, pairs, wmax, n)
            for got in (C._topology_arrays(P, near, pairs, wmax, n),
                        on_numpy_path(C._topology_arrays, P, near, pairs, wmax, n)):
                g_rows, g_cols, g_ub, g_edges, g_code = got
                np.testing.assert_array_equal(g_rows, rows)
                np.testing.assert_array_equal(g_cols, cols)
                np.testing.assert_array_equal(float_bits(g_ub), float_bits(ub))
                np.testing.assert_array_equal(g_edges, np.column_stack([rows, cols]))
                np.testing.assert_array_equal(g_code, np.minimum(rows, cols) * n + np.maximum(rows, cols))
                assert g_edges.dtype == g_code.dtype == g_rows.dtype == np.int64


class _DictFeedback:
    """The feedback's semantics on a dict of gains, written out plainly: asked-for pairs step
    ``g <- clip(g - k tau clip(ln((R + eps) / (D + eps)), -1, 1), 0, g_max)`` from 0 or their
    gain, the others halve and are dropped below 1e-3."""

    def __init__(self, n, floor, k, g_max):
        self.n, self.floor, self.k, self.g_max = n, floor, k, g_max
        self.gain: dict[int, float] = {}

    def observe(self, t0, t1, edges, desired, realised):
        tau = max(t1 - t0, 1e-12)
        eps = 1e-3 * tau * max(self.floor, 1e-6)
        dmax: dict[int, float] = {}
        rmax: dict[int, float] = {}
        for (a, b), d, r in zip(edges.tolist(), desired.tolist(), realised.tolist()):
            c = min(a, b) * self.n + max(a, b)
            dmax[c] = max(dmax.get(c, 0.0), d)
            rmax[c] = max(rmax.get(c, 0.0), r)
        seen = {c for c, d in dmax.items() if d >= self.floor * tau}
        for c in list(self.gain):
            if c not in seen:
                self.gain[c] *= 0.5
                if self.gain[c] < 1e-3:
                    del self.gain[c]
        for c in seen:
            e = min(1.0, max(-1.0, math.log((rmax[c] + eps) / (dmax[c] + eps))))
            self.gain[c] = min(self.g_max, max(0.0, self.gain.get(c, 0.0) - self.k * tau * e))


def _feedback_run(rng, n=12, intervals=12):
    A = rng.uniform(0.0, 50.0, (n, 2))
    m = FormationMapping(A, expected_rate=lambda d: np.where(d <= 14.0, 2.0 * np.exp(-0.15 * d), 0.0), R=14.0,
                         v_max=1.5, d_min=1.0, feedback_gain=5.0, omega_floor=1e-3)
    ref = _DictFeedback(n, 1e-3, 5.0, 5.0)
    out = []
    P = A.copy()
    for k in range(intervals):
        pairs, wmax = m.candidates(P, 1.0)
        keep = rng.random(pairs.shape[0]) < (0.9 if k % 3 else 0.3)  # pairs come and go
        pairs, wmax = pairs[keep], wmax[keep]
        edges = np.concatenate([pairs, pairs[:, ::-1]])
        omega = np.concatenate([wmax, 0.5 * wmax]) * rng.uniform(0.0, 1.0, 2 * pairs.shape[0])
        plan = m.plan(float(k), P, edges, omega, 1.0)
        for s in range(1, 6):
            t0, t1 = k + 0.2 * (s - 1), k + 0.2 * s
            real = omega * 0.2 * rng.choice([0.0, 0.5, 1.0, 3.0], omega.size)
            m.observe(t0, t1, edges, omega * 0.2, real)
            ref.observe(t0, t1, edges, omega * 0.2, real)
            assert m.gain == ref.gain  # the same pairs, the same values
            plan = m.replan(t1, P)
            out += [np.array(sorted(m.gain.items())).reshape(-1, 2), plan.d_star, plan.targets]
        P = 0.5 * (P + plan.targets)
    return out


def test_the_dense_feedback_gains_follow_the_dictionary_semantics_on_both_paths():
    fast = _feedback_run(np.random.default_rng(21))
    slow = on_numpy_path(_feedback_run, np.random.default_rng(21))
    assert len(fast) == len(slow) and any(a.size for a in fast[::3])
    for a, b in zip(fast, slow):
        np.testing.assert_array_equal(float_bits(a), float_bits(b))


def test_a_failed_feedback_step_changes_no_gain():
    K = pytest.importorskip("rhcast.comms._jit_kernels")
    gain = np.array([0.0, 0.7, 0.0, 0.002])
    present = np.array([False, True, False, True])
    inv = np.array([0, 1])
    codes = np.array([1, 2])
    # a NaN realised integral (the pair maxima keep it) is out of the log's domain: nothing is written
    ok = K.observe_feedback(inv, np.array([1.0, 1.0]), np.array([np.nan, 1.0]), codes, 2, 0.1, 1e-6, 1.0, 5.0,
                            gain, present)
    assert not ok
    np.testing.assert_array_equal(gain, [0.0, 0.7, 0.0, 0.002])
    np.testing.assert_array_equal(present, [False, True, False, True])


def test_the_compiled_replan_is_the_separations_the_change_test_and_the_newton_loop():
    K = pytest.importorskip("rhcast.comms._jit_kernels")
    kern = _jit.kernel("separation_solve")
    if kern is None:
        pytest.skip("numpy is not linked against an ILP64 OpenBLAS: the loop kernel is off")
    rng = np.random.default_rng(5)
    A = rng.uniform(0.0, 50.0, (15, 2))
    m = FormationMapping(A, expected_rate=lambda d: np.where(d <= 14.0, 2.0 * np.exp(-0.15 * d), 0.0), R=14.0,
                         v_max=1.5, d_min=1.0)
    pairs = _kdtree_pairs(A, 20.0)
    i, j = np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1])
    for _ in range(10):
        asked = rng.uniform(0.0, 2.5, pairs.shape[0])
        d_star = on_numpy_path(m.separations, asked)
        P_want = on_numpy_path(M._solve_targets, m.anchors, i, j, d_star, 1.0, 100.0, A.copy())
        d, P, status = kern(asked, m._table_w, m._table_d, m.rate_at_R, m.rate_max, m.d_min, m.R, np.zeros(0), A,
                            m.anchors, i, j, 1.0, 100.0, 50, 1e-9, True)
        assert status == 1
        np.testing.assert_array_equal(float_bits(d), float_bits(d_star))
        np.testing.assert_array_equal(float_bits(P), float_bits(P_want))
        d2, _, status = kern(asked, m._table_w, m._table_d, m.rate_at_R, m.rate_max, m.d_min, m.R, d_star.copy(),
                             A, m.anchors, i, j, 1.0, 100.0, 50, 1e-9, True)
        assert status == 0 and np.array_equal(d2, d_star)  # unchanged separations: no solve
        assert K.table_separations is not None
