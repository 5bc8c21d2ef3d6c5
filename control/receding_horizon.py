"""Sampled-data receding-horizon controller of broadcast rates (docs/controller.md, paper eq. 4).

At every sample time ``t_k`` the controller sees the informed state ``X(t_k)`` and picks
edge rates ``omega`` in the budget set U, held on ``[t_k, t_k + dt)``, solving::

    minimise   C(omega) + slack_weight * sum(s)
    subject to omega in U,  s >= 0,
               q_i(t_k + dt) <= (1 - X_i(t_k)) exp(-r dt) + s_i      (per-node, paper eq. 4)
         or    sum_i q_i(t_k + dt) <= (n - S(X(t_k))) exp(-r dt) + s  (network)

with ``q_i = Pr(X_i(t_k + dt) = 0 | X(t_k))`` from a predictor (``exact``, ``rmc`` or
``onehop``). ``onehop`` is convex and solved once; ``exact`` and ``rmc`` are non-convex and
solved by sequential convex programming: the constraint is linearised with the exact
Jacobian at the step's first iterate (Broyden updates from the predictor's ``q`` at every
trial point after that, or the exact Jacobian at every accepted iterate with
``jacobian_updates="exact"``), the convex subproblem is solved inside an infinity-norm
trust region (with a second-order correction when the model called a candidate feasible
and the predictor did not), and the step is accepted on the actual decrease of the merit
``C + slack_weight * violation`` (docs/controller.md, section 5).

The subproblem of the default cost ``sum omega^2`` is a QP assembled in scipy.sparse and
solved by Clarabel directly (:mod:`rhcast.control._qp`): nothing is compiled, whatever the
edge list. A user ``cost`` (and ``onehop``) goes through cvxpy, compiled once per edge list
with Parameters/DPP (:mod:`rhcast.control._program`).

On a moving team ``decide(t, x, topology=...)`` takes the candidate links of the moment and
per-edge upper bounds (:class:`~rhcast.control.Topology`): the controller keeps a superset
edge list on which decisions are expressed; with cvxpy its per-edge bounds and budget rows
are Parameters, and it recompiles only when a candidate link outside the superset appears
(docs/controller.md, section 10).

Slack makes every step solvable: the status says ``optimal`` (no slack at the returned
rates), ``relaxed`` (slack used: the step was infeasible, or SCP stopped short) or
``fallback`` (the solver failed; the auxiliary law of :meth:`Budget.auxiliary` is applied).
:meth:`decide` never raises for a valid state and never returns NaN.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import cvxpy as cp
import numpy as np

from rhcast.comms import _jit
from rhcast.comms._validate import check_positive
from rhcast.comms.closure_sensitivity import DEFAULT_RATE_STEP, MIN_STEPS
from rhcast.comms.exact import EXACT_MAX_UNINFORMED
from rhcast.control._program import DirectProgram, Linearization, Program
from rhcast.control._qp import prime as _qp_prime
from rhcast.control._validate import adjacency_pattern, check_state, check_time, unreachable
from rhcast.control.budget import Budget
from rhcast.control.decision import Decision
from rhcast.control.policy import Topology, topology_caps
from rhcast.control.predictors import PREDICTORS
from rhcast.errors import ConfigError, InputError

__all__ = ["RecedingHorizonController", "CONSTRAINTS", "JACOBIAN_UPDATES"]

#: Constraint forms accepted by ``constraint``.
CONSTRAINTS = ("per-node", "network")

#: The subproblem's rows aim this many ``feas_tol`` inside the targets.
_MARGIN = 10.0

#: How SCP updates the Jacobian between iterates (``jacobian_updates``).
JACOBIAN_UPDATES = ("broyden", "exact")

CostFn = Callable[[cp.Expression], cp.Expression]


class RecedingHorizonController:
    """Receding-horizon broadcast controller on a fixed graph or a changing one.

    It satisfies :class:`~rhcast.control.Policy`. ``decide(t, x)`` plans on ``adjacency``;
    ``decide(t, x, topology=T)`` plans on the candidate links of ``T`` with their per-edge
    upper bounds (a moving team; see docs/controller.md, section 10, for the capped budgets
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
        constraint: ``"per-node"`` (paper eq. 4) or ``"network"`` (summed over nodes).
        omega_min: lower bound on every edge rate (a positive value keeps Assumption 1).
        cost: ``None`` for ``sum omega^2`` (QPs solved by Clarabel without cvxpy), or a
            callable ``cost(omega) -> cvxpy expression`` that is convex in the cvxpy variable
            ``omega``. It is called once per compiled edge list: with ``omega`` ordered as
            :attr:`edges` for the fixed graph, and as the superset (:attr:`superset_edges`)
            for topologies, so it must not assume a length.
        slack_weight: penalty per unit of constraint violation; large values make the
            controller spend its budget on infeasible steps to shrink the violation.
        max_iter: cap on convex solves per step (SCP predictors).
        tol: SCP stops when the predicted merit decrease falls below ``tol`` (relative).
        rel_stop: SCP also stops at an accepted iterate whose actual merit decrease was below
            ``rel_stop`` (relative) if it meets the constraint, or if even the linearised
            model needed slack there (an infeasible step): the remaining gains are below the
            noise of the run.
        feas_tol: a step is ``optimal`` when the predictor's violation is at most this.
        trust_radius: initial infinity-norm trust radius (default ``mu_max / 2``).
        solver: cvxpy solver name (default Clarabel, which the default cost calls directly;
            another solver sends the default cost through cvxpy too).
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
            (With the default cost nothing is compiled; the superset only fixes the edge
            list of the decisions.)
        jacobian_updates: ``"broyden"`` (default): the exact Jacobian once per step, at the
            warm start, then Broyden's update on the Jacobian pattern from the predictor's
            ``q`` at every trial point (a ``q`` costs a fraction of a Jacobian);
            ``"exact"``: the exact Jacobian at every accepted iterate.

    Attributes:
        budget: the :class:`~rhcast.control.budget.Budget` of the fixed graph (edge list, U).
        edges: ``(E, 2)`` array of ``(i, j)`` pairs of the fixed graph: edge ``e`` is the
            rate ``j -> i``.
        compiles: cvxpy compilations so far (the fixed graph's at construction, then one per
            superset the topologies needed); always 0 with the default cost.
    """

    def __init__(self, adjacency, *, mu, r: float, dt: float, budget: str = "receiver",
                 predictor: str = "exact", constraint: str = "per-node", omega_min: float = 0.0,
                 cost: CostFn | None = None, slack_weight: float = 1e3, max_iter: int = 15,
                 tol: float = 1e-7, rel_stop: float = 1e-3, feas_tol: float = 1e-7, trust_radius: float | None = None,
                 solver: str = "CLARABEL", jacobian_hops: int | str | None = "auto", superset=None,
                 jacobian_updates: str = "broyden"):
        self.r = check_positive(r, "r", error=ConfigError)
        self.dt = check_positive(dt, "dt", error=ConfigError)
        self.slack_weight = check_positive(slack_weight, "slack_weight", error=ConfigError)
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
        if jacobian_updates not in JACOBIAN_UPDATES:
            raise ConfigError(f"jacobian_updates must be one of {', '.join(JACOBIAN_UPDATES)}; got {jacobian_updates!r}")
        self.jacobian_updates = jacobian_updates
        self._cost_fn = cost if cost is not None else cp.sum_squares
        # the default cost on an SCP predictor: QPs assembled and solved without cvxpy
        self._direct = cost is None and predictor != "onehop" and str(solver).upper() == "CLARABEL"
        # load the compiled kernels now (set-up, not the first step): the closure's for rmc,
        # the QP kernels (assembly, dual solver) for the direct QPs
        if predictor == "rmc":
            _jit.warm_up()
        if self._direct:
            _qp_prime()
        self._clock: dict[str, float] = {}
        self._memo: tuple | None = None  # (program, step key, decision) of a step that converged at once
        self.compiles = 0
        self._fixed = self._program(self.budget, parametric=False)
        if self.predictor != "onehop" and self.constraint == "per-node":
            # the fixed graph's Jacobian pattern (all-pairs hop distances): set-up, not the
            # first step's time
            self._fixed.pattern_mask(self.budget)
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
        self._topo_index: np.ndarray | None = None  # the superset's edge of every i * n + j (-1: none)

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
        return np.nonzero(self._fixed.pattern_mask(self.budget))[0]

    @property
    def _pat_edges(self) -> np.ndarray:
        return np.nonzero(self._fixed.pattern_mask(self.budget))[1]

    def _program(self, budget: Budget, *, parametric: bool) -> Program | DirectProgram:
        if self._direct:
            return DirectProgram(budget, predictor=self.predictor, constraint=self.constraint, dt=self.dt,
                                 slack_weight=self.slack_weight, jacobian_hops=self.jacobian_hops)
        start = time.perf_counter()
        prog = Program(budget, parametric=parametric, predictor=self.predictor, constraint=self.constraint,
                       dt=self.dt, cost_fn=self._cost_fn, slack_weight=self.slack_weight, solver=self.solver,
                       jacobian_hops=self.jacobian_hops, trust_radius=self.trust_radius)
        if prog.problem is not None:
            prog.compile()
            self.compiles += 1
        self._tick("compile", start)
        return prog

    def _tick(self, phase: str, start: float) -> None:
        self._clock[phase] = self._clock.get(phase, 0.0) + time.perf_counter() - start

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
        # link budgets: the caps in one compiled call, which also tells whether a live
        # candidate lies outside the superset
        kern = _jit.kernel("link_caps") if self.budget.kind == "link" else None
        bounds = None
        if self._topo is None:
            rebuild = True
        elif kern is not None:
            bounds = self._link_caps(kern, self._topo.budget, topology)
            rebuild = bounds[2]
        else:
            live = topology.omega_max > 0
            rebuild = not np.all(self._superset[topology.rows[live], topology.cols[live]])
        if rebuild:
            bounds = None
            listed = self._initial_superset.copy()
            listed[topology.rows, topology.cols] = True
            listed |= listed.T
            old = self._topo
            self._superset = listed
            sup = Budget.on_edges(self.n, *np.nonzero(listed), mu=self.budget.mu, kind=self.budget.kind)
            self._topo = self._program(sup, parametric=True)
            index = np.full(self.n * self.n, -1, dtype=np.int64)
            index[sup.rows * self.n + sup.cols] = np.arange(sup.n_edges)
            self._topo_index = index
            if old is not None and old.last_omega is not None:  # carry the warm start over
                where = index[old.budget.rows * self.n + old.budget.cols]
                warm = np.zeros(sup.n_edges)
                warm[where[where >= 0]] = old.last_omega[where >= 0]
                self._topo.last_omega = warm
        prog = self._topo
        sup = prog.budget
        if kern is None:
            capped = sup.capped(topology_caps(sup, topology), self.omega_min)
        else:  # the same bounds (the topology is validated: caps >= 0)
            if bounds is None:
                bounds = self._link_caps(kern, sup, topology)
            capped = sup.with_bounds(bounds[0], bounds[1], sup.mu.copy())
        prog.set_bounds(capped)
        return prog, capped

    def _link_caps(self, kern, sup: Budget, topology) -> tuple:
        """``link_caps`` of ``topology`` on the superset budget ``sup`` (the current ``_topo``'s,
        indexed by ``_topo_index``): ``(lower, upper, outside)``."""
        c = np.ascontiguousarray  # one argument layout: one compiled specialization (nonzero's rows are strided)
        return kern(self._topo_index, c(topology.rows), c(topology.cols), c(topology.omega_max), self.n, sup.pair,
                    sup.rows, sup.cols, c(sup.mu), sup.omega_max, self.omega_min)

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
        self._clock = {}
        t = check_time(t)
        x = check_state(x, self.n, compiled=self.predictor == "rmc" or self._direct)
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
            key = self._step_key(bud, x, omega)
            if self._memo is not None and self._memo[0] is prog and self._memo[1] == key:
                # the same problem from the same warm start, which SCP left at its first
                # solve last time: it would do exactly that again
                d = self._memo[2]
                return dataclasses.replace(d, t=float(t), W=d.W.copy(), omega=d.omega.copy(), q=d.q.copy(),
                                           target=d.target.copy(), solve_time=time.perf_counter() - start,
                                           timings=dict(self._clock))
            d = self._decide_scp(prog, bud, t, x, b, omega, start)
            self._memo = (prog, key, d) if d.iterations == 1 and d.message == "converged" else None
            return d
        except (InputError, FloatingPointError, np.linalg.LinAlgError) as exc:  # pragma: no cover
            return self._fallback(prog, bud, t, x, b, start, f"predictor failed: {exc}")

    @staticmethod
    def _step_key(bud, x, omega) -> tuple:
        """What a step's result depends on besides its program: the caps, the state, the warm start."""
        caps = (b"" if bud.upper is None else bud.lower.tobytes() + bud.upper.tobytes() + bud.total.tobytes())
        return (caps, x.tobytes(), omega.tobytes())

    def _q(self, prog, bud, omega, x) -> np.ndarray:
        start = time.perf_counter()
        q = prog.predict(bud, omega, x, jacobian=False)[0]
        self._tick("predict", start)
        return q

    def _fused_kernels(self, prog) -> tuple | None:
        """The compiled ``(model_merit, rmc_q_violation)`` for SCP's candidates, or None.

        For the default cost on the direct QPs with ``rmc`` and the per-node constraint: the
        model's violation and cost, and the predictor's ``q``, finiteness and violation, each
        in one call with the numpy code's operations (:meth:`_model_violation`,
        ``prog.cost``, :meth:`_q`, :meth:`_violation`).
        """
        if not (prog.direct and self.predictor == "rmc" and self.constraint == "per-node"):
            return None
        model, qv = _jit.kernel("model_merit"), _jit.kernel("rmc_q_violation")
        return None if model is None or qv is None else (model, qv)

    def _q_violation(self, prog, bud, omega, x, b, fused) -> tuple[np.ndarray, bool, float]:
        """``(q, all finite, violation)`` at ``omega`` (the violation only when finite, else 0.0)."""
        if fused is None:
            q = self._q(prog, bud, omega, x)
            if not np.all(np.isfinite(q)):
                return q, False, 0.0
            return q, True, self._violation(q, b)
        start = time.perf_counter()
        out = fused[1](prog.n, bud.rows, bud.cols, omega, x, float(prog.dt), DEFAULT_RATE_STEP, MIN_STEPS, b)
        self._tick("predict", start)
        return out

    def _qJ(self, prog, bud, omega, x):
        start = time.perf_counter()
        q, J = prog.predict(bud, omega, x)
        self._tick("jacobian", start)
        return q, J

    def _solve(self, prog, bud, lin: Linearization, radius: float):
        start = time.perf_counter()
        # the subproblem aims a margin inside the targets: SCP iterates approach the curved
        # constraint from outside, and would otherwise crawl to within feas_tol of it
        out = prog.solve_linearized(bud, lin.shifted(_MARGIN * self.feas_tol), radius)
        self._tick("solve", start)
        return out

    __call__ = decide

    def reset(self) -> None:
        """Forget what a run taught: the warm starts, and any superset growth.

        Returning to the initial superset keeps runs reproducible bit for bit on a reused
        controller (the next run recompiles the same supersets in the same order).
        """
        self._fixed.last_omega = None
        self._memo = None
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
        t0 = time.perf_counter()
        omega, msg = prog.solve(bud)
        self._tick("solve", t0)
        if omega is None:
            return self._fallback(prog, bud, t, x, b, start, msg)
        prog.last_omega = omega
        return self._finish(prog, bud, t, omega, x, b, 1, start, msg)

    def _decide_scp(self, prog, bud, t, x, b, omega, start) -> Decision:
        rho = self.slack_weight
        q, J = self._qJ(prog, bud, omega, x)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(J))):
            return self._fallback(prog, bud, t, x, b, start, "predictor returned non-finite values")
        cost = prog.cost(omega)
        viol = self._violation(q, b)
        merit = cost + rho * viol
        # SCP iterates approach the (curved) constraint from outside: remember the cheapest
        # iterate that meets it, and return it if the last iterate still needs slack.
        best = (cost, omega, q) if viol <= self.feas_tol else None
        radius = self.trust_radius
        iterations, message, solved_once = 0, "max_iter reached", False
        broyden = self.jacobian_updates == "broyden"
        mask, rows = self._model_rows(prog, bud, x)
        pattern = None
        if mask.flags.c_contiguous:  # the entries SCP updates, and their flat positions
            pr, pc = np.nonzero(mask)
            pattern = (pr, pc, pr * mask.shape[1] + pc)
        # a dense pattern keeps every active column in every row: Broyden's row norms are
        # then one norm
        uniform = pattern is not None and prog.hops is None and mask.shape[0] > 0
        Jm = self._model_jacobian(J, x, mask, rows, pattern)
        lin = self._linearization(omega, q, Jm, x, b, rows)
        fused = self._fused_kernels(prog)
        while iterations < self.max_iter:
            cand, msg = self._solve(prog, bud, lin, radius)
            iterations += 1
            if cand is None:
                if not solved_once:
                    return self._fallback(prog, bud, t, x, b, start, msg, iterations)
                message = f"stopped: {msg}"
                break
            solved_once = True
            if fused is not None and lin.jac.flags.c_contiguous:
                model_viol, cost_new = fused[0](lin.jac, lin.offset, cand)
            else:
                model_viol, cost_new = self._model_violation(lin, cand), prog.cost(cand)
            model = cost_new + rho * model_viol
            predicted = merit - model
            if predicted <= self.tol * (1.0 + abs(merit)):
                message = "converged"
                break
            q_new, finite, viol_new = self._q_violation(prog, bud, cand, x, b, fused)
            if not finite:
                radius *= 0.25
                continue
            merit_new = cost_new + rho * viol_new
            if viol_new <= self.feas_tol and (best is None or cost_new < best[0]):
                best = (cost_new, cand, q_new)
            if broyden:  # the model now reproduces q along the trial step
                Jm = self._broyden(Jm, mask, rows, cand - omega, q_new - q, x, pattern, uniform)
            if (viol_new > self.feas_tol >= model_viol and iterations < self.max_iter
                    and merit - merit_new < 0.5 * predicted):
                # second-order correction: shift the rows by the model's error at the
                # candidate and re-solve around the same centre (one QP and one q)
                err = self._row_values(q_new, b, x, rows) - lin.value(cand)
                if np.any(err > 0):
                    lin2 = lin.shifted(err)
                    cand2, _ = self._solve(prog, bud, lin2, radius)
                    iterations += 1
                    if cand2 is not None:
                        q2, finite2, viol2 = self._q_violation(prog, bud, cand2, x, b, fused)
                        if finite2:
                            cost2 = prog.cost(cand2)
                            if viol2 <= self.feas_tol and (best is None or cost2 < best[0]):
                                best = (cost2, cand2, q2)
                            if broyden:
                                Jm = self._broyden(Jm, mask, rows, cand2 - omega, q2 - q, x, pattern, uniform)
                            if cost2 + rho * viol2 < merit_new:
                                cand, q_new, cost_new, viol_new = cand2, q2, cost2, viol2
                                merit_new = cost2 + rho * viol2
            ratio = (merit - merit_new) / predicted
            if ratio > 1e-4:
                step = float(np.max(np.abs(cand - omega)))
                decrease = merit - merit_new
                omega, q, merit = cand, q_new, merit_new
                if ratio > 0.75 and step > 0.99 * radius:
                    radius = min(2.0 * radius, bud.omega_max)
                if step <= 1e-9 * (1.0 + bud.omega_max):
                    message = "converged"
                    break
                # a small decrease ends SCP at a feasible iterate, or at one the model itself
                # cannot make feasible (an infeasible step); an iterate that the model calls
                # feasible but the predictor does not is still approaching the constraint
                if decrease <= self.rel_stop * (1.0 + abs(merit)) and (
                        viol_new <= self.feas_tol or model_viol > self.feas_tol):
                    message = "converged (relative decrease)"
                    break
                if not broyden:
                    # keep the iterate's finite q if the recomputation fails: the step
                    # then ends at the accepted rates, judged by that q
                    q_exact, J = self._qJ(prog, bud, omega, x)
                    if not (np.all(np.isfinite(q_exact)) and np.all(np.isfinite(J))):
                        message = "stopped: predictor returned non-finite values"
                        break
                    q = q_exact
                    Jm = self._model_jacobian(J, x, mask, rows, pattern)
            else:
                radius *= 0.25
                if radius < 1e-9 * bud.omega_max:
                    message = "trust region collapsed"
                    break
            # only accepted steps move the centre; a rejected one changes the radius (and
            # with Broyden updates the slopes)
            lin = self._linearization(omega, q, Jm, x, b, rows)
        if self._violation(q, b) > self.feas_tol and best is not None:
            _, omega, q = best
            message += "; returned the cheapest iterate that meets the constraint"
        prog.last_omega = omega
        return self._finish(prog, bud, t, omega, x, b, iterations, start, message, q=q)

    def _model_rows(self, prog, bud, x) -> tuple[np.ndarray, np.ndarray]:
        """The Jacobian pattern of the model rows and the rows: uninformed nodes, or the sum."""
        if self.constraint == "per-node":
            rows = np.flatnonzero(~x)
            return prog.pattern_mask(bud)[rows], rows
        return bud.active[None, :].copy(), np.zeros(1, dtype=np.int64)

    def _model_jacobian(self, J, x, mask, rows, pattern=None) -> np.ndarray:
        """The model rows of ``J`` on the pattern ``mask``, +0.0 off it.

        ``pattern``: ``np.nonzero(mask)`` of a C-ordered mask (optionally with the entries' flat
        positions, see :meth:`_flat`), to copy just those entries (the pattern is sparse at
        100 nodes; the same array as through ``np.where``).
        """
        if pattern is not None and self.constraint == "per-node":
            Jm = np.zeros(mask.shape)
            pr, pc, flat = self._flat(pattern, mask)
            Jm.reshape(-1)[flat] = J[rows[pr], pc]
            return Jm
        Jm = J[rows] if self.constraint == "per-node" else J[~x].sum(axis=0, keepdims=True)
        return np.where(mask, Jm, 0.0)

    @staticmethod
    def _flat(pattern, mask) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(rows, cols, flat positions)`` of a pattern given as ``np.nonzero(mask)``, with or
        without its flat positions ``rows * mask.shape[1] + cols`` (``_decide_scp`` adds them
        once per step)."""
        if len(pattern) == 3:
            return pattern
        pr, pc = pattern
        return pr, pc, pr * mask.shape[1] + pc

    def _linearization(self, omega, q, Jm, x, b, rows) -> Linearization:
        qr = q[rows] if self.constraint == "per-node" else np.array([q[~x].sum()])
        return Linearization(center=omega, rows=rows, jac=Jm, offset=qr - b[rows] - Jm @ omega)

    def _row_values(self, q, b, x, rows) -> np.ndarray:
        """``q_r - b_r`` of the model rows (the sum for ``network``)."""
        if self.constraint == "per-node":
            return q[rows] - b[rows]
        return np.array([q[~x].sum() - b[0]])

    def _model_violation(self, lin: Linearization, w: np.ndarray) -> float:
        return float(np.maximum(lin.value(w), 0.0).sum())

    def _broyden(self, Jm, mask, rows, s, dq, x, pattern=None, uniform: bool = False) -> np.ndarray:
        """Broyden's update of the model rows on their pattern: ``Jm s`` becomes ``dq`` exactly.

        Row by row (Schubert's sparse form): the residual ``dq_r - Jm_r s`` is spread over the
        pattern entries of the row in proportion to ``s``, the least change that makes the
        row reproduce the observed change. ``Jm`` is +0.0 off the pattern (as
        :meth:`_model_jacobian` makes it) and stays so; ``pattern`` (``np.nonzero`` of a
        C-ordered ``mask``) computes only the pattern's entries, with the same arithmetic.
        ``uniform`` (with ``pattern``): every row of ``mask`` is the same, so every row of the
        masked step and its squared norm are too; the norm is computed on the first row by
        the same ``einsum`` (the same inner loop on the same numbers) and repeated.
        """
        dqr = dq[rows] if self.constraint == "per-node" else np.array([dq[~x].sum()])
        if pattern is None:
            S = np.where(mask, s[None, :], 0.0)
        else:
            pr, pc, flat = self._flat(pattern, mask)
            if not uniform:
                S = np.zeros(mask.shape)
                S.reshape(-1)[flat] = s[pc]
        if uniform:
            S1 = np.where(mask[:1], s[None, :], 0.0)
            norm2 = np.repeat(np.einsum("ij,ij->i", S1, S1), mask.shape[0])
        else:
            norm2 = np.einsum("ij,ij->i", S, S)
        resid = dqr - Jm @ s
        if pattern is not None and Jm.flags.c_contiguous:
            kern = _jit.kernel("broyden_pattern")
            if kern is not None:  # the operations below, in one compiled call
                return kern(Jm, s, norm2, resid, pr, pc, flat)
        ok = norm2 > 0
        scale = np.where(ok, resid / np.where(ok, norm2, 1.0), 0.0)
        if pattern is None:
            return Jm + scale[:, None] * S
        # off the pattern +0.0 + scale * 0.0 is +0.0: only the pattern's entries change
        out = Jm.copy()
        out.reshape(-1)[flat] = Jm.reshape(-1)[flat] + scale[pr] * s[pc]
        return out

    def _finish(self, prog, bud, t, omega, x, b, iterations, start, message, q=None, status=None) -> Decision:
        if q is None:
            q = self._q(prog, bud, omega, x) if not x.all() else np.zeros(self.n)
        q = np.where(x, 0.0, q)
        slack = self._violation(q, b)
        if status is None:
            status = "optimal" if slack <= self.feas_tol else "relaxed"
        lost = unreachable(bud.rows, bud.cols, x, active=bud.active)
        return Decision(t=float(t), W=bud.to_matrix(omega), omega=omega.copy(), edges=prog.edges, status=status,
                        slack=slack, q=q, target=b, cost=prog.cost(omega), iterations=iterations,
                        solve_time=time.perf_counter() - start, message=message,
                        unreachable=lost, timings=dict(self._clock))

    def _fallback(self, prog, bud, t, x, b, start, message, iterations=0) -> Decision:
        omega = bud.auxiliary(x)
        prog.last_omega = None
        try:
            q = self._q(prog, bud, omega, x)
            if not np.all(np.isfinite(q)):
                raise FloatingPointError
        except Exception:  # noqa: BLE001 - the fallback must never raise
            q = np.where(x, 0.0, 1.0)
        return self._finish(prog, bud, t, omega, x, b, iterations, start, message, q=q, status="fallback")
