"""The policy protocol shared by network runs and the co-simulation, and the topology it is given.

A *policy* chooses the transmission rates to hold on ``[t, t + dt)`` from the informed state
seen at the sample time ``t``. :func:`rhcast.control.run_network` (fixed graph, exact
simulator) and the co-simulation of :mod:`rhcast.sim` (moving robots, line of sight) drive
any object that satisfies :class:`Policy`, so a controller written once runs in both.

On a moving team the graph changes: the co-simulation passes a :class:`Topology` at every
sample, with the candidate links of the moment and per-edge upper bounds ``omega_max`` (the
rate the robots can physically reach within one ``dt``). Network runs pass ``None``: the
policy's own fixed graph, unbounded except by its budget.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from rhcast.control._validate import adjacency_pattern, entries
from rhcast.control.decision import Decision
from rhcast.errors import ConfigError, InputError

__all__ = ["Policy", "Topology", "topology_caps"]


@dataclass(frozen=True, eq=False)
class Topology:
    """Candidate links at one sample time.

    Attributes:
        n: number of nodes.
        rows: ``(E,)`` receivers ``i`` (int64).
        cols: ``(E,)`` senders ``j``: edge ``e`` is the rate ``j -> i``, ``W[rows[e], cols[e]]``.
        omega_max: ``(E,)`` upper bound on each edge's rate (>= 0, finite).
    """

    n: int
    rows: np.ndarray
    cols: np.ndarray
    omega_max: np.ndarray

    def __post_init__(self) -> None:
        rows = np.asarray(self.rows, dtype=np.int64).reshape(-1)
        cols = np.asarray(self.cols, dtype=np.int64).reshape(-1)
        ub = np.asarray(self.omega_max, dtype=np.float64).reshape(-1)
        if not (isinstance(self.n, (int, np.integer)) and self.n >= 1):
            raise InputError(f"Topology.n must be an integer >= 1; got {self.n!r}")
        if not (rows.size == cols.size == ub.size):
            raise InputError(f"Topology.rows, cols and omega_max must have the same length; got "
                             f"{rows.size}, {cols.size} and {ub.size}")
        if rows.size and (min(rows.min(), cols.min()) < 0 or max(rows.max(), cols.max()) >= self.n):
            raise InputError(f"Topology.rows and cols must be node indices in [0, {self.n}); got values in "
                             f"[{min(rows.min(), cols.min())}, {max(rows.max(), cols.max())}]")
        loops = rows == cols
        if np.any(loops):
            raise InputError(f"Topology must not hold self-loops (rows[e] == cols[e]); got "
                             f"{entries('rows', rows, loops)}")
        bad = ~np.isfinite(ub) | (ub < 0)
        if np.any(bad):
            raise InputError(f"Topology.omega_max must be finite and >= 0 on every edge; got "
                             f"{entries('omega_max', ub, bad)}")
        object.__setattr__(self, "n", int(self.n))
        object.__setattr__(self, "rows", rows)
        object.__setattr__(self, "cols", cols)
        object.__setattr__(self, "omega_max", ub)

    @classmethod
    def from_adjacency(cls, adjacency, omega_max=np.inf) -> "Topology":
        """Topology of the non-zero off-diagonal pattern of ``adjacency`` (``[i, j]`` = j -> i).

        ``adjacency`` is read as a pattern (see :func:`~rhcast.control.Budget.build`: weights
        dropped with a :class:`~rhcast.errors.PatternWarning`, diagonal ignored).
        ``omega_max`` is a scalar or an ``(n, n)`` matrix read on the pattern; ``inf`` is
        replaced by a large finite bound (1e300) so the field stays finite.
        """
        try:
            mask = adjacency_pattern(adjacency)
        except ConfigError as exc:
            raise InputError(str(exc)) from None
        A = mask
        rows, cols = np.nonzero(mask)
        ub = np.broadcast_to(np.asarray(omega_max, dtype=np.float64), A.shape)[rows, cols]
        return cls(n=A.shape[0], rows=rows, cols=cols, omega_max=np.minimum(ub, 1e300))

    @property
    def n_edges(self) -> int:
        """Number of candidate edges."""
        return int(self.rows.size)


def topology_caps(budget, topology: Topology) -> np.ndarray:
    """Per-edge caps of ``topology`` on ``budget``'s edge list (``(E,)``; 0 off the candidates).

    An edge listed more than once takes its smallest bound. Candidate edges that are not on
    the budget's list are ignored (the caller makes sure the list covers them).
    """
    C = np.full((topology.n, topology.n), np.inf)
    np.minimum.at(C, (topology.rows, topology.cols), topology.omega_max)
    caps = C[budget.rows, budget.cols]
    return np.where(np.isinf(caps), 0.0, caps)


@runtime_checkable
class Policy(Protocol):
    """What :func:`~rhcast.control.run_network` and the co-simulation drive.

    Attributes:
        dt: sample period, seconds: ``decide`` is called at ``t_k = k dt``.
    """

    dt: float

    def reset(self) -> None:
        """Forget everything learnt in a run (warm starts); called before each run."""

    def decide(self, t: float, x: np.ndarray, *, topology: Topology | None = None) -> Decision:
        """Rates for ``[t, t + dt)`` given the informed state ``x`` (0/1, length n).

        Args:
            t: sample time (finite, >= 0).
            x: informed state at ``t``.
            topology: candidate links and per-edge bounds of the moment, or ``None`` for the
                policy's own fixed graph.

        Returns:
            A :class:`~rhcast.control.Decision`. Never raises for valid input; a failed
            solve is a status on the decision.
        """
