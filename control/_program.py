"""The controller's convex subproblem on one edge list, compiled once (cvxpy Parameters, DPP).

A :class:`Program` holds the cvxpy problem of one step over a fixed list of decision edges:
the budget set U, the slack, and either the one-hop constraint (convex, solved once) or the
linearised constraint with its trust region (sequential convex programming). Everything
that changes from step to step is a Parameter, so a step re-solves through cvxpy's cached
canonicalisation instead of recompiling (~1 s at n = 100).

Two kinds (see docs/controller.md section 10):

- *fixed*: U with constant bounds on the controller's own graph (``topology=None``);
- *parametric*: U on a superset edge list with per-edge lower / upper bounds and the
  budget rows' right-hand sides as Parameters, so the candidate links and their caps
  (:class:`~rhcast.control.Topology`) can change at every step without recompiling.

With the default cost ``sum omega^2`` the SCP subproblem is a QP that
:class:`DirectProgram` assembles and solves without cvxpy (:mod:`rhcast.control._qp`);
:class:`Program` remains for user costs and for ``onehop``. Both pose the same linearised
rows (:class:`Linearization`, on the pattern of :meth:`_Base.pattern_mask`).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Callable

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import shortest_path

from rhcast.comms import _jit
from rhcast.comms.closure_sensitivity import q_upper_jacobian_on_edges, q_upper_on_edges
from rhcast.control._qp import solve_qp
from rhcast.control.budget import Budget
from rhcast.control.predictors import PREDICTORS, onehop_q, predict_q
from rhcast.errors import ConfigError

__all__ = ["Program", "DirectProgram", "Linearization", "resolve_hops"]

#: Entries per block of the linearised constraint (see :meth:`Program._linear_part`).
_BLOCK = 256
#: Longest pattern the fixed program compiles as one product.
_FIXED_SINGLE = 8192

#: With a ``link`` budget, the ``rmc`` predictor and the direct QP, the
#: Jacobian has one tangent column per link pair (seeded with ``e_ij + e_ji``, the direction
#: of the one decision ``omega_ij = omega_ji``), carried by the pair's first edge, the
#: reverse edge's column 0 (docs/controller.md, "One tangent column per link pair").
#: ``RHCAST_PAIR_COLUMNS=0`` in the environment turns it off (the per-direction columns).
PAIR_COLUMNS = os.environ.get("RHCAST_PAIR_COLUMNS", "1") != "0"


def resolve_hops(jacobian_hops, n: int, n_edges: int) -> int | None:
    """The hop count of the Jacobian pattern (``None``: dense) for ``jacobian_hops``.

    ``"auto"`` is dense for small problems (``n * E <= 4000``) and 2 hops otherwise:
    measured on the 100-node paper cell, 2 hops give the dense model's cost and slack to
    0.05 % at 2/3 of its solve time; 1 hop leaves 5 % more slack.
    """
    if jacobian_hops == "auto":
        return None if n * n_edges <= 4000 else 2
    return jacobian_hops


def hop_mask(n: int, rows: np.ndarray, cols: np.ndarray, hops: int | None, on: np.ndarray | None = None) -> np.ndarray:
    """``(n, E)`` entries ``(i, e)`` whose edge's receiver is within ``hops - 1`` hops upstream of ``i``.

    Hops are counted along the edges ``on`` (default all); ``hops = None`` keeps every entry.
    """
    E = rows.size
    if hops is None:
        return np.ones((n, E), dtype=bool)
    on = np.ones(E, dtype=bool) if on is None else on
    if hops <= 2:
        # 0 hops: the receiver itself; 1 hop: also the receivers of the edges leaving it.
        # (Built as the (E, n) array transposed, the layout of the general case below.)
        near = np.zeros((n, n), dtype=bool)  # near[a, b]: b within hops - 1 of a
        np.fill_diagonal(near, True)
        if hops == 2:
            near[cols[on], rows[on]] = True
        return near[rows].T
    G = sp.csr_matrix((np.ones(int(on.sum())), (cols[on], rows[on])), shape=(n, n))  # j -> i
    dist = shortest_path(G, directed=True, unweighted=True)  # dist[a, b]: hops a -> b
    return (dist[rows, :] <= hops - 1).T


def _reached(x: np.ndarray, rows: np.ndarray, cols: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Nodes reachable from the nodes ``x`` along edges of positive rate (``x`` included).

    From the informed nodes: the predictors' state of any other node stays at its initial
    value over the horizon, so the derivative of every ``q`` with respect to an edge leaving
    such a node is 0 (exactly: the chain never enters a state in which it is informed; the
    closure's terms of that edge stay 0). From the receivers of the other edges: no ``q``
    outside depends on their rates.
    """
    reach = x.copy()
    on = omega > 0
    while True:
        new = on & reach[cols] & ~reach[rows]
        if not new.any():
            return reach
        reach[rows[new]] = True


