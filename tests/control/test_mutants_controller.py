"""Controller properties that mutation testing found unpinned (docs/testing.md).

Fallback decisions, ``reset`` on a grown superset and Broyden's secant update, each
checked against a definition written here or in ``tests/control/oracle.py``: the exact
chain's ``q``, targets from ``x``, ``r`` and ``dt``, a fresh controller's decision, and the
secant equation ``J_new s = dq``.
"""

from __future__ import annotations

import cvxpy as cp
import networkx as nx
import numpy as np
import pytest

from rhcast.control import RecedingHorizonController, Topology
from rhcast.control._program import hop_mask
from rhcast.errors import ConfigError
from tests.conftest import random_pattern
from tests.control import oracle

#: 0 - 1 - 2 - 3 - 4 path plus the chord 0 - 2 (undirected)
A5 = np.zeros((5, 5))
for i, j in [(0, 1), (1, 2), (2, 3), (3, 4), (0, 2)]:
    A5[i, j] = A5[j, i] = 1.0
R, DT, MU = 0.22, 1.0, 2.0


def _fail_solves(monkeypatch):
    import rhcast.control._qp as qp

    def boom(*args, **kwargs):
        raise RuntimeError("injected failure")

    # the dual solver does not certify, and Clarabel, which then gets the QP, fails
    monkeypatch.setattr(qp, "solve_groups", lambda *a, **k: (None, 60))
    monkeypatch.setattr(qp.clarabel, "DefaultSolver", boom)


@pytest.mark.parametrize("predictor", ["exact", "rmc"])
def test_solver_failure_decision_is_judged_by_the_predictor_at_the_auxiliary_law(monkeypatch, predictor):
    _fail_solves(monkeypatch)
    r = 0.5  # targets e^{-0.5} = 0.61: nodes 3 and 4 miss them under the auxiliary law
    ctrl = RecedingHorizonController(A5, mu=MU, r=r, dt=DT, predictor=predictor)
    x = np.array([1, 0, 0, 0, 0], dtype=bool)
    d = ctrl.decide(0.0, x)
    assert d.status == "fallback" and d.iterations == 1  # the one solve that failed
    np.testing.assert_allclose(d.omega, ctrl.budget.auxiliary(x))
    # q, slack and target of the auxiliary rates, recomputed from their definitions
    oracle.check_decision(d, x, A=A5, mu=MU, r=r, dt=DT, omega_min=0.0, predictor=predictor, kind="receiver",
                          constraint="per-node", feas_tol=ctrl.feas_tol)
    assert d.slack > 0.1


def test_predictor_failure_falls_back_with_the_worst_case_q(monkeypatch):
    ctrl = RecedingHorizonController(A5, mu=MU, r=R, dt=DT, predictor="exact")

    def broken(*args, **kwargs):
        raise FloatingPointError("injected")

    monkeypatch.setattr(ctrl._fixed, "predict", broken)
    x = np.array([1, 1, 0, 0, 0], dtype=bool)
    d = ctrl.decide(0.0, x)
    assert d.status == "fallback" and d.iterations == 0 and "injected" in d.message
    np.testing.assert_allclose(d.omega, ctrl.budget.auxiliary(x))
    # no prediction: every uninformed node counts as staying uninformed (q = 1)
    np.testing.assert_array_equal(d.q, np.where(x, 0.0, 1.0))
    b = oracle.targets(x, R, DT, "per-node")
    assert d.slack == pytest.approx(oracle.violation(d.q, b, "per-node"), abs=1e-15)


def _topology(n, links, cap):
    rows = [i for i, j in links] + [j for i, j in links]
    cols = [j for i, j in links] + [i for i, j in links]
    return Topology(n=n, rows=np.array(rows), cols=np.array(cols), omega_max=np.full(len(rows), cap))


def test_reset_returns_to_the_initial_superset_and_reproduces_a_fresh_controller():
    path = np.zeros((5, 5))
    for k in range(4):
        path[k, k + 1] = path[k + 1, k] = 1.0
    kwargs = dict(mu=MU, r=R, dt=DT, predictor="exact")
    x = np.array([1, 0, 0, 0, 0], dtype=bool)
    T_path = _topology(5, [(0, 1), (1, 2), (2, 3), (3, 4)], 1.5)
    T_grow = _topology(5, [(0, 1), (1, 2), (2, 3), (3, 4), (0, 3)], 1.5)  # 0 - 3 is outside the superset

    used = RecedingHorizonController(path, **kwargs)
    initial = used.superset_edges.copy()
    used.decide(0.0, x, topology=T_path)
    used.decide(1.0, x, topology=T_grow)
    assert len(used.superset_edges) > len(initial)
    used.reset()
    np.testing.assert_array_equal(used.superset_edges, initial)

    fresh = RecedingHorizonController(path, **kwargs)
    for t, T in ((0.0, T_path), (1.0, T_grow), (2.0, T_path)):
        a, b = used.decide(t, x, topology=T), fresh.decide(t, x, topology=T)
        np.testing.assert_array_equal(a.edges, b.edges)
        np.testing.assert_array_equal(a.omega, b.omega)
        assert (a.status, a.iterations) == (b.status, b.iterations)
    # the fixed graph too: reset forgets its warm start
    used.reset()
    fresh = RecedingHorizonController(path, **kwargs)
    used.decide(0.0, x)
    used.reset()
    np.testing.assert_array_equal(used.decide(0.0, x).omega, fresh.decide(0.0, x).omega)


@pytest.mark.parametrize("constraint", ["per-node", "network"])
def test_broyden_update_meets_the_secant_equation_on_its_pattern(constraint):
    """Schubert's update: ``J_new s = dq`` on every modelled row, zero stays zero off the pattern,
    and the change of each row is a multiple of ``s`` restricted to the row's pattern."""
    ctrl = RecedingHorizonController(A5, mu=MU, r=R, dt=DT, predictor="exact", constraint=constraint,
                                     jacobian_hops=1)
    prog, bud = ctrl._fixed, ctrl.budget
    x = np.array([1, 0, 0, 1, 0], dtype=bool)
    mask, rows = ctrl._model_rows(prog, bud, x)
    rng = np.random.default_rng(0)
    E = bud.n_edges
    Jm = np.where(mask, rng.normal(size=(rows.size, E)), 0.0)
    s = rng.normal(size=E)
    dq = rng.normal(size=5)
    new = ctrl._broyden(Jm, mask, rows, s, dq, x)
    target = dq[rows] if constraint == "per-node" else np.array([dq[~x].sum()])
    np.testing.assert_allclose(new @ s, target, rtol=1e-12, atol=1e-12)
    assert np.all(new[~mask] == 0.0)
    for k in range(rows.size):
        S = np.where(mask[k], s, 0.0)
        change = new[k] - Jm[k]
        c = change @ S / (S @ S)
        np.testing.assert_allclose(change, c * S, atol=1e-12)
    # a step that moves no edge of a row leaves that row alone
    s0 = np.where(mask[0], 0.0, s)
    new0 = ctrl._broyden(Jm, mask, rows, s0, dq, x)
    np.testing.assert_array_equal(new0[0], Jm[0])


