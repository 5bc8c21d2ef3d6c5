"""Budget models: the admissible set U of edge rates (docs/controller.md), all linear.

Decision variables are the rates ``omega_e`` of the directed edges ``e = (j -> i)`` of the
communication graph, listed once per topology as ``rows[e] = i`` (receiver) and
``cols[e] = j`` (sender). ``adjacency[i, j] = 1`` when j can send to i.

- ``receiver`` (the paper's equations): ``sum_{j in N_i} omega_ij = mu_i`` for every i
  that has in-neighbours.
- ``sender``: ``sum_{i : j in N_i} omega_ij = mu_j`` for every j that has out-neighbours.
- ``link`` (physical robots): ``omega_ij = omega_ji`` and ``sum_j omega_ij <= mu_i``; the
  adjacency must then be symmetric.

Plus ``omega_min <= omega_e <= mu_max`` on every edge (``mu_max`` = the largest budget).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from rhcast.control._validate import adjacency_pattern, entries
from rhcast.errors import ConfigError

__all__ = ["BUDGETS", "Budget"]

#: Budget models accepted by ``budget``.
BUDGETS = ("receiver", "sender", "link")


@dataclass(frozen=True)
class Budget:
    """A budget model on a fixed topology.

    Attributes:
        kind: one of :data:`BUDGETS`.
        n: number of nodes.
        rows, cols: edge list, ``rows[e]`` = receiver i, ``cols[e]`` = sender j.
        mu: ``(n,)`` per-node budget.
        omega_min: lower bound on every edge rate.
        omega_max: upper bound on every edge rate.
        pair: for ``link``, ``pair[e]`` is the index of the reverse edge (else ``-1``).
    """

    kind: str
    n: int
    rows: np.ndarray
    cols: np.ndarray
    mu: np.ndarray
    omega_min: float
    omega_max: float
    pair: np.ndarray

    @classmethod
    def build(cls, adjacency, *, mu, kind: str = "receiver", omega_min: float = 0.0) -> "Budget":
        """Validate the topology and budget and list the decision edges.

        Args:
            adjacency: ``(n, n)`` 0/1 array or sparse matrix, ``adjacency[i, j] = 1`` when j
                can send to i. It is a pattern: any non-zero entry is a link (weights are
                dropped with a :class:`~rhcast.errors.PatternWarning`) and the diagonal
                (self-loops) is ignored.
            mu: budget per node (scalar or length ``n``), > 0.
            kind: ``"receiver"``, ``"sender"`` or ``"link"``.
            omega_min: lower bound on every edge rate (>= 0).

        Raises:
            ConfigError: bad ``adjacency``, ``mu``, ``kind`` or ``omega_min`` (names the field).
        """
        if kind not in BUDGETS:
            raise ConfigError(f"budget must be one of {', '.join(BUDGETS)}; got {kind!r}")
        Ad = adjacency_pattern(adjacency)
        n = Ad.shape[0]
        rows, cols = np.nonzero(Ad)
        if np.ndim(mu) == 0:
            try:
                mu_arr = np.full(n, float(mu))
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"mu must be a number > 0 or a length-n vector of them; got {mu!r}") from exc
        else:
            mu_arr = np.asarray(mu, dtype=np.float64)
        if mu_arr.shape != (n,):
            raise ConfigError(f"mu must be a scalar or have length n = {n}; got shape {mu_arr.shape}")
        bad = ~np.isfinite(mu_arr) | (mu_arr <= 0)
        if bad.any():
            raise ConfigError(f"mu must be finite and > 0 for every node; got {entries('mu', mu_arr, bad)}")
        if not (np.isfinite(omega_min) and omega_min >= 0):
            raise ConfigError(f"omega_min must be a finite number >= 0; got {omega_min!r}")
        pair = np.full(rows.size, -1, dtype=np.int64)
        if kind == "link":
            if not np.array_equal(Ad, Ad.T):
                raise ConfigError("budget 'link' needs a symmetric adjacency (omega_ij = omega_ji)")
            index = {(int(i), int(j)): e for e, (i, j) in enumerate(zip(rows, cols))}
            pair = np.array([index[(int(j), int(i))] for i, j in zip(rows, cols)], dtype=np.int64)
        budget = cls(kind=kind, n=n, rows=rows.astype(np.int64), cols=cols.astype(np.int64), mu=mu_arr,
                     omega_min=float(omega_min), omega_max=float(mu_arr.max()), pair=pair)
        budget._check_omega_min()
        return budget

    # ------------------------------------------------------------------ structure
    @property
    def n_edges(self) -> int:
        """Number of decision edges."""
        return int(self.rows.size)

    def _groups(self) -> np.ndarray:
        """Node whose budget each edge draws on (receiver i, or sender j)."""
        return self.cols if self.kind == "sender" else self.rows

    def _degree(self) -> np.ndarray:
        return np.bincount(self._groups(), minlength=self.n)

    def _check_omega_min(self) -> None:
        deg = self._degree()
        need = self.omega_min * deg
        bad = np.flatnonzero((deg > 0) & (need > self.mu * (1 + 1e-12)))
        if bad.size:
            i = int(bad[0])
            raise ConfigError(
                f"omega_min = {self.omega_min:g} is infeasible: node {i} has {deg[i]} edges in its "
                f"{self.kind} budget mu = {self.mu[i]:g}; need omega_min <= mu_i / degree_i"
            )

    def incidence(self) -> sp.csr_matrix:
        """``(n, E)`` 0/1 matrix: row v sums the edges drawing on node v's budget."""
        g = self._groups()
        return sp.csr_matrix((np.ones(self.n_edges), (g, np.arange(self.n_edges))), shape=(self.n, self.n_edges))

    def constrained_nodes(self) -> np.ndarray:
        """Nodes whose budget row is a constraint (those with at least one edge)."""
        return np.flatnonzero(self._degree() > 0)

    def cvxpy_constraints(self, omega) -> list:
        """The constraints of U on a cvxpy variable ``omega`` of length ``E``."""
        import cvxpy as cp

        cons = [omega >= self.omega_min, omega <= self.omega_max]
        if self.n_edges == 0:
            return cons
        nodes = self.constrained_nodes()
        B = self.incidence()[nodes]
        if self.kind in ("receiver", "sender"):
            cons.append(B @ omega == self.mu[nodes])
        else:
            cons.append(B @ omega <= self.mu[nodes])
            fwd = np.flatnonzero(np.arange(self.n_edges) < self.pair)
            if fwd.size:
                cons.append(omega[fwd] == omega[self.pair[fwd]])
        return cons

    # ------------------------------------------------------------------ points of U
    def to_matrix(self, omega: np.ndarray) -> np.ndarray:
        """Dense rate matrix ``W`` (``W[i, j]`` = rate j -> i) from edge rates."""
        W = np.zeros((self.n, self.n))
        W[self.rows, self.cols] = omega
        return W

    def even_split(self) -> np.ndarray:
        """The open-loop law: every budget split evenly over its edges (a point of U)."""
        deg = self._degree()
        if self.n_edges == 0:
            return np.zeros(0)
        if self.kind == "link":
            share = self.mu / np.maximum(deg, 1)
            return np.minimum(share[self.rows], share[self.cols])
        g = self._groups()
        return self.mu[g] / deg[g]

    def auxiliary(self, informed: np.ndarray) -> np.ndarray:
        """The auxiliary (fallback) law: budgets go to links from informed to uninformed nodes.

        Edges that carry no such link get ``omega_min``; a budget with no such link is split
        evenly. The result is a point of U.
        """
        x = np.asarray(informed, dtype=bool)
        if self.n_edges == 0:
            return np.zeros(0)
        useful = x[self.cols] & ~x[self.rows]
        if self.kind == "link":
            useful = useful | useful[self.pair]
            return self.repair(np.where(useful, self.omega_max, self.omega_min))
        g = self._groups()
        deg = self._degree()
        cnt = np.bincount(g, weights=useful, minlength=self.n)
        rest = self.mu - self.omega_min * (deg - cnt)
        w = np.where(useful, rest[g] / np.maximum(cnt[g], 1), self.omega_min)
        even = self.even_split()
        return np.where(cnt[g] > 0, w, even)

    def repair(self, omega: np.ndarray) -> np.ndarray:
        """Map a solver's near-feasible point onto U (removes ~1e-9 solver residuals).

        Clips to the bounds, then rescales each budget row to its equality (``receiver``,
        ``sender``) or symmetrises and scales down rows over budget (``link``).
        """
        w = np.clip(np.asarray(omega, dtype=np.float64), self.omega_min, self.omega_max)
        if self.n_edges == 0:
            return w
        if self.kind == "link":
            # symmetrise, then shrink the excess over omega_min of every row over budget
            # (an edge shrinks by the tighter of its two endpoints, so symmetry is kept)
            w = 0.5 * (w + w[self.pair])
            excess = w - self.omega_min
            tot = np.bincount(self.rows, weights=excess, minlength=self.n)
            room = self.mu - self.omega_min * self._degree()
            f = np.where(tot > room, room / np.maximum(tot, 1e-300), 1.0)
            return self.omega_min + excess * np.minimum(f[self.rows], f[self.cols])
        g = self._groups()
        for _ in range(3):  # rescale, re-clip; converges at once unless a bound is active
            tot = np.bincount(g, weights=w, minlength=self.n)
            w = np.clip(w * (self.mu[g] / np.maximum(tot[g], 1e-300)), self.omega_min, self.omega_max)
        return w

    def violation(self, omega: np.ndarray) -> float:
        """Largest violation of any constraint of U at ``omega`` (0 inside U)."""
        w = np.asarray(omega, dtype=np.float64)
        if self.n_edges == 0:
            return 0.0
        v = max(0.0, float(np.max(self.omega_min - w)), float(np.max(w - self.omega_max)))
        nodes = self.constrained_nodes()
        tot = np.bincount(self._groups(), weights=w, minlength=self.n)[nodes]
        if self.kind == "link":
            v = max(v, float(np.max(tot - self.mu[nodes], initial=0.0)), float(np.max(np.abs(w - w[self.pair]))))
        else:
            v = max(v, float(np.max(np.abs(tot - self.mu[nodes]))))
        return v
