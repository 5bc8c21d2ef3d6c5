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

**Per-edge caps** (a moving team, see docs/controller.md section 10): :meth:`Budget.capped`
returns the same model on the same edge list with an upper bound ``c_e`` per edge (0 for
an edge that is not a candidate now). Then

- ``omega_e <= ub_e = min(c_e, mu_max)``; for ``link`` the symmetric cap
  ``ub_ij = ub_ji = min(c_ij, c_ji, mu_max)`` (a direction that is not listed caps both at 0);
- ``receiver`` / ``sender``: the equality becomes ``sum = T_v = min(mu_v, sum of the caps of
  v's edges)``: a node whose links cannot carry its budget spends what they can carry;
- ``link``: ``sum_j omega_ij <= mu_i`` as before;
- ``omega_e >= lb_e = min(omega_min, ub_e, T_v / d_v)`` with ``d_v`` the number of v's
  edges with a positive cap (for ``link``, the tighter of both endpoints with ``T = mu``),
  so the lower bounds never make U empty when many links appear at once.

Every point this module produces (:meth:`even_split`, :meth:`auxiliary`, :meth:`repair`)
lies in the capped set, and is exactly 0 on edges with cap 0.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from rhcast.comms import _jit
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
        lower, upper: ``(E,)`` per-edge bounds of a :meth:`capped` budget (``None``: the
            scalars ``omega_min`` and ``omega_max`` apply).
        total: ``(n,)`` right-hand side of each budget row of a :meth:`capped` budget
            (``None``: ``mu``).
    """

    kind: str
    n: int
    rows: np.ndarray
    cols: np.ndarray
    mu: np.ndarray
    omega_min: float
    omega_max: float
    pair: np.ndarray
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    total: np.ndarray | None = None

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
            # the edges are in row-major order, so their codes i * n + j are sorted: the
            # reverse edge (j, i) of each is found by a binary search
            code = rows.astype(np.int64) * n + cols
            pair = np.searchsorted(code, cols.astype(np.int64) * n + rows).astype(np.int64)
        budget = cls(kind=kind, n=n, rows=rows.astype(np.int64), cols=cols.astype(np.int64), mu=mu_arr,
                     omega_min=float(omega_min), omega_max=float(mu_arr.max()), pair=pair)
        budget._check_omega_min()
        return budget

    @classmethod
    def on_edges(cls, n: int, rows, cols, *, mu, kind: str = "receiver") -> "Budget":
        """The budget on the edge list ``cols[e] -> rows[e]`` (``link`` adds the reverse edges).

        Built with ``omega_min = 0``: per-edge lower bounds come with :meth:`capped`.
        """
        P = np.zeros((n, n), dtype=bool)
        P[np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)] = True
        if kind == "link":
            P |= P.T
        np.fill_diagonal(P, False)
        return cls.build(P, mu=mu, kind=kind)

    def capped(self, caps: np.ndarray, omega_min: float = 0.0) -> "Budget":
        """This budget with per-edge upper bounds ``caps`` (``(E,)``, >= 0; 0 = not a candidate).

        See the module docstring for the capped set. ``omega_min`` is the lower bound
        wished on every candidate edge; it is reduced where a cap or a node's degree
        requires.

        Raises:
            ConfigError: ``caps`` of the wrong length, negative or NaN.
        """
        c = np.asarray(caps, dtype=np.float64)
        if c.shape != (self.n_edges,) or np.any(np.isnan(c)) or np.any(c < 0):
            raise ConfigError(f"caps must be {self.n_edges} non-negative numbers, one per edge; got shape {c.shape}")
        ub = np.minimum(c, self.omega_max)
        if self.kind == "link" and ub.size:
            ub = np.minimum(ub, ub[self.pair])
        on = ub > 0
        g = self._groups()
        deg = np.bincount(g, weights=on, minlength=self.n)
        if self.kind == "link":
            total = self.mu.copy()
            share = self.mu / np.maximum(deg, 1)
            room = np.minimum(share[self.rows], share[self.cols])
        else:
            total = np.minimum(self.mu, np.bincount(g, weights=ub, minlength=self.n))
            room = (total / np.maximum(deg, 1))[g]
        lb = np.where(on, np.minimum(np.minimum(float(omega_min), ub), room), 0.0)
        return self.with_bounds(lb, ub, total)

    @property
    def is_capped(self) -> bool:
        """True for a budget made by :meth:`capped` (per-edge bounds)."""
        return self.upper is not None

    @functools.cached_property
    def active(self) -> np.ndarray:
        """``(E,)`` edges that may carry a positive rate (upper bound > 0).

        Computed once per budget (a controller asks for it some ten times per decision): the
        same array every time, not to be modified.
        """
        if self.upper is None:
            return np.full(self.n_edges, self.omega_max > 0)
        return self.upper > 0

    @functools.cached_property
    def active_edges(self) -> np.ndarray:
        """``np.flatnonzero(active)``: the indices of the active edges (once per budget, not to be modified)."""
        return np.flatnonzero(self.active)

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

    def cvxpy_constraints(self, omega, *, lower=None, upper=None, total=None) -> list:
        """The constraints of U on a cvxpy variable ``omega`` of length ``E``.

        ``lower``, ``upper`` (length E) and ``total`` (one entry per
        :meth:`constrained_nodes`) replace ``omega_min``, ``omega_max`` and the equality
        right-hand side ``mu`` (``receiver`` / ``sender``); pass cvxpy Parameters to get a
        problem whose caps change without recompiling (see :meth:`capped`).
        """
        cons = [omega >= (self.omega_min if lower is None else lower),
                omega <= (self.omega_max if upper is None else upper)]
        if self.n_edges == 0:
            return cons
        nodes = self.constrained_nodes()
        B = self.incidence()[nodes]
        if self.kind in ("receiver", "sender"):
            cons.append(B @ omega == (self.mu[nodes] if total is None else total))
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
        """The open-loop law: every budget split evenly over its edges (a point of U).

        Capped (:meth:`capped`): each budget row is water-filled over its candidate edges,
        ``omega_e = min(ub_e, lam_v)`` with ``lam_v`` such that the row spends ``T_v``: a
        cap below the even share frees budget for the row's other edges. For ``link`` each
        node's level ``lam_i`` is water-filled the same way and an edge takes
        ``min(lam_i, lam_j, ub_e)``. Without binding caps this is the uncapped even split.
        """
        if self.is_capped:
            return self._even_split_capped()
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
        evenly. The result is a point of U. Capped: the useful edges are water-filled up to
        their caps first, and what they cannot carry goes to the row's other edges.
        """
        x = np.asarray(informed, dtype=bool)
        if self.is_capped:
            return self._auxiliary_capped(x)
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
        ``sender``) or symmetrises and scales down rows over budget (``link``). Capped: a
        row short of ``T_v`` is raised in proportion to each edge's room below its cap, a
        row over it lowered in proportion to the room above its lower bound, so the result
        is in U exactly (up to rounding) whenever U is not empty.
        """
        if self.is_capped:
            return self._repair_capped(np.asarray(omega, dtype=np.float64))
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
        if self.is_capped:
            return self._violation_capped(w)
        v = max(0.0, float(np.max(self.omega_min - w)), float(np.max(w - self.omega_max)))
        nodes = self.constrained_nodes()
        tot = np.bincount(self._groups(), weights=w, minlength=self.n)[nodes]
        if self.kind == "link":
            v = max(v, float(np.max(tot - self.mu[nodes], initial=0.0)), float(np.max(np.abs(w - w[self.pair]))))
        else:
            v = max(v, float(np.max(np.abs(tot - self.mu[nodes]))))
        return v

    # ------------------------------------------------------------------ capped budgets
    def _even_split_capped(self) -> np.ndarray:
        ub, g = self.upper, self._groups()
        if self.n_edges == 0:
            return np.zeros(0)
        if self.kind == "link":
            lam = _levels(g, ub, np.minimum(self.mu, np.bincount(g, weights=ub, minlength=self.n)), self.n)
            return np.maximum(np.minimum(np.minimum(lam[self.rows], lam[self.cols]), ub), self.lower)
        lam = _levels(g, ub, self.total, self.n)
        return np.clip(lam[g], self.lower, ub)

    def _auxiliary_capped(self, x: np.ndarray) -> np.ndarray:
        if self.n_edges == 0:
            return np.zeros(0)
        lb, ub = self.lower, self.upper
        useful = x[self.cols] & ~x[self.rows] & (ub > 0)
        if self.kind == "link":
            useful = useful | useful[self.pair]
            return self._repair_capped(np.where(useful, ub, lb))
        g = self._groups()
        if not useful.any():
            return self._even_split_capped()
        # each row: lower bounds first, then its remaining budget water-filled over the
        # useful edges' room, then whatever they cannot carry over the other edges' room
        rest = self.total - np.bincount(g, weights=lb, minlength=self.n)
        room = ub - lb
        room_u = np.where(useful, room, 0.0)
        first = np.bincount(g, weights=room_u, minlength=self.n)
        put_u = _levels(g, room_u, np.minimum(rest, first), self.n)
        w = lb + np.minimum(room_u, put_u[g])
        left = np.maximum(rest - np.bincount(g, weights=w - lb, minlength=self.n), 0.0)
        room_o = np.where(useful, 0.0, room)
        put_o = _levels(g, room_o, np.minimum(left, np.bincount(g, weights=room_o, minlength=self.n)), self.n)
        w = w + np.minimum(room_o, put_o[g])
        # rows without a useful edge keep the even split, as uncapped
        cnt = np.bincount(g, weights=useful, minlength=self.n)
        return self._repair_capped(np.where(cnt[g] > 0, w, self._even_split_capped()))

    def with_bounds(self, lower: np.ndarray, upper: np.ndarray, total: np.ndarray) -> "Budget":
        """This budget with the per-edge bounds and row totals ``lower``, ``upper``, ``total``
        (trusted: what :meth:`capped` computes, or the compiled ``link_caps`` of a topology).

        The fields are copied directly, without ``dataclasses.replace``'s field-by-field
        rebuild (a controller makes one per decision); cached properties are not carried over.
        """
        out = object.__new__(Budget)
        out.__dict__.update({name: self.__dict__[name] for name in _FIELDS})
        out.__dict__.update(lower=lower, upper=upper, total=total)
        return out

    def _repair_capped(self, w: np.ndarray) -> np.ndarray:
        lb, ub = self.lower, self.upper
        if self.kind == "link":
            kern = _jit.kernel("repair_link_capped")
            if kern is not None:  # the numpy operations below, in one compiled call
                return kern(np.ascontiguousarray(w, dtype=np.float64), lb, ub, self.pair, self.rows, self.cols,
                            self.mu)
        w = np.clip(w, lb, ub)
        if self.n_edges == 0:
            return w
        if self.kind == "link":
            w = 0.5 * (w + w[self.pair])  # the bounds are symmetric, so this stays inside them
            excess = w - lb
            tot = np.bincount(self.rows, weights=excess, minlength=self.n)
            room = self.mu - np.bincount(self.rows, weights=lb, minlength=self.n)
            f = np.where(tot > room, np.maximum(room, 0.0) / np.maximum(tot, 1e-300), 1.0)
            return np.clip(lb + excess * np.minimum(f[self.rows], f[self.cols]), lb, ub)
        g = self._groups()
        gap = self.total - np.bincount(g, weights=w, minlength=self.n)
        up = ub - w
        down = w - lb
        up_tot = np.bincount(g, weights=up, minlength=self.n)
        down_tot = np.bincount(g, weights=down, minlength=self.n)
        raise_by = np.where(gap > 0, np.minimum(gap / np.maximum(up_tot, 1e-300), 1.0), 0.0)
        lower_by = np.where(gap < 0, np.minimum(-gap / np.maximum(down_tot, 1e-300), 1.0), 0.0)
        return np.clip(w + raise_by[g] * up - lower_by[g] * down, lb, ub)

    def _violation_capped(self, w: np.ndarray) -> float:
        v = max(0.0, float(np.max(self.lower - w)), float(np.max(w - self.upper)))
        nodes = self.constrained_nodes()
        tot = np.bincount(self._groups(), weights=w, minlength=self.n)[nodes]
        if self.kind == "link":
            return max(v, float(np.max(tot - self.mu[nodes], initial=0.0)), float(np.max(np.abs(w - w[self.pair]))))
        return max(v, float(np.max(np.abs(tot - self.total[nodes]))))


_FIELDS = tuple(f.name for f in dataclasses.fields(Budget))


def _levels(groups: np.ndarray, caps: np.ndarray, totals: np.ndarray, n: int) -> np.ndarray:
    """Water levels: ``lam_v`` with ``sum_{e in v} min(caps_e, lam_v) = totals_v`` for every group.

    ``totals_v`` must not exceed the sum of the group's caps; a group with no edge (or a
    total of 0) gets level 0. Caps may be ``inf``.
    """
    kern = _jit.kernel("water_levels")
    if kern is not None:  # the loop below, compiled
        return kern(np.ascontiguousarray(groups, dtype=np.int64), np.ascontiguousarray(caps, dtype=np.float64),
                    np.ascontiguousarray(totals, dtype=np.float64), int(n))
    lam = np.zeros(n)
    order = np.lexsort((caps, groups))
    g_sorted, c_sorted = groups[order], caps[order]
    starts = np.searchsorted(g_sorted, np.arange(n))
    ends = np.searchsorted(g_sorted, np.arange(n), side="right")
    for v in np.flatnonzero((ends > starts) & (totals > 0)):
        c = c_sorted[starts[v]:ends[v]]
        k = c.size
        below = 0.0  # sum of the caps already under the level
        lam[v] = c[-1]  # the total equals the sum of the caps: every edge at its cap
        for m in range(k):
            level = (totals[v] - below) / (k - m)
            if level <= c[m]:
                lam[v] = level
                break
            below += c[m]
    return lam