def _fd_jacobian(bud, omega, x, dt, h=1e-6):
    """Finite differences of the exact chain's ``q`` over every edge rate (forward at 0)."""
    J = np.zeros((bud.n, bud.n_edges))
    for e in range(bud.n_edges):
        up, down = omega.copy(), omega.copy()
        up[e] += h
        down[e] = max(omega[e] - h, 0.0)
        J[:, e] = (oracle.exact_q(bud.to_matrix(up), x, dt) - oracle.exact_q(bud.to_matrix(down), x, dt)) / (
            up[e] - down[e])
    return J


@pytest.mark.parametrize("constraint", ["per-node", "network"])
@pytest.mark.parametrize("zeros", [False, True])
def test_linearisation_is_the_exact_chain_and_its_derivative_at_the_centre(constraint, zeros):
    """``q`` and ``J`` of the exact predictor against the chain and its finite differences; the
    model rows reproduce ``q - b`` at their centre and the model violation is ``sum max(row, 0)``.

    With ``zeros`` some rates are 0, so only part of the network can be informed within the
    horizon and the predictor computes the Jacobian on the reachable part only."""
    ctrl = RecedingHorizonController(A5, mu=MU, r=R, dt=DT, predictor="exact", constraint=constraint,
                                     jacobian_hops=None)
    prog, bud = ctrl._fixed, ctrl.budget
    x = np.array([1, 0, 0, 0, 0], dtype=bool)
    omega = bud.even_split()
    if zeros:
        W = bud.to_matrix(omega)
        W[3, 2] = 0.0  # 2 -> 3 off: nodes 3 and 4 cannot be informed at these rates
        W[1, 0] = 0.0
        omega = W[bud.rows, bud.cols]
    q, J = prog.predict(bud, omega, x)
    np.testing.assert_allclose(q, oracle.exact_q(bud.to_matrix(omega), x, DT), atol=oracle.Q_TOL)
    np.testing.assert_allclose(J, _fd_jacobian(bud, omega, x, DT), atol=1e-6)
    if zeros:  # edges out of nodes that cannot be informed within the horizon: exactly 0
        assert np.all(J[:, np.isin(bud.cols, [3, 4])] == 0.0)

    b = oracle.targets(x, R, DT, constraint)
    mask, rows = ctrl._model_rows(prog, bud, x)
    Jm = ctrl._model_jacobian(J, x, mask, rows)
    lin = ctrl._linearization(omega, q, Jm, x, b, rows)
    q_ex = oracle.exact_q(bud.to_matrix(omega), x, DT)
    want = (q_ex - b)[~x] if constraint == "per-node" else np.array([q_ex.sum() - b[0]])
    np.testing.assert_allclose(lin.value(omega), want, atol=oracle.Q_TOL)
    np.testing.assert_allclose(ctrl._row_values(q, b, x, rows), want, atol=oracle.Q_TOL)
    want_J = J[~x] if constraint == "per-node" else J[~x].sum(axis=0, keepdims=True)
    np.testing.assert_allclose(Jm, want_J, atol=1e-15)
    w = omega + np.random.default_rng(1).normal(scale=0.3, size=omega.size)
    rows_at_w = want + want_J @ (w - omega)
    np.testing.assert_allclose(lin.value(w), rows_at_w, atol=1e-12)
    assert ctrl._model_violation(lin, w) == pytest.approx(np.maximum(rows_at_w, 0.0).sum(), abs=1e-12)


def test_a_repeated_step_is_reused_only_under_the_same_caps():
    """A step that SCP left at its first solve is reused for the same state and warm start,
    but not once the topology's caps change: a looser cap on the source's link lets its rate
    grow past the old cap (the old rates stay feasible, so the warm start is the same)."""
    path = np.zeros((3, 3))
    path[0, 1] = path[1, 0] = path[1, 2] = path[2, 1] = 1.0
    ctrl = RecedingHorizonController(path, mu=MU, r=1.0, dt=DT, predictor="exact")
    x = np.array([1, 0, 0], dtype=bool)
    rows, cols = np.array([1, 0, 2, 1]), np.array([0, 1, 1, 2])  # 0 -> 1, 1 -> 0, 1 -> 2, 2 -> 1

    def caps(c01):
        return Topology(n=3, rows=rows, cols=cols, omega_max=np.array([c01, MU, MU, MU]))

    ctrl.decide(0.0, x, topology=caps(0.3))
    d_tight = ctrl.decide(1.0, x, topology=caps(0.3))  # from its own result: converges at once
    assert d_tight.iterations == 1 and d_tight.message == "converged"
    assert d_tight.W[1, 0] == pytest.approx(0.3)
    d_loose = ctrl.decide(2.0, x, topology=caps(MU))
    assert d_loose.W[1, 0] > 0.3 + 0.1
    assert d_loose.slack < d_tight.slack - 0.01


def test_optimal_means_violation_at_most_feas_tol_even_when_it_is_zero():
    # complete graph, every node adjacent to the source: the even split meets every target,
    # so the violation is exactly 0 and feas_tol = 0 still calls the step optimal
    n = 4
    A = np.ones((n, n)) - np.eye(n)
    ctrl = RecedingHorizonController(A, mu=MU, r=R, dt=DT, predictor="exact", feas_tol=0.0)
    x = np.eye(n, dtype=bool)[0]
    d = ctrl.decide(0.0, x)
    assert d.slack == 0.0 and d.status == "optimal"
    assert isinstance(d.solve_time, float) and d.solve_time >= 0.0
    done = ctrl.decide(1.0, np.ones(n, dtype=bool))
    assert done.status == "optimal" and done.slack == 0.0 and np.all(done.q == 0.0)


