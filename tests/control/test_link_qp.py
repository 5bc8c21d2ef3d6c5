"""The interior-point solver of the default-cost subproblem with ``link`` budgets.

The reference is independent of the solver's reformulations: cvxpy with Clarabel at tight
tolerances on the subproblem as the controller poses it (one variable per directed edge,
``omega_ij = omega_ji``, the budget rows ``sum_j omega_ij <= mu_i``, the box of the bounds and
the trust region).
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from rhcast.control import _link_qp, _qp
from rhcast.control.budget import Budget


def _box(bud, center, radius):
    E = bud.n_edges
    lb = np.full(E, bud.omega_min) if bud.lower is None else bud.lower
    ub = np.full(E, bud.omega_max) if bud.upper is None else bud.upper
    return lb, ub, np.maximum(lb, center - radius), np.minimum(ub, center + radius)


def _objective(w, jac, off, rho) -> float:
    return float(w @ w + rho * np.maximum(jac @ w + off, 0.0).sum())


def _reference(bud, center, radius, jac, off, rho):
    """``(w, value)`` by a tight conic solve of the subproblem on the directed edges."""
    _, _, lo, hi = _box(bud, center, radius)
    E = bud.n_edges
    w = cp.Variable(E)
    B = np.zeros((bud.n, E))
    B[bud.rows, np.arange(E)] = 1.0
    fwd = np.flatnonzero(np.arange(E) < bud.pair)
    cons = [w >= lo, w <= hi, B @ w <= bud.mu, w[fwd] == w[bud.pair[fwd]]]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(w) + rho * cp.sum(cp.pos(jac @ w + off))), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    if prob.status != "optimal":  # Clarabel stalled short of 1e-12 (large slack costs): as tight as it gets
        prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-11, tol_feas=1e-11)
    assert prob.status == "optimal"
    return np.asarray(w.value), float(prob.value)


def _instance(rng, trial: int):
    """A random link subproblem: a graph, a (capped) budget, a centre in U, rows of every kind."""
    n = int(rng.integers(3, 13))
    A = rng.random((n, n)) < rng.uniform(0.25, 0.8)
    A = np.triu(A, 1)
    A = A | A.T
    A[0, 1] = A[1, 0] = True
    bud = Budget.build(A.astype(float), mu=rng.uniform(0.5, 3.0, n), kind="link")
    if trial % 2:
        caps = np.where(rng.random(bud.n_edges) < 0.25, 0.0, rng.uniform(0.05, 2.0, bud.n_edges))
        bud = bud.capped(caps, omega_min=float(rng.choice([0.0, 0.05])))
    E = bud.n_edges
    # a centre in U: the even split, or a random point of U (repaired)
    center = bud.even_split() if trial % 3 == 0 else bud.repair(rng.uniform(0.0, 2.0, E))
    radius = float(rng.choice([1e-5, 0.05, 0.5, 2.0]))
    k = int(rng.integers(0, 9))
    jac = np.where(rng.random((k, E)) < 0.6, -rng.uniform(0.0, 1.0, (k, E)), 0.0)
    if trial % 4 == 1:  # rows of both signs
        jac = jac * rng.choice([-1.0, 1.0], (k, E))
    # offsets: rows near their kink at the centre, and rows positive or negative throughout
    off = rng.uniform(-0.3, 0.3, k) - jac @ center + rng.choice([0.0, 0.0, 5.0, -5.0], k)
    rho = float(rng.choice([1.0, 100.0, 1e3, 1e4]))
    return bud, center, radius, jac, off, rho


def _solve(bud, center, radius, jac, off, rho, **kw):
    lb, ub, _, _ = _box(bud, center, radius)
    return _link_qp.solve_link(np.flatnonzero(bud.active), lb, ub, center, radius, bud.pair, bud.rows, bud.cols,
                               jac, off, rho, bud.mu, **kw)


def _check_against_reference(bud, center, radius, jac, off, rho, w):
    _, _, lo, hi = _box(bud, center, radius)
    act = bud.active
    # a point of the subproblem's feasible set: box, symmetric pairs, budget rows
    assert np.all(w[act] >= lo[act]) and np.all(w[act] <= hi[act])
    assert np.all(w[~act] == 0.0)
    assert np.array_equal(w, w[bud.pair])
    assert np.all(np.bincount(bud.rows, weights=w, minlength=bud.n) <= bud.mu * (1 + 1e-12))
    w_ref, val = _reference(bud, center, radius, jac, off, rho)
    F = _objective(w, jac, off, rho)
    # certified to a relative gap of 1e-10; the reference is itself optimal to ~1e-12
    assert abs(F - val) <= 2e-10 * (1.0 + abs(val)) + 1e-9, (F, val)
    # the cost is strongly convex (2 |y|^2 per pair): the gap bounds the distance to the optimum
    assert np.max(np.abs(w - w_ref)) <= np.sqrt(2e-10 * (1.0 + abs(val)) + 1e-9) + 1e-6


def test_solutions_are_optimal_against_a_tight_conic_solve():
    rng = np.random.default_rng(11)
    its = []
    for trial in range(60):
        bud, center, radius, jac, off, rho = _instance(rng, trial)
        w, it = _solve(bud, center, radius, jac, off, rho)
        assert w is not None, trial
        its.append(it)
        _check_against_reference(bud, center, radius, jac, off, rho, w)
    assert np.median(its) <= 15


def test_subproblems_of_a_closed_loop_are_optimal_and_its_decisions_match_clarabel(monkeypatch):
    # two controllers in lockstep on one trajectory with link budgets, both reset before
    # every decision (the same warm start: SCP on these cells is sensitive to its start, so
    # the decisions are compared step by step): one solves its QPs with the interior-point
    # method, the other with Clarabel at tight tolerances. Every subproblem the first one
    # meets is checked against the tight reference; both take the same statuses, with merits
    # within a few times SCP's rel_stop (1e-3). (Clarabel at its default tolerances, the
    # path before this solver, is itself up to ~1.5e-2 off the tight path on these steps.)
    import networkx as nx

    import rhcast.control._program as program
    from rhcast.comms.stochastic import broadcast_times
    from rhcast.control import RecedingHorizonController
    from rhcast.tools.graphs import connected_gnp

    real_link, real_qp, real_settings = _qp.solve_link, _qp.solve_qp, _qp._settings

    def tight():
        st = real_settings()
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-12
        st.iterative_refinement_enable = True
        return st

    seen = []

    def spy(bud, center, radius, jac, offset, slack_weight):
        seen.append((bud, np.array(center), radius, np.array(jac), np.array(offset, dtype=float), slack_weight))
        return real_qp(bud, center, radius, jac, offset, slack_weight)

    steps = 0
    for k in range(3):
        A = nx.to_numpy_array(connected_gnp(12, 0.35, 200 + k)[0])
        ipm, clar = (RecedingHorizonController(A, mu=2.0, r=0.3, dt=1.0, predictor="rmc", budget="link")
                     for _ in range(2))
        rng = np.random.default_rng(k)
        x = np.eye(12, dtype=bool)[0]
        t = 0.0
        while not x.all() and steps < 60:
            ipm.reset()
            clar.reset()
            monkeypatch.setattr(_qp, "solve_link", real_link)
            monkeypatch.setattr(_qp, "_settings", real_settings)
            monkeypatch.setattr(program, "solve_qp", spy)
            d1 = ipm.decide(t, x)
            monkeypatch.setattr(program, "solve_qp", real_qp)
            monkeypatch.setattr(_qp, "solve_link", lambda *a, **kw: (None, 0))
            monkeypatch.setattr(_qp, "_settings", tight)
            d2 = clar.decide(t, x)
            assert d1.status == d2.status, (k, t)
            m1, m2 = d1.cost + ipm.slack_weight * d1.slack, d2.cost + clar.slack_weight * d2.slack
            assert abs(m1 - m2) <= 5e-3 * (1 + m2), (k, t, m1, m2)
            x = x | (broadcast_times(d2.W, x, rng=rng) <= 1.0)
            t += 1.0
            steps += 1
    assert steps >= 8 and len(seen) >= 20
    monkeypatch.setattr(_qp, "solve_link", real_link)
    monkeypatch.setattr(_qp, "_settings", real_settings)
    for bud, center, radius, jac, off, rho in seen[::3]:
        w, _ = _solve(bud, center, radius, jac, off, rho)
        assert w is not None
        _check_against_reference(bud, center, radius, jac, off, rho, w)


def test_an_uncertified_solve_is_none_and_solve_qp_falls_back_to_clarabel(monkeypatch):
    rng = np.random.default_rng(3)
    bud, center, radius, jac, off, rho = _instance(rng, 1)
    while jac.shape[0] == 0:
        bud, center, radius, jac, off, rho = _instance(rng, 1)
    # a problem whose start point does not certify at once: no steps, no answer
    w0, it0 = _solve(bud, center, radius, jac, off, rho, max_iter=0)
    assert it0 == 0
    if w0 is not None:  # pragma: no cover - the seed is chosen so that it does not
        pytest.skip("start point certified")
    assert _solve(bud, center, radius, jac, off, rho)[0] is not None
    w_ipm, s_ipm = _qp.solve_qp(bud, center, radius, jac, off, rho)
    calls = []
    monkeypatch.setattr(_qp, "solve_link", lambda *a, **kw: (calls.append(1), (None, 0))[1])
    w_clar, s_clar = _qp.solve_qp(bud, center, radius, jac, off, rho)
    assert calls and s_ipm == s_clar == "optimal"
    # Clarabel's default tolerances are looser than the certificate
    F_ipm, F_clar = _objective(w_ipm, jac, off, rho), _objective(w_clar, jac, off, rho)
    assert F_ipm <= F_clar + 1e-6 * (1 + F_clar)
    np.testing.assert_allclose(w_ipm, w_clar, rtol=0, atol=1e-3)


def test_a_box_that_is_a_point_goes_to_clarabel():
    # a pair whose bounds coincide (cap below omega_min) has no interior: no interior-point solve
    A = np.ones((4, 4)) - np.eye(4)
    bud = Budget.build(A, mu=1.0, kind="link")
    caps = np.full(bud.n_edges, 1.0)
    bud = bud.capped(caps, omega_min=0.1)
    lb = bud.lower.copy()
    ub = bud.upper.copy()
    ub[0] = ub[bud.pair[0]] = lb[0]
    bud2 = Budget(**{**bud.__dict__, "upper": ub})
    center = bud2.repair(bud2.even_split())
    jac = -np.ones((1, bud.n_edges))
    assert _solve(bud2, center, 0.5, jac, np.array([0.3]), 1e3) == (None, 0)
    w, status = _qp.solve_qp(bud2, center, 0.5, jac, np.array([0.3]), 1e3)
    assert status == "optimal" and bud2.violation(w) <= 1e-9


@pytest.mark.parametrize("n", [2, 5])
def test_solve_qp_returns_points_of_u(n):
    rng = np.random.default_rng(n)
    A = np.ones((n, n)) - np.eye(n)
    bud = Budget.build(A, mu=1.5, kind="link")
    for trial in range(10):
        jac = np.where(rng.random((2, bud.n_edges)) < 0.7, -rng.uniform(0, 1, (2, bud.n_edges)), 0.0)
        off = rng.uniform(-0.5, 1.5, 2)
        w, status = _qp.solve_qp(bud, bud.even_split(), float(rng.uniform(0.05, 2.0)), jac, off, 1e3)
        assert status == "optimal" and bud.violation(w) <= 1e-9
