"""Independent definitions the controller tests judge decisions by.

Nothing here reads a controller's intermediate values: targets come from ``x``, ``r`` and
``dt``; ``q`` from the exact chain (:func:`rhcast.comms.exact.marginals`), the moment
closure (:func:`rhcast.comms.moment_closure.solve`) or the one-hop formula; budgets from the
adjacency, ``mu`` and the per-edge caps, written out as the docs state them.
"""

from __future__ import annotations

import numpy as np
import pytest

from rhcast.comms import exact, moment_closure
from rhcast.comms.closure_sensitivity import default_steps
from rhcast.control import STATUSES

#: Numerical slack for recomputed probabilities: the exact chain's uniformisation error
#: (1e-13), float sums over <= 2^6 states and the predictor's own tolerance.
Q_TOL = 1e-9
#: How far the ``rmc`` predictor may sit below the exact ``q``: it integrates the closure with
#: fixed-step RK4 (``step * max in-rate <= 0.1``), whose error is a few 1e-7 (worst seen over
#: 400 random graphs with n <= 6 and rates <= 3: 6e-7). The bound holds exactly only in the
#: limit of small steps, so "optimal" under ``rmc`` guarantees the exact constraint to this.
RMC_TOL = 2e-6
#: Numerical slack for budget rows recomputed from W (solver residuals after repair).
BUDGET_TOL = 1e-8


def targets(x: np.ndarray, r: float, dt: float, constraint: str) -> np.ndarray:
    """Right-hand side of the constraint: per-node ``(1 - x_i) e^{-r dt}``, network ``(n - S) e^{-r dt}``."""
    x = np.asarray(x, dtype=bool)
    per_node = np.where(x, 0.0, np.exp(-r * dt))
    if constraint == "per-node":
        return per_node
    return np.array([(x.size - x.sum()) * np.exp(-r * dt)])


def violation(q: np.ndarray, b: np.ndarray, constraint: str) -> float:
    """Total violation: ``sum_i max(q_i - b_i, 0)`` (per-node) or ``max(sum q - b, 0)`` (network)."""
    if constraint == "per-node":
        return float(np.maximum(q - b, 0.0).sum())
    return float(max(q.sum() - b[0], 0.0))


def exact_q(W: np.ndarray, x: np.ndarray, dt: float) -> np.ndarray:
    """``Pr(X_i(dt) = 0 | X(0) = x)`` from the exact chain."""
    x = np.asarray(x, dtype=bool)
    return np.where(x, 0.0, 1.0 - exact.marginals(W, x.astype(int), [dt])[0])


def onehop_q(W: np.ndarray, x: np.ndarray, dt: float) -> np.ndarray:
    """``exp(-dt * sum_{j informed} W[i, j])`` for uninformed i."""
    x = np.asarray(x, dtype=bool)
    return np.where(x, 0.0, np.exp(-dt * np.asarray(W)[:, x].sum(axis=1)))


def rmc_q(W: np.ndarray, x: np.ndarray, dt: float) -> np.ndarray:
    """Moment-closure upper bound ``min(un_i, 1 - li_i)``, integrated by the closure's own RK4
    with the predictor's documented step count (so the two agree to rounding)."""
    x = np.asarray(x, dtype=bool)
    steps = default_steps(W, x.astype(int), dt)
    sol = moment_closure.solve(W, x.astype(int), [dt], method="rk4", step=dt / steps)
    return np.where(x, 0.0, sol.q_upper[0])


def predictor_q(predictor: str, W: np.ndarray, x: np.ndarray, dt: float) -> np.ndarray:
    """The predictor's ``q`` recomputed from its definition."""
    return {"exact": exact_q, "rmc": rmc_q, "onehop": onehop_q}[predictor](W, x, dt)


def budget_rows(W: np.ndarray, kind: str) -> np.ndarray:
    """Per-node budget use: receiver row sums, sender column sums, link row sums."""
    return W.sum(axis=0) if kind == "sender" else W.sum(axis=1)