def test_unreachable_nodes_follow_the_links_that_may_carry_a_rate():
    """On a topology, a node whose every candidate link is capped at 0 cannot be informed."""
    path = np.zeros((3, 3))
    path[0, 1] = path[1, 0] = path[1, 2] = path[2, 1] = 1.0
    ctrl = RecedingHorizonController(path, mu=MU, r=R, dt=DT, predictor="exact")
    x = np.array([1, 0, 0], dtype=bool)
    T = Topology(n=3, rows=np.array([1, 0, 2, 1]), cols=np.array([0, 1, 1, 2]),
                 omega_max=np.array([MU, MU, 0.0, 0.0]))  # the 1 - 2 link is listed but off
    d = ctrl.decide(0.0, x, topology=T)
    assert d.unreachable == (2,)
    assert d.status == "relaxed" and d.W[2, 1] == 0.0 and d.q[2] == pytest.approx(1.0, abs=1e-12)
    assert ctrl.decide(0.0, x).unreachable == ()  # the fixed graph links 1 - 2


def hop_mask_by_definition(n, rows, cols, hops, on):
    """``(i, e)`` kept when the receiver of ``e`` reaches ``i`` in at most ``hops - 1`` hops along ``on``."""
    G = nx.DiGraph()
    G.add_nodes_from(range(n))
    G.add_edges_from((int(cols[e]), int(rows[e])) for e in np.flatnonzero(on))  # j -> i
    dist = dict(nx.all_pairs_shortest_path_length(G))
    out = np.zeros((n, rows.size), dtype=bool)
    for e in range(rows.size):
        for i, d in dist[int(rows[e])].items():
            out[i, e] = d <= hops - 1
    return out


@pytest.mark.parametrize("seed", range(3))
def test_hop_mask_is_the_hop_distance_along_the_given_edges(seed):
    rng = np.random.default_rng(seed)
    n = 7
    A = random_pattern(rng, n, 0.35)
    rows, cols = np.nonzero(A)
    on = rng.random(rows.size) < 0.7
    for hops in (1, 2, 3):
        m = hop_mask(n, rows, cols, hops, on)
        assert m.dtype == bool
        np.testing.assert_array_equal(m, hop_mask_by_definition(n, rows, cols, hops, on))
        np.testing.assert_array_equal(hop_mask(n, rows, cols, hops),
                                      hop_mask_by_definition(n, rows, cols, hops, np.ones(rows.size, bool)))
    dense = hop_mask(n, rows, cols, None)
    assert dense.dtype == bool and dense.shape == (n, rows.size) and dense.all()


def test_pattern_mask_counts_hops_along_the_links_that_may_carry_a_rate():
    """On a topology, edges capped at 0 neither enter the pattern nor shorten hop distances."""
    ring = np.zeros((6, 6))
    for k in range(6):
        ring[k, (k + 1) % 6] = ring[(k + 1) % 6, k] = 1.0
    ctrl = RecedingHorizonController(ring, mu=MU, r=R, dt=DT, predictor="exact", jacobian_hops=2)
    links = [(k, (k + 1) % 6) for k in range(6)]
    T = _topology(6, links, 1.0)
    caps = T.omega_max.copy()
    caps[(T.rows == 0) & (T.cols == 1)] = 0.0  # 1 -> 0 off
    caps[(T.rows == 1) & (T.cols == 0)] = 0.0  # 0 -> 1 off
    T = Topology(n=6, rows=T.rows, cols=T.cols, omega_max=caps)
    prog, bud = ctrl._topology_program(T)
    m = prog.pattern_mask(bud)
    act = bud.active
    assert not act.all()
    want = hop_mask_by_definition(6, bud.rows, bud.cols, 2, act)
    want[:, ~act] = False
    np.testing.assert_array_equal(m, want)


def test_steps_with_nothing_to_optimise_say_why_and_report_the_worst_case():
    x = np.array([1, 0, 0], dtype=bool)
    b = oracle.targets(x, R, DT, "per-node")
    # no edges at all, and a topology whose every listed link is capped at 0
    empty = RecedingHorizonController(np.zeros((3, 3)), mu=MU, r=R, dt=DT, predictor="exact")
    path = np.zeros((3, 3))
    path[0, 1] = path[1, 0] = path[1, 2] = path[2, 1] = 1.0
    ctrl = RecedingHorizonController(path, mu=MU, r=R, dt=DT, predictor="exact")
    off = Topology(n=3, rows=np.array([1, 0, 2, 1]), cols=np.array([0, 1, 1, 2]), omega_max=np.zeros(4))
    for d, note in ((empty.decide(0.0, x), "no edges"), (ctrl.decide(0.0, x, topology=off), "no candidate links")):
        assert d.message == note and d.iterations == 0 and d.status == "relaxed"
        assert np.all(d.W == 0.0)
        np.testing.assert_array_equal(d.q, np.where(x, 0.0, 1.0))  # nobody can be informed
        assert d.slack == pytest.approx(oracle.violation(d.q, b, "per-node"), abs=1e-15)
    d = ctrl.decide(0.0, np.ones(3, dtype=bool))
    assert d.message == "nothing to decide" and d.iterations == 0 and d.status == "optimal"


@pytest.mark.parametrize("topology", [False, True])
def test_a_reused_step_is_a_fresh_copy_at_the_new_time_without_a_solve(topology):
    """The memoised step comes back at the new sample time, with arrays of its own (editing
    one decision's arrays never changes another's), and spends no solve or Jacobian."""
    path = np.zeros((3, 3))
    path[0, 1] = path[1, 0] = path[1, 2] = path[2, 1] = 1.0
    ctrl = RecedingHorizonController(path, mu=MU, r=1.0, dt=DT, predictor="exact")
    x = np.array([1, 0, 0], dtype=bool)
    T = Topology.from_adjacency(path) if topology else None
    ctrl.decide(0.0, x, topology=T)
    d2 = ctrl.decide(1.0, x, topology=T)
    assert d2.iterations == 1 and d2.message == "converged"
    d3 = ctrl.decide(2.5, x, topology=T)
    assert d3.t == 2.5 and d2.t == 1.0
    assert isinstance(d3.solve_time, float) and d3.solve_time >= 0.0
    assert isinstance(d3.timings, dict) and not {"solve", "jacobian"} & set(d3.timings)
    for name in ("W", "omega", "q", "target"):
        a, b = getattr(d2, name), getattr(d3, name)
        np.testing.assert_array_equal(a, b)
        assert not np.shares_memory(a, b), name
    assert (d3.status, d3.iterations, d3.message, d3.slack) == (d2.status, d2.iterations, d2.message, d2.slack)
    # and it is a decision the independent checks accept (targets, budget, status)
    oracle.check_decision(d3, x, A=path, mu=MU, r=1.0, dt=DT, omega_min=0.0, predictor="exact",
                          kind="receiver", constraint="per-node", feas_tol=ctrl.feas_tol)


