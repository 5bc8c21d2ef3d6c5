"""Shared tangent columns of :func:`q_upper_jacobian` (``columns=``): one column per link pair."""

from __future__ import annotations

import numpy as np
import pytest

from rhcast.comms import moment_closure
from rhcast.comms.closure_sensitivity import default_steps, q_upper_jacobian
from rhcast.errors import InputError
from tests.conftest import random_rates


def _pairs(rng, n, p, lo, hi):
    """A symmetric rate matrix on a random graph (rates in [lo, hi], one per pair), its
    directed edges and each edge's pair id."""
    A = np.triu(rng.random((n, n)) < p, 1)
    A[np.arange(n - 1), np.arange(1, n)] = True  # a path: every node can be reached
    i, j = np.nonzero(A)
    rate = rng.uniform(lo, hi, i.size)
    W = np.zeros((n, n))
    W[i, j] = rate
    W[j, i] = rate
    rows = np.concatenate([i, j])
    cols = np.concatenate([j, i])
    pid = np.concatenate([np.arange(i.size), np.arange(i.size)])
    return W, rows, cols, pid


def _q_rk4(W, x0, dt, step):
    """``min(un, 1 - li)`` of the fixed-step RK4 closure (0 at informed nodes), computed by
    ``moment_closure.solve`` (not by the sensitivity module)."""
    sol = moment_closure.solve(W, x0, [dt], method="rk4", step=step)
    q = np.minimum(np.clip(sol.un[0], 0, 1), 1.0 - np.clip(sol.li[0], 0, 1))
    return np.where(np.asarray(x0) == 1, 0.0, q)


