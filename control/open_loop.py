"""The open-loop baseline: the even split of every budget, held constant."""

from __future__ import annotations

import numpy as np

from rhcast.control.budget import Budget
from rhcast.control.decision import Decision
from rhcast.errors import InputError

__all__ = ["OpenLoop"]


class OpenLoop:
    """Even split under a budget model (``omega_ij = mu_i / |N_i|`` for ``receiver``).

    Same interface as :class:`~rhcast.control.RecedingHorizonController`: ``decide(t, x)``
    (or calling the object) returns a :class:`~rhcast.control.decision.Decision` with status
    ``optimal`` and no prediction (``q`` is NaN-free: the one-hop bound, for reference).

    Args:
        adjacency: ``(n, n)`` 0/1 matrix, ``adjacency[i, j] = 1`` when j can send to i.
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
        """Return the constant even-split rates."""
        xa = np.asarray(x)
        if xa.shape != (self.n,):
            raise InputError(f"x must be a 0/1 vector of length n = {self.n}; got shape {xa.shape}")
        z = np.zeros(self.n)
        return Decision(t=float(t), W=self._W, omega=self._omega, status="optimal", slack=0.0, q=z,
                        target=z, cost=float(np.sum(self._omega**2)), iterations=0, solve_time=0.0,
                        message="open loop")

    __call__ = decide

    def reset(self) -> None:
        """No state to forget (kept for interface parity)."""