@pytest.mark.parametrize("bad", ["q", "J"])
def test_a_non_finite_q_or_jacobian_alone_makes_the_step_fall_back(monkeypatch, bad):
    ctrl = RecedingHorizonController(A5, mu=MU, r=R, dt=DT, predictor="exact")
    real = ctrl._fixed.predict

    def poisoned(*args, **kwargs):
        out = real(*args, **kwargs)
        if kwargs.get("jacobian", True) is False:
            return out
        q, J = out[0].copy(), out[1].copy()
        (q if bad == "q" else J)[-1] = np.nan
        return (q, J, *out[2:])

    monkeypatch.setattr(ctrl._fixed, "predict", poisoned)
    x = np.array([1, 1, 0, 0, 0], dtype=bool)
    d = ctrl.decide(0.0, x)
    assert d.status == "fallback" and d.message == "predictor returned non-finite values"
    np.testing.assert_allclose(d.omega, ctrl.budget.auxiliary(x))
    np.testing.assert_allclose(d.q, oracle.exact_q(d.W, x, DT), atol=1e-10)  # judged by the predictor itself


@pytest.mark.parametrize("max_iter", [1, 2])
@pytest.mark.parametrize("predictor", ["exact", "rmc"])
def test_scp_cut_short_by_max_iter_says_so_and_is_still_a_valid_decision(predictor, max_iter):
    ctrl = RecedingHorizonController(A5, mu=MU, r=R, dt=DT, predictor=predictor, max_iter=max_iter)
    x = np.array([1, 0, 0, 0, 0], dtype=bool)
    d = ctrl.decide(0.0, x)
    assert d.iterations == max_iter and d.message.startswith("max_iter reached")
    oracle.check_decision(d, x, A=A5, mu=MU, r=R, dt=DT, omega_min=0.0, predictor=predictor,
                          kind="receiver", constraint="per-node", feas_tol=ctrl.feas_tol)


def test_a_solver_failure_after_a_solve_stops_scp_at_its_last_iterate(monkeypatch):
    ctrl = RecedingHorizonController(A5, mu=MU, r=R, dt=DT, predictor="exact")
    real, calls = ctrl._fixed.solve_linearized, []

    def second_fails(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs) if len(calls) == 1 else (None, "injected")

    monkeypatch.setattr(ctrl._fixed, "solve_linearized", second_fails)
    x = np.array([1, 0, 0, 0, 0], dtype=bool)
    d = ctrl.decide(0.0, x)
    assert len(calls) >= 2 and d.status != "fallback" and d.message.startswith("stopped: injected")
    oracle.check_decision(d, x, A=A5, mu=MU, r=R, dt=DT, omega_min=0.0, predictor="exact",
                          kind="receiver", constraint="per-node", feas_tol=ctrl.feas_tol)


@pytest.mark.parametrize("updates", ["broyden", "exact"])
def test_broyden_updates_compute_the_jacobian_once_per_step(monkeypatch, updates):
    ctrl = RecedingHorizonController(A5, mu=MU, r=R, dt=DT, predictor="exact", jacobian_updates=updates)
    real, jac_calls = ctrl._fixed.predict, []

    def counted(*args, **kwargs):
        if kwargs.get("jacobian", True) is not False:
            jac_calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(ctrl._fixed, "predict", counted)
    d = ctrl.decide(0.0, np.array([1, 0, 0, 0, 0], dtype=bool))
    assert d.iterations >= 2
    if updates == "broyden":
        assert len(jac_calls) == 1
    else:
        assert len(jac_calls) >= 2  # recomputed after every accepted step


def _undirected(n, links):
    A = np.zeros((n, n))
    for i, j in links:
        A[i, j] = A[j, i] = 1.0
    return A


#: Steps on which SCP's second-order correction re-solves around the same centre (found by
#: search over small random graphs): a 4-node path from its end node, a 6-node graph with
#: nine links, a 5-node graph under the network constraint.
SOC_CASES = {
    "path4": (_undirected(4, [(0, 1), (1, 2), (2, 3)]), "per-node", 0.2),
    "six": (_undirected(6, [(0, 2), (0, 5), (1, 2), (1, 4), (1, 5), (2, 3), (2, 4), (3, 4), (3, 5)]),
            "per-node", 0.7),
    "network5": (_undirected(5, [(0, 1), (1, 2), (1, 4), (2, 3), (2, 4)]), "network", 0.7),
}


def _count_solves(monkeypatch, ctrl, fail_at=None):
    """Count the convex solves of ``ctrl``'s fixed program; make the ``fail_at``-th one fail."""
    real, calls = ctrl._fixed.solve_linearized, []

    def counted(*args, **kwargs):
        calls.append(1)
        if fail_at is not None and len(calls) == fail_at:
            return None, "injected"
        return real(*args, **kwargs)

    monkeypatch.setattr(ctrl._fixed, "solve_linearized", counted)
    return calls


