"""The default cost's QP (:func:`rhcast.control._qp.solve_qp`) against its definition.

Prompted by mutation testing (docs/testing.md): the subproblem

    minimise sum_e w_e^2 + rho * sum_r max(J_r w + o_r, 0)
    subject to w in U, |w - c|_inf <= radius

is written out here with cvxpy from the budget's definition (row sums, bounds, the symmetry
of ``link``) and solved by a different method, on small random instances that mix rows
never needing slack, rows always needing it and rows in between, with and without caps.
"""

from __future__ import annotations

import itertools

import cvxpy as cp
import numpy as np
import pytest

from rhcast.control import Budget
from rhcast.control._qp import solve_qp


def _reference(bud: Budget, center, radius, jac, offset, rho, kind, mu, caps, omega_min):
    """The subproblem from the definition of U (docs/controller.md, section 2 and 10)."""
    E = bud.n_edges
    rows, cols = bud.rows, bud.cols
    w = cp.Variable(E)
    ub = np.full(E, mu.max()) if caps is None else np.minimum(caps, mu.max())
    if kind == "link" and caps is not None:
        pair = {(int(i), int(j)): e for e, (i, j) in enumerate(zip(rows, cols))}
        ub = np.minimum(ub, ub[[pair[(int(j), int(i))] for i, j in zip(rows, cols)]])
    lb = np.minimum(omega_min, ub) if caps is None else bud.lower  # the capped lower bounds (tested elsewhere)
    cons = [w >= lb, w <= ub, w - center <= radius, center - w <= radius]
    g = cols if kind == "sender" else rows
    for v in range(bud.n):
        idx = np.flatnonzero(g == v)
        if idx.size == 0:
            continue
        if kind == "link":
            cons.append(cp.sum(w[idx]) <= mu[v])
        else:
            total = mu[v] if caps is None else min(mu[v], float(ub[idx].sum()))
            cons.append(cp.sum(w[idx]) == total)
    if kind == "link":
        for e, (i, j) in enumerate(zip(rows, cols)):
            f = int(np.flatnonzero((rows == j) & (cols == i))[0])
            if e < f:
                cons.append(w[e] == w[f])
    obj = cp.sum_squares(w) + rho * cp.sum(cp.pos(jac @ w + offset))
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver="SCS", eps_abs=1e-9, eps_rel=1e-9, max_iters=200000)
    assert prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE), prob.status
    return w.value, prob.value


@pytest.mark.parametrize("kind, capped", list(itertools.product(("receiver", "sender", "link"), (False, True))))
def test_solve_qp_is_the_minimiser_of_the_subproblem(kind, capped):
    rng = np.random.default_rng([3, ("receiver", "sender", "link").index(kind), int(capped)])
    checked = 0
    for trial in range(8):
        n = int(rng.integers(3, 6))
        A = rng.random((n, n)) < 0.6
        np.fill_diagonal(A, False)
        if kind == "link":
            A = np.triu(A, 1)
            A = A | A.T
        if not A.any():
            continue
        mu = rng.uniform(0.5, 2.5, n)
        omega_min = 0.05 if trial % 2 else 0.0
        bud = Budget.build(A.astype(float), mu=mu, kind=kind, omega_min=omega_min)
        caps = None
        if capped:
            caps = rng.uniform(0.2, 2.0, bud.n_edges) * (rng.random(bud.n_edges) > 0.25)
            bud = bud.capped(caps, omega_min=omega_min)
        E = bud.n_edges
        center = bud.repair(rng.uniform(0.0, 2.0, E))
        k = int(rng.integers(1, 4))
        # slopes of either sign: the predictor's are <= 0, but Broyden's updates can flip them
        sign = -1.0 if trial % 3 else rng.choice([-1.0, 1.0], size=(k, E))
        jac = sign * rng.uniform(0.0, 1.0, (k, E)) * (rng.random((k, E)) < 0.7)
        # rows that never bind, always bind, or bind in part of the box
        offset = np.array([-5.0, 5.0, 0.3][:k]) - jac @ center + rng.uniform(-0.2, 0.2, k)
        radius = float(rng.choice([0.1, 0.6, 5.0]))
        rho = float(rng.choice([1.0, 30.0]))
        w, status = solve_qp(bud, center, radius, jac, offset, rho)
        assert w is not None, status
        w_ref, f_ref = _reference(bud, center, radius, jac, offset, rho, kind, mu, caps, omega_min)

        def f(v):
            return float(v @ v + rho * np.maximum(jac @ v + offset, 0.0).sum())

        # the same optimum (strictly convex: the same point); the returned point lies in U and
        # in the trust region
        assert f(w) == pytest.approx(f_ref, rel=1e-5, abs=1e-6)
        np.testing.assert_allclose(w, w_ref, atol=2e-3)
        assert bud.violation(w) <= 1e-8
        assert np.max(np.abs(w - center)) <= radius + 1e-7
        checked += 1
    assert checked >= 5


