"""The open-loop baseline: the even split of every budget, held constant."""

from __future__ import annotations

import numpy as np

from rhcast.control._validate import check_state, check_time, unreachable
from rhcast.control.budget import Budget
from rhcast.control.decision import Decision
from rhcast.control.predictors import onehop_q

__all__ = ["OpenLoop"]


class OpenLoop:
    """Even split under a budget model (``omega_ij = mu_i / |N_i|`` for ``receiver``).

    Same interface as :class:`~rhcast.control.RecedingHorizonController`: ``decide(t, x)``
    (or calling the object) returns a :class:`~rhcast.control.decision.Decision` with status
    ``optimal`` (there is no constraint to miss: ``target`` and ``slack`` are 0) and, for
    reference, ``q`` the one-hop upper bound ``exp(-dt * sum_{j informed} W[i, j])`` on the
    probability that node i is still uninformed at ``t + dt``.

    Args:
        adjacency: ``(n, n)`` 0/1 matrix, ``adjacency[i, j] = 1`` when j can send to i (a
            pattern, as for the controller: weights dropped with a warning, diagonal ignored).
        mu: budget per node (scalar or length n).
        budget: ``"receiver"``, ``"sender"`` or ``"link"``.
        dt: sample period (only used when driven by :func:`~rhcast.control.run_network`).
    """

    def __init__(self, adjacency, *, mu, budget: str = "receiver", dt: float = 1.0):
        self.budget = Budget.build(adjacency, mu=mu, kind=budget)
        self.dt = float(dt)
        self._omega = self.budget.even_split()
        self._W = self.budget.to_matrix(self._omega)

    @property
    def n(self) -> int:
        """Number of nodes."""
        return self.budget.n

    def decide(self, t: float, x) -> Decision:
        """Return the constant even-split rates.

        Raises:
            InputError: ``t`` is NaN, infinite or negative; ``x`` is not a 0/1 vector of
                length n or has no informed node.
        """
        t = check_time(t)
        xb = check_state(x, self.n)
        b = self.budget
        return Decision(t=t, W=self._W, omega=self._omega, status="optimal", slack=0.0,
                        q=onehop_q(self._W, xb, self.dt), target=np.zeros(self.n),
                        cost=float(np.sum(self._omega**2)), iterations=0, solve_time=0.0, message="open loop",
                        unreachable=unreachable(b.rows, b.cols, xb))

    __call__ = decide

    def reset(self) -> None:
        """No state to forget (kept for interface parity)."""