@pytest.mark.parametrize("case", sorted(SOC_CASES))
@pytest.mark.parametrize("max_iter", [1, 2, 3, 4, 15])
def test_iterations_count_every_convex_solve_and_never_exceed_max_iter(monkeypatch, case, max_iter):
    """``Decision.iterations`` is the number of convex solves of the step (second-order
    corrections included) and ``max_iter`` caps it; the decision stays valid whatever the cap."""
    A, constraint, r = SOC_CASES[case]
    ctrl = RecedingHorizonController(A, mu=MU, r=r, dt=DT, predictor="exact", constraint=constraint,
                                     max_iter=max_iter)
    calls = _count_solves(monkeypatch, ctrl)
    x = np.eye(A.shape[0], dtype=bool)[0]
    d = ctrl.decide(0.0, x)
    assert d.iterations == len(calls) and 1 <= len(calls) <= max_iter
    if len(calls) < max_iter:
        assert not d.message.startswith("max_iter reached")
    if "meets the constraint" in d.message:
        assert d.status == "optimal"
    oracle.check_decision(d, x, A=A, mu=MU, r=r, dt=DT, omega_min=0.0, predictor="exact", kind="receiver",
                          constraint=constraint, feas_tol=ctrl.feas_tol)


@pytest.mark.parametrize("fail_at", range(2, 10))
def test_a_failed_solve_at_any_point_of_scp_still_gives_a_valid_decision(monkeypatch, fail_at):
    """The k-th convex solve fails (a trial step, or a second-order correction): ``decide``
    does not raise, keeps the rates of a solve that succeeded (no fallback) and counts the
    failed solve."""
    A, constraint, r = SOC_CASES["six"]
    ctrl = RecedingHorizonController(A, mu=MU, r=r, dt=DT, predictor="exact", constraint=constraint)
    calls = _count_solves(monkeypatch, ctrl, fail_at=fail_at)
    x = np.eye(A.shape[0], dtype=bool)[0]
    d = ctrl.decide(0.0, x)
    assert d.status != "fallback" and d.iterations == len(calls)
    oracle.check_decision(d, x, A=A, mu=MU, r=r, dt=DT, omega_min=0.0, predictor="exact", kind="receiver",
                          constraint=constraint, feas_tol=ctrl.feas_tol)


def _onehop_receiver_optimum(A, x, mu, r):
    """The per-node ``onehop`` step under the receiver budget, solved by hand.

    ``exp(-dt s_i) <= e^{-r dt}`` is ``s_i >= r`` for the informed in-rate ``s_i`` of an
    uninformed node, so rows decouple: each row spends ``mu`` at least cost ``sum W_ij^2``,
    which is the even split when it already gives ``s_i >= r``, and otherwise ``r`` spread
    evenly over the informed in-neighbours and ``mu - r`` over the others (requires ``mu >= r``).
    """
    n = A.shape[0]
    W = np.zeros((n, n))
    for i in range(n):
        nbrs = np.flatnonzero(A[i])
        if nbrs.size == 0:
            continue
        W[i, nbrs] = mu / nbrs.size
        inf = nbrs[x[nbrs]]
        if x[i] or inf.size == 0 or mu * inf.size / nbrs.size >= r:
            continue
        W[i, inf] = r / inf.size
        rest = nbrs[~x[nbrs]]
        W[i, rest] = (mu - r) / rest.size
    return W


@pytest.mark.parametrize("informed", [(0,), (0, 1), (0, 3)])
@pytest.mark.parametrize("r", [0.3, 1.5])
def test_onehop_per_node_step_is_the_hand_solved_optimum(informed, r):
    x = np.zeros(5, dtype=bool)
    x[list(informed)] = True
    ctrl = RecedingHorizonController(A5, mu=MU, r=r, dt=DT, predictor="onehop")
    d = ctrl.decide(0.0, x)
    W = _onehop_receiver_optimum(A5, x, MU, r)
    np.testing.assert_allclose(d.W, W, atol=1e-5)  # the interior-point solver's accuracy
    assert d.cost == pytest.approx(float((W ** 2).sum()), rel=1e-5)
    oracle.check_decision(d, x, A=A5, mu=MU, r=r, dt=DT, omega_min=0.0, predictor="onehop", kind="receiver",
                          constraint="per-node", feas_tol=ctrl.feas_tol)
    # nodes with an informed in-neighbour meet their target; the others cannot (q = 1)
    reach = ~x & (A5[:, x].sum(axis=1) > 0)
    assert d.iterations == 1 and isinstance(d.message, str) and d.message  # convex: one solve
    assert d.status == ("optimal" if reach.sum() == (~x).sum() else "relaxed")
    assert {"solve"} <= set(d.timings) <= {"predict", "jacobian", "solve", "compile"}


@pytest.mark.parametrize(("informed", "r"), [((0,), 0.4), ((0, 2), 0.8)])
def test_onehop_network_step_is_the_optimum_of_the_convex_problem(informed, r):
    """``sum_i exp(-dt s_i) <= (n - S) e^{-r dt}`` with receiver rows ``sum_j W_ij = mu``: a
    convex problem, written out here link by link and solved by cvxpy (both cases are
    feasible, and the constraint binds)."""
    x = np.zeros(5, dtype=bool)
    x[list(informed)] = True
    rows, cols = np.nonzero(A5)
    w = cp.Variable(rows.size, nonneg=True)
    informed_in = [cp.sum(w[np.flatnonzero((rows == i) & x[cols])]) for i in range(5)]
    b = oracle.targets(x, r, DT, "network")[0]
    cons = [cp.sum(w[np.flatnonzero(rows == i)]) == MU for i in range(5)]
    cons.append(sum(cp.exp(-DT * informed_in[i]) for i in np.flatnonzero(~x)) <= b)
    ref = cp.Problem(cp.Minimize(cp.sum_squares(w)), cons)
    ref.solve(solver="CLARABEL")
    assert ref.status == cp.OPTIMAL
    ctrl = RecedingHorizonController(A5, mu=MU, r=r, dt=DT, predictor="onehop", constraint="network")
    d = ctrl.decide(0.0, x)
    assert d.status == "optimal"
    assert d.cost == pytest.approx(ref.value, rel=1e-5)
    np.testing.assert_allclose(d.W[rows, cols], w.value, atol=1e-4)
    oracle.check_decision(d, x, A=A5, mu=MU, r=r, dt=DT, omega_min=0.0, predictor="onehop", kind="receiver",
                          constraint="network", feas_tol=ctrl.feas_tol)
    # the constraint binds: the even split alone would not meet it
    q_even = oracle.onehop_q(ctrl.budget.to_matrix(ctrl.budget.even_split()), x, DT)
    assert q_even.sum() > b + 1e-3


