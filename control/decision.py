"""The result of one controller step."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rhcast.records import DecisionRecord

__all__ = ["Decision", "STATUSES"]

#: ``optimal``: the prediction constraint holds at the returned rates (no slack);
#: ``relaxed``: slack was needed (the step was infeasible, or the solver stopped short);
#: ``fallback``: the solver failed and the auxiliary law was applied.
STATUSES = ("optimal", "relaxed", "fallback")


@dataclass(frozen=True)
class Decision:
    """Rates chosen at one sample time, with the solve's report.

    Attributes:
        t: sample time.
        W: ``(n, n)`` rate matrix to hold on ``[t, t + dt)`` (``W[i, j]`` = rate j -> i).
        omega: ``(E,)`` the same rates on the policy's edge list :attr:`edges`.
        edges: ``(E, 2)`` int64, the ``(i, j)`` of each entry of ``omega`` (rate ``j -> i``):
            the fixed graph's edges, or, for a decision on a
            :class:`~rhcast.control.Topology`, the controller's superset (rates exactly 0
            off the candidate links).
        status: one of :data:`STATUSES`.
        slack: total constraint violation of the predictor at ``omega`` (0 when optimal).
        q: ``(n,)`` predicted ``Pr(X_i(t + dt) = 0 | X(t))`` at ``omega`` (the predictor's value).
        target: ``(n,)`` (per-node) or ``(1,)`` (network) right-hand side of the constraint.
        cost: control cost at ``omega``.
        iterations: convex solves used.
        solve_time: wall-clock seconds spent in the step.
        message: short human-readable note (solver failures, stopping reason).
        unreachable: uninformed nodes with no path from the informed set along the policy's
            links (any rate, even 0): no choice of rates can inform them, so a step with such
            nodes cannot be ``optimal`` under the per-node constraint. Empty when every node
            can still be reached (the paper's Assumption 1 holds from this state).
        timings: wall-clock seconds of the step by phase: ``predict`` (``q`` alone),
            ``jacobian`` (``q`` and its gradient), ``solve`` (convex subproblems, assembly
            included), ``compile`` (cvxpy compilations); the rest of :attr:`solve_time` is
            overhead. Like ``solve_time`` it is not reproducible: it is left out of equality
            and of :meth:`to_record`.
    """

    t: float
    W: np.ndarray = field(repr=False)
    omega: np.ndarray = field(repr=False)
    edges: np.ndarray = field(repr=False)
    status: str
    slack: float
    q: np.ndarray = field(repr=False)
    target: np.ndarray = field(repr=False)
    cost: float
    iterations: int
    solve_time: float
    message: str = ""
    unreachable: tuple[int, ...] = ()
    timings: dict = field(default_factory=dict, repr=False, compare=False)

    def to_record(self) -> DecisionRecord:
        """The decision as a :class:`~rhcast.records.DecisionRecord` (what logs store).

        ``W`` is not stored (it is ``omega`` on ``edges``), nor is :attr:`unreachable`.
        """
        return DecisionRecord(t=float(self.t), edges=np.asarray(self.edges, dtype=np.int64).reshape(-1, 2),
                              omega=np.asarray(self.omega, dtype=np.float64), status=self.status,
                              slack=float(self.slack), cost=float(self.cost), iterations=int(self.iterations),
                              solve_time=float(self.solve_time), q=np.asarray(self.q, dtype=np.float64),
                              target=np.asarray(self.target, dtype=np.float64), message=self.message)

    @property
    def optimal(self) -> bool:
        """True when the constraint holds without slack."""
        return self.status == "optimal"
