"""The RMC sensitivity: its step count on exact products, its work buffers, random coarse steps.

Written for the survivors of a mutation run (docs/testing.md, "Mutation testing"): the
documented step count in exact arithmetic, results that do not depend on the thread or on
earlier calls (the work buffers are kept per thread), and random small networks with
coarse RK4 steps against finite differences of the same discrete map.
"""

from __future__ import annotations

import math
import threading
from fractions import Fraction

import numpy as np
import pytest

from rhcast.comms import closure_sensitivity
from rhcast.comms.closure_sensitivity import default_steps, q_upper_jacobian
from tests.comms.test_closure_sensitivity import _check_against_fd, _decision_edges, _random_x0
from tests.conftest import random_rates


@pytest.mark.parametrize("lam, dt", [("1", "1"), ("2", "0.5"), ("5", "0.3"), ("3", "0.7"), ("7", "0.3"),
                                     ("4", "0.1"), ("0.5", "0.9"), ("6", "0.25"), ("3", "0.2"),
                                     ("1.5", "1.6"), ("3", "1.6")])
def test_default_steps_is_the_exact_ceiling_on_decimal_inputs(lam, dt):
    # max(4, ceil(dt * lam / 0.1)) in exact arithmetic: products that are integers in decimal
    # (and a few ulps off in binary, either side: 3 * 0.2 / 0.1 = 6.000000000000001) take
    # exactly that many steps, not one more
    W = np.array([[0.0, 0.0], [float(lam), 0.0]])
    expected = max(4, math.ceil(Fraction(dt) * Fraction(lam) / Fraction("0.1")))
    assert default_steps(W, [1, 0], float(dt)) == expected


def _case(seed: int, n: int):
    rng = np.random.default_rng(seed)
    W = random_rates(rng, n, 0.3)
    x0 = np.zeros(n, dtype=int)
    x0[0] = 1
    rows, cols = np.nonzero(W)
    return W, x0, rows, cols


def test_results_do_not_depend_on_the_thread_or_on_earlier_calls():
    # the tangent buffers are kept per thread and grown on demand: a fresh thread (no buffers
    # yet), a larger problem after a smaller one, and the smaller one again must all give the
    # values computed in the main thread
    cases = [_case(1, 6), _case(2, 40), _case(1, 6)]
    expected = [q_upper_jacobian(W, x0, 0.5, r, c) for W, x0, r, c in cases]
    got: list = []

    def work():
        for W, x0, r, c in cases:
            got.append(q_upper_jacobian(W, x0, 0.5, r, c))

    worker = threading.Thread(target=work)
    worker.start()
    worker.join()
    assert len(got) == len(cases)
    for (q, J), (qe, Je) in zip(got, expected):
        np.testing.assert_array_equal(q, qe)
        np.testing.assert_array_equal(J, Je)


