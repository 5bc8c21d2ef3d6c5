"""The dual solver of the default-cost subproblem (``receiver`` / ``sender`` budgets).

References are independent (``tests/control/dual_reference.py``): cvxpy with Clarabel at
tight tolerances for the QP, bisection for the projection onto the budget rows.
"""

from __future__ import annotations

import numpy as np
import pytest

from rhcast.control import _qp
from rhcast.control._dual_qp import TOL, levels, solve_groups
from rhcast.control.budget import Budget
from tests.control.dual_reference import objective as _objective
from tests.control.dual_reference import projection
from tests.control.dual_reference import reference as _reference


def _instance(rng, trial: int):
    """A random subproblem: groups, a box with some fixed variables, rows of every kind."""
    ng = int(rng.integers(1, 7))
    V = int(rng.integers(ng, 28))
    k = int(rng.integers(0, 9))
    grp = np.concatenate([np.arange(ng), rng.integers(0, ng, V - ng)])
    lo = np.where(rng.random(V) < 0.3, 0.0, rng.uniform(0.0, 0.5, V))
    hi = lo + np.where(rng.random(V) < 0.15, 0.0, rng.uniform(0.0, 1.5, V))
    s_lo = np.bincount(grp, weights=lo, minlength=ng)
    s_hi = np.bincount(grp, weights=hi, minlength=ng)
    # totals anywhere in the range, and at its ends (every variable at lo, or at hi)
    frac = rng.choice([0.0, 1.0, 0.5], ng) if trial % 3 == 0 else rng.random(ng)
    T = s_lo + frac * (s_hi - s_lo)
    J = np.where(rng.random((k, V)) < 0.4, rng.normal(0.0, 1.0, (k, V)) * rng.choice([0.1, 1.0, 10.0]), 0.0)
    off = rng.normal(0.0, 1.0, k)
    rho = float(rng.choice([1.0, 100.0, 1e4]))
    return J, off, rho, lo, hi, grp, T


def test_solutions_are_optimal_against_a_tight_conic_solve():
    rng = np.random.default_rng(7)
    solved = 0
    for trial in range(120):
        J, off, rho, lo, hi, grp, T = _instance(rng, trial)
        y, it = solve_groups(J, off, rho, lo, hi, grp, T)
        x, best = _reference(J, off, rho, lo, hi, grp, T)
        if y is None:  # allowed (the caller falls back to Clarabel), but must stay rare
            continue
        solved += 1
        assert np.all(y >= lo) and np.all(y <= hi)
        np.testing.assert_allclose(np.bincount(grp, weights=y, minlength=T.size), T, rtol=0, atol=1e-9)
        F = _objective(y, J, off, rho)
        # certified to TOL; the reference itself is accurate to ~1e-12 relative
        assert F <= best + 10 * TOL * (1 + abs(best)) + 1e-9, (trial, F, best)
        # the optimum is unique (strictly convex in y): the points agree
        np.testing.assert_allclose(y, x, rtol=0, atol=1e-3 * (1 + np.abs(x).max()))
    assert solved >= 115


def test_levels_meet_every_budget_row_and_match_a_bisection():
    rng = np.random.default_rng(3)
    for trial in range(200):
        ng = int(rng.integers(1, 6))
        V = int(rng.integers(ng, 20))
        grp = np.concatenate([np.arange(ng), rng.integers(0, ng, V - ng)])
        lo = rng.uniform(0.0, 1.0, V)
        hi = lo + np.where(rng.random(V) < 0.2, 0.0, rng.uniform(0.0, 2.0, V))
        # repeated breakpoints (ties) in a third of the trials
        u = rng.normal(0.0, 2.0, V) if trial % 3 else lo + rng.choice([0.0, 0.5, 1.0], V)
        frac = rng.random(ng) if trial % 4 else rng.choice([0.0, 1.0], ng)
        T = np.bincount(grp, weights=lo, minlength=ng) + frac * np.bincount(grp, weights=hi - lo, minlength=ng)
        tau, y, free = levels(u, lo, hi, grp, T)
        np.testing.assert_allclose(np.bincount(grp, weights=y, minlength=ng), T, rtol=0, atol=1e-12)
        assert np.all(y >= lo) and np.all(y <= hi)
        # free variables sit at their level, the others at a bound
        v = u - tau[grp]
        np.testing.assert_allclose(y[free], v[free], rtol=0, atol=1e-12)
        assert np.all(np.minimum(np.abs(y - lo), np.abs(y - hi))[~free] == 0.0)
        # bisection on the decreasing sum of every row, independently
        np.testing.assert_allclose(y, projection(u, lo, hi, grp, T), rtol=0, atol=1e-9)


def test_rows_that_bind_everywhere_or_nowhere_take_their_closed_form():
    # one group, every row positive on the whole box (its hinge is linear) or negative on
    # it (no cost): the optimum is the projection of -rho * sum(a_r) / 2 onto the budget
    rng = np.random.default_rng(11)
    V = 9
    lo, hi = np.zeros(V), np.full(V, 2.0)
    grp, T = np.zeros(V, dtype=np.int64), np.array([3.0])
    J = -rng.uniform(0.1, 1.0, (4, V))
    off = np.array([100.0, 100.0, -100.0, -100.0])  # rows 0, 1 always > 0; rows 2, 3 always < 0
    y, it = solve_groups(J, off, 1.0, lo, hi, grp, T)
    c = -(J[0] + J[1]) / 2.0
    np.testing.assert_allclose(y, projection(c, lo, hi, grp, T), rtol=0, atol=1e-8)
    assert it <= 1  # nothing to search: every multiplier is fixed


