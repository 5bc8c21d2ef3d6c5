"""RMC bound on Pr(X_i(dt) = 0) and its exact Jacobian in the decision rates."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp

from rhcast.comms import closure_sensitivity, exact, moment_closure
from rhcast.comms._validate import check_rates
from rhcast.comms.closure_sensitivity import default_steps, q_upper_jacobian
from rhcast.errors import InputError
from tests.conftest import random_rates

H = 1e-7  # finite-difference step
RTOL, ATOL = 1e-5, 1e-7


def _random_x0(rng, n, k):
    x0 = np.zeros(n, dtype=int)
    x0[rng.choice(n, size=k, replace=False)] = 1
    return x0


def _decision_edges(rng, W, n_extra=4, n_zeroed=2):
    """Edges of W, plus a few non-edges (rate 0); a few edges of W are set to rate 0."""
    n = W.shape[0]
    free = np.argwhere((W == 0) & ~np.eye(n, dtype=bool))
    W = W.copy()
    rows, cols = np.nonzero(W)
    if rows.size > n_zeroed:
        z = rng.choice(rows.size, size=n_zeroed, replace=False)
        W[rows[z], cols[z]] = 0.0
    extra = free[rng.choice(len(free), size=min(n_extra, len(free)), replace=False)]
    rows = np.concatenate([rows, extra[:, 0]])
    cols = np.concatenate([cols, extra[:, 1]])
    return W, rows, cols


def _q(W, x0, dt, step):
    return q_upper_jacobian(W, x0, dt, [], [], step=step)[0]


# ------------------------------------------------------------------------------ values


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("dt", [0.1, 0.5, 1.0])
def test_q_agrees_with_adaptive_closure(seed, dt):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 30))
    W = random_rates(rng, n, float(rng.uniform(0.1, 0.4)), scale=2.0)
    x0 = _random_x0(rng, n, int(rng.integers(1, 4)))
    q, _ = q_upper_jacobian(W, x0, dt, *np.nonzero(W))
    ref = 1.0 - moment_closure.solve(W, x0, [dt]).lower[0]
    np.testing.assert_allclose(q, ref, atol=1e-5, rtol=0)


@pytest.mark.parametrize("seed", range(4))
def test_q_is_the_closure_rk4_map_bit_for_bit(seed):
    # the same stage arithmetic (moment_closure.edge_terms / rk4_step) as solve(method="rk4")
    rng = np.random.default_rng(7 + seed)
    n = int(rng.integers(8, 30))
    W = random_rates(rng, n, 0.2)
    x0 = _random_x0(rng, n, int(rng.integers(1, 4)))
    dt = float(rng.uniform(0.2, 1.2))
    steps = default_steps(W, x0, dt)
    assert steps == max(4, int(np.ceil(dt * W[x0 == 0].sum(axis=1).max() / 0.1)))
    W, rows, cols = _decision_edges(rng, W)  # zero-rate decision edges join the propagator's edge set
    q, _ = q_upper_jacobian(W, x0, dt, rows, cols, step=dt / steps)
    sol = moment_closure.solve(W, x0, [dt], method="rk4", step=dt / steps)
    np.testing.assert_array_equal(q, np.where(x0 == 1, 0.0, np.minimum(sol.un[0], 1.0 - sol.li[0])))


@pytest.mark.parametrize("seed", range(4))
def test_sensitivity_stage_is_the_closure_field_bit_for_bit(seed):
    rng = np.random.default_rng(50 + seed)
    n = int(rng.integers(5, 40))
    W = random_rates(rng, n, float(rng.uniform(0.1, 0.5)))
    x0 = _random_x0(rng, n, int(rng.integers(1, 4)))
    W, rows, cols = _decision_edges(rng, W)
    Ws, _ = check_rates(W, sparse=True)
    prop = closure_sensitivity._Propagator(Ws, x0.astype(bool), np.asarray(rows), np.asarray(cols))
    cl = moment_closure.Closure(W)
    inf = np.flatnonzero(x0)
    for _ in range(4):
        y = rng.uniform(-0.1, 1.1, 4 * n)  # outside [0, 1] too: both clip
        y[inf], y[n + inf], y[2 * n + inf], y[3 * n + inf] = 1.0, 1.0, 0.0, 0.0  # informed: stationary
        np.testing.assert_array_equal(prop._stage(y, None, False)[0], cl.rhs(0.0, y))


@pytest.mark.parametrize("seed", range(8))
def test_q_bounds_the_exact_chain(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(3, 11))
    W = random_rates(rng, n, float(rng.uniform(0.2, 0.6)), scale=2.0)
    x0 = _random_x0(rng, n, int(rng.integers(1, 3)))
    for dt in (0.2, 1.0):
        q, _ = q_upper_jacobian(W, x0, dt, *np.nonzero(W))
        q_exact = 1.0 - exact.marginals(W, x0, [dt])[0]
        assert np.all(q >= q_exact - 1e-6)


@pytest.mark.parametrize("a, dt", [(2.0, 0.1), (4.0, 0.25), (1.0, 0.3), (0.5, 0.1)])
def test_single_link_is_exponential(a, dt):
    W = np.array([[0.0, 0.0], [a, 0.0]])
    q, J = q_upper_jacobian(W, [1, 0], dt, [1], [0])
    assert q[0] == 0.0 and J[0, 0] == 0.0
    assert abs(q[1] - np.exp(-a * dt)) < 1e-6
    assert abs(J[1, 0] + dt * np.exp(-a * dt)) < 1e-6


@pytest.mark.parametrize("a, dt", [(1.0, 1.0), (0.3, 2.0), (2.0, 0.1), (10.0, 0.7)])
def test_single_link_is_the_exact_derivative_of_rk4(a, dt):
    # un_1' = -a un_1, so RK4 gives q_1 = R(-a h)^N with R the degree-4 Taylor polynomial
    # of exp, and dq_1/da = N R^(N-1) R'(-a h) (-h): J must be that, to rounding.
    W = np.array([[0.0, 0.0], [a, 0.0]])
    N = default_steps(W, [1, 0], dt)
    h = dt / N
    z = -a * h
    R = 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    dR = 1 + z + z**2 / 2 + z**3 / 6
    q, J = q_upper_jacobian(W, [1, 0], dt, [1], [0])
    assert abs(q[1] - R**N) < 1e-14
    assert abs(J[1, 0] - N * R ** (N - 1) * dR * (-h)) < 1e-13


def test_zero_horizon_and_all_informed():
    W = np.array([[0.0, 1.0], [2.0, 0.0]])
    q, J = q_upper_jacobian(W, [1, 0], 0.0, [1, 0], [0, 1])
    np.testing.assert_array_equal(q, [0.0, 1.0])
    np.testing.assert_array_equal(J, np.zeros((2, 2)))
    q, J = q_upper_jacobian(W, [1, 1], 1.0, [1], [0])
    np.testing.assert_array_equal(q, [0.0, 0.0])
    np.testing.assert_array_equal(J, np.zeros((2, 1)))


def test_sparse_and_dense_rates_agree():
    rng = np.random.default_rng(3)
    W = random_rates(rng, 20, 0.2)
    x0 = _random_x0(rng, 20, 2)
    W, rows, cols = _decision_edges(rng, W)
    qd, Jd = q_upper_jacobian(W, x0, 0.4, rows, cols)
    qs, Js = q_upper_jacobian(sp.csr_matrix(W), x0, 0.4, rows, cols)
    np.testing.assert_allclose(qs, qd, rtol=0, atol=1e-15)
    np.testing.assert_allclose(Js, Jd, rtol=0, atol=1e-15)


# ------------------------------------------------------------------------------ Jacobian


def _check_against_fd(W, x0, dt, rows, cols, step):
    """Compare J with finite differences; returns (checked, total) entry counts."""
    q, J = q_upper_jacobian(W, x0, dt, rows, cols, step=step)
    checked = 0
    for e, (i, j) in enumerate(zip(rows, cols)):
        Wp, Wp2 = W.copy(), W.copy()
        Wp[i, j] += H
        Wp2[i, j] += 2 * H
        qp, qp2 = _q(Wp, x0, dt, step), _q(Wp2, x0, dt, step)
        fwd = (qp - q) / H
        fwd2 = (qp2 - q) / (2 * H)
        right = 2 * fwd - fwd2  # second-order one-sided difference
        smooth_right = np.abs(fwd - fwd2) <= RTOL * np.abs(fwd) + ATOL
        if W[i, j] >= H:
            Wm = W.copy()
            Wm[i, j] -= H
            bwd = (q - _q(Wm, x0, dt, step)) / H
            central = (fwd + bwd) / 2
            smooth = np.abs(fwd - bwd) <= RTOL * np.abs(central) + ATOL
        else:  # a rate at 0 can only increase: the right derivative is the derivative
            central = right
            smooth = np.zeros_like(smooth_right)
        # smooth: central difference; a kink at the current rates: J is the right derivative
        ref = np.where(smooth, central, right)
        ok = smooth | smooth_right
        np.testing.assert_array_less(np.abs(J[ok, e] - ref[ok]), RTOL * np.abs(ref[ok]) + ATOL + 1e-300,
                                     err_msg=f"edge {e} = ({i} <- {j}), rate {W[i, j]:g}")
        checked += int(ok.sum())
    return checked, J.size


@pytest.mark.parametrize("seed", range(6))
def test_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(200 + seed)
    n = int(rng.integers(4, 13))
    W = random_rates(rng, n, float(rng.uniform(0.2, 0.5)), scale=2.0)
    W, rows, cols = _decision_edges(rng, W)
    x0 = _random_x0(rng, n, int(rng.integers(1, max(2, n // 3) + 1)))
    dt = float(rng.choice([0.1, 0.5, 1.0]))
    step = dt / default_steps(W, x0, dt)  # fixed, so the perturbed maps take the same steps
    checked, total = _check_against_fd(W, x0, dt, rows, cols, step)
    assert checked >= 0.9 * total


@pytest.mark.parametrize("seed", [3, 17, 98])
def test_jacobian_matches_finite_differences_with_coarse_steps(seed):
    # large steps (the state leaves [0, 1] and is clipped), half of the edges at rate 0:
    # the derivative is still that of the discrete map
    rng = np.random.default_rng(900 + seed)
    n = int(rng.integers(3, 12))
    W = random_rates(rng, n, float(rng.uniform(0.2, 0.7)), scale=float(rng.uniform(0.5, 5)))
    W, rows, cols = _decision_edges(rng, W, n_extra=int(rng.integers(0, 8)), n_zeroed=int((W > 0).sum()) // 2)
    x0 = _random_x0(rng, n, int(rng.integers(1, 3)))
    dt = float(rng.choice([0.05, 0.3, 1.0, 2.0]))
    checked, total = _check_against_fd(W, x0, dt, rows, cols, dt / int(rng.integers(1, 4)))
    assert checked >= 0.9 * total


def test_rate_zero_edge_opening_a_path_gets_its_right_derivative():
    # 0 -> 1 -> 2 -> 3 with the first link at rate 0: nodes 1..3 are unreached, every
    # closure term meets exact ties, and an increase of W[1, 0] lowers every q_i.
    W = np.zeros((4, 4))
    W[2, 1] = 1.5
    W[3, 2] = 0.7
    rows, cols = [1, 2, 3], [0, 1, 2]
    x0 = [1, 0, 0, 0]
    q, J = q_upper_jacobian(W, x0, 1.0, rows, cols, step=0.05)
    np.testing.assert_array_equal(q, [0, 1, 1, 1])
    assert np.all(J[1:, 0] < 0) and np.all(J[:, 1:] == 0)
    checked, total = _check_against_fd(W, x0, 1.0, rows, cols, 0.05)
    assert checked == total
    # the single-link closure is exact: q_1 = exp(-a) for a rate a, so dq_1/da(0) = -1
    assert abs(J[1, 0] + 1.0) < 1e-6


def test_informed_nodes_have_zero_bound_and_zero_rows():
    rng = np.random.default_rng(11)
    n = 15
    W = random_rates(rng, n, 0.3)
    W, rows, cols = _decision_edges(rng, W)
    x0 = _random_x0(rng, n, 4)
    q, J = q_upper_jacobian(W, x0, 0.5, rows, cols)
    inf = x0 == 1
    assert np.all(q[inf] == 0.0) and np.all(J[inf] == 0.0)
    assert np.all(q[~inf] > 0.0)
    # an edge into an informed node changes nothing
    assert np.all(J[:, inf[rows]] == 0.0)


def test_nodes_subset_and_repeated_edges():
    rng = np.random.default_rng(5)
    n = 30
    W = random_rates(rng, n, 0.15)
    W, rows, cols = _decision_edges(rng, W)
    x0 = _random_x0(rng, n, 2)
    _, J = q_upper_jacobian(W, x0, 0.3, rows, cols)
    nodes = [int(np.flatnonzero(x0)[0]), 3, 3, n - 1]
    _, Jn = q_upper_jacobian(W, x0, 0.3, rows, cols, nodes=nodes)
    assert Jn.shape == (4, rows.size)
    np.testing.assert_allclose(Jn, J[nodes], rtol=1e-12, atol=1e-15)
    r2, c2 = np.r_[rows, rows[:3]], np.r_[cols, cols[:3]]
    _, J2 = q_upper_jacobian(W, x0, 0.3, r2, c2)
    np.testing.assert_array_equal(J2[:, -3:], J2[:, :3])


def test_receiver_split_network():
    # the controller's 100-node setting: receiver budget mu = 4 split evenly, dt = 0.1
    G = nx.gnp_random_graph(100, 0.05, seed=1)
    A = nx.to_numpy_array(G)
    W = 4.0 * A / np.maximum(A.sum(axis=1), 1)[:, None]
    rows, cols = np.nonzero(W)
    x0 = np.eye(100, dtype=int)[0]
    q, J = q_upper_jacobian(W, x0, 0.1, rows, cols)
    np.testing.assert_allclose(q, 1 - moment_closure.solve(W, x0, [0.1]).lower[0], atol=1e-6)
    assert J.shape == (100, rows.size) and np.all(J <= 1e-12)  # more rate never raises q
    # spot-check a few columns against central differences
    step = 0.1 / default_steps(W, x0, 0.1)
    for e in (0, 17, 250, rows.size - 1):
        Wp, Wm = W.copy(), W.copy()
        Wp[rows[e], cols[e]] += H
        Wm[rows[e], cols[e]] -= H
        fd = (_q(Wp, x0, 0.1, step) - _q(Wm, x0, 0.1, step)) / (2 * H)
        np.testing.assert_allclose(J[:, e], fd, rtol=RTOL, atol=ATOL)


# ------------------------------------------------------------------------------ input


GOOD = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@pytest.mark.parametrize(
    "rows, cols, match",
    [
        ([1, 2], [0], r"rows and cols must have the same length"),
        ([[1, 2]], [0, 1], r"rows must be a 1-D integer array"),
        ([1], [[0]], r"cols must be a 1-D integer array"),
        ([3], [0], r"rows must hold node indices in \[0, n\) with n = 3; got values in \[3, 3\]"),
        ([1], [-1], r"cols must hold node indices in \[0, n\) with n = 3"),
        ([1, 2], [0, 2], r"must not describe self-loops .* rows\[1\] = cols\[1\] = 2"),
        ([1.5], [0], r"rows must hold integer node indices"),
        (["a"], [0], r"rows must hold integer node indices"),
        ([True], [0], r"rows must hold integer node indices"),
    ],
)
def test_bad_edges_name_the_argument(rows, cols, match):
    with pytest.raises(InputError, match=match):
        q_upper_jacobian(GOOD, [1, 0, 0], 1.0, rows, cols)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(dt=-1.0), r"dt must be a finite number >= 0; got -1\.0"),
        (dict(dt=np.inf), "dt must be a finite number >= 0; got inf"),
        (dict(dt="1"), r"dt must be a finite number >= 0; got '1' \(a str\)"),
        (dict(step=0.0), r"step must be a finite number > 0; got 0\.0"),
        (dict(nodes=[5]), r"nodes must hold node indices in \[0, n\) with n = 3"),
        (dict(W=-GOOD), "non-negative"),
        (dict(x0=[0, 0, 0]), "x0 must have at least one informed node"),
    ],
)
def test_bad_arguments(kwargs, match):
    args = dict(W=GOOD, x0=[1, 0, 0], dt=1.0)
    args.update({k: v for k, v in kwargs.items() if k in args})
    extra = {k: v for k, v in kwargs.items() if k not in args}
    with pytest.raises(InputError, match=match):
        q_upper_jacobian(args["W"], args["x0"], args["dt"], [1], [0], **extra)


def test_float_indices_are_rejected_and_empty_edge_lists_accepted():
    # edge lists are integer arrays (as np.nonzero gives them), shared with the exact predictor
    with pytest.raises(InputError, match="rows must hold integer node indices"):
        q_upper_jacobian(GOOD, [1, 0, 0], 1.0, np.array([1.0, 2.0]), np.array([0.0, 1.0]))
    _, J3 = q_upper_jacobian(GOOD, [1, 0, 0], 1.0, [], [])
    assert J3.shape == (3, 0)
