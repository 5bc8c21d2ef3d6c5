"""Exact Jacobian of the uninformed probabilities: analytic cases, finite differences, Van Loan."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp

from rhcast.comms import _kernels, exact, sensitivity
from rhcast.comms.sensitivity import uninformed_jacobian
from rhcast.errors import InputError, RhcastError
from tests.conftest import random_rates

ATOL = RTOL = 1e-6  # finite-difference comparisons
FD_STEP = 1e-6


def all_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every off-diagonal entry of an n x n rate matrix, as (rows, cols)."""
    rows, cols = np.nonzero(~np.eye(n, dtype=bool))
    return rows, cols


def q_exact(W, x0, dt) -> np.ndarray:
    """Reference q from the forward chain of rhcast.comms.exact (informed nodes: 0)."""
    return 1.0 - exact.marginals(W, x0, [dt], tol=1e-15)[0]


def fd_jacobian(W, x0, dt, rows, cols, h=FD_STEP) -> np.ndarray:
    """Central differences; one-sided second order where the rate is too small to step down."""
    W = np.asarray(W, dtype=float)
    J = np.zeros((W.shape[0], len(rows)))
    for e, (i, j) in enumerate(zip(rows, cols)):

        def f(d, i=i, j=j):
            W2 = W.copy()
            W2[i, j] += d
            return q_exact(W2, x0, dt)

        if W[i, j] > 2 * h:
            J[:, e] = (f(h) - f(-h)) / (2 * h)
        else:  # (-3 f(0) + 4 f(h) - f(2h)) / 2h, error O(h^2) like the central difference
            J[:, e] = (-3 * f(0.0) + 4 * f(h) - f(2 * h)) / (2 * h)
    return J


def van_loan_jacobian(W, x0, dt, rows, cols) -> np.ndarray:
    """Independent reference: the top-right block of expm([[Q, A], [0, Q]] dt) (dense, small n)."""
    chain = exact.ReachableChain.build(W, x0)
    Q = chain.generator().toarray()
    N, m, free = chain.n_states, chain.m, chain.free
    loc = {int(node): k for k, node in enumerate(free)}
    s = np.arange(N)
    J = np.zeros((len(x0), len(rows)))
    for e, (i, j) in enumerate(zip(rows, cols)):
        if int(i) not in loc:
            continue
        t = loc[int(i)]
        src_on = np.ones(N, bool) if int(j) not in loc else ((s >> loc[int(j)]) & 1).astype(bool)
        S = s[src_on & (((s >> t) & 1) == 0)]
        A = np.zeros((N, N))
        A[S, S + (1 << t)] = 1.0
        A[S, S] = -1.0
        M = np.block([[Q, A], [np.zeros((N, N)), Q]]) * dt
        D = scipy.linalg.expm(M)[:N, N:]
        for k, node in enumerate(free):
            c = ((s >> k) & 1) == 0
            J[node, e] = D[0] @ c
    return J


def random_case(seed: int, n: int, p: float, n_inf: int, scale: float = 2.0):
    rng = np.random.default_rng(seed)
    W = random_rates(rng, n, p, scale)
    x0 = np.zeros(n, dtype=int)
    x0[rng.choice(n, n_inf, replace=False)] = 1
    return W, x0


# ------------------------------------------------------------------------ (1) q is the exact q
@pytest.mark.parametrize("seed, n, p, n_inf, dt", [(0, 5, 0.5, 1, 1.0), (1, 7, 0.4, 2, 0.7),
                                                     (2, 8, 0.3, 3, 2.5), (3, 6, 0.8, 1, 0.1)])
def test_q_matches_exact_marginals(seed, n, p, n_inf, dt):
    W, x0 = random_case(seed, n, p, n_inf)
    rows, cols = all_pairs(n)
    q, J = uninformed_jacobian(W, x0, dt, rows, cols)
    assert q.shape == (n,) and J.shape == (n, rows.size)
    np.testing.assert_allclose(q, 1.0 - exact.marginals(W, x0, [dt])[0], rtol=0, atol=1e-12)


# ------------------------------------------------------------------------ (2) analytic cases
def test_two_nodes_analytic():
    a, dt = 1.7, 0.8
    W = np.array([[0.0, 0.0], [a, 0.0]])
    q, J = uninformed_jacobian(W, [1, 0], dt, [1, 0], [0, 1])
    np.testing.assert_allclose(q, [0.0, np.exp(-a * dt)], atol=1e-14)
    np.testing.assert_allclose(J[:, 0], [0.0, -dt * np.exp(-a * dt)], atol=1e-13)
    np.testing.assert_allclose(J[:, 1], 0.0, atol=0)  # edge 1 -> 0 goes into the informed node


