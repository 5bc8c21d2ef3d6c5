"""The exact Jacobian at the edges of its range: slow links, loose and extreme tolerances.

Written for the survivors of a mutation run (docs/testing.md, "Mutation testing"): the
truncation rule against its definition, the documented error bound ``dt * tol`` (``2 dt tol``
with the horizon split) against the Van Loan block exponential, and uniformization means so
small that the Poisson series stop after one or two terms.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rhcast.comms import exact, sensitivity
from rhcast.comms.sensitivity import uninformed_jacobian
from tests.comms.test_sensitivity import all_pairs, fd_jacobian, q_exact, random_case, van_loan_jacobian
from tests.conftest import random_rates


def _poisson_tail(K: int, mu: float) -> float:
    """``Pr(Pois(mu) >= K)``, summed term by term in log space (no scipy special functions)."""
    js = np.arange(K, K + 4000)
    logp = js * math.log(mu) - mu - np.array([math.lgamma(j + 1.0) for j in js])
    top = logp.max()
    return math.exp(top) * float(np.exp(logp - top).sum())


@pytest.mark.parametrize("mu", [1e-15, 1e-3, 0.5, 3.0, 40.0, 300.0, 2000.0])
@pytest.mark.parametrize("eps", [0.5, 1e-6, 1e-12, 1e-14, 1e-100, 1e-250])
def test_truncation_is_the_smallest_index_whose_tail_is_below_eps(mu, eps):
    # the series keep the terms a < K: K is the smallest K >= 1 with Pr(Pois(mu) >= K) <= eps
    # (the tiny eps need more terms than mu + 10 sqrt(mu) + 60)
    K = sensitivity._truncation(mu, eps)
    assert K >= 1
    assert _poisson_tail(K, mu) <= eps
    assert K == 1 or _poisson_tail(K - 1, mu) > eps


def test_a_tolerance_far_below_double_precision_still_gives_the_exact_jacobian():
    W, x0 = random_case(20, 5, 0.5, 1)
    rows, cols = all_pairs(5)
    q, J = uninformed_jacobian(W, x0, 1.0, rows, cols, tol=1e-200)
    np.testing.assert_allclose(q, q_exact(W, x0, 1.0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(J, van_loan_jacobian(W, x0, 1.0, rows, cols), rtol=0, atol=1e-11)


@pytest.mark.parametrize("dt", [0.3, 1.0])
@pytest.mark.parametrize("tol", [1e-2, 1e-4, 1e-6])
def test_loose_tolerances_meet_the_documented_error_bound(monkeypatch, dt, tol):
    # |J - J_exact| <= dt tol per entry, 2 dt tol when the horizon is cut into pieces (here
    # forced to ~60 pieces; an implementation without that constant does not split, and the
    # tighter bound holds then); q is exact to ~1e-14 whatever tol
    W, x0 = random_case(20, 5, 0.5, 1)
    rows, cols = all_pairs(5)
    ref = van_loan_jacobian(W, x0, dt, rows, cols)
    q, J = uninformed_jacobian(W, x0, dt, rows, cols, tol=tol)
    assert np.abs(J - ref).max() <= dt * tol
    np.testing.assert_allclose(q, q_exact(W, x0, dt), rtol=0, atol=1e-13)
    monkeypatch.setattr(sensitivity, "_MAX_PIECE_MEAN", 0.05, raising=False)
    q, J = uninformed_jacobian(W, x0, dt, rows, cols, tol=tol)
    assert np.abs(J - ref).max() <= 2 * dt * tol
    np.testing.assert_allclose(q, q_exact(W, x0, dt), rtol=0, atol=1e-13)


@pytest.mark.parametrize("a", [1e-17, 1e-13, 1e-9, 1e-7, 1e-5])
def test_slow_links_are_exact(a):
    # uniformization means L dt from 1e-17 to 1e-5: the series stop after one, two or three
    # terms. Path 0 -> 1 -> 2 at rates a, 2a, plus the absent shortcut 0 -> 2:
    # q1 = e^{-aT}, dq1/da = -T e^{-aT}; q2 = (2a e^{-aT} - a e^{-2aT}) / a = e^{-aT} (2 - e^{-aT});
    # the whole Jacobian against the Van Loan block exponential (dense, exact at any rate),
    # within the documented bound dt * tol (default tol = 1e-12)
    T = 1.3
    W = np.zeros((3, 3))
    W[1, 0], W[2, 1] = a, 2.0 * a
    x0 = [1, 0, 0]
    rows, cols = [1, 2, 2, 1], [0, 1, 0, 2]
    q, J = uninformed_jacobian(W, x0, T, rows, cols)
    ea = math.exp(-a * T)
    np.testing.assert_allclose(q, [0.0, ea, ea * (2.0 - ea)], rtol=0, atol=1e-15)
    assert abs(J[1, 0] + T * ea) <= T * 1e-12
    np.testing.assert_allclose(J, van_loan_jacobian(W, x0, T, rows, cols), rtol=0, atol=T * 1e-12)


@pytest.mark.parametrize("dt", [1e-30, 1e-3])
def test_no_rates_at_all_is_first_order_exact_at_any_horizon(dt):
    # W = 0: q = 1 on the uninformed nodes and dq_i/dw = -dt exactly when the source is
    # informed (q_i = exp(-dt sum_j w_ij) for the edges from informed nodes); dt = 1e-30 makes
    # the uniformization mean underflow to 0
    n = 4
    x0 = np.array([1, 0, 0, 1])
    rows, cols = all_pairs(n)
    q, J = uninformed_jacobian(np.zeros((n, n)), x0, dt, rows, cols)
    np.testing.assert_array_equal(q, [0.0, 1.0, 1.0, 0.0])
    expected = np.where((x0[cols] == 1) & (x0[rows] == 0), -dt, 0.0)
    for e in range(rows.size):
        col = np.zeros(n)
        col[rows[e]] = expected[e]
        np.testing.assert_allclose(J[:, e], col, rtol=1e-15, atol=0)


def test_a_ten_node_chain_with_one_wanted_row_matches_finite_differences():
    # 2^10 states, a long horizon (L dt = 150, many Poisson terms contracted together) and one
    # adjoint: the layout of the contraction differs from the small cases above
    rng = np.random.default_rng(7)
    n = 11
    W = random_rates(rng, n, 0.3, scale=20.0)
    W[:, 0] = 0.0
    W[0, :] = 0.0
    W[1, 0] = 0.5  # one slow link out of the informed node: q stays away from 0
    x0 = np.eye(n, dtype=int)[0]
    dt = 150.0 / exact.ReachableChain.build(W, x0).uniform_rate
    rows, cols = np.nonzero(W)
    nodes = [5, 9]
    q, J = uninformed_jacobian(W, x0, dt, rows, cols, nodes=nodes)
    np.testing.assert_allclose(q, q_exact(W, x0, dt), rtol=0, atol=1e-12)
    assert 0.3 < q[5] < 0.9
    sel = np.arange(0, rows.size, 3)
    ref = fd_jacobian(W, x0, dt, rows[sel], cols[sel])[nodes]
    np.testing.assert_allclose(J[:, sel], ref, rtol=1e-6, atol=1e-6)
    assert np.abs(ref[0]).max() > 0.1


# ---------------------------------------------------------------- the rewritten contraction
# Written for the survivors of the run over the contraction summed over a first (per-target
# accumulators, blocks of backward vectors): docs/testing.md, "Run 4".


@pytest.mark.parametrize("depth", [2, 3, 7])
@pytest.mark.parametrize("limit", [None, 2.0])
def test_blocks_of_backward_vectors_give_the_same_jacobian(monkeypatch, depth, limit):
    # the backward vectors z_a are added to the sums in blocks of `depth` terms (a ring buffer:
    # the first z_a of a block is computed from the last one of the previous block); with
    # ~33 terms per piece (or ~15 with the horizon cut into pieces of mean 2) every block
    # size below the term count gives the same sums in the same order, hence the same J, and
    # J is the Van Loan block exponential's within the documented bound
    n, dt = 6, 2.0
    W, x0 = random_case(43, n, 0.5, 2)  # 4 uninformed nodes: 16 states, 4 adjoint columns
    rows, cols = all_pairs(n)
    ref = van_loan_jacobian(W, x0, dt, rows, cols)
    if limit is not None:
        monkeypatch.setattr(sensitivity, "_MAX_PIECE_MEAN", limit)
    q0, J0 = uninformed_jacobian(W, x0, dt, rows, cols)
    monkeypatch.setattr(sensitivity, "_Z_BLOCK_BYTES", depth * 8 * 16 * 4)
    q, J = uninformed_jacobian(W, x0, dt, rows, cols)
    np.testing.assert_array_equal(q, q0)
    np.testing.assert_array_equal(J, J0)
    np.testing.assert_allclose(J, ref, rtol=0, atol=2 * dt * 1e-12)
    np.testing.assert_allclose(q, q_exact(W, x0, dt), rtol=0, atol=1e-13)
    assert np.abs(ref).max() > 0.1