def test_onehop_solver_failure_falls_back_and_says_why(monkeypatch):
    ctrl = RecedingHorizonController(A5, mu=MU, r=R, dt=DT, predictor="onehop")

    def broken(*args, **kwargs):
        raise cp.SolverError("injected")

    monkeypatch.setattr(ctrl._fixed.problem, "solve", broken)
    x = np.array([1, 0, 0, 0, 0], dtype=bool)
    d = ctrl.decide(0.0, x)
    assert d.status == "fallback" and isinstance(d.message, str) and "injected" in d.message
    np.testing.assert_allclose(d.omega, ctrl.budget.auxiliary(x))
    oracle.check_decision(d, x, A=A5, mu=MU, r=R, dt=DT, omega_min=0.0, predictor="onehop", kind="receiver",
                          constraint="per-node", feas_tol=ctrl.feas_tol)


@pytest.mark.parametrize(("case", "r", "newly", "max_iter"), [
    ("A5", 0.22, 1, 1), ("six", 0.7, 5, 1), ("six", 0.8, 1, 2), ("six", 0.8, 3, 3), ("six", 0.8, 3, 15)])
def test_a_step_from_a_feasible_warm_start_stays_feasible_and_no_dearer(case, r, newly, max_iter):
    """The warm start is the previous step's rates; when they already meet the new step's
    constraint, the step is ``optimal`` and costs no more than them, however soon SCP is cut."""
    A, constraint = (A5 if case == "A5" else SOC_CASES[case][0]), "per-node"
    n = A.shape[0]
    ctrl = RecedingHorizonController(A, mu=MU, r=r, dt=DT, predictor="exact", constraint=constraint,
                                     max_iter=max_iter)
    x1 = np.eye(n, dtype=bool)[0]
    d1 = ctrl.decide(0.0, x1)
    x2 = x1.copy()
    x2[newly] = True
    b2 = oracle.targets(x2, r, DT, constraint)
    assert oracle.violation(oracle.exact_q(d1.W, x2, DT), b2, constraint) <= ctrl.feas_tol  # the premise
    d2 = ctrl.decide(1.0, x2)
    assert d2.status == "optimal"
    assert d2.cost <= float(d1.omega @ d1.omega) + 1e-12
    oracle.check_decision(d2, x2, A=A, mu=MU, r=r, dt=DT, omega_min=0.0, predictor="exact", kind="receiver",
                          constraint=constraint, feas_tol=ctrl.feas_tol)


@pytest.mark.parametrize("predictor", ["exact", "rmc"])
def test_a_recompile_for_a_new_link_keeps_the_warm_start(predictor):
    """A candidate link outside the superset costs a recompile, not a different decision: the
    next step is taken from the previous rates exactly as by a controller whose superset held
    the link from the start (the same edge list, no recompile). Starting that step from the
    even split instead ends at other rates (by ~0.03 here)."""
    path = np.zeros((5, 5))
    for k in range(4):
        path[k, k + 1] = path[k + 1, k] = 1.0
    grown = path.copy()
    grown[0, 3] = grown[3, 0] = 1.0
    kwargs = dict(mu=MU, r=0.5, dt=DT, predictor=predictor)
    T_path = _topology(5, [(0, 1), (1, 2), (2, 3), (3, 4)], 1.5)
    T_grow = _topology(5, [(0, 1), (1, 2), (2, 3), (3, 4), (0, 3)], 1.5)
    x1, x2 = np.array([1, 0, 0, 0, 0], dtype=bool), np.array([1, 1, 0, 0, 0], dtype=bool)
    recompiled = RecedingHorizonController(path, **kwargs)
    ready = RecedingHorizonController(path, superset=grown, **kwargs)
    for ctrl in (recompiled, ready):
        ctrl.decide(0.0, x1, topology=T_path)
    small = len(recompiled.superset_edges)
    a, b = recompiled.decide(1.0, x2, topology=T_grow), ready.decide(1.0, x2, topology=T_grow)
    assert len(recompiled.superset_edges) > small  # it did grow
    np.testing.assert_array_equal(a.edges, b.edges)
    np.testing.assert_allclose(a.W, b.W, atol=1e-9)
    assert (a.status, a.iterations) == (b.status, b.iterations)
    oracle.check_decision(a, x2, A=grown, mu=MU, r=0.5, dt=DT, omega_min=0.0, predictor=predictor,
                          kind="receiver", constraint="per-node", feas_tol=recompiled.feas_tol,
                          caps=np.where(grown > 0, 1.5, 0.0))


@pytest.mark.parametrize("case", sorted(SOC_CASES))
def test_a_non_finite_q_at_a_trial_point_does_not_end_scp(monkeypatch, case):
    """The predictor fails (NaN) at the first trial point only: SCP retries with a smaller step
    and still reaches an ``optimal`` step (each case is feasible, its even split is not)."""
    A, constraint, r = SOC_CASES[case]
    ctrl = RecedingHorizonController(A, mu=MU, r=r, dt=DT, predictor="exact", constraint=constraint)
    real, trials = ctrl._fixed.predict, []

    def first_trial_fails(*args, **kwargs):
        out = real(*args, **kwargs)
        if kwargs.get("jacobian", True) is False:
            trials.append(1)
            if len(trials) == 1:
                return (np.full_like(out[0], np.nan), *out[1:])
        return out

    monkeypatch.setattr(ctrl._fixed, "predict", first_trial_fails)
    x = np.eye(A.shape[0], dtype=bool)[0]
    d = ctrl.decide(0.0, x)
    assert len(trials) >= 2 and d.status == "optimal"
    oracle.check_decision(d, x, A=A, mu=MU, r=r, dt=DT, omega_min=0.0, predictor="exact", kind="receiver",
                          constraint=constraint, feas_tol=ctrl.feas_tol)