@dataclass(frozen=True)
class Linearization:
    """The linearised constraint rows of one SCP subproblem: ``jac @ w + offset <= s``.

    Attributes:
        center: ``(E,)`` the iterate the rows are linearised at (trust-region centre).
        rows: ``(k,)`` constraint row of each linearised row (a node for ``per-node``, 0 for
            ``network``); rows not listed are not in the model.
        jac: ``(k, E)`` the Jacobian rows, zero off the pattern.
        offset: ``(k,)`` ``q_r - b_r - jac[r] @ center``.
    """

    center: np.ndarray
    rows: np.ndarray
    jac: np.ndarray
    offset: np.ndarray

    def value(self, w: np.ndarray) -> np.ndarray:
        """The rows' values ``jac @ w + offset`` (positive: slack needed)."""
        return self.jac @ w + self.offset

    def shifted(self, d) -> "Linearization":
        """The same rows with ``d`` added to the offsets (a margin, or a correction)."""
        return Linearization(center=self.center, rows=self.rows, jac=self.jac, offset=self.offset + d)


class _Base:
    """What both subproblem kinds share: the edge list, the warm start, the Jacobian pattern."""

    direct = False

    def _setup(self, budget: Budget, predictor: str, constraint: str, dt: float, jacobian_hops) -> None:
        self.budget = budget
        self.predictor = predictor
        self.constraint = constraint
        self.dt = dt
        self.n = budget.n
        self.hops = resolve_hops(jacobian_hops, budget.n, budget.n_edges)
        self.last_omega: np.ndarray | None = None
        self.edges = np.column_stack([budget.rows, budget.cols]).astype(np.int64)
        self.edges.setflags(write=False)
        self._mask_key: bytes | None = None
        self._mask: np.ndarray | None = None

    def pattern_mask(self, bud: Budget) -> np.ndarray:
        """``(n, E)`` Jacobian entries kept in the per-node subproblem for ``bud``'s active edges.

        ``q_i`` depends on every edge upstream of ``i``, but over one horizon the influence
        of an edge falls off like ``(omega dt)^h / h!`` with its hop distance ``h``. A dense
        ``n x E`` block makes the interior-point KKT systems dense, so for large problems
        only edges whose receiver is within ``jacobian_hops - 1`` hops upstream of ``i`` are
        kept, the hops counted along the edges that may carry a rate. The truncation only
        changes the local model: every iterate is judged with the full predictor, and the
        trust region and the acceptance test absorb the difference.
        """
        act = bud.active
        pairs = self._pair_columns(bud)
        key = act.tobytes() + bytes([pairs])
        if key != self._mask_key:
            if self.hops is None:  # every row keeps every active column: one row, repeated below
                m = act[None, :].copy()
            else:
                m = hop_mask(self.n, bud.rows, bud.cols, self.hops, act)
                m[:, ~act] = False
            if pairs:  # the pair's column (on its first edge) keeps either direction's rows
                lead = np.flatnonzero(np.arange(bud.n_edges) < bud.pair)
                m[:, lead] |= m[:, bud.pair[lead]]
            if self.hops is None:
                m = np.repeat(m, self.n, axis=0)
            self._mask, self._mask_key = m, key
        return self._mask

    def _pair_columns(self, bud: Budget) -> bool:
        """Whether the Jacobian has one column per link pair (see :data:`PAIR_COLUMNS`)."""
        return PAIR_COLUMNS and self.direct and self.predictor == "rmc" and bud.kind == "link"

    def predict(self, bud: Budget, omega: np.ndarray, x: np.ndarray, *, jacobian: bool = True):
        """``(q, J)`` of the predictor at ``omega`` (``J`` is None for ``onehop`` or ``jacobian=False``).

        On a capped budget the predictor only sees the edges that may carry a rate; the
        Jacobian columns of the others are 0 (their rates are pinned to 0).
        """
        if self.predictor == "rmc":
            if jacobian:
                return self._rmc_jacobian(bud, omega, x)
            # straight from the edge list (the same q as through W, bit for bit)
            q = q_upper_on_edges(self.n, bud.rows, bud.cols, omega, x, self.dt)
            if q is not None:
                return q, None
        W = bud.to_matrix(omega)
        if self.predictor == "onehop":
            return onehop_q(W, x, self.dt), None
        if not jacobian:
            return predict_q(self.predictor, W, x, self.dt), None
        cols, rows = self._live(bud, omega, x)
        if cols.size == bud.n_edges and rows.size == self.n - int(x.sum()):
            return PREDICTORS[self.predictor](W, x, self.dt, bud.rows, bud.cols)
        q, Ja = PREDICTORS[self.predictor](W, x, self.dt, bud.rows[cols], bud.cols[cols], nodes=rows)
        J = np.zeros((self.n, bud.n_edges))
        J[np.ix_(rows, cols)] = Ja
        return q, J

    def _live(self, bud: Budget, omega: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The edges with a nonzero Jacobian column and the nodes with a nonzero row.

        Only edges whose sender can be informed within the horizon (along positive rates)
        and whose receiver is uninformed have a nonzero column, and only their receivers and
        the nodes downstream of them along positive rates a nonzero row: the rest of the
        Jacobian is exactly 0 and is not computed.
        """
        kern = _jit.kernel("rmc_live")
        if kern is not None:  # the same sets, compiled
            return kern(bud.rows, bud.cols, omega, bud.active, x)
        reach = _reached(x, bud.rows, bud.cols, omega)
        cols = np.flatnonzero(bud.active & reach[bud.cols] & ~x[bud.rows])
        seed = np.zeros(self.n, dtype=bool)
        seed[bud.rows[cols]] = True
        rows = np.flatnonzero(_reached(seed, bud.rows, bud.cols, omega) & ~x)
        return cols, rows

    def _rmc_jacobian(self, bud: Budget, omega: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(q, J)`` of the ``rmc`` predictor from the edge list (no rate matrix).

        The Jacobian of :func:`~rhcast.comms.closure_sensitivity.q_upper_jacobian` on the
        live columns and rows (:meth:`_live`), by its edge-list form (the same numbers).
        With pair columns the column id of an edge is its pair's first edge: ``J[:, lead]``
        is the derivative along ``e_lead + e_reverse``, ``J[:, reverse] = 0``, so the QP's
        pair sum is that derivative.
        """
        cols, rows = self._live(bud, omega, x)
        J = np.zeros((self.n, bud.n_edges))
        if self._pair_columns(bud):
            lead = np.minimum(cols, bud.pair[cols])
            q, Jp = q_upper_jacobian_on_edges(self.n, bud.rows, bud.cols, omega, x, self.dt, bud.rows[cols],
                                              bud.cols[cols], nodes=rows, columns=lead)
            J[rows, : Jp.shape[1]] = Jp
            return q, J
        # (all rows and columns live: the same passes as without ``nodes``, the same numbers)
        q, Ja = q_upper_jacobian_on_edges(self.n, bud.rows, bud.cols, omega, x, self.dt, bud.rows[cols],
                                          bud.cols[cols], nodes=rows)
        J[np.ix_(rows, cols)] = Ja
        return q, J


class DirectProgram(_Base):
    """The SCP subproblem with the cost ``sum omega^2``, built and solved per call (no compile).

    Args:
        budget: the (uncapped) budget on the edge list.
        predictor, constraint, dt, slack_weight, jacobian_hops: the controller's settings.
    """

    direct = True
    problem = None
    compiled = False

    def __init__(self, budget: Budget, *, predictor: str, constraint: str, dt: float, slack_weight: float,
                 jacobian_hops):
        self._setup(budget, predictor, constraint, dt, jacobian_hops)
        self.slack_weight = slack_weight

    def set_bounds(self, capped: Budget) -> None:
        """Nothing to load: the capped budget is passed to every solve."""

    def cost(self, omega: np.ndarray) -> float:
        """Control cost ``sum omega^2`` at ``omega``."""
        return float(np.dot(omega, omega))

    def solve_linearized(self, bud: Budget, lin: Linearization, radius: float) -> tuple[np.ndarray | None, str]:
        """Solve the subproblem of ``lin`` inside the trust radius; the solution on U, or ``None`` and why."""
        return solve_qp(bud, lin.center, radius, lin.jac, lin.offset, self.slack_weight)


class Program(_Base):
    """The compiled subproblem of one edge list.

    Args:
        budget: the (uncapped) budget on the edge list.
        parametric: per-edge bounds and budget rows as Parameters (set with :meth:`set_bounds`).
        predictor, constraint, dt, cost_fn, slack_weight, solver, jacobian_hops,
        trust_radius: the controller's settings.

    Attributes:
        last_omega: the last accepted rates on this edge list (warm start), or ``None``.
    """

    def __init__(self, budget: Budget, *, parametric: bool, predictor: str, constraint: str, dt: float,
                 cost_fn: Callable, slack_weight: float, solver: str, jacobian_hops, trust_radius: float):
        self._setup(budget, predictor, constraint, dt, jacobian_hops)
        self.parametric = parametric
        self.solver = solver
        self.jacobian_hops = jacobian_hops
        self.trust_radius = trust_radius
        self._build(cost_fn, slack_weight)

    # ------------------------------------------------------------------ set-up
    def _build(self, cost_fn, slack_weight) -> None:
        bud = self.budget
        E = bud.n_edges
        K = self.n if self.constraint == "per-node" else 1
        if E == 0:  # no links: nothing to decide, every step returns at once
            self.problem = None
            return
        self.omega = cp.Variable(E, name="omega")
        self.slack = cp.Variable(K, nonneg=True, name="slack")
        cost_expr = cost_fn(self.omega)
        self.eval_param = cp.Parameter(E, name="omega_eval")
        self.cost_eval = cost_fn(self.eval_param)
        objective = cp.Minimize(cost_expr + slack_weight * cp.sum(self.slack))
        if self.parametric:
            self.lower = cp.Parameter(E, nonneg=True, name="lower")
            self.upper = cp.Parameter(E, nonneg=True, name="upper")
            # link rows are inequalities against the constant mu: no right-hand side to change
            self.total = (None if bud.kind == "link" else
                          cp.Parameter(bud.constrained_nodes().size, nonneg=True, name="total"))
            U = bud.cvxpy_constraints(self.omega, lower=self.lower, upper=self.upper, total=self.total)
        else:
            U = bud.cvxpy_constraints(self.omega)
        if self.predictor == "onehop":
            # q_i = exp(-dt * sum of informed in-neighbour rates): convex, one solve. The mask
            # is a vector over edges so the problem data keep the graph's sparsity.
            self.mask = cp.Parameter(E, nonneg=True, name="informed_mask")
            self.rhs = cp.Parameter(K, name="rhs")
            R = sp.csr_matrix((np.ones(E), (bud.rows, np.arange(E))), shape=(self.n, E))
            if self.parametric and E > _BLOCK:  # blocks, for the reason given in _linear_part
                informed_in = cp.sum([R[:, lo:lo + _BLOCK] @ cp.multiply(self.mask[lo:lo + _BLOCK],
                                                                         self.omega[lo:lo + _BLOCK])
                                      for lo in range(0, E, _BLOCK)])
            else:
                informed_in = R @ cp.multiply(self.mask, self.omega)
            expo = cp.exp(-self.dt * informed_in)
            lhs = expo if K == self.n else cp.sum(expo, keepdims=True)
            cons = U + [lhs <= self.rhs + self.slack]
        else:
            # linearised constraint J omega + offset <= slack, with J on a fixed sparsity
            # pattern (see jacobian_pattern) held as a parameter vector
            self.pat_rows, self.pat_edges = self.jacobian_pattern(K)
            self._pos = -np.ones((K, E), dtype=np.int64)  # (row, edge) -> position in the pattern
            self._pos[self.pat_rows, self.pat_edges] = np.arange(self.pat_rows.size)
            P = self.pat_rows.size
            S = sp.csr_matrix((np.ones(P), (self.pat_rows, np.arange(P))), shape=(K, P))
            self.jac = cp.Parameter(P, name="jacobian")
            self.offset = cp.Parameter(K, name="offset")
            self.center = cp.Parameter(E, name="center")
            self.radius = cp.Parameter(nonneg=True, name="radius")
            lin = self._linear_part(S)
            cons = U + [lin + self.offset <= self.slack,
                        self.omega - self.center <= self.radius,
                        self.center - self.omega <= self.radius]
        self.problem = cp.Problem(objective, cons)
        if not self.problem.is_dcp(dpp=True):
            raise ConfigError("cost must be convex in omega (a DCP cvxpy expression)")

    def _linear_part(self, S: sp.csr_matrix) -> cp.Expression:
        """``S @ (jac * omega[pat_edges])``, in blocks when the pattern is long.

        cvxpy's COO backend stacks one slice per parameter entry for an elementwise
        parameter-variable product, so one product over P entries costs O(P^2) time and
        memory to compile (an index array of P^2 entries: 1.5 GB and 3-7 s at P = 13 500).
        Blocks of :data:`_BLOCK` entries cost O(P * _BLOCK) (0.4 s CPU for the whole compile
        at P = 13 500). The fixed program keeps the single product up to
        :data:`_FIXED_SINGLE` entries, so fixed-graph results stay bit for bit what they
        were (the paper's 100-node graphs have P <= ~5000).
        """
        P = self.pat_rows.size
        if P <= (_BLOCK if self.parametric else _FIXED_SINGLE):
            return S @ cp.multiply(self.jac, self.omega[self.pat_edges])
        parts = []
        for lo in range(0, P, _BLOCK):
            blk = slice(lo, min(lo + _BLOCK, P))
            parts.append(S[:, blk] @ cp.multiply(self.jac[blk], self.omega[self.pat_edges[blk]]))
        return cp.sum(parts) if len(parts) > 1 else parts[0]

    def compile(self) -> None:
        """Compile the DPP problem once, so every step re-solves through the same cached path.

        cvxpy's very first solve builds the parameter map and its floating-point result can
        differ (by ~1e-14) from later re-solves; compiling here makes a step's result depend
        only on its inputs, so runs are bit-for-bit reproducible on a reused controller.
        """
        if self.problem is None:
            return
        # cvxpy's COO canonicalisation backend (cvxpy >= 1.8) compiles these parameter-heavy problems ~8x
        # faster than the default (n = 100: 1 s instead of 8 s) with identical results
        self.backend = "COO"
        for p in self.problem.parameters():
            p.value = np.zeros(p.shape)
        if self.predictor == "onehop":
            self.rhs.value = np.ones(self.rhs.shape)
        else:
            # parametric: bounds are 0 here, so the centre must be too for a feasible solve
            self.center.value = np.zeros(self.budget.n_edges) if self.parametric else self.budget.even_split()
            self.radius.value = self.trust_radius
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.problem.solve(solver=self.solver, canon_backend=self.backend)
        except cp.SolverError as exc:
            if "not installed" in str(exc):
                raise ConfigError(f"solver {self.solver!r} is not available: {exc}") from exc

    def jacobian_pattern(self, K: int) -> tuple[np.ndarray, np.ndarray]:
        """Entries ``(constraint row, edge)`` of the Jacobian compiled into the subproblem.

        The pattern of :meth:`pattern_mask` with every edge counted (on a superset edge list
        the hops are counted on the superset graph, which contains the pattern of any of its
        candidate subgraphs); the network form has one dense row.
        """
        bud = self.budget
        E = bud.n_edges
        if K == 1:
            return np.zeros(E, dtype=np.int64), np.arange(E)
        i_idx, e_idx = np.nonzero(hop_mask(self.n, bud.rows, bud.cols, self.hops))
        return i_idx.astype(np.int64), e_idx.astype(np.int64)

    # ------------------------------------------------------------------ per step
    def set_bounds(self, capped: Budget) -> None:
        """Load a :meth:`Budget.capped` budget (same edge list) into the bound Parameters."""
        if self.problem is None:
            return
        self.lower.value = capped.lower
        self.upper.value = capped.upper
        if capped.kind != "link":  # link rows are inequalities against the constant mu
            self.total.value = capped.total[capped.constrained_nodes()]

    def cost(self, omega: np.ndarray) -> float:
        """Control cost at ``omega``."""
        if omega.size == 0:
            return 0.0
        self.eval_param.value = omega
        return float(self.cost_eval.value)

    def solve_linearized(self, bud: Budget, lin: Linearization, radius: float) -> tuple[np.ndarray | None, str]:
        """Load ``lin`` and the radius into the Parameters and solve (see :meth:`solve`).

        Rows of the compiled pattern that ``lin`` does not list get offset -1 (never binding).
        """
        K = self.offset.size
        jv = np.zeros(self.pat_rows.size)
        rr, ee = np.nonzero(lin.jac)
        at = self._pos[lin.rows[rr], ee]
        ok = at >= 0  # always: the compiled pattern contains every step's pattern
        jv[at[ok]] = lin.jac[rr[ok], ee[ok]]
        offset = np.full(K, -1.0)
        offset[lin.rows] = lin.offset
        self.jac.value = jv
        self.offset.value = offset
        self.center.value = lin.center
        self.radius.value = radius
        return self.solve(bud)

    def solve(self, bud: Budget) -> tuple[np.ndarray | None, str]:
        """Solve the loaded subproblem; the solution repaired onto ``bud``'s U, or ``None`` and why."""
        try:
            with warnings.catch_warnings():  # an inaccurate solve is reported in the message
                warnings.simplefilter("ignore")
                self.problem.solve(solver=self.solver, canon_backend=self.backend)
        except (cp.SolverError, ValueError, ArithmeticError) as exc:  # solver failure is a status
            return None, f"solver error: {exc}"
        status = self.problem.status
        w = self.omega.value
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or w is None or not np.all(np.isfinite(w)):
            return None, f"solver status {status}"
        return bud.repair(w), status
