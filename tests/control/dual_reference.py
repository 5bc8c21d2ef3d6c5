"""Independent references for the dual QP solver's tests (:mod:`rhcast.control._dual_qp`).

The subproblem ``min |y|^2 + rho sum_r max(J_r y + off_r, 0)`` on the box ``lo <= y <= hi``
with the budget rows ``sum_{e in g} y_e = T_g``: solved by cvxpy with Clarabel at tight
tolerances, and the projection onto the box with the budget rows found by bisection.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np


def reference(J, off, rho, lo, hi, grp, T):
    """``(y, value)`` of the subproblem, by a tight conic solve."""
    x = cp.Variable(lo.size)
    cons = [x >= lo, x <= hi] + [cp.sum(x[grp == g]) == T[g] for g in range(T.size)]
    obj = cp.sum_squares(x) + (rho * cp.sum(cp.pos(J @ x + off)) if J.shape[0] else 0)
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return np.asarray(x.value), float(prob.value)


def objective(y, J, off, rho) -> float:
    """The subproblem's objective at ``y``."""
    return float(y @ y + rho * np.maximum(J @ y + off, 0.0).sum())


def projection(c, lo, hi, grp, T):
    """``argmin |y - c|`` on the box and budget rows: one level per row, by bisection."""
    y = np.empty_like(c)
    for g in range(T.size):
        m = grp == g
        a, b = float((c[m] - hi[m]).min()) - 1.0, float((c[m] - lo[m]).max()) + 1.0
        for _ in range(200):
            t = 0.5 * (a + b)
            a, b = (t, b) if np.clip(c[m] - t, lo[m], hi[m]).sum() > T[g] else (a, t)
        y[m] = np.clip(c[m] - 0.5 * (a + b), lo[m], hi[m])
    return y