@pytest.mark.parametrize("seed", range(5))
def test_pair_column_is_the_sum_of_the_edge_columns_at_positive_rates(seed):
    # every rate positive: q is differentiable at W, so the directional derivative along
    # e_ij + e_ji is the sum of the two partials
    rng = np.random.default_rng(300 + seed)
    n = int(rng.integers(4, 16))
    W, rows, cols, pid = _pairs(rng, n, 0.4, 0.3, 3.0)
    x0 = np.zeros(n, dtype=int)
    x0[rng.choice(n, size=int(rng.integers(1, 3)), replace=False)] = 1
    dt = float(rng.choice([0.1, 0.5, 1.0]))
    q, J = q_upper_jacobian(W, x0, dt, rows, cols)
    qp, Jp = q_upper_jacobian(W, x0, dt, rows, cols, columns=pid)
    np.testing.assert_array_equal(qp, q)
    P = pid.max() + 1
    assert Jp.shape == (n, P)
    ref = np.zeros((n, P))
    np.add.at(ref.T, pid, J.T)
    np.testing.assert_allclose(Jp, ref, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("seed", range(6))
def test_pair_column_at_rate_zero_is_the_one_sided_difference_along_the_pair(seed):
    # new links at rate 0 (ties downstream of unreached nodes): the pair column is the right
    # derivative along e_ij + e_ji, against a second-order one-sided difference of the RK4
    # map with the step fixed (H = 1e-7: truncation O(H^2), rounding ~1e-16 / H ~ 1e-9)
    rng = np.random.default_rng(400 + seed)
    n = int(rng.integers(4, 13))
    W, rows, cols, pid = _pairs(rng, n, 0.5, 0.3, 2.5)
    P = pid.max() + 1
    zero = rng.choice(P, size=max(1, P // 3), replace=False)
    for k in zero:
        e = np.flatnonzero(pid == k)
        W[rows[e], cols[e]] = 0.0
    x0 = np.zeros(n, dtype=int)
    x0[rng.choice(n, size=int(rng.integers(1, 3)), replace=False)] = 1
    dt = float(rng.choice([0.3, 1.0]))
    step = dt / default_steps(W, x0, dt)
    q, Jp = q_upper_jacobian(W, x0, dt, rows, cols, step=step, columns=pid)
    np.testing.assert_array_equal(q, _q_rk4(W, x0, dt, step))
    H, rtol, atol = 1e-7, 1e-5, 1e-7
    checked = total = 0
    for k in range(P):
        e = np.flatnonzero(pid == k)
        W1, W2 = W.copy(), W.copy()
        W1[rows[e], cols[e]] += H
        W2[rows[e], cols[e]] += 2 * H
        fwd = (_q_rk4(W1, x0, dt, step) - q) / H
        fwd2 = (_q_rk4(W2, x0, dt, step) - q) / (2 * H)
        right = 2 * fwd - fwd2
        ok = np.abs(fwd - fwd2) <= rtol * np.abs(fwd) + atol  # no kink inside [0, 2H]
        np.testing.assert_array_less(np.abs(Jp[ok, k] - right[ok]), rtol * np.abs(right[ok]) + atol,
                                     err_msg=f"pair {k}, rate {W[rows[e[0]], cols[e[0]]]:g}")
        checked += int(ok.sum())
        total += n
    assert checked >= 0.9 * total


def test_a_rate_zero_link_into_an_unreached_pair_is_seen_from_both_sides():
    # 0 - 1 at rate 1, 1 - 2 at rate 0: node 2 is unreached, node 1 is reached only through
    # the positive link, and q_2 falls at once when the pair (1, 2) opens
    W = np.zeros((3, 3))
    W[0, 1] = W[1, 0] = 1.0
    rows, cols, pid = [1, 0, 2, 1], [0, 1, 1, 2], [0, 0, 1, 1]
    x0 = [1, 0, 0]
    step = 0.05
    q, Jp = q_upper_jacobian(W, x0, 1.0, rows, cols, step=step, columns=pid)
    W1 = W.copy()
    W1[2, 1] = W1[1, 2] = 1e-7
    W2 = W.copy()
    W2[2, 1] = W2[1, 2] = 2e-7
    right = 2 * (_q_rk4(W1, x0, 1.0, step) - q) / 1e-7 - (_q_rk4(W2, x0, 1.0, step) - q) / 2e-7
    assert Jp[2, 1] < 0
    np.testing.assert_allclose(Jp[:, 1], right, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("seed", range(3))
def test_one_column_per_edge_is_the_default_bit_for_bit(seed):
    rng = np.random.default_rng(500 + seed)
    n = int(rng.integers(4, 20))
    W = random_rates(rng, n, 0.3)
    A = rng.random((n, n)) < 0.2
    np.fill_diagonal(A, False)
    rows, cols = np.nonzero(A | (W > 0))
    x0 = np.zeros(n, dtype=int)
    x0[rng.choice(n, size=2, replace=False)] = 1
    q, J = q_upper_jacobian(W, x0, 0.7, rows, cols)
    q1, J1 = q_upper_jacobian(W, x0, 0.7, rows, cols, columns=np.arange(rows.size))
    np.testing.assert_array_equal(q1, q)
    np.testing.assert_array_equal(J1, J)


def test_unused_ids_and_dead_columns_are_zero():
    W = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    q, J = q_upper_jacobian(W, [1, 0, 0], 0.5, [1, 0, 2], [0, 1, 1], columns=[3, 1, 3])
    assert J.shape == (3, 4)
    assert np.all(J[:, [0, 1, 2]] == 0.0)  # ids 0, 2 unused; id 1 is an edge into the informed node
    _, Je = q_upper_jacobian(W, [1, 0, 0], 0.5, [1, 2], [0, 1])
    np.testing.assert_allclose(J[:, 3], Je.sum(axis=1), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("columns, match", [
    ([0, 1], "one entry per decision edge"),
    ([[0, 1, 2]], "one entry per decision edge"),
    ([0.0, 1.0, 2.0], "integer column ids"),
    ([0, -1, 2], ">= 0"),
])
def test_bad_columns_name_the_argument(columns, match):
    W = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    with pytest.raises(InputError, match=match):
        q_upper_jacobian(W, [1, 0, 0], 0.5, [1, 0, 2], [0, 1, 1], columns=columns)