@pytest.mark.parametrize(("kwargs", "match"), [
    (dict(r=0.0), r"r must be a finite number > 0; got 0"),
    (dict(dt=-1.0), r"dt must be a finite number > 0; got -1"),
    (dict(slack_weight=0.0), r"slack_weight must be a finite number > 0; got 0"),
    (dict(max_iter=0), r"max_iter must be an integer >= 1; got 0"),
    (dict(max_iter=2.0), r"max_iter must be an integer >= 1; got 2\.0"),
    (dict(jacobian_hops=0), r"jacobian_hops must be None \(dense\), 'auto' or an integer >= 1; got 0"),
    (dict(jacobian_hops="dense"), r"jacobian_hops must be .*; got 'dense'"),
    (dict(jacobian_updates="newton"), r"jacobian_updates must be one of broyden, exact; got 'newton'"),
    (dict(predictor="mean"), r"predictor must be one of exact, rmc, onehop; got 'mean'"),
    (dict(constraint="sum"), r"constraint must be one of per-node, network; got 'sum'"),
    (dict(superset=np.ones((4, 4))), r"superset must be 5 x 5 like adjacency; got shape \(4, 4\)"),
])
def test_bad_controller_settings_name_the_setting_and_the_value(kwargs, match):
    base = dict(mu=MU, r=R, dt=DT)
    with pytest.raises(ConfigError, match=match):
        RecedingHorizonController(A5, **{**base, **kwargs})


def test_the_exact_predictor_accepts_n_up_to_its_limit_and_the_settings_are_kept():
    from rhcast.comms.exact import EXACT_MAX_UNINFORMED

    n = EXACT_MAX_UNINFORMED + 1
    ring = np.roll(np.eye(n), 1, axis=1) + np.roll(np.eye(n), -1, axis=1)
    RecedingHorizonController(ring, mu=MU, r=R, dt=DT, predictor="exact")  # 2^(n-1) states: allowed
    big = np.roll(np.eye(n + 1), 1, axis=1) + np.roll(np.eye(n + 1), -1, axis=1)
    with pytest.raises(ConfigError, match=rf"predictor 'exact' needs n <= {n} .*got n = {n + 1}.*'rmc'"):
        RecedingHorizonController(big, mu=MU, r=R, dt=DT, predictor="exact")
    ctrl = RecedingHorizonController(A5, mu=[1.0, 2.0, 3.0, 2.0, 1.0], r=R, dt=DT, max_iter=np.int64(3),
                                     jacobian_hops=np.int64(2), omega_min=0.1, tol=1e-6, rel_stop=1e-2,
                                     feas_tol=1e-6)
    assert (ctrl.r, ctrl.dt, ctrl.max_iter, ctrl.omega_min) == (R, DT, 3, 0.1)
    assert (ctrl.tol, ctrl.rel_stop, ctrl.feas_tol) == (1e-6, 1e-2, 1e-6)
    assert ctrl.trust_radius == 0.5 * 3.0  # half the largest budget by default
    assert RecedingHorizonController(A5, mu=MU, r=R, dt=DT, trust_radius=0.3).trust_radius == 0.3
    # the fixed graph's edges: every link of the adjacency, both directions, rate j -> i
    want = {(i, j) for i, j in zip(*np.nonzero(A5))}
    assert {tuple(e) for e in ctrl.edges.tolist()} == want and len(ctrl.edges) == len(want)


#: The stopping reasons docs/controller.md lists for an SCP step (section 5).
STOPS = ("converged", "converged (relative decrease)", "max_iter reached", "trust region collapsed")


@pytest.mark.parametrize("updates", ["broyden", "exact"])
@pytest.mark.parametrize("case", sorted(SOC_CASES))
@pytest.mark.parametrize("max_iter", [2, 15])
def test_scp_says_why_it_stopped_and_reaches_an_optimal_step_when_one_exists(case, updates, max_iter):
    """The message is one of the documented stopping reasons (with the note that the cheapest
    feasible iterate was returned); given enough solves, each case (feasible) ends ``optimal``
    whichever Jacobian updates are used."""
    A, constraint, r = SOC_CASES[case]
    ctrl = RecedingHorizonController(A, mu=MU, r=r, dt=DT, predictor="exact", constraint=constraint,
                                     max_iter=max_iter, jacobian_updates=updates)
    x = np.eye(A.shape[0], dtype=bool)[0]
    d = ctrl.decide(0.0, x)
    reason, _, note = d.message.partition("; ")
    assert reason in STOPS and note in ("", "returned the cheapest iterate that meets the constraint")
    if max_iter == 15:
        assert d.status == "optimal"
    oracle.check_decision(d, x, A=A, mu=MU, r=r, dt=DT, omega_min=0.0, predictor="exact", kind="receiver",
                          constraint=constraint, feas_tol=ctrl.feas_tol)



@pytest.mark.parametrize("predictor", ["exact", "onehop"])
def test_timings_add_up_the_time_spent_in_each_phase(monkeypatch, predictor):
    """A fake clock that advances only inside the predictor and the solver: each phase of
    ``Decision.timings`` is then exactly the (fake) time spent in it, summed over its calls,
    and ``solve_time`` is their total (nothing else takes time)."""
    import rhcast.control.receding_horizon as rh

    clock = [100.0]
    monkeypatch.setattr(rh.time, "perf_counter", lambda: clock[0])
    A, constraint, r = SOC_CASES["six"]
    ctrl = RecedingHorizonController(A, mu=MU, r=r, dt=DT, predictor=predictor, constraint=constraint)
    prog, spent = ctrl._fixed, {"predict": 0.0, "jacobian": 0.0, "solve": 0.0}
    real_predict = prog.predict
    solver_name = "solve" if predictor == "onehop" else "solve_linearized"
    real_solve = getattr(prog, solver_name)

    def predict(*args, **kwargs):
        phase = "predict" if kwargs.get("jacobian", True) is False or predictor == "onehop" else "jacobian"
        cost = 1.0 if phase == "predict" else 10.0
        clock[0] += cost
        spent[phase] += cost
        return real_predict(*args, **kwargs)

    def solve(*args, **kwargs):
        clock[0] += 100.0
        spent["solve"] += 100.0
        return real_solve(*args, **kwargs)

    monkeypatch.setattr(prog, "predict", predict)
    monkeypatch.setattr(prog, solver_name, solve)
    d = ctrl.decide(0.0, np.eye(A.shape[0], dtype=bool)[0])
    assert spent["solve"] > 0 and spent["predict"] > 0
    assert d.timings == {k: v for k, v in spent.items() if v > 0}
    assert d.solve_time == pytest.approx(sum(spent.values()), abs=1e-9)