def _random_network(seed: int):
    """A small random network, decision edges at rate 0 among them, a coarse or default step,
    and one or two nodes whose rows of ``J`` are asked for."""
    rng = np.random.default_rng(5000 + seed)
    n = int(rng.integers(2, 10))
    W = random_rates(rng, n, float(rng.uniform(0.2, 0.8)), scale=float(rng.uniform(0.5, 6)))
    W, rows, cols = _decision_edges(rng, W, n_extra=int(rng.integers(0, 6)), n_zeroed=int(rng.integers(0, 4)))
    x0 = _random_x0(rng, n, int(rng.integers(1, max(2, n // 2))))
    dt = float(rng.choice([0.05, 0.3, 1.0, 2.0, 4.0]))
    step = dt / int(rng.integers(1, 6)) if rng.random() < 0.7 else dt / default_steps(W, x0, dt)
    nodes = rng.choice(n, size=int(rng.integers(1, 3)))
    return W, x0, dt, rows, cols, step, nodes


@pytest.mark.parametrize("seed", [15, 80, 94, 159, 205, 206, 216, 218, 254, 260, 284, 288, 322, 368])
def test_coarse_steps_on_random_networks_match_finite_differences(seed):
    # one to five RK4 steps over dt up to 4 (the state leaves [0, 1] and is clipped): every
    # entry of J is the (right) derivative finite differences of the same discrete map see;
    # these networks need tangent rows that only a later stage of a step reads, clip rows
    # at every position of the tangent, and the tie corrections of the inner and outer
    # min / max
    W, x0, dt, rows, cols, step, _ = _random_network(seed)
    checked, total = _check_against_fd(W, x0, dt, rows, cols, step)
    assert checked == total


@pytest.mark.parametrize("seed", [50, 158, 249])
def test_rows_asked_for_on_random_networks_are_those_of_the_full_jacobian(seed):
    # with nodes=, only the tangent rows that can reach those rows are propagated (and they
    # drop out step by step): the rows must still be those of the full J, itself checked
    # against finite differences
    W, x0, dt, rows, cols, step, nodes = _random_network(seed)
    checked, total = _check_against_fd(W, x0, dt, rows, cols, step)
    assert checked == total
    _, J = q_upper_jacobian(W, x0, dt, rows, cols, step=step)
    _, Jn = q_upper_jacobian(W, x0, dt, rows, cols, step=step, nodes=nodes)
    np.testing.assert_allclose(Jn, J[nodes], rtol=1e-12, atol=1e-15)


def test_buffers_too_large_to_keep_give_the_same_results(monkeypatch):
    # above the size limit the work buffers are allocated afresh on every call, not kept
    cases = [_case(1, 6), _case(2, 40)]
    expected = [q_upper_jacobian(W, x0, 0.5, r, c) for W, x0, r, c in cases]
    monkeypatch.setattr(closure_sensitivity, "_WORKSPACE_CACHE_BYTES", 0, raising=False)
    for (W, x0, r, c), (qe, Je) in zip(cases, expected):
        q, J = q_upper_jacobian(W, x0, 0.5, r, c)
        np.testing.assert_array_equal(q, qe)
        np.testing.assert_array_equal(J, Je)


def test_default_steps_with_every_node_informed_is_the_minimum():
    # no uninformed node, no in-rate to resolve: MIN_STEPS (q_upper_jacobian returns q = 0
    # without stepping, but default_steps is public)
    W = np.array([[0.0, 3.0], [2.0, 0.0]])
    assert default_steps(W, [1, 1], 5.0) == closure_sensitivity.MIN_STEPS == 4


@pytest.mark.parametrize("a, dt", [(1.0, 0.5), (3.0, 0.2), (0.4, 2.0)])
def test_a_step_as_long_as_the_horizon_is_one_rk4_step(a, dt):
    # steps = ceil(dt / step): one step when step >= dt, q_1 = R(-a dt) with R the degree-4
    # Taylor polynomial of exp, dq_1/da = R'(-a dt) (-dt)
    W = np.array([[0.0, 0.0], [a, 0.0]])
    z = -a * dt
    for step in (dt, 2.5 * dt):
        q, J = q_upper_jacobian(W, [1, 0], dt, [1], [0], step=step)
        assert abs(q[1] - (1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)) < 1e-15
        assert abs(J[1, 0] - (1 + z + z**2 / 2 + z**3 / 6) * (-dt)) < 1e-15


def test_zero_horizon_and_all_informed_with_rows_asked_for():
    W = np.array([[0.0, 1.0, 0.0], [2.0, 0.0, 1.0], [0.0, 3.0, 0.0]])
    rows, cols = np.nonzero(W)
    for x0, dt, nodes in (([1, 0, 0], 0.0, [2, 1]), ([1, 1, 1], 0.7, [0]), ([1, 0, 1], 0.0, [1])):
        q, J = q_upper_jacobian(W, x0, dt, rows, cols, nodes=nodes)
        np.testing.assert_array_equal(q, np.where(np.asarray(x0) == 1, 0.0, 1.0))
        assert J.shape == (len(nodes), rows.size) and not J.any()


def test_rows_asked_for_with_a_decision_edge_into_an_informed_node():
    # the path 0 - 1 - 2 from node 0: the edges into node 0 have zero columns, and the rows
    # asked for (every uninformed node, or one) are those of the full Jacobian, which meets
    # finite differences of the same RK4 map
    W = np.array([[0.0, 1.5, 0.0], [2.0, 0.0, 0.7], [0.0, 1.2, 0.0]])
    rows, cols = np.array([1, 0, 2, 1]), np.array([0, 1, 1, 2])
    x0, dt, step = [1, 0, 0], 0.8, 0.2
    q, J = q_upper_jacobian(W, x0, dt, rows, cols, step=step)
    h = 1e-6
    for e, (i, j) in enumerate(zip(rows, cols)):
        Wp, Wm = W.copy(), W.copy()
        Wp[i, j] += h
        Wm[i, j] -= h
        fd = (q_upper_jacobian(Wp, x0, dt, [], [], step=step)[0] - q_upper_jacobian(Wm, x0, dt, [], [], step=step)[0])
        np.testing.assert_allclose(J[:, e], fd / (2 * h), atol=1e-8)
    assert not J[:, 1].any() and not J[0].any()
    for nodes in ([1, 2], [2, 1], [2]):
        _, Jn = q_upper_jacobian(W, x0, dt, rows, cols, step=step, nodes=nodes)
        np.testing.assert_array_equal(Jn, J[nodes])
    # and with every decision edge into an uninformed node
    _, Jl = q_upper_jacobian(W, x0, dt, rows[[0, 2, 3]], cols[[0, 2, 3]], step=step, nodes=[1, 2])
    np.testing.assert_array_equal(Jl, J[1:][:, [0, 2, 3]])


@pytest.mark.skipif(not closure_sensitivity._jit.jit_active(), reason="q_upper_on_edges needs the compiled kernels")
def test_q_from_an_edge_list_with_round_rates_and_without_rates():
    # q_upper_on_edges equals q_upper_jacobian's q bit for bit: rates of exactly 1 count, a
    # step count whose product dt * lam / 0.1 is an integer in decimal is not rounded up, and a
    # state with no rate into an uninformed node keeps q = 1 there
    from rhcast.comms.closure_sensitivity import q_upper_on_edges

    none = np.zeros(0, dtype=np.int64)
    for lam, dt in (("1", "1"), ("2", "0.5"), ("3", "0.2"), ("5", "0.3")):
        W = np.array([[0.0, 0.0, 0.0], [float(lam), 0.0, 1.0], [0.0, 1.0, 0.0]])
        rows, cols = np.nonzero(W)
        x = np.array([True, False, False])
        want = q_upper_jacobian(W, x.astype(int), float(dt), none, none)[0]
        np.testing.assert_array_equal(q_upper_on_edges(3, rows, cols, W[rows, cols], x, float(dt)), want)
    # an edge into the informed node and one at rate 0: no rate into an uninformed node
    rows, cols = np.array([0, 1]), np.array([1, 2])
    got = q_upper_on_edges(3, rows, cols, np.array([1.0, 0.0]), np.array([True, False, False]), 0.7)
    np.testing.assert_array_equal(got, [0.0, 1.0, 1.0])


def test_no_rows_or_no_columns_asked_for_give_empty_jacobians_of_the_right_shape():
    W = np.array([[0.0, 1.0, 0.0], [2.0, 0.0, 1.0], [0.0, 3.0, 0.0]])
    rows, cols = np.nonzero(W)
    q_all = q_upper_jacobian(W, [1, 0, 0], 0.6, rows, cols)[0]
    q, J = q_upper_jacobian(W, [1, 0, 0], 0.6, rows, cols, nodes=np.zeros(0, dtype=int))
    assert J.shape == (0, rows.size)
    np.testing.assert_array_equal(q, q_all)
    q, J = q_upper_jacobian(W, [1, 0, 0], 0.6, [], [], nodes=[2])
    assert J.shape == (1, 0)
    np.testing.assert_array_equal(q, q_all)
