"""Predictors of ``q_i = Pr(X_i(t + dt) = 0 | X(t))`` and their Jacobians (docs/controller.md).

Every predictor is a function ``(W, x, dt, rows, cols) -> (q, J)`` with ``q`` of shape
``(n,)`` (0 for informed nodes) and ``J[i, e] = d q_i / d W[rows[e], cols[e]]``.

| name     | q_i                                               | cost            |
|----------|---------------------------------------------------|-----------------|
| exact    | exact CTMC (uniformization; exact adjoint)        | 2^(n - S) states |
| rmc      | moment-closure upper bound ``min(un_i, 1 - li_i)`` | O(|E|) per RHS   |
| onehop   | ``exp(-dt * sum_{j informed} W[i, j])``           | O(|E|)           |

All three are valid for the per-node constraint in the sense that ``rmc`` and ``onehop``
are upper bounds of the exact ``q`` (the informed set only grows), so a step that meets the
constraint with them meets it under the exact chain too.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PREDICTORS", "exact_predictor", "rmc_predictor", "onehop_predictor", "onehop_q", "predict_q"]


#: Tail bound of the exact Jacobian's series: ``dt * 1e-9`` per entry is far below what a
#: linearised step resolves; ``q`` itself is always summed to 1e-14.
EXACT_JACOBIAN_TOL = 1e-9


def exact_predictor(W, x, dt, rows, cols, nodes=None):
    """Exact ``q`` and Jacobian from the 2^n-state chain (:mod:`rhcast.comms.sensitivity`).

    ``nodes``: the rows of ``J`` wanted (default all), as in :func:`uninformed_jacobian`.
    """
    from rhcast.comms.sensitivity import uninformed_jacobian

    return uninformed_jacobian(W, x, dt, rows, cols, tol=EXACT_JACOBIAN_TOL, nodes=nodes)


def rmc_predictor(W, x, dt, rows, cols, nodes=None):
    """Moment-closure upper bound on ``q`` and the Jacobian of its RK4 map (rows ``nodes``)."""
    from rhcast.comms.closure_sensitivity import q_upper_jacobian

    return q_upper_jacobian(W, x, dt, rows, cols, nodes=nodes)


def predict_q(name: str, W, x, dt) -> np.ndarray:
    """The predictor's ``q`` alone, by the same computation as with the Jacobian (equal bit for bit).

    ``exact`` runs the forward series only (no adjoint pass); ``rmc`` the RK4 steps without
    the tangent: a fraction of the cost of ``(q, J)``.
    """
    none = np.zeros(0, dtype=np.int64)
    if name == "exact":
        from rhcast.comms.sensitivity import uninformed_jacobian

        return uninformed_jacobian(W, x, dt, none, none, tol=EXACT_JACOBIAN_TOL, nodes=none)[0]
    if name == "rmc":
        from rhcast.comms.closure_sensitivity import q_upper_jacobian

        return q_upper_jacobian(W, x, dt, none, none)[0]
    return onehop_q(W, x, dt)


def onehop_q(W, x, dt) -> np.ndarray:
    """One-hop upper bound ``q_i = exp(-dt * sum_{j informed} W[i, j])`` (0 for informed i)."""
    x = np.asarray(x, dtype=bool)
    s = np.asarray(W)[:, x].sum(axis=1)
    return np.where(x, 0.0, np.exp(-dt * s))


def onehop_predictor(W, x, dt, rows, cols, nodes=None):
    """One-hop ``q`` and its Jacobian (rows ``nodes``, default all)."""
    x = np.asarray(x, dtype=bool)
    q = onehop_q(W, x, dt)
    J = np.zeros((x.size, len(rows)))
    e = np.arange(len(rows))
    on = x[cols] & ~x[rows]
    J[rows[on], e[on]] = -dt * q[rows[on]]
    return q, (J if nodes is None else J[np.asarray(nodes, dtype=np.int64)])


#: Predictors by name.
PREDICTORS = {"exact": exact_predictor, "rmc": rmc_predictor, "onehop": onehop_predictor}
