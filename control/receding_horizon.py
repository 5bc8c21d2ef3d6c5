"""Sampled-data receding-horizon controller of broadcast rates (docs/controller.md, paper eq. 5).

At every sample time ``t_k`` the controller sees the informed state ``X(t_k)`` and picks
edge rates ``omega`` in the budget set U, held on ``[t_k, t_k + dt)``, solving::

    minimise   C(omega) + slack_weight * sum(s)
    subject to omega in U,  s >= 0,
               q_i(t_k + dt) <= (1 - X_i(t_k)) exp(-r dt) + s_i      (per-node, paper eq. 5)
         or    sum_i q_i(t_k + dt) <= (n - S(X(t_k))) exp(-r dt) + s  (network)

with ``q_i = Pr(X_i(t_k + dt) = 0 | X(t_k))`` from a predictor (``exact``, ``rmc`` or
``onehop``). ``onehop`` is convex and solved once; ``exact`` and ``rmc`` are non-convex and
solved by sequential convex programming: the constraint is linearised with exact gradients
at the current iterate, the convex subproblem (cvxpy, compiled once per topology with
Parameters/DPP) is solved inside an infinity-norm trust region, and the step is accepted on
the actual decrease of the merit ``C + slack_weight * violation``.

Slack makes every step solvable: the status says ``optimal`` (no slack at the returned
rates), ``relaxed`` (slack used: the step was infeasible, or SCP stopped short) or
``fallback`` (the solver failed; the auxiliary law of :meth:`Budget.auxiliary` is applied).
:meth:`decide` never raises for a valid state and never returns NaN.
"""

from __future__ import annotations

import time
import warnings
from typing import Callable

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import shortest_path

from rhcast.comms.exact import EXACT_MAX_UNINFORMED
from rhcast.control._validate import check_state, check_time, unreachable
from rhcast.control.budget import Budget
from rhcast.control.decision import Decision
from rhcast.control.predictors import PREDICTORS, onehop_q
from rhcast.errors import ConfigError, InputError

__all__ = ["RecedingHorizonController", "CONSTRAINTS"]

#: Constraint forms accepted by ``constraint``.
CONSTRAINTS = ("per-node", "network")

CostFn = Callable[[cp.Expression], cp.Expression]


