"""The controller's convex subproblem on one edge list, compiled once (cvxpy Parameters, DPP).

A :class:`Program` holds the cvxpy problem of one step over a fixed list of decision edges:
the budget set U, the slack, and either the one-hop constraint (convex, solved once) or the
linearised constraint with its trust region (sequential convex programming). Everything
that changes from step to step is a Parameter, so a step re-solves through cvxpy's cached
canonicalisation instead of recompiling (~1 s at n = 100).

Two kinds (see docs/controller-topology.md):

- *fixed*: U with constant bounds on the controller's own graph (``topology=None``);
- *parametric*: U on a superset edge list with per-edge lower / upper bounds and the
  budget rows' right-hand sides as Parameters, so the candidate links and their caps
  (:class:`~rhcast.control.Topology`) can change at every step without recompiling.
"""

from __future__ import annotations

import warnings
from typing import Callable

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import shortest_path

from rhcast.control.budget import Budget
from rhcast.control.predictors import PREDICTORS, onehop_q
from rhcast.errors import ConfigError

__all__ = ["Program"]

#: Entries per block of the linearised constraint (see :meth:`Program._linear_part`).
_BLOCK = 256
#: Longest pattern the fixed program compiles as one product.
_FIXED_SINGLE = 8192


class Program:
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
        self.budget = budget
        self.parametric = parametric
        self.predictor = predictor
        self.constraint = constraint
        self.dt = dt
        self.n = budget.n
        self.solver = solver
        self.jacobian_hops = jacobian_hops
        self.trust_radius = trust_radius
        self.last_omega: np.ndarray | None = None
        self.edges = np.column_stack([budget.rows, budget.cols]).astype(np.int64)
        self.edges.setflags(write=False)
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
        """Entries ``(constraint row, edge)`` of the Jacobian kept in the convex subproblem.

        ``q_i`` depends on every edge upstream of ``i``, but over one horizon the influence
        of an edge falls off like ``(omega dt)^h / h!`` with its hop distance ``h``. A dense
        ``n x E`` block makes the interior-point KKT systems dense, so for large problems
        only edges whose receiver is within ``jacobian_hops - 1`` hops upstream of ``i`` are
        kept. The truncation only changes the local model: every iterate is judged with the
        full predictor, and the trust region and the acceptance test absorb the difference.
        (On a superset edge list the hops are counted on the superset graph, a superset of
        the pattern any candidate subgraph needs.)
        """
        bud = self.budget
        E = bud.n_edges
        if K == 1:
            return np.zeros(E, dtype=np.int64), np.arange(E)
        hops = self.jacobian_hops
        if hops == "auto":
            # measured on the 100-node paper cell: 2 hops give the dense model's cost and
            # slack to 0.05 % at 2/3 of its solve time; 1 hop leaves 5 % more slack
            hops = None if self.n * E <= 4000 else 2
        if hops is None:
            return np.repeat(np.arange(self.n), E), np.tile(np.arange(E), self.n)
        G = sp.csr_matrix((np.ones(E), (bud.cols, bud.rows)), shape=(self.n, self.n))  # j -> i
        dist = shortest_path(G, directed=True, unweighted=True)  # dist[a, b]: hops a -> b
        near = dist[bud.rows, :] <= hops - 1  # (E, n): edge e's receiver reaches node i
        e_idx, i_idx = np.nonzero(near)
        order = np.lexsort((e_idx, i_idx))
        return i_idx[order].astype(np.int64), e_idx[order].astype(np.int64)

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

    def predict(self, bud: Budget, omega: np.ndarray, x: np.ndarray):
        """``(q, J)`` of the predictor at ``omega`` (``J`` is None for ``onehop``).

        On a capped budget the predictor only sees the edges that may carry a rate; the
        Jacobian columns of the others are 0 (their rates are pinned to 0).
        """
        W = bud.to_matrix(omega)
        if self.predictor == "onehop":
            return onehop_q(W, x, self.dt), None
        if not bud.is_capped:
            return PREDICTORS[self.predictor](W, x, self.dt, bud.rows, bud.cols)
        act = np.flatnonzero(bud.active)
        q, Ja = PREDICTORS[self.predictor](W, x, self.dt, bud.rows[act], bud.cols[act])
        J = np.zeros((Ja.shape[0], bud.n_edges))
        J[:, act] = Ja
        return q, J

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