def test_the_defaults_are_the_documented_ones():
    """docs/controller.md, section 9."""
    ctrl = RecedingHorizonController(A5, mu=[1.0, 2.0, 3.0, 2.0, 1.0], r=R, dt=DT)
    assert (ctrl.budget.kind, ctrl.predictor, ctrl.constraint, ctrl.omega_min) == ("receiver", "exact", "per-node", 0.0)
    assert (ctrl.slack_weight, ctrl.max_iter, ctrl.tol, ctrl.rel_stop, ctrl.feas_tol) == (1e3, 15, 1e-7, 1e-3, 1e-7)
    assert (ctrl.solver, ctrl.jacobian_hops, ctrl.jacobian_updates) == ("CLARABEL", "auto", "broyden")
    assert ctrl.trust_radius == 1.5 and ctrl.compiles == 0  # mu_max / 2; the default cost compiles nothing


def test_a_recompile_inside_a_step_is_timed_as_its_compile_phase():
    """With a cost callable the first topology step compiles the superset program: that step's
    timings have a ``compile`` phase, the next step (no recompile) none."""
    ctrl = RecedingHorizonController(A5, mu=MU, r=R, dt=DT, predictor="exact", cost=cp.sum_squares)
    assert ctrl.compiles == 1  # the fixed graph's, at construction
    T = Topology.from_adjacency(A5)
    x = np.array([1, 0, 0, 0, 0], dtype=bool)
    first = ctrl.decide(0.0, x, topology=T)
    assert ctrl.compiles == 2 and "compile" in first.timings and first.timings["compile"] >= 0.0
    second = ctrl.decide(1.0, np.array([1, 1, 0, 0, 0], dtype=bool), topology=T)
    assert ctrl.compiles == 2 and "compile" not in second.timings
    assert set(first.timings) <= {"predict", "jacobian", "solve", "compile"}


def test_scp_whose_every_trial_point_is_worse_stops_when_the_trust_region_collapses(monkeypatch):
    """A predictor that is worse at every trial point than its linearisation says: every step
    is rejected, the radius shrinks below ``1e-9 mu_max`` and SCP says so, returning the warm
    start (the even split), judged by the predictor there."""
    A, constraint, r = SOC_CASES["path4"]
    ctrl = RecedingHorizonController(A, mu=MU, r=r, dt=DT, predictor="exact", constraint=constraint, tol=0.0,
                                     max_iter=40)
    real = ctrl._fixed.predict

    def worse_off_centre(*args, **kwargs):
        out = real(*args, **kwargs)
        if kwargs.get("jacobian", True) is False:
            return (np.minimum(out[0] + 0.5 * (out[0] > 0), 1.0), *out[1:])
        return out

    monkeypatch.setattr(ctrl._fixed, "predict", worse_off_centre)
    x = np.eye(A.shape[0], dtype=bool)[0]
    d = ctrl.decide(0.0, x)
    assert d.message == "trust region collapsed" and d.iterations < 40
    np.testing.assert_allclose(d.omega, ctrl.budget.even_split(), atol=1e-15)
    np.testing.assert_allclose(d.q, oracle.exact_q(d.W, x, DT), atol=oracle.Q_TOL)
    assert d.status == "relaxed"


@pytest.mark.parametrize("bad", ["q", "J"])
def test_a_non_finite_exact_update_stops_scp_at_the_accepted_iterate(monkeypatch, bad):
    """With ``jacobian_updates='exact'`` the Jacobian is recomputed at every accepted iterate;
    if that fails (a non-finite ``q`` or ``J``) SCP stops there and says so, with the accepted
    rates (not a fallback) judged by the predictor."""
    A, constraint, r = SOC_CASES["six"]
    ctrl = RecedingHorizonController(A, mu=MU, r=r, dt=DT, predictor="exact", constraint=constraint,
                                     jacobian_updates="exact")
    real, jac_calls = ctrl._fixed.predict, []

    def second_jacobian_fails(*args, **kwargs):
        out = real(*args, **kwargs)
        if kwargs.get("jacobian", True) is False:
            return out
        jac_calls.append(1)
        if len(jac_calls) < 2:
            return out
        q, J = out[0].copy(), out[1].copy()
        (q if bad == "q" else J)[-1] = np.nan
        return (q, J, *out[2:])

    monkeypatch.setattr(ctrl._fixed, "predict", second_jacobian_fails)
    x = np.eye(A.shape[0], dtype=bool)[0]
    d = ctrl.decide(0.0, x)
    assert len(jac_calls) == 2
    assert d.status != "fallback" and d.message.startswith("stopped: predictor returned non-finite values")
    assert d.iterations >= 1
    oracle.check_decision(d, x, A=A, mu=MU, r=r, dt=DT, omega_min=0.0, predictor="exact", kind="receiver",
                          constraint=constraint, feas_tol=ctrl.feas_tol)


def test_the_superset_holds_the_adjacency_and_the_given_links_in_both_directions():
    """docs/controller.md, section 10: the initial superset is ``adjacency`` plus ``superset``,
    made symmetric (links come in pairs), even for a one-way adjacency."""
    one_way = np.zeros((4, 4))
    one_way[1, 0] = one_way[2, 1] = 1.0  # 0 -> 1 -> 2 only
    extra = np.zeros((4, 4))
    extra[3, 2] = 1.0
    ctrl = RecedingHorizonController(one_way, mu=MU, r=R, dt=DT, superset=extra)
    want = {(1, 0), (0, 1), (2, 1), (1, 2), (3, 2), (2, 3)}
    got = {tuple(e) for e in ctrl.superset_edges.tolist()}
    assert got == want and len(ctrl.superset_edges) == len(want)
    assert {tuple(e) for e in ctrl.edges.tolist()} == {(1, 0), (2, 1)}  # the fixed graph stays one-way
    bad = extra.copy()
    bad[0, 3] = -1.0
    with pytest.raises(ConfigError, match=r"^superset must hold finite, non-negative entries .*superset\[0, 3\] = -1"):
        RecedingHorizonController(one_way, mu=MU, r=R, dt=DT, superset=bad)


def test_a_network_too_large_for_the_exact_chain_is_pointed_to_the_moment_closure():
    from rhcast.comms.exact import EXACT_MAX_UNINFORMED

    n = EXACT_MAX_UNINFORMED + 2
    ring = np.roll(np.eye(n), 1, axis=1) + np.roll(np.eye(n), -1, axis=1)
    with pytest.raises(ConfigError, match=r"Use predictor='rmc' \(moment closure\) for larger networks\.$"):
        RecedingHorizonController(ring, mu=MU, r=R, dt=DT, predictor="exact")