def test_solve_qp_prints_nothing(capfd):
    bud = Budget.build(np.ones((4, 4)) - np.eye(4), mu=1.0)
    jac = -np.ones((1, bud.n_edges))
    w, status = solve_qp(bud, bud.even_split(), 0.5, jac, np.array([2.0]) + jac @ bud.even_split(), 10.0)
    assert w is not None
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_solve_qp_reports_a_solver_failure_instead_of_raising(monkeypatch):
    import rhcast.control._qp as qp

    bud = Budget.build(np.ones((3, 3)) - np.eye(3), mu=1.0)
    center = bud.even_split()
    jac, offset = np.zeros((1, bud.n_edges)), np.array([-1.0])
    w, status = solve_qp(bud, center, 0.5, jac, offset, 10.0)
    assert w is not None and status == "optimal"
    np.testing.assert_allclose(w, center, atol=1e-6)  # nothing binds: the even split is optimal

    def boom(*args, **kwargs):
        raise RuntimeError("injected")

    monkeypatch.setattr(qp, "solve_groups", lambda *a, **k: (None, 60))  # Clarabel gets the QP
    monkeypatch.setattr(qp.clarabel, "DefaultSolver", boom)
    w, status = solve_qp(bud, center, 0.5, jac, offset, 10.0)
    assert w is None and status == "solver error: injected"


def test_solve_qp_rejects_an_unfinished_solve_and_reports_an_inaccurate_one(monkeypatch):
    # the statuses solve_qp returns are those of the cvxpy program: a finite point from a
    # solve that did not finish is no solution, an "AlmostSolved" one is "optimal_inaccurate"
    import rhcast.control._qp as qp

    bud = Budget.build(np.ones((3, 3)) - np.eye(3), mu=1.0)
    center = bud.even_split()
    jac, offset = np.ones((1, bud.n_edges)), np.array([-1.0])  # a row that binds: the solve takes iterations
    default = qp._settings
    monkeypatch.setattr(qp, "solve_groups", lambda *a, **k: (None, 60))  # Clarabel gets the QP

    def one_iteration():
        s = default()
        s.max_iter = 1
        return s

    monkeypatch.setattr(qp, "_settings", one_iteration)
    w, status = solve_qp(bud, center, 0.5, jac, offset, 10.0)
    assert w is None and status == "solver status MaxIterations"
    monkeypatch.setattr(qp, "_settings", default)

    real = qp.clarabel.DefaultSolver

    class AlmostSolved:
        """Clarabel's own solution, reported with the status of a solve that stopped short."""

        def __init__(self, *args):
            self.sol = real(*args).solve()

        def solve(self):
            sol = self.sol

            class Solution:
                status = "AlmostSolved"
                x = sol.x

            return Solution()

    monkeypatch.setattr(qp.clarabel, "DefaultSolver", AlmostSolved)
    w, status = solve_qp(bud, center, 0.5, jac, offset, 10.0)
    assert status == "optimal_inaccurate"
    assert w is not None and bud.violation(w) <= 1e-9