def assert_in_budget(W: np.ndarray, pattern: np.ndarray, *, kind: str, mu, omega_min: float = 0.0,
                     caps: np.ndarray | None = None) -> None:
    """``W`` lies in the budget set U of ``kind`` on ``pattern`` (with optional per-edge caps).

    Without caps: ``omega_min <= W_ij <= max(mu)`` on the pattern, 0 elsewhere; ``receiver`` /
    ``sender`` rows sum to ``mu_i`` wherever node i has an edge; ``link`` is symmetric with rows
    ``<= mu_i``. With ``caps`` (``(n, n)``, 0 off the candidates): ``W_ij <= caps_ij`` (for
    ``link`` the symmetric cap ``min(caps_ij, caps_ji)``), ``W_ij >= min(omega_min, cap)``
    unless the node's degree forbids it, and equality rows sum to ``min(mu_i, sum of caps)``.
    """
    n = W.shape[0]
    mu = np.broadcast_to(np.asarray(mu, dtype=np.float64), (n,))
    P = np.asarray(pattern) != 0
    np.fill_diagonal(P, False)
    if caps is not None:
        C = np.where(P, caps, 0.0)
        if kind == "link":
            C = np.minimum(C, C.T)
        P = P & (C > 0)
    else:
        C = np.where(P, mu.max(), 0.0)
    assert np.all(W[~P] == 0.0), "rate on a non-candidate edge"
    assert np.all(W[P] <= np.minimum(C[P], mu.max()) + BUDGET_TOL), "rate above its upper bound"
    assert np.all(W >= 0.0)
    if omega_min > 0 and caps is None:
        assert np.all(W[P] >= omega_min - BUDGET_TOL), "rate below omega_min"
    if omega_min > 0 and caps is not None:
        # documented lower bound: min(omega_min, ub_e, the node's budget over its degree)
        ub = np.minimum(C, mu.max())
        deg = budget_rows(P.astype(float), kind)
        if kind == "link":
            share = mu / np.maximum(deg, 1)
            room = np.minimum(share[:, None], share[None, :])
        else:
            total = np.minimum(mu, budget_rows(ub * P, kind))
            per = total / np.maximum(deg, 1)
            room = per[None, :] if kind == "sender" else per[:, None]
            room = np.broadcast_to(room, W.shape)
        lb = np.minimum(np.minimum(omega_min, ub), room)
        assert np.all(W[P] >= lb[P] - BUDGET_TOL), "rate below its lower bound"
    if kind == "link":
        np.testing.assert_allclose(W, W.T, atol=1e-12, err_msg="link rates not symmetric")
        assert np.all(W.sum(axis=1) <= mu + BUDGET_TOL), "link budget exceeded"
    else:
        use = budget_rows(W, kind)
        deg = budget_rows(P.astype(float), kind)
        total = np.minimum(mu, budget_rows(np.minimum(C, mu.max()) * P, kind))
        has = deg > 0
        np.testing.assert_allclose(use[has], total[has], atol=BUDGET_TOL, err_msg=f"{kind} budget rows")


def check_decision(d, x, *, A, mu, r, dt, omega_min, predictor, kind, constraint, feas_tol, caps=None) -> None:
    """Assert every property of one decision taken at state ``x`` (independent of the controller).

    ``A`` is the graph planned on (for a topology: its candidate pattern) and ``caps`` the
    ``(n, n)`` per-edge upper bounds of a topology decision (``None`` on a fixed graph).
    """
    assert d.status in STATUSES
    for arr in (d.W, d.omega, d.q, d.target):
        assert np.all(np.isfinite(arr))
    b = targets(x, r, dt, constraint)
    np.testing.assert_allclose(d.target, b, rtol=1e-12, atol=0.0, err_msg="target is not (1 - x) e^{-r dt}")
    assert_in_budget(d.W, A, kind=kind, mu=mu, omega_min=omega_min, caps=caps)
    # omega is W on the decision's own edge list
    np.testing.assert_array_equal(d.omega, d.W[d.edges[:, 0], d.edges[:, 1]])
    off = np.ones_like(d.W, dtype=bool)
    off[d.edges[:, 0], d.edges[:, 1]] = False
    assert np.all(d.W[off] == 0.0)
    if x.all():
        assert d.status == "optimal" and d.slack == 0.0
        return
    q_exact = exact_q(d.W, x, dt)
    q_pred = predictor_q(predictor, d.W, x, dt)
    viol_exact = violation(q_exact, b, constraint)
    viol_pred = violation(q_pred, b, constraint)
    np.testing.assert_allclose(d.q, q_pred, atol=Q_TOL, err_msg="reported q is not the predictor's q")
    # rmc and onehop bound the exact q from above (rmc up to its RK4 error)
    bound_tol = {"exact": 0.0, "rmc": RMC_TOL, "onehop": Q_TOL}[predictor]
    if predictor != "exact":
        assert np.all(q_exact <= q_pred + bound_tol)
        assert np.all(q_exact <= d.q + bound_tol)
    if d.status == "optimal":
        assert viol_pred <= feas_tol + Q_TOL, f"optimal with predictor violation {viol_pred:.3g}"
        # each node's exact q may exceed the predictor's by bound_tol
        exact_tol = Q_TOL + x.size * bound_tol
        assert viol_exact <= feas_tol + exact_tol, f"optimal with exact-chain violation {viol_exact:.3g}"
    if d.status == "relaxed":
        assert viol_pred > feas_tol - Q_TOL, f"relaxed without violation ({viol_pred:.3g})"
    assert d.slack == pytest.approx(viol_pred, abs=Q_TOL)