def test_an_uncertified_solve_is_none_and_solve_qp_falls_back_to_clarabel(monkeypatch):
    rng = np.random.default_rng(5)
    A = rng.random((7, 7)) < 0.5
    np.fill_diagonal(A, False)
    A[1, 0] = True
    bud = Budget.build(A.astype(float), mu=2.0)
    E = bud.n_edges
    center = bud.even_split()
    jac = np.where(rng.random((5, E)) < 0.6, -rng.uniform(0.5, 2.0, (5, E)), 0.0)
    off = rng.uniform(-0.2, 0.2, 5) - jac @ center  # rows near their kink at the centre
    act = np.flatnonzero(bud.active)
    lo = np.maximum(0.0, center - 0.8)
    hi = np.minimum(bud.omega_max, center + 0.8)
    _, grp = np.unique(bud.rows, return_inverse=True)
    T = bud.mu[np.unique(bud.rows)]
    assert solve_groups(jac[:, act], off, 1e3, lo, hi, grp, T, max_iter=0) == (None, 0)
    w_dual, s_dual = _qp.solve_qp(bud, center, 0.8, jac, off, 1e3)
    monkeypatch.setattr(_qp, "solve_groups", lambda *a, **k: (None, 0))
    w_clar, s_clar = _qp.solve_qp(bud, center, 0.8, jac, off, 1e3)
    assert s_dual == s_clar == "optimal"
    F = lambda w: float(w @ w + 1e3 * np.maximum(jac @ w + off, 0.0).sum())  # noqa: E731
    # Clarabel's default tolerances are looser than the dual's certificate
    assert F(w_dual) <= F(w_clar) + 1e-6 * (1 + F(w_clar))
    np.testing.assert_allclose(w_dual, w_clar, rtol=0, atol=1e-4)


@pytest.mark.parametrize("kind", ["receiver", "sender"])
def test_solve_qp_returns_points_of_u_for_both_budget_rows(kind):
    rng = np.random.default_rng({"receiver": 1, "sender": 2}[kind])
    for trial in range(20):
        n = int(rng.integers(3, 12))
        A = rng.random((n, n)) < 0.4
        np.fill_diagonal(A, False)
        A[1, 0] = True
        bud = Budget.build(A.astype(float), mu=float(rng.uniform(0.5, 3.0)), kind=kind)
        if trial % 2:
            bud = bud.capped(np.where(rng.random(bud.n_edges) < 0.3, 0.0, rng.uniform(0.1, 2.0, bud.n_edges)))
        E = bud.n_edges
        k = int(rng.integers(1, n + 1))
        jac = np.where(rng.random((k, E)) < 0.5, -rng.uniform(0.0, 1.0, (k, E)), 0.0)
        off = rng.uniform(-0.5, 1.5, k)
        w, status = _qp.solve_qp(bud, bud.even_split(), float(rng.uniform(0.05, 2.0)), jac, off, 1e3)
        assert status == "optimal" and bud.violation(w) <= 1e-9


@pytest.mark.parametrize("predictor, n, p, dt", [("rmc", 15, 0.3, 1.0), ("exact", 8, 0.5, 1.0), ("rmc", 40, 0.12, 0.1)])
def test_decisions_from_the_same_states_match_the_clarabel_path(monkeypatch, predictor, n, p, dt):
    # two controllers in lockstep on one trajectory, one solving its QPs through the dual,
    # one with Clarabel (the dual solver switched off): the same statuses at every step and
    # the same merit C + slack_weight * V to a few times SCP's own stopping tolerance
    # (rel_stop = 1e-3 per iteration: on a relaxed step the merit's valley is flat, so the
    # cost alone may differ more)
    import networkx as nx

    from rhcast.comms.stochastic import broadcast_times
    from rhcast.control import RecedingHorizonController
    from rhcast.tools.graphs import connected_gnp

    real = _qp.solve_groups
    steps = 0
    for k in range(4):
        A = nx.to_numpy_array(connected_gnp(n, p, 100 + k)[0])
        dual, clar = (RecedingHorizonController(A, mu=2.0, r=0.3 if dt == 1.0 else 2.8, dt=dt, predictor=predictor)
                      for _ in range(2))
        rng = np.random.default_rng(k)
        x = np.eye(n, dtype=bool)[0]
        t = 0.0
        while not x.all() and steps < 200:
            monkeypatch.setattr(_qp, "solve_groups", real)
            d1 = dual.decide(t, x)
            monkeypatch.setattr(_qp, "solve_groups", lambda *a, **kw: (None, 0))
            d2 = clar.decide(t, x)
            assert d1.status == d2.status, (k, t)
            m1, m2 = d1.cost + dual.slack_weight * d1.slack, d2.cost + clar.slack_weight * d2.slack
            assert abs(m1 - m2) <= 5e-3 * (1 + m2), (k, t, m1, m2)
            if d2.status == "optimal":
                assert abs(d1.cost - d2.cost) <= 1e-3 * (1 + d2.cost)
            x = x | (broadcast_times(d2.W, x, rng=rng) <= dt)
            t += dt
            steps += 1
    assert steps >= 10
