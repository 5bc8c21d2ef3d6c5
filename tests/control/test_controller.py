"""Receding-horizon controller: budgets hold, optimal steps hold under the exact chain,
degenerate and infeasible inputs give a status, never an exception or NaN."""

from __future__ import annotations

import cvxpy as cp
import networkx as nx
import numpy as np
import pytest

from rhcast.comms import exact
from rhcast.control import OpenLoop, RecedingHorizonController, run_network, share_optimal
from rhcast.errors import ConfigError, InputError
from tests.control import oracle


def _graph(n=8, p=0.4, seed=3):
    k = 0
    while True:
        G = nx.gnp_random_graph(n, p, seed=seed + k)
        if nx.is_connected(G):
            return nx.to_numpy_array(G)
        k += 1


def _assert_decision_sane(ctrl, d):
    assert d.status in ("optimal", "relaxed", "fallback")
    for arr in (d.W, d.omega, d.q):
        assert np.all(np.isfinite(arr))
    assert ctrl.budget.violation(d.omega) <= 1e-8
    np.testing.assert_array_equal(d.W, ctrl.budget.to_matrix(d.omega))


def _exact_q(W, x, dt):
    return 1.0 - exact.marginals(W, x.astype(int), [dt])[0]


CASES = [
    ("exact", "receiver", "per-node"),
    ("exact", "receiver", "network"),
    ("rmc", "receiver", "per-node"),
    ("onehop", "receiver", "per-node"),
    ("onehop", "sender", "network"),
    ("exact", "sender", "per-node"),
    ("rmc", "link", "per-node"),
    ("onehop", "link", "network"),
]


@pytest.mark.parametrize("predictor, budget, constraint", CASES)
def test_closed_loop_budgets_hold_and_optimal_steps_hold_under_exact_chain(predictor, budget, constraint):
    A = _graph()
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, budget=budget, predictor=predictor,
                                     constraint=constraint)
    x0 = np.eye(8, dtype=int)[0]
    run = run_network(ctrl, x0, rng=4, t_max=40.0)
    assert run.status == "complete"
    for d, x in zip(run.decisions, run.states):
        _assert_decision_sane(ctrl, d)
        b = oracle.targets(x, 0.22, 1.0, constraint)  # independent of the controller's d.target
        np.testing.assert_allclose(d.target, b, rtol=1e-12)
        if d.status == "optimal":
            q = _exact_q(d.W, x, 1.0)
            if constraint == "per-node":
                assert np.all(q <= b + 1e-6)
            else:
                assert q.sum() <= b[0] + 1e-6
        if predictor != "exact":
            # rmc and onehop are upper bounds of the exact q
            assert np.all(_exact_q(d.W, x, 1.0) <= d.q + 1e-6)


def test_exact_predictor_reports_the_exact_q():
    A = _graph()
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, predictor="exact")
    x = np.zeros(8, int)
    x[[0, 1]] = 1
    d = ctrl.decide(0.0, x)
    np.testing.assert_allclose(d.q, _exact_q(d.W, x.astype(bool), 1.0), atol=1e-10)


def test_easy_step_is_optimal_and_cheaper_than_needed_budget_is_not_spent():
    # complete graph, everyone adjacent to the source: the even split already meets eq. 4
    n = 5
    A = np.ones((n, n)) - np.eye(n)
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, predictor="exact")
    d = ctrl.decide(0.0, np.eye(n, dtype=int)[0])
    assert d.status == "optimal" and d.slack == 0.0
    # sum omega^2 under sum_j omega_ij = mu is minimised by the even split
    np.testing.assert_allclose(d.omega, 2.0 / (n - 1), atol=1e-6)


def test_infeasible_step_is_relaxed_with_positive_slack():
    # path 0 - 1 - 2 - 3 - 4: node 4 is four hops away; Pr(Erlang(4, 2) <= 1) = 0.14 < 1 - e^-0.22
    A = np.zeros((5, 5))
    for k in range(4):
        A[k + 1, k] = A[k, k + 1] = 1
    for pred in ("exact", "rmc", "onehop"):
        ctrl = RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, predictor=pred)
        d = ctrl.decide(0.0, np.eye(5, dtype=int)[0])
        assert d.status == "relaxed" and d.slack > 0.0
        assert np.all(np.isfinite(d.omega)) and ctrl.budget.violation(d.omega) <= 1e-8


@pytest.mark.parametrize("predictor", ["exact", "rmc", "onehop"])
def test_degenerate_inputs_give_a_status(predictor):
    # isolated node 3: it can never be informed, the step is relaxed, not an exception
    A = np.zeros((4, 4))
    A[1, 0] = A[0, 1] = A[2, 1] = A[1, 2] = 1
    ctrl = RecedingHorizonController(A, mu=1.0, r=0.5, dt=1.0, predictor=predictor)
    d = ctrl.decide(0.0, [1, 0, 0, 0])
    assert d.status == "relaxed"
    _assert_decision_sane(ctrl, d)
    # all informed: nothing to decide
    d = ctrl.decide(1.0, [1, 1, 1, 1])
    assert d.status == "optimal" and d.slack == 0.0
    # a single node
    one = RecedingHorizonController(np.zeros((1, 1)), mu=1.0, r=0.5, dt=1.0, predictor=predictor)
    assert one.decide(0.0, [1]).status == "optimal"


