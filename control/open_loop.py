"""The open-loop baseline: the even split of every budget, held constant."""

from __future__ import annotations

import numpy as np

from rhcast.comms._validate import check_positive
from rhcast.control._validate import check_state, check_time, unreachable
from rhcast.control.budget import Budget
from rhcast.control.decision import Decision
from rhcast.control.policy import Topology, topology_caps
from rhcast.control.predictors import onehop_q
from rhcast.errors import ConfigError, InputError

__all__ = ["OpenLoop"]


class OpenLoop:
    """Even split under a budget model (``omega_ij = mu_i / |N_i|`` for ``receiver``).

    A :class:`~rhcast.control.Policy`, like :class:`~rhcast.control.RecedingHorizonController`:
    ``decide(t, x)`` (or calling the object) returns a
    :class:`~rhcast.control.decision.Decision` with status ``optimal`` (there is no
    constraint to miss: ``target`` and ``slack`` are 0) and, for reference, ``q`` the
    one-hop upper bound ``exp(-dt * sum_{j informed} W[i, j])`` on the probability that an
    uninformed node i is still uninformed at ``t + dt`` (0 for informed nodes; 1 for a node
    with no informed in-neighbour). It is the ``onehop`` predictor's value, not the exact
    chain's: for nodes two or more hops from the informed set it is 1.

    With a :class:`~rhcast.control.Topology` (``decide(t, x, topology=T)``) the split is
    over the candidate links of ``T``, capped by their ``omega_max``: each budget is
    water-filled over its links (``omega_e = min(omega_max_e, lam_v)``, the level ``lam_v``
    set so the budget is spent; a link capped below the even share leaves its remainder to
    the others, and a node whose links cannot carry ``mu_v`` at all spends the sum of their
    caps). For ``link`` each node's level is water-filled and a link takes
    ``min(lam_i, lam_j, omega_max_e)``, which can leave budget unspent. ``edges`` are then
    the candidate links (both directions for ``link``).

    Args:
        adjacency: ``(n, n)`` 0/1 matrix, ``adjacency[i, j] = 1`` when j can send to i (a
            pattern, as for the controller: weights dropped with a warning, diagonal
            ignored). Used when ``topology`` is ``None``.
        mu: budget per node (scalar or length n).
        budget: ``"receiver"``, ``"sender"`` or ``"link"``.
        dt: sample period (the run's default ``dt``, and the horizon of ``q``), > 0.
    """

    def __init__(self, adjacency, *, mu, budget: str = "receiver", dt: float = 1.0):
        self.budget = Budget.build(adjacency, mu=mu, kind=budget)
        self.dt = check_positive(dt, "dt", error=ConfigError)
        self._omega = self.budget.even_split()
        self._W = self.budget.to_matrix(self._omega)
        self._edges = np.column_stack([self.budget.rows, self.budget.cols]).astype(np.int64)
        self._edges.setflags(write=False)

    @property
    def n(self) -> int:
        """Number of nodes."""
        return self.budget.n

    def decide(self, t: float, x, *, topology: Topology | None = None) -> Decision:
        """Return the even-split rates (on ``adjacency``, or on ``topology``'s capped links).

        Raises:
            InputError: ``t`` is NaN, infinite or negative; ``x`` is not a 0/1 vector of
                length n or has no informed node; ``topology`` is not a Topology on n nodes.
        """
        t = check_time(t)
        xb = check_state(x, self.n)
        if topology is None:
            b, omega, W, edges = self.budget, self._omega, self._W, self._edges
        else:
            if not isinstance(topology, Topology):
                raise InputError(f"topology must be a rhcast.control.Topology or None; got {type(topology).__name__}")
            if topology.n != self.n:
                raise InputError(f"topology.n must equal the policy's n = {self.n}; got {topology.n}")
            live = topology.omega_max > 0
            b = Budget.on_edges(self.n, topology.rows[live], topology.cols[live], mu=self.budget.mu,
                                kind=self.budget.kind)
            b = b.capped(topology_caps(b, topology))
            omega = b.even_split()
            W = b.to_matrix(omega)
            edges = np.column_stack([b.rows, b.cols]).astype(np.int64)
        return Decision(t=t, W=W, omega=omega, edges=edges, status="optimal", slack=0.0,
                        q=onehop_q(W, xb, self.dt), target=np.zeros(self.n),
                        cost=float(np.sum(omega**2)), iterations=0, solve_time=0.0, message="open loop",
                        unreachable=unreachable(b.rows, b.cols, xb, active=b.active))

    __call__ = decide

    def reset(self) -> None:
        """No state to forget (kept for the :class:`~rhcast.control.Policy` protocol)."""
