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
at the current iterate, the convex subproblem (cvxpy, compiled once per edge list with
Parameters/DPP, :mod:`rhcast.control._program`) is solved inside an infinity-norm trust
region, and the step is accepted on the actual decrease of the merit
``C + slack_weight * violation``.

On a moving team ``decide(t, x, topology=...)`` takes the candidate links of the moment and
per-edge upper bounds (:class:`~rhcast.control.Topology`): the controller keeps a superset
edge list whose per-edge bounds and budget rows are Parameters, and recompiles only when a
candidate link outside the superset appears (docs/controller-topology.md).

Slack makes every step solvable: the status says ``optimal`` (no slack at the returned
rates), ``relaxed`` (slack used: the step was infeasible, or SCP stopped short) or
``fallback`` (the solver failed; the auxiliary law of :meth:`Budget.auxiliary` is applied).
:meth:`decide` never raises for a valid state and never returns NaN.
"""

from __future__ import annotations

import time
from typing import Callable

import cvxpy as cp
import numpy as np

from rhcast.comms.exact import EXACT_MAX_UNINFORMED
from rhcast.control._program import Program
from rhcast.control._validate import adjacency_pattern, check_state, check_time, unreachable
from rhcast.control.budget import Budget
from rhcast.control.decision import Decision
from rhcast.control.policy import Topology, topology_caps
from rhcast.control.predictors import PREDICTORS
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
    """Receding-horizon broadcast controller on a fixed graph or a changing one.

    It satisfies :class:`~rhcast.control.Policy`. ``decide(t, x)`` plans on ``adjacency``;
    ``decide(t, x, topology=T)`` plans on the candidate links of ``T`` with their per-edge
    upper bounds (a moving team; see docs/controller-topology.md for the capped budgets
    and the superset mechanism that avoids recompiling every step).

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
            that is convex in the cvxpy variable ``omega``. It is called once per compiled
            edge list: with ``omega`` ordered as :attr:`edges` for the fixed graph, and as the
            superset (:attr:`superset_edges`) for topologies, so it must not assume a length.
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
        superset: optional ``(n, n)`` pattern of links that topologies may hold, compiled
            for from the first ``decide(..., topology=...)`` on (with ``adjacency``, made
            symmetric; always kept). A candidate link outside the current superset costs
            one recompile, after which the superset is this initial one plus every link the
            topology lists (list near-future links with ``omega_max = 0`` to make
            recompiles rare). For small teams the complete graph avoids every recompile.

    Attributes:
        budget: the :class:`~rhcast.control.budget.Budget` of the fixed graph (edge list, U).
        edges: ``(E, 2)`` array of ``(i, j)`` pairs of the fixed graph: edge ``e`` is the
            rate ``j -> i``.
        compiles: cvxpy compilations so far (the fixed graph's at construction, then one per
            superset the topologies needed).
    """

    def __init__(self, adjacency, *, mu, r: float, dt: float, budget: str = "receiver",
                 predictor: str = "exact", constraint: str = "per-node", omega_min: float = 0.0,
                 cost: CostFn | None = None, slack_weight: float = 1e3, max_iter: int = 15,
                 tol: float = 1e-7, rel_stop: float = 1e-4, feas_tol: float = 1e-7, trust_radius: float | None = None,
                 solver: str = "CLARABEL", jacobian_hops: int | str | None = "auto", superset=None):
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
        self.omega_min = float(omega_min)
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
        self.compiles = 0
        self._fixed = self._program(self.budget, parametric=False)
        # the superset for topologies: adjacency and superset, symmetric (links come in pairs)
        pattern = np.zeros((n, n), dtype=bool)
        pattern[self.budget.rows, self.budget.cols] = True
        if superset is not None:
            extra = adjacency_pattern(superset, name="superset")
            if extra.shape != pattern.shape:
                raise ConfigError(f"superset must be {n} x {n} like adjacency; got shape {extra.shape}")
            pattern = pattern | extra
        self._initial_superset = pattern | pattern.T
        self._superset = self._initial_superset
        self._topo: Program | None = None  # compiled at the first decide with a topology

    # ------------------------------------------------------------------ set-up
    @property
    def n(self) -> int:
        """Number of nodes."""
        return self.budget.n

    @property
    def edges(self) -> np.ndarray:
        """``(E, 2)`` decision edges ``(i, j)`` (rate of j -> i) of the fixed graph."""
        return np.column_stack([self.budget.rows, self.budget.cols])

    @property
    def superset_edges(self) -> np.ndarray:
        """``(S, 2)`` edges ``(i, j)`` that topology decisions are expressed on (grows as needed)."""
        rows, cols = np.nonzero(self._superset)
        return np.column_stack([rows, cols]).astype(np.int64)

    # kept for introspection and tests: the fixed graph's compiled problem
    @property
    def _problem(self):
        return self._fixed.problem

    @property
    def _pat_rows(self) -> np.ndarray:
        return self._fixed.pat_rows

    @property
    def _pat_edges(self) -> np.ndarray:
        return self._fixed.pat_edges

    def _program(self, budget: Budget, *, parametric: bool) -> Program:
        prog = Program(budget, parametric=parametric, predictor=self.predictor, constraint=self.constraint,
                       dt=self.dt, cost_fn=self._cost_fn, slack_weight=self.slack_weight, solver=self.solver,
                       jacobian_hops=self.jacobian_hops, trust_radius=self.trust_radius)
        if prog.problem is not None:
            prog.compile()
            self.compiles += 1
        return prog

    def _topology_program(self, topology) -> tuple[Program, Budget]:
        """The superset program with ``topology``'s caps loaded, recompiled if a live link is new.

        A recompile is triggered only by a candidate with ``omega_max > 0`` outside the
        superset; the new superset is the initial one plus every link ``topology`` lists,
        including those listed with ``omega_max = 0`` (links that may become candidates
        soon), both directions. Links of the old superset that are no longer listed are
        dropped, so the superset follows the team instead of growing without bound.
        """
        if not isinstance(topology, Topology):
            raise InputError(f"topology must be a rhcast.control.Topology or None; got {type(topology).__name__}")
        if topology.n != self.n:
            raise InputError(f"topology.n must equal the controller's n = {self.n}; got {topology.n}")
        live = topology.omega_max > 0
        if self._topo is None or not np.all(self._superset[topology.rows[live], topology.cols[live]]):
            listed = self._initial_superset.copy()
            listed[topology.rows, topology.cols] = True
            listed |= listed.T
            old = self._topo
            self._superset = listed
            sup = Budget.on_edges(self.n, *np.nonzero(listed), mu=self.budget.mu, kind=self.budget.kind)
            self._topo = self._program(sup, parametric=True)
            if old is not None and old.last_omega is not None:  # carry the warm start over
                index = -np.ones((self.n, self.n), dtype=np.int64)
                index[sup.rows, sup.cols] = np.arange(sup.n_edges)
                where = index[old.budget.rows, old.budget.cols]
                warm = np.zeros(sup.n_edges)
                warm[where[where >= 0]] = old.last_omega[where >= 0]
                self._topo.last_omega = warm
        prog = self._topo
        capped = prog.budget.capped(topology_caps(prog.budget, topology), self.omega_min)
        prog.set_bounds(capped)
        return prog, capped

    # ------------------------------------------------------------------ helpers
    def _targets(self, x: np.ndarray) -> np.ndarray:
        decay = np.exp(-self.r * self.dt)
        b = (~x).astype(np.float64) * decay
        return b if self.constraint == "per-node" else np.array([b.sum()])

    def _violation(self, q: np.ndarray, b: np.ndarray) -> float:
        if self.constraint == "per-node":
            return float(np.maximum(q - b, 0.0).sum())
        return float(max(q.sum() - b[0], 0.0))

    # ------------------------------------------------------------------ the step
    def decide(self, t: float, x, *, topology: Topology | None = None) -> Decision:
        """Choose the rates for ``[t, t + dt)`` given the informed state ``x``.

        Args:
            t: sample time (finite, >= 0; recorded in the decision).
            x: 0/1 (or boolean) vector of length n, 1 = informed, at least one 1.
            topology: ``None`` to plan on the fixed ``adjacency``; or the candidate links of
                the moment with per-edge upper bounds (:class:`~rhcast.control.Topology`).
                Rates are then expressed on :attr:`superset_edges` (``Decision.edges``),
                exactly 0 off the candidates and at most ``omega_max`` on them.

        Returns:
            A :class:`~rhcast.control.decision.Decision`; never raises for valid input.

        Raises:
            InputError: ``t`` is NaN, infinite or negative; ``x`` is not a 0/1 vector of
                length n (the offending entries are listed) or has no informed node;
                ``topology`` is not a :class:`~rhcast.control.Topology` on n nodes.
        """
        start = time.perf_counter()
        t = check_time(t)
        x = check_state(x, self.n)
        if topology is None:
            prog, bud = self._fixed, self.budget
            omega = prog.last_omega if prog.last_omega is not None else bud.even_split()
        else:
            prog, bud = self._topology_program(topology)
            omega = bud.repair(prog.last_omega) if prog.last_omega is not None else bud.even_split()
        b = self._targets(x)
        if x.all() or bud.n_edges == 0 or not bud.active.any():
            note = "nothing to decide" if x.all() else "no edges" if bud.n_edges == 0 else "no candidate links"
            q = None if bud.active.any() or x.all() else np.where(x, 0.0, 1.0)
            return self._finish(prog, bud, t, omega, x, b, 0, start, note, q=q)
        try:
            if self.predictor == "onehop":
                return self._decide_onehop(prog, bud, t, x, b, start)
            return self._decide_scp(prog, bud, t, x, b, omega, start)
        except (InputError, FloatingPointError, np.linalg.LinAlgError) as exc:  # pragma: no cover
            return self._fallback(prog, bud, t, x, b, start, f"predictor failed: {exc}")

    __call__ = decide

    def reset(self) -> None:
        """Forget what a run taught: the warm starts, and any superset growth.

        Returning to the initial superset keeps runs reproducible bit for bit on a reused
        controller (the next run recompiles the same supersets in the same order).
        """
        self._fixed.last_omega = None
        if self._topo is not None and not np.array_equal(self._superset, self._initial_superset):
            self._topo = None
        self._superset = self._initial_superset
        if self._topo is not None:
            self._topo.last_omega = None

    def _decide_onehop(self, prog, bud, t, x, b, start) -> Decision:
        useful = (x[bud.cols] & ~x[bud.rows]).astype(np.float64)
        prog.mask.value = useful
        # informed rows of the mask are zero, so their exp term is exactly 1
        prog.rhs.value = np.where(x, 1.0, b) if self.constraint == "per-node" else b + x.sum()
        omega, msg = prog.solve(bud)
        if omega is None:
            return self._fallback(prog, bud, t, x, b, start, msg)
        prog.last_omega = omega
        return self._finish(prog, bud, t, omega, x, b, 1, start, msg)

    def _decide_scp(self, prog, bud, t, x, b, omega, start) -> Decision:
        rho = self.slack_weight
        q, J = prog.predict(bud, omega, x)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(J))):
            return self._fallback(prog, bud, t, x, b, start, "predictor returned non-finite values")
        cost = prog.cost(omega)
        merit = cost + rho * self._violation(q, b)
        # SCP iterates approach the (curved) constraint from outside: remember the cheapest
        # iterate that meets it, and return it if the last iterate still needs slack.
        best = (cost, omega, q) if self._violation(q, b) <= self.feas_tol else None
        radius = self.trust_radius
        iterations, message, solved_once = 0, "max_iter reached", False
        self._linearize(prog, omega, q, J, x, b)
        while iterations < self.max_iter:
            prog.radius.value = radius
            cand, msg = prog.solve(bud)
            iterations += 1
            if cand is None:
                if not solved_once:
                    return self._fallback(prog, bud, t, x, b, start, msg, iterations)
                message = f"stopped: {msg}"
                break
            solved_once = True
            predicted = merit - float(prog.problem.value)
            if predicted <= self.tol * (1.0 + abs(merit)):
                message = "converged"
                break
            q_new, J_new = prog.predict(bud, cand, x)
            if not (np.all(np.isfinite(q_new)) and np.all(np.isfinite(J_new))):
                radius *= 0.25
                continue
            cost_new = prog.cost(cand)
            viol_new = self._violation(q_new, b)
            merit_new = cost_new + rho * viol_new
            if viol_new <= self.feas_tol and (best is None or cost_new < best[0]):
                best = (cost_new, cand, q_new)
            ratio = (merit - merit_new) / predicted
            if ratio > 1e-4:
                step = float(np.max(np.abs(cand - omega)))
                decrease = merit - merit_new
                omega, q, J, merit = cand, q_new, J_new, merit_new
                self._linearize(prog, omega, q, J, x, b)
                if ratio > 0.75 and step > 0.99 * radius:
                    radius = min(2.0 * radius, bud.omega_max)
                if step <= 1e-9 * (1.0 + bud.omega_max):
                    message = "converged"
                    break
                if viol_new <= self.feas_tol and decrease <= self.rel_stop * (1.0 + abs(merit)):
                    message = "converged (relative decrease)"
                    break
            else:
                radius *= 0.25
                if radius < 1e-9 * bud.omega_max:
                    message = "trust region collapsed"
                    break
        if self._violation(q, b) > self.feas_tol and best is not None:
            _, omega, q = best
            message += "; returned the cheapest iterate that meets the constraint"
        prog.last_omega = omega
        return self._finish(prog, bud, t, omega, x, b, iterations, start, message, q=q)

    def _linearize(self, prog, omega, q, J, x, b) -> None:
        """Set the subproblem's linearised constraint and trust-region centre at ``omega``.

        Only accepted steps move the linearisation; a rejected step changes the radius alone.
        """
        rows, edges = prog.pat_rows, prog.pat_edges
        if self.constraint == "per-node":
            jv = np.where(x[rows], 0.0, J[rows, edges])
            qk = np.where(x, 0.0, q)
        else:
            jv = J.sum(axis=0)[edges]
            qk = np.array([q.sum()])
        prog.jac.value = jv
        lin0 = np.bincount(rows, weights=jv * omega[edges], minlength=qk.size)
        prog.offset.value = qk - lin0 - b
        prog.center.value = omega

    def _finish(self, prog, bud, t, omega, x, b, iterations, start, message, q=None, status=None) -> Decision:
        if q is None:
            q = prog.predict(bud, omega, x)[0] if not x.all() else np.zeros(self.n)
        q = np.where(x, 0.0, q)
        slack = self._violation(q, b)
        if status is None:
            status = "optimal" if slack <= self.feas_tol else "relaxed"
        act = bud.active
        return Decision(t=float(t), W=bud.to_matrix(omega), omega=omega.copy(), edges=prog.edges, status=status,
                        slack=slack, q=q, target=b, cost=prog.cost(omega), iterations=iterations,
                        solve_time=time.perf_counter() - start, message=message,
                        unreachable=unreachable(bud.rows[act], bud.cols[act], x))

    def _fallback(self, prog, bud, t, x, b, start, message, iterations=0) -> Decision:
        omega = bud.auxiliary(x)
        prog.last_omega = None
        try:
            q = prog.predict(bud, omega, x)[0]
            if not np.all(np.isfinite(q)):
                raise FloatingPointError
        except Exception:  # noqa: BLE001 - the fallback must never raise
            q = np.where(x, 0.0, 1.0)
        return self._finish(prog, bud, t, omega, x, b, iterations, start, message, q=q, status="fallback")