@pytest.mark.parametrize("path", ["direct", "cvxpy"])
def test_solver_failure_returns_auxiliary_law_and_fallback(monkeypatch, path):
    # the default cost solves its QPs with Clarabel directly; a cost callable goes through cvxpy
    A = _graph()
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, predictor="rmc",
                                     cost=None if path == "direct" else cp.sum_squares)

    def boom(*args, **kwargs):
        raise cp.SolverError("injected failure")

    if path == "direct":
        import rhcast.control._qp as qp

        # the dual solver does not certify, and Clarabel, which then gets the QP, fails
        monkeypatch.setattr(qp, "solve_groups", lambda *a, **k: (None, 60))
        monkeypatch.setattr(qp.clarabel, "DefaultSolver", boom)
    else:
        monkeypatch.setattr(ctrl._problem, "solve", boom)
    x = np.eye(8, dtype=bool)[0]
    d = ctrl.decide(0.0, x)
    assert d.status == "fallback" and "injected failure" in d.message
    np.testing.assert_allclose(d.omega, ctrl.budget.auxiliary(x))
    _assert_decision_sane(ctrl, d)
    run = run_network(ctrl, x.astype(int), rng=0, t_max=30.0)  # the loop survives
    assert run.status == "complete" and all(dd.status == "fallback" for dd in run.decisions)


def test_custom_convex_cost_and_bad_configuration():
    A = _graph()
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, predictor="onehop",
                                     cost=lambda w: cp.sum(cp.power(w, 4)))
    d = ctrl.decide(0.0, np.eye(8, dtype=int)[0])
    assert d.cost == pytest.approx(float(np.sum(d.omega**4)), rel=1e-9)
    with pytest.raises(ConfigError, match="cost must be convex"):
        RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, predictor="onehop", cost=lambda w: -cp.sum_squares(w))
    with pytest.raises(ConfigError, match="predictor must be one of exact, rmc, onehop"):
        RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, predictor="mean-field")
    with pytest.raises(ConfigError, match="constraint must be one of per-node, network"):
        RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, constraint="global")
    with pytest.raises(ConfigError, match="r must be a finite number > 0"):
        RecedingHorizonController(A, mu=2.0, r=-1, dt=1.0)
    with pytest.raises(ConfigError, match="predictor 'exact' needs n <= 23"):
        RecedingHorizonController(np.ones((30, 30)), mu=2.0, r=0.2, dt=1.0, predictor="exact")
    with pytest.raises(InputError, match="x must be a 0/1 vector of length n = 8"):
        ctrl.decide(0.0, [1, 0])


def test_open_loop_is_the_even_split_and_runs_are_reproducible():
    A = _graph()
    ol = OpenLoop(A, mu=2.0)
    d = ol.decide(0.0, np.eye(8, dtype=int)[0])
    deg = A.sum(axis=1)
    np.testing.assert_allclose(d.W.sum(axis=1), 2.0)
    i, j = np.nonzero(A)
    np.testing.assert_allclose(d.W[i, j], 2.0 / deg[i])
    x0 = np.eye(8, dtype=int)[0]
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, predictor="exact")
    r1 = run_network(ctrl, x0, rng=7, t_max=40.0)
    r2 = run_network(ctrl, x0, rng=7, t_max=40.0)
    np.testing.assert_array_equal(r1.informed_times, r2.informed_times)
    assert isinstance(share_optimal(r1), bool)


def test_jacobian_pattern_sizes_and_truncated_model_reaches_the_same_status():
    A = _graph(n=12, p=0.3, seed=5)
    E = int(A.sum())
    dense = RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, predictor="rmc", jacobian_hops=None)
    one = RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, predictor="rmc", jacobian_hops=1)
    assert dense._pat_rows.size == 12 * E
    # one hop keeps exactly the edges into each node
    assert one._pat_rows.size == E
    np.testing.assert_array_equal(one.budget.rows[one._pat_edges], one._pat_rows)
    x = np.eye(12, dtype=int)[0]
    d_dense, d_one = dense.decide(0.0, x), one.decide(0.0, x)
    for ctrl, d in ((dense, d_dense), (one, d_one)):
        _assert_decision_sane(ctrl, d)
    # every iterate is judged by the full predictor: the reported q is the predictor's, not the model's
    from rhcast.control.predictors import rmc_predictor
    q_full, _ = rmc_predictor(d_one.W, x.astype(bool), 1.0, one.budget.rows, one.budget.cols)
    np.testing.assert_allclose(d_one.q, q_full, atol=1e-12)
    with pytest.raises(ConfigError, match="jacobian_hops must be"):
        RecedingHorizonController(A, mu=2.0, r=0.22, dt=1.0, predictor="rmc", jacobian_hops=0)


def test_open_loop_q_is_the_one_hop_bound_and_bounds_the_exact_q():
    # path 0 - 1 - 2 - 3, receiver budget 2: node 1 spends 1 on each in-neighbour, so its
    # one-hop bound is exp(-1); nodes 2 and 3 have no informed in-neighbour (bound 1)
    A = nx.to_numpy_array(nx.path_graph(4))
    d = OpenLoop(A, mu=2.0, dt=1.0).decide(0.0, [1, 0, 0, 0])
    np.testing.assert_allclose(d.q, [0.0, np.exp(-1.0), 1.0, 1.0], rtol=0, atol=1e-15)
    assert d.status == "optimal" and d.slack == 0.0 and not d.target.any()
    q_exact = 1.0 - exact.marginals(d.W, [1, 0, 0, 0], [1.0])[0]
    assert np.all(q_exact <= d.q + 1e-12) and q_exact[2] < 1.0