def _positive(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be a number > 0; got {value!r}") from exc
    if not (np.isfinite(v) and v > 0):
        raise ConfigError(f"{name} must be a finite number > 0; got {value!r}")
    return v


class RecedingHorizonController:
    """Receding-horizon broadcast controller on a fixed topology.

    **Assumption 1** (the paper's): the graph has a directed spanning tree rooted at the
    source whose edges keep a positive baseline rate (here: every node reachable from the
    informed set along the adjacency, and ``omega_min > 0``). Then every node is informed
    with probability 1 whatever the controller chooses, and the controller only shapes how
    fast. The controller does not require it:

    - a node with no path from the informed set (a disconnected adjacency) can never be
      informed; every decision lists such nodes in :attr:`Decision.unreachable`, per-node
      steps are ``relaxed`` for as long as they remain (their ``q_i = 1`` exceeds any
      target), the rates for the reachable nodes are still optimised, and
      :func:`~rhcast.control.run_network` stops at ``t_max`` with the nodes named in
      :attr:`~rhcast.control.NetworkRun.unreachable`;
    - with ``omega_min = 0`` the controller may switch links off; the broadcast then relies
      on each step's constraint, and the expected-time bound of
      :func:`~rhcast.control.expected_broadcast_time_bound` holds only if every step was
      ``optimal``.

    Args:
        adjacency: ``(n, n)`` 0/1 matrix or sparse matrix, ``adjacency[i, j] = 1`` when j can
            send to i. A pattern: any non-zero entry is a link (other weights are dropped
            with a :class:`~rhcast.errors.PatternWarning`), the diagonal is ignored.
        mu: transmission budget per node (scalar or length n), > 0.
        r: desired exponential decay rate of the expected number of uninformed nodes, > 0.
        dt: sample period and prediction horizon, > 0.
        budget: budget model, ``"receiver"`` (paper), ``"sender"`` or ``"link"``.
        predictor: ``"exact"`` (2^n-state chain, n <= 23), ``"rmc"`` (moment-closure upper
            bound, any n) or ``"onehop"`` (informed in-neighbours only; convex).
        constraint: ``"per-node"`` (paper eq. 5) or ``"network"`` (summed over nodes).
        omega_min: lower bound on every edge rate (a positive value keeps Assumption 1).
        cost: ``None`` for ``sum omega^2``, or a callable ``cost(omega) -> cvxpy expression``
            that is convex in the cvxpy variable ``omega`` (length E, ordered as
            :attr:`edges`).
        slack_weight: penalty per unit of constraint violation; large values make the
            controller spend its budget on infeasible steps to shrink the violation.
        max_iter: cap on convex solves per step (SCP predictors).
        tol: SCP stops when the predicted merit decrease falls below ``tol`` (relative).
        rel_stop: SCP also stops at a feasible iterate whose actual merit decrease was below
            ``rel_stop`` (relative): the remaining gains are below the noise of the run.
        feas_tol: a step is ``optimal`` when the predictor's violation is at most this.
        trust_radius: initial infinity-norm trust radius (default ``mu_max / 2``).
        solver: cvxpy solver name (default Clarabel).
        jacobian_hops: sparsity of the linearised constraint in the SCP subproblem: ``None``
            keeps the dense Jacobian, an integer ``h`` keeps the edges whose receiver is
            within ``h - 1`` hops upstream of the constrained node, ``"auto"`` is dense for
            small problems (``n * E <= 4000``) and 2 otherwise.

    Attributes:
        budget: the :class:`~rhcast.control.budget.Budget` (edge list, U).
        edges: ``(E, 2)`` array of ``(i, j)`` pairs: edge ``e`` is the rate ``j -> i``.
    """

    def __init__(self, adjacency, *, mu, r: float, dt: float, budget: str = "receiver",
                 predictor: str = "exact", constraint: str = "per-node", omega_min: float = 0.0,
                 cost: CostFn | None = None, slack_weight: float = 1e3, max_iter: int = 15,
                 tol: float = 1e-7, rel_stop: float = 1e-4, feas_tol: float = 1e-7, trust_radius: float | None = None,
                 solver: str = "CLARABEL", jacobian_hops: int | str | None = "auto"):
        self.r = _positive("r", r)
        self.dt = _positive("dt", dt)
        self.slack_weight = _positive("slack_weight", slack_weight)
        if predictor not in PREDICTORS:
            raise ConfigError(f"predictor must be one of {', '.join(PREDICTORS)}; got {predictor!r}")
        if constraint not in CONSTRAINTS:
            raise ConfigError(f"constraint must be one of {', '.join(CONSTRAINTS)}; got {constraint!r}")
        if not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
            raise ConfigError(f"max_iter must be an integer >= 1; got {max_iter!r}")
        self.budget = Budget.build(adjacency, mu=mu, kind=budget, omega_min=omega_min)
        n = self.budget.n
        if predictor == "exact" and n - 1 > EXACT_MAX_UNINFORMED:
            raise ConfigError(
                f"predictor 'exact' needs n <= {EXACT_MAX_UNINFORMED + 1} (2^(n-1) states); got n = {n}. "
                "Use predictor='rmc' (moment closure) for larger networks."
            )
        self.predictor = predictor
        self.constraint = constraint
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.rel_stop = float(rel_stop)
        self.feas_tol = float(feas_tol)
        self.trust_radius = float(trust_radius) if trust_radius is not None else 0.5 * self.budget.omega_max
        self.solver = solver
        if not (jacobian_hops in (None, "auto") or (isinstance(jacobian_hops, (int, np.integer)) and jacobian_hops >= 1)):
            raise ConfigError(f"jacobian_hops must be None (dense), 'auto' or an integer >= 1; got {jacobian_hops!r}")
        self.jacobian_hops = jacobian_hops
        self._cost_fn = cost if cost is not None else cp.sum_squares
        self._last_omega: np.ndarray | None = None
        self._build_problems()

    # ------------------------------------------------------------------ set-up
    @property
    def n(self) -> int:
        """Number of nodes."""
        return self.budget.n

    @property
    def edges(self) -> np.ndarray:
        """``(E, 2)`` decision edges ``(i, j)`` (rate of j -> i)."""
        return np.column_stack([self.budget.rows, self.budget.cols])

    def _build_problems(self) -> None:
        E = self.budget.n_edges
        K = self.n if self.constraint == "per-node" else 1
        if E == 0:  # no links: nothing to decide, every step returns at once
            self._problem = None
            return
        self._omega = cp.Variable(E, name="omega")
        self._slack = cp.Variable(K, nonneg=True, name="slack")
        cost_expr = self._cost_fn(self._omega)
        self._eval_param = cp.Parameter(E, name="omega_eval")
        self._cost_eval = self._cost_fn(self._eval_param)
        objective = cp.Minimize(cost_expr + self.slack_weight * cp.sum(self._slack))
        U = self.budget.cvxpy_constraints(self._omega)
        bud = self.budget
        if self.predictor == "onehop":
            # q_i = exp(-dt * sum of informed in-neighbour rates): convex, one solve. The mask
            # is a vector over edges so the problem data keep the graph's sparsity.
            self._mask = cp.Parameter(E, nonneg=True, name="informed_mask")
            self._rhs = cp.Parameter(K, name="rhs")
            R = sp.csr_matrix((np.ones(E), (bud.rows, np.arange(E))), shape=(self.n, E))
            expo = cp.exp(-self.dt * (R @ cp.multiply(self._mask, self._omega)))
            lhs = expo if K == self.n else cp.sum(expo, keepdims=True)
            cons = U + [lhs <= self._rhs + self._slack]
        else:
            # linearised constraint J omega + offset <= slack, with J on a fixed sparsity
            # pattern (see _jacobian_pattern) held as a parameter vector
            self._pat_rows, self._pat_edges = self._jacobian_pattern(K)
            P = self._pat_rows.size
            S = sp.csr_matrix((np.ones(P), (self._pat_rows, np.arange(P))), shape=(K, P))
            self._jac = cp.Parameter(P, name="jacobian")
            self._offset = cp.Parameter(K, name="offset")
            self._center = cp.Parameter(E, name="center")
            self._radius = cp.Parameter(nonneg=True, name="radius")
            lin = S @ cp.multiply(self._jac, self._omega[self._pat_edges])
            cons = U + [lin + self._offset <= self._slack,
                        self._omega - self._center <= self._radius,
                        self._center - self._omega <= self._radius]
        self._problem = cp.Problem(objective, cons)
        if not self._problem.is_dcp(dpp=True):
            raise ConfigError("cost must be convex in omega (a DCP cvxpy expression)")
        self._compile()

    def _compile(self) -> None:
        """Compile the DPP problem once, so every step re-solves through the same cached path.

        cvxpy's very first solve builds the parameter map and its floating-point result can
        differ (by ~1e-14) from later re-solves; compiling here makes a step's result depend
        only on its inputs, so runs are bit-for-bit reproducible on a reused controller.
        """
        # cvxpy's COO canonicalisation backend (cvxpy >= 1.8) compiles these parameter-heavy problems ~8x
        # faster than the default (n = 100: 1 s instead of 8 s) with identical results
        self._backend = "COO"
        for p in self._problem.parameters():
            p.value = np.zeros(p.shape)
        if self.predictor == "onehop":
            self._rhs.value = np.ones(self._rhs.shape)
        else:
            self._center.value = self.budget.even_split()
            self._radius.value = self.trust_radius
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self._problem.solve(solver=self.solver, canon_backend=self._backend)
        except cp.SolverError as exc:
            if "not installed" in str(exc):
                raise ConfigError(f"solver {self.solver!r} is not available: {exc}") from exc

    def _jacobian_pattern(self, K: int) -> tuple[np.ndarray, np.ndarray]:
        """Entries ``(constraint row, edge)`` of the Jacobian kept in the convex subproblem.

        ``q_i`` depends on every edge upstream of ``i``, but over one horizon the influence
        of an edge falls off like ``(omega dt)^h / h!`` with its hop distance ``h``. A dense
        ``n x E`` block makes the interior-point KKT systems dense, so for large problems
        only edges whose receiver is within ``jacobian_hops - 1`` hops upstream of ``i`` are
        kept. The truncation only changes the local model: every iterate is judged with the
        full predictor, and the trust region and the acceptance test absorb the difference.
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

    # ------------------------------------------------------------------ helpers
    def _targets(self, x: np.ndarray) -> np.ndarray:
        decay = np.exp(-self.r * self.dt)
        b = (~x).astype(np.float64) * decay
        return b if self.constraint == "per-node" else np.array([b.sum()])

    def _violation(self, q: np.ndarray, b: np.ndarray) -> float:
        if self.constraint == "per-node":
            return float(np.maximum(q - b, 0.0).sum())
        return float(max(q.sum() - b[0], 0.0))

    def _cost(self, omega: np.ndarray) -> float:
        if omega.size == 0:
            return 0.0
        self._eval_param.value = omega
        return float(self._cost_eval.value)

    def _predict(self, omega: np.ndarray, x: np.ndarray):
        """``(q, J)`` of the predictor at ``omega`` (``J`` is None for ``onehop``)."""
        b = self.budget
        if self.predictor == "onehop":
            return onehop_q(b.to_matrix(omega), x, self.dt), None
        return PREDICTORS[self.predictor](b.to_matrix(omega), x, self.dt, b.rows, b.cols)

    def _solve(self) -> tuple[np.ndarray | None, str]:
        try:
            with warnings.catch_warnings():  # an inaccurate solve is reported in the message
                warnings.simplefilter("ignore")
                self._problem.solve(solver=self.solver, canon_backend=self._backend)
        except (cp.SolverError, ValueError, ArithmeticError) as exc:  # solver failure is a status
            return None, f"solver error: {exc}"
        status = self._problem.status
        w = self._omega.value
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or w is None or not np.all(np.isfinite(w)):
            return None, f"solver status {status}"
        return self.budget.repair(w), status

    # ------------------------------------------------------------------ the step
    def decide(self, t: float, x) -> Decision:
        """Choose the rates for ``[t, t + dt)`` given the informed state ``x``.

        Args:
            t: sample time (finite, >= 0; recorded in the decision).
            x: 0/1 (or boolean) vector of length n, 1 = informed, at least one 1.

        Returns:
            A :class:`~rhcast.control.decision.Decision`; never raises for valid input.

        Raises:
            InputError: ``t`` is NaN, infinite or negative; ``x`` is not a 0/1 vector of
                length n (the offending entries are listed) or has no informed node.
        """
        start = time.perf_counter()
        t = check_time(t)
        x = check_state(x, self.n)
        b = self._targets(x)
        omega = self._last_omega if self._last_omega is not None else self.budget.even_split()
        if x.all() or self.budget.n_edges == 0:
            return self._finish(t, omega, x, b, 0, start, "nothing to decide" if x.all() else "no edges")
        try:
            if self.predictor == "onehop":
                return self._decide_onehop(t, x, b, start)
            return self._decide_scp(t, x, b, omega, start)
        except (InputError, FloatingPointError, np.linalg.LinAlgError) as exc:  # pragma: no cover
            return self._fallback(t, x, b, start, f"predictor failed: {exc}")

    __call__ = decide

    def reset(self) -> None:
        """Forget the warm start (call between independent runs)."""
        self._last_omega = None

    def _decide_onehop(self, t, x, b, start) -> Decision:
        bud = self.budget
        useful = (x[bud.cols] & ~x[bud.rows]).astype(np.float64)
        self._mask.value = useful
        # informed rows of the mask are zero, so their exp term is exactly 1
        self._rhs.value = np.where(x, 1.0, b) if self.constraint == "per-node" else b + x.sum()
        omega, msg = self._solve()
        if omega is None:
            return self._fallback(t, x, b, start, msg)
        self._last_omega = omega
        return self._finish(t, omega, x, b, 1, start, msg)

    def _decide_scp(self, t, x, b, omega, start) -> Decision:
        rho = self.slack_weight
        q, J = self._predict(omega, x)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(J))):
            return self._fallback(t, x, b, start, "predictor returned non-finite values")
        cost = self._cost(omega)
        merit = cost + rho * self._violation(q, b)
        # SCP iterates approach the (curved) constraint from outside: remember the cheapest
        # iterate that meets it, and return it if the last iterate still needs slack.
        best = (cost, omega, q) if self._violation(q, b) <= self.feas_tol else None
        radius = self.trust_radius
        iterations, message, solved_once = 0, "max_iter reached", False
        self._linearize(omega, q, J, x, b)
        while iterations < self.max_iter:
            self._radius.value = radius
            cand, msg = self._solve()
            iterations += 1
            if cand is None:
                if not solved_once:
                    return self._fallback(t, x, b, start, msg, iterations)
                message = f"stopped: {msg}"
                break
            solved_once = True
            predicted = merit - float(self._problem.value)
            if predicted <= self.tol * (1.0 + abs(merit)):
                message = "converged"
                break
            q_new, J_new = self._predict(cand, x)
            if not (np.all(np.isfinite(q_new)) and np.all(np.isfinite(J_new))):
                radius *= 0.25
                continue
            cost_new = self._cost(cand)
            viol_new = self._violation(q_new, b)
            merit_new = cost_new + rho * viol_new
            if viol_new <= self.feas_tol and (best is None or cost_new < best[0]):
                best = (cost_new, cand, q_new)
            ratio = (merit - merit_new) / predicted
            if ratio > 1e-4:
                step = float(np.max(np.abs(cand - omega)))
                decrease = merit - merit_new
                omega, q, J, merit = cand, q_new, J_new, merit_new
                self._linearize(omega, q, J, x, b)
                if ratio > 0.75 and step > 0.99 * radius:
                    radius = min(2.0 * radius, self.budget.omega_max)
                if step <= 1e-9 * (1.0 + self.budget.omega_max):
                    message = "converged"
                    break
                if viol_new <= self.feas_tol and decrease <= self.rel_stop * (1.0 + abs(merit)):
                    message = "converged (relative decrease)"
                    break
            else:
                radius *= 0.25
                if radius < 1e-9 * self.budget.omega_max:
                    message = "trust region collapsed"
                    break
        if self._violation(q, b) > self.feas_tol and best is not None:
            _, omega, q = best
            message += "; returned the cheapest iterate that meets the constraint"
        self._last_omega = omega
        return self._finish(t, omega, x, b, iterations, start, message, q=q)

    def _linearize(self, omega, q, J, x, b) -> None:
        """Set the subproblem's linearised constraint and trust-region centre at ``omega``.

        Only accepted steps move the linearisation; a rejected step changes the radius alone.
        """
        rows, edges = self._pat_rows, self._pat_edges
        if self.constraint == "per-node":
            jv = np.where(x[rows], 0.0, J[rows, edges])
            qk = np.where(x, 0.0, q)
        else:
            jv = J.sum(axis=0)[edges]
            qk = np.array([q.sum()])
        self._jac.value = jv
        lin0 = np.bincount(rows, weights=jv * omega[edges], minlength=qk.size)
        self._offset.value = qk - lin0 - b
        self._center.value = omega

    def _finish(self, t, omega, x, b, iterations, start, message, q=None, status=None) -> Decision:
        if q is None:
            q = self._predict(omega, x)[0] if not x.all() else np.zeros(self.n)
        q = np.where(x, 0.0, q)
        slack = self._violation(q, b)
        if status is None:
            status = "optimal" if slack <= self.feas_tol else "relaxed"
        return Decision(t=float(t), W=self.budget.to_matrix(omega), omega=omega.copy(), status=status,
                        slack=slack, q=q, target=b, cost=self._cost(omega), iterations=iterations,
                        solve_time=time.perf_counter() - start, message=message,
                        unreachable=unreachable(self.budget.rows, self.budget.cols, x))

    def _fallback(self, t, x, b, start, message, iterations=0) -> Decision:
        omega = self.budget.auxiliary(x)
        self._last_omega = None
        try:
            q = self._predict(omega, x)[0]
            if not np.all(np.isfinite(q)):
                raise FloatingPointError
        except Exception:  # noqa: BLE001 - the fallback must never raise
            q = np.where(x, 0.0, 1.0)
        return self._finish(t, omega, x, b, iterations, start, message, q=q, status="fallback")