def test_path_of_three_analytic():
    """0 -> 1 -> 2 at rates a, b: q2 = Pr(Exp(a) + Exp(b) > T) = (b e^{-aT} - a e^{-bT}) / (b - a).

    With D = b - a and N = b e^{-aT} - a e^{-bT} (so q2 = N / D):
        dq2/da = ((-b T e^{-aT} - e^{-bT}) D + N) / D^2,
        dq2/db = (( e^{-aT} + a T e^{-bT}) D - N) / D^2,
    q1 = e^{-aT}: dq1/da = -T e^{-aT}, dq1/db = 0. The absent shortcut 0 -> 2 (rate c = 0)
    multiplies q2 by e^{-cT}: dq2/dc = -T q2, dq1/dc = 0. The absent back edge 2 -> 1 cannot fire
    before node 1 is informed: zero derivative.
    """
    a, b, T = 0.9, 2.3, 1.4
    W = np.zeros((3, 3))
    W[1, 0], W[2, 1] = a, b
    rows, cols = [1, 2, 2, 1], [0, 1, 0, 2]  # a, b, shortcut c, back edge
    q, J = uninformed_jacobian(W, [1, 0, 0], T, rows, cols)
    ea, eb, D = np.exp(-a * T), np.exp(-b * T), b - a
    N = b * ea - a * eb
    q2 = N / D
    np.testing.assert_allclose(q, [0.0, ea, q2], atol=1e-13)
    dq2_da = ((-b * T * ea - eb) * D + N) / D**2
    dq2_db = ((ea + a * T * eb) * D - N) / D**2
    expected = np.array([
        [0.0, 0.0, 0.0, 0.0],
        [-T * ea, 0.0, 0.0, 0.0],
        [dq2_da, dq2_db, -T * q2, 0.0],
    ])
    np.testing.assert_allclose(J, expected, atol=1e-12)


# ------------------------------------------------------------------------ (3) finite differences
FD_CASES = [
    # seed, n, p, informed, dt
    (10, 4, 0.6, 1, 1.0),
    (11, 6, 0.5, 1, 0.8),
    (12, 7, 0.4, 2, 1.5),
    (13, 8, 0.35, 3, 1.0),
    (14, 8, 0.5, 1, 0.4),
]


@pytest.mark.parametrize("seed, n, p, n_inf, dt", FD_CASES)
def test_jacobian_matches_finite_differences(seed, n, p, n_inf, dt):
    W, x0 = random_case(seed, n, p, n_inf)
    rows, cols = all_pairs(n)  # includes many entries whose rate is 0
    assert (W[rows, cols] == 0).any()
    q, J = uninformed_jacobian(W, x0, dt, rows, cols)
    np.testing.assert_allclose(J, fd_jacobian(W, x0, dt, rows, cols), rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("seed, n, n_inf, dt", [(20, 5, 1, 1.0), (21, 6, 2, 2.0), (22, 4, 1, 0.3)])
def test_jacobian_matches_van_loan_block_exponential(seed, n, n_inf, dt):
    W, x0 = random_case(seed, n, 0.5, n_inf)
    rows, cols = all_pairs(n)
    _, J = uninformed_jacobian(W, x0, dt, rows, cols)
    np.testing.assert_allclose(J, van_loan_jacobian(W, x0, dt, rows, cols), rtol=0, atol=1e-11)


def test_large_uniformization_mean_is_split_and_exact():
    # fast links among the uninformed nodes, a slow link from the informed one: L dt > 300
    n = 6
    rng = np.random.default_rng(30)
    W = random_rates(rng, n, 0.7, scale=150.0)
    W[:, 0] = 0.0
    W[1, 0], W[3, 0] = 0.6, 0.2
    x0 = np.eye(n, dtype=int)[0]
    dt = 1.5
    L = exact.ReachableChain.build(W, x0).uniform_rate
    assert L * dt > 2 * sensitivity._MAX_PIECE_MEAN  # at least three pieces
    rows, cols = all_pairs(n)
    q, J = uninformed_jacobian(W, x0, dt, rows, cols)
    np.testing.assert_allclose(q, q_exact(W, x0, dt), atol=1e-12)
    np.testing.assert_allclose(J, fd_jacobian(W, x0, dt, rows, cols), rtol=RTOL, atol=ATOL)
    assert np.abs(J[:, (rows == 1) & (cols == 0)]).max() > 0.1  # the slow link matters


@pytest.mark.parametrize("limit", [0.5, 2.0, 7.0])
def test_forced_splitting_gives_the_same_jacobian(monkeypatch, limit):
    W, x0 = random_case(40, 7, 0.5, 2)
    rows, cols = all_pairs(7)
    q0, J0 = uninformed_jacobian(W, x0, 1.3, rows, cols)
    monkeypatch.setattr(sensitivity, "_MAX_PIECE_MEAN", limit)
    q1, J1 = uninformed_jacobian(W, x0, 1.3, rows, cols)
    np.testing.assert_allclose(q1, q0, atol=1e-13)
    np.testing.assert_allclose(J1, J0, atol=1e-12)
    np.testing.assert_allclose(J1, fd_jacobian(W, x0, 1.3, rows, cols), rtol=RTOL, atol=ATOL)


def test_memory_budget_splitting_gives_the_same_jacobian(monkeypatch):
    W, x0 = random_case(41, 7, 0.5, 1)
    rows, cols = all_pairs(7)
    q0, J0 = uninformed_jacobian(W, x0, 1.0, rows, cols)
    monkeypatch.setattr(sensitivity, "_U_BUDGET_BYTES", 8 * 64 * 10)  # ~10 stored vectors
    q1, J1 = uninformed_jacobian(W, x0, 1.0, rows, cols)
    np.testing.assert_allclose(q1, q0, atol=1e-13)
    np.testing.assert_allclose(J1, J0, atol=1e-12)


@pytest.mark.parametrize("width", [1, 2, 4, 5])
def test_column_groups_and_kernels_do_not_change_the_result(monkeypatch, width):
    W, x0 = random_case(42, 7, 0.5, 1)  # 64 states, 6 constraints
    rows, cols = all_pairs(7)
    q0, J0 = uninformed_jacobian(W, x0, 1.0, rows, cols)
    ntargets, N = 6, 64
    # a budget for `width` adjoint columns per backward pass (the last group may be smaller)
    monkeypatch.setattr(sensitivity, "_ACC_BUDGET_BYTES", 8 * width * (ntargets * N // 2 + N))
    q1, J1 = uninformed_jacobian(W, x0, 1.0, rows, cols)
    np.testing.assert_array_equal(q1, q0)
    np.testing.assert_allclose(J1, J0, atol=1e-14)
    monkeypatch.setattr(_kernels, "_CSR_MATVECS", None)  # public scipy products instead
    monkeypatch.setattr(_kernels, "_CSC_MATVEC", None)
    monkeypatch.setattr(sensitivity, "_GEMM_MNK", 64)  # many small BLAS blocks
    q2, J2 = uninformed_jacobian(W, x0, 1.0, rows, cols)
    np.testing.assert_allclose(q2, q0, atol=1e-14)
    np.testing.assert_allclose(J2, J0, atol=1e-13)
    np.testing.assert_allclose(J2, fd_jacobian(W, x0, 1.0, rows, cols), rtol=RTOL, atol=ATOL)


def test_column_groups_with_a_split_horizon(monkeypatch):
    # several pieces and several groups of adjoint columns: every group re-runs the pieces
    # (the last piece's forward vectors are kept, the others recomputed)
    W, x0 = random_case(43, 7, 0.5, 1)
    rows, cols = all_pairs(7)
    q0, J0 = uninformed_jacobian(W, x0, 1.3, rows, cols)
    monkeypatch.setattr(sensitivity, "_MAX_PIECE_MEAN", 1.0)
    monkeypatch.setattr(sensitivity, "_ACC_BUDGET_BYTES", 8 * 2 * (6 * 64 // 2 + 64))  # 2 columns
    q1, J1 = uninformed_jacobian(W, x0, 1.3, rows, cols)
    np.testing.assert_allclose(q1, q0, atol=1e-13)
    np.testing.assert_allclose(J1, J0, atol=1e-12)
    np.testing.assert_allclose(J1, fd_jacobian(W, x0, 1.3, rows, cols), rtol=RTOL, atol=ATOL)


def test_zero_rates_first_order_formula():
    # L = 0: q = 1 on the uninformed nodes, dq_i/dw = -dt exactly when the source is informed
    n, dt = 4, 0.7
    x0 = np.array([1, 0, 0, 1])
    rows, cols = all_pairs(n)
    q, J = uninformed_jacobian(np.zeros((n, n)), x0, dt, rows, cols)
    np.testing.assert_array_equal(q, [0.0, 1.0, 1.0, 0.0])
    expected = np.zeros((n, rows.size))
    for e, (i, j) in enumerate(zip(rows, cols)):
        if x0[j] and not x0[i]:
            expected[i, e] = -dt
    np.testing.assert_allclose(J, expected, atol=1e-15)
    np.testing.assert_allclose(J, fd_jacobian(np.zeros((n, n)), x0, dt, rows, cols), atol=ATOL)


# ------------------------------------------------------------------------ (4) informed nodes
def test_informed_rows_and_edges_into_informed_nodes_are_zero():
    W, x0 = random_case(50, 7, 0.6, 3)
    rows, cols = all_pairs(7)
    q, J = uninformed_jacobian(sp.csr_matrix(W), x0, 1.0, rows, cols)
    informed = x0.astype(bool)
    assert np.all(q[informed] == 0.0)
    assert np.all(J[informed] == 0.0)
    assert np.all(J[:, informed[rows]] == 0.0)
    assert np.all(q[~informed] > 0.0)
    # more rate can only help: every derivative is <= 0 in this SI model
    assert J.max() <= 1e-14


def test_degenerate_inputs():
    W, x0 = random_case(51, 5, 0.6, 2)
    rows, cols = all_pairs(5)
    q, J = uninformed_jacobian(W, x0, 0.0, rows, cols)  # dt = 0
    np.testing.assert_array_equal(q, 1.0 - x0)
    np.testing.assert_array_equal(J, 0.0)
    q, J = uninformed_jacobian(W, np.ones(5, int), 1.0, rows, cols)  # everyone informed
    np.testing.assert_array_equal(q, 0.0)
    np.testing.assert_array_equal(J, 0.0)
    q, J = uninformed_jacobian(W, x0, 1.0, [], [])  # no decision edges
    assert J.shape == (5, 0)
    np.testing.assert_allclose(q, q_exact(W, x0, 1.0), atol=1e-12)


@pytest.mark.parametrize("seed, n, n_inf", [(61, 7, 1), (62, 9, 3)])
def test_row_subset_carries_only_the_wanted_adjoints(seed, n, n_inf):
    # rows asked for with nodes= (any order, repeated, informed ones included) are the rows of
    # the finite-difference Jacobian; q does not depend on them, and nodes=[] is q alone
    W, x0 = random_case(seed, n, 0.5, n_inf)
    rows, cols = all_pairs(n)
    q_full, J_full = uninformed_jacobian(W, x0, 0.8, rows, cols)
    informed = int(np.flatnonzero(x0)[0])
    nodes = [n - 1, informed, 2, n - 1]
    q, J = uninformed_jacobian(W, x0, 0.8, rows, cols, nodes=nodes)
    np.testing.assert_array_equal(q, q_full)
    assert J.shape == (4, rows.size)
    np.testing.assert_allclose(J, fd_jacobian(W, x0, 0.8, rows, cols)[nodes], atol=ATOL, rtol=RTOL)
    np.testing.assert_allclose(J, J_full[nodes], atol=1e-14)
    assert np.all(J[1] == 0.0)  # an informed node's row
    q0, J0 = uninformed_jacobian(W, x0, 0.8, rows, cols, nodes=[])
    np.testing.assert_array_equal(q0, q_full)
    assert J0.shape == (0, rows.size)
    with pytest.raises(InputError, match="nodes must hold node indices"):
        uninformed_jacobian(W, x0, 0.8, rows, cols, nodes=[n])


# ------------------------------------------------------------------------ (5) bad input
GOOD = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@pytest.mark.parametrize(
    "rows, cols, match",
    [
        ([1, 2], [0], "rows and cols must have the same length"),
        ([1, 3], [0, 1], "rows must hold node indices in \\[0, n\\)"),
        ([1, 2], [0, -1], "cols must hold node indices in \\[0, n\\)"),
        ([1, 2], [0, 2], "self-loops"),
        ([1.0, 2.0], [0, 1], "rows must hold integer node indices"),
        ([1, 2], [True, False], "cols must hold integer node indices"),
        ([[1, 2]], [0, 1], "rows must be a 1-D integer array"),
    ],
)
def test_bad_edges(rows, cols, match):
    with pytest.raises(InputError, match=match) as info:
        uninformed_jacobian(GOOD, [1, 0, 0], 1.0, rows, cols)
    assert isinstance(info.value, ValueError) and isinstance(info.value, RhcastError)


@pytest.mark.parametrize(
    "W, x0, dt, kw, match",
    [
        (np.zeros((2, 3)), [1, 0], 1.0, {}, "W must be a square"),
        (GOOD, [0, 0, 0], 1.0, {}, "x0 must have at least one informed node"),
        (GOOD, [1, 0, 0], -1.0, {}, r"dt must be a finite number >= 0; got -1\.0"),
        (GOOD, [1, 0, 0], np.nan, {}, "dt must be a finite number >= 0; got nan"),
        (GOOD, [1, 0, 0], "soon", {}, r"dt must be a finite number >= 0; got 'soon' \(a str\)"),
        (GOOD, [1, 0, 0], 1.0, {"tol": 0.0}, r"tol must be a finite number in \(0, 1\); got 0\.0"),
    ],
)
def test_bad_arguments(W, x0, dt, kw, match):
    with pytest.raises(InputError, match=match):
        uninformed_jacobian(W, x0, dt, [1], [0], **kw)
