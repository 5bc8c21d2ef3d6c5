"""The co-simulation loop: a policy's rates become motion, physics and trees decide what is sent.

Two clocks (docs/cosim.md): physics steps of ``h = 1 / physics_hz`` and controller samples
every ``dt = steps_per_sample * h``. At every sample ``t_k``:

1. the informed state ``X(t_k)`` is sampled;
2. the mapping lists the candidate links and their per-edge bounds ``omega_max`` (pairs
   within the planning range ``R + 2 v_max dt`` for separation targets; the home graph
   for visits) and the policy decides rates on them (:class:`rhcast.control.policy.Topology`);
3. the mapping turns the decided rates into motion targets.

At every physics step ``[t, t + h)``: the channel evaluates every in-range pair's line of
sight at the positions of ``t`` and holds ``rate = beta(d) * LOS`` over the step;
transmissions over the step are drawn exactly (relays inside the step included); the
realised hazard ``rate * h`` is added to each decision edge's interval integral; then the
robots drive one step towards their targets.

Everything observable is emitted as :mod:`rhcast.records` records, in time order, to the
observers (``RunInfo`` first, ``Summary`` last); ``sim`` never imports ``logs``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from rhcast import records as rec
from rhcast.comms import _jit, moment_closure
from rhcast.control.decision import Decision
from rhcast.control.mapping import FormationMapping, MotionMapping, PatrolMapping, coverage_anchors, coverage_fraction
from rhcast.control.mapping import _pairs_within
from rhcast.control.policy import Topology
from rhcast.control.realised import RateRatio, ReliabilityTable, rate_ratio, reliability_from_intervals
from rhcast.errors import ConfigError, InputError, is_interrupt
from rhcast.sim.scenario import ScenarioConfig

__all__ = ["CoveragePolicy", "CosimResult", "CoSimulation", "run_cosim", "INFORM_LEVELS", "Observer", "Recorder",
           "inform_times", "channel_model", "build_mapping", "build_policy", "world_config", "start_forest"]

#: Shares of the team at which the time to inform is reported.
INFORM_LEVELS = (0.2, 0.4, 0.6, 0.8, 1.0)

Observer = Callable[[rec.Record], None]


class CoveragePolicy:
    """No communication-aware motion: every candidate rate is 0, robots keep to their anchors.

    A :class:`~rhcast.control.policy.Policy`; its decisions predict nothing (``q`` is NaN).

    Args:
        n: number of robots.
        dt: sample period (s).
    """

    def __init__(self, n: int, *, dt: float):
        self.n = int(n)
        self.dt = float(dt)

    def reset(self) -> None:
        """Nothing to forget."""

    def decide(self, t: float, x, *, topology: Topology | None = None) -> Decision:
        """Zero rates on every candidate link."""
        if topology is None:
            edges = np.zeros((0, 2), dtype=np.int64)
        else:
            edges = np.column_stack([topology.rows, topology.cols]).astype(np.int64)
        z = np.zeros(self.n)
        return Decision(t=float(t), W=np.zeros((self.n, self.n)), omega=np.zeros(edges.shape[0]), edges=edges,
                        status="optimal", slack=0.0, q=np.full(self.n, np.nan), target=z, cost=0.0, iterations=0,
                        solve_time=0.0, message="coverage only")


class Recorder:
    """An observer that keeps the records it receives (all, or only some types), in order.

    Args:
        types: record classes to keep (default: every record).

    Example:
        >>> from rhcast import records
        >>> keep = Recorder(types=(records.Transmission,))
        >>> keep(records.Transmission(t=1.5, receiver=2, sender=0))
        >>> [(r.receiver, r.sender) for r in keep.of(records.Transmission)]
        [(2, 0)]
    """

    def __init__(self, types: Iterable[type] | None = None):
        self.types = tuple(types) if types is not None else None
        self.records: list[rec.Record] = []

    def __call__(self, record: rec.Record) -> None:
        if self.types is None or isinstance(record, self.types):
            self.records.append(record)

    def of(self, cls: type) -> list:
        """The kept records of type ``cls``, in order."""
        return [r for r in self.records if isinstance(r, cls)]


@dataclass(frozen=True)
class CosimResult:
    """Outcome of one co-simulation run.

    Attributes:
        scenario, policy: names.
        seed: the run's root seed.
        n: robots.
        informed_times: ``(n,)`` time each robot was informed (``inf`` if never; 0 for the
            source).
        t_inform: time at which ``20/40/60/80/100 %`` of the team was informed (``None``
            if never within the run).
        t_end: simulated seconds of the run (the end of the last interval).
        coverage: time average of the covered share of the box over the sample times.
        coverage_trace: ``(K,)`` covered share at every sample.
        rate: realised against desired rates (:class:`~rhcast.control.realised.RateRatio`).
        reliability: predicted ``q`` against outcomes
            (:class:`~rhcast.control.realised.ReliabilityTable`; empty for policies that
            predict nothing).
        status_counts: decisions by status.
        n_transmissions: transmissions that informed a robot.
        wall_time: wall-clock seconds of the broadcast phase.
        realtime_factor: ``t_end / wall_time``.
        timings: wall-clock seconds by part: ``physics`` (the world's step: motion,
            pymunk and transmissions), ``los`` (its link layer), ``channel`` (the rate
            ledger), ``controller``, ``mapping``, ``coverage``, ``bounds``, ``observers``,
            and ``setup`` (outside the timed broadcast phase); ``cpu`` is the process's CPU
            seconds over the broadcast phase (less noisy than wall time on a shared machine).
        complete: every robot informed.
    """

    scenario: str
    policy: str
    seed: int
    n: int
    informed_times: np.ndarray = field(repr=False)
    t_inform: tuple
    t_end: float
    coverage: float
    coverage_trace: np.ndarray = field(repr=False)
    rate: RateRatio = field(repr=False)
    reliability: ReliabilityTable = field(repr=False)
    status_counts: dict
    n_transmissions: int
    wall_time: float
    realtime_factor: float
    timings: dict = field(repr=False)
    complete: bool

    @property
    def broadcast_time(self) -> float:
        """Time at which the last robot was informed (``inf`` if some never was)."""
        return float(np.max(self.informed_times))

    def metrics(self) -> dict[str, Any]:
        """Everything but the wall-clock figures: a pure function of the config and the seed."""
        rr = self.rate
        return {
            "scenario": self.scenario, "policy": self.policy, "seed": self.seed, "n": self.n,
            "t_inform": [None if v is None else float(v) for v in self.t_inform],
            "t_end": float(self.t_end), "complete": bool(self.complete),
            "coverage": float(self.coverage),
            "rate_ratio": {"pooled": _num(rr.pooled), "p10": _num(rr.p10), "median": _num(rr.median),
                           "p90": _num(rr.p90), "n_links": rr.n_links, "desired": float(rr.desired),
                           "realised": float(rr.realised)},
            "status_counts": dict(self.status_counts), "n_transmissions": int(self.n_transmissions),
            "reliability": self.reliability.rows(),
        }

    def to_json(self) -> dict[str, Any]:
        """The command line's JSON object: :meth:`metrics` plus ``wall_time`` and ``realtime_factor``."""
        out = self.metrics()
        out["wall_time"] = float(self.wall_time)
        out["realtime_factor"] = _num(self.realtime_factor)
        return out


def _num(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def inform_times(informed_times: np.ndarray, levels: Sequence[float] = INFORM_LEVELS) -> tuple:
    """Time at which each share of the team was informed (``None`` if never)."""
    T = np.sort(np.asarray(informed_times, dtype=np.float64))
    n = T.size
    out = []
    for lv in levels:
        k = max(1, int(math.ceil(lv * n - 1e-9)))
        out.append(float(T[k - 1]) if np.isfinite(T[k - 1]) else None)
    return tuple(out)


# ---------------------------------------------------------------------------------- building
def channel_model(config: ScenarioConfig):
    """The channel's closed forms for a scenario, with ``d_min = 2 r_b + mapping.gap``.

    Raises:
        ConfigError: the tree radius is a distribution (the closed forms take one radius).
    """
    return dataclasses.replace(config.channel_model(), d_min=2.0 * config.robots.radius + config.mapping.gap)


def start_forest(config: ScenarioConfig, seed: int):
    """The forest :class:`~rhcast.sim.World` builds for ``seed``, drawn from the same stream.

    The world derives one ``SeedSequence(seed, spawn_key=(k,))`` per concern (its
    :data:`~rhcast.sim.world.STREAMS`), so the forest depends on the seed and the forest
    table alone; drawing it first lets the team start at anchors moved out of its trees.
    """
    from rhcast.sim.forest import generate_forest
    from rhcast.sim.world import STREAMS

    return generate_forest(config.forest, rng=np.random.SeedSequence(seed, spawn_key=(STREAMS.index("forest"),)))


def world_config(config: ScenarioConfig, seed: int) -> tuple[ScenarioConfig, np.ndarray]:
    """The world the run steps: start positions and the link layer's planning range.

    With ``run.start = "anchors"`` the robots start at their coverage anchors (the homes of
    ``patrol``), moved out of the trees of this seed's forest; the link layer lists the
    pairs within the formation's planning range ``R + 2 v_max dt`` (what
    :class:`~rhcast.records.Links` records carry).

    Returns:
        ``(config, anchors)``: the configuration to build the world from and the anchors.
    """
    n = config.robots.count
    forest = start_forest(config, seed)
    anchors = coverage_anchors(n, config.forest.width, config.forest.height)
    rb, clr = config.robots.radius, max(config.robots.clearance, 0.1)
    anchors = _free_points(forest, anchors, rb, clr)
    if config.run.start == "anchors":
        from scipy.spatial import cKDTree

        tight = forest.clearance(anchors, rb) < config.robots.clearance
        close = cKDTree(anchors).query_pairs(2.0 * rb + config.robots.clearance) if n > 1 else set()
        if tight.any() or close:
            raise ConfigError(
                f"robots.count: {n} robots of radius {rb} m do not fit at their coverage anchors in the "
                f"{config.forest.width} x {config.forest.height} m box with this forest (density "
                f"{config.forest.density}); use fewer or smaller robots, a larger box, a lower forest.density, "
                f"or run.start = 'placement'")
    changes: dict[str, Any] = {}
    if config.run.start == "anchors":
        changes["robots"] = {"placement": "points", "points": [[float(x), float(y)] for x, y in anchors]}
        changes["run"] = {"start": "placement"}  # the world now places the robots at these points
    if config.mapping.kind == "formation":
        plan = config.channel.range + 2.0 * config.robots.max_speed * config.policy.dt
        changes["channel"] = {"planning_range": max(plan, config.channel.planning_range or 0.0)}
    return (config.updated(changes) if changes else config), anchors


def _free_points(forest, points: np.ndarray, radius: float, clearance: float) -> np.ndarray:
    """Move points that a robot disc cannot occupy to a nearby point where it can.

    First radially out of the tree a point overlaps (a few rounds, since a pushed point may
    land in a neighbour); points still blocked (inside a thicket) go to the nearest free
    point of rings of candidates around them, 0.25 m apart, up to 10 m. The result stays
    in the box by ``radius + clearance``.
    """
    orig = np.array(points, dtype=np.float64)
    P = orig.copy()
    if forest.n_trees == 0:
        return P
    lo = radius + clearance
    hi = np.array([forest.width - lo, forest.height - lo])

    def inside(Q):
        return np.clip(Q, lo, hi)

    for _ in range(4):
        bad = np.flatnonzero(forest.clearance(P, radius) < clearance)
        if bad.size == 0:
            return P
        _, k = forest.kdtree.query(P[bad])
        c, r = forest.centers[k], forest.radii[k]
        v = P[bad] - c
        nv = np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)
        P[bad] = inside(c + v / nv * (r + radius + clearance + 1e-6)[:, None])
    bad = np.flatnonzero(forest.clearance(P, radius) < clearance)
    ang = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    for i in bad:
        for rad in np.arange(0.25, 10.0 + 1e-9, 0.25):
            cand = inside(orig[i] + rad * ring)
            ok = np.flatnonzero(forest.clearance(cand, radius) >= clearance)
            if ok.size:
                P[i] = cand[ok[np.argmin(np.linalg.norm(cand[ok] - orig[i], axis=1))]]
                break
    return P


def build_mapping(config: ScenarioConfig, channel, anchors: np.ndarray) -> MotionMapping:
    """The scenario's mapping around ``anchors`` (the coverage anchors, or the patrol homes)."""
    m = config.mapping
    if m.kind == "formation":
        return FormationMapping(anchors, expected_rate=channel.expected_rate, R=channel.R,
                                v_max=config.robots.max_speed, d_min=channel.d_min, w_anchor=m.w_anchor,
                                w_link=m.w_link, omega_floor=m.omega_floor, feedback_gain=m.feedback_gain,
                                bound=m.bound)
    return PatrolMapping(anchors, expected_rate=channel.expected_rate, R=channel.R,
                         speed=config.robots.max_speed, tau_c=m.tau_c, contact_distance=m.contact_distance,
                         visit_range=config.visit_range(), detour=m.detour, utilisation=m.utilisation,
                         success=m.success, credit_cap=m.credit_cap)


#: The controller's superset: pairs within this multiple of the planning range are listed
#: in every topology (``omega_max = 0`` beyond the planning range) so that the links of the
#: near future are compiled for before they are needed (recompiles stay rare).
SUPERSET_FACTOR = 1.5


def candidate_adjacency(n: int, pairs: np.ndarray) -> np.ndarray:
    """Symmetric 0/1 ``(n, n)`` pattern of unordered ``pairs``."""
    A = np.zeros((n, n))
    if pairs.size:
        A[pairs[:, 0], pairs[:, 1]] = 1.0
        A[pairs[:, 1], pairs[:, 0]] = 1.0
    return A


def build_policy(config: ScenarioConfig, n: int, adjacency, *, superset=None):
    """The scenario's policy (``rhc``, ``open-loop`` or ``coverage``) on the initial candidates.

    Args:
        config: the scenario.
        n: robots.
        adjacency: ``(n, n)`` pattern of the candidate links at the first sample.
        superset: links later topologies may hold (compiled for once; see
            :class:`~rhcast.control.RecedingHorizonController`).
    """
    p = config.policy
    if p.kind == "coverage":
        return CoveragePolicy(n, dt=p.dt)
    from rhcast.control import OpenLoop, RecedingHorizonController

    if p.kind == "open-loop":
        return OpenLoop(adjacency, mu=p.mu, budget=p.budget, dt=p.dt)
    return RecedingHorizonController(adjacency, mu=p.mu, r=p.r, dt=p.dt, budget=p.budget, predictor=p.predictor,
                                     constraint=p.constraint, omega_min=p.omega_min,
                                     slack_weight=p.slack_weight, max_iter=p.max_iter, superset=superset,
                                     jacobian_hops=None if p.jacobian_hops == "dense" else p.jacobian_hops)


def _topology_arrays(P: np.ndarray, near: float | None, pairs: np.ndarray, wmax: np.ndarray, n: int):
    """A sample's candidate links as the controller's directed edges.

    The candidate ``pairs`` (bounds ``wmax``) come first, then (``near`` not ``None``) the
    pairs within ``near`` that are not candidates, at bound 0, in ``(i, j)`` order. Every
    pair gives both directions: ``rows = [i, j]``, ``cols = [j, i]``, ``ub = [w, w]``.

    Returns:
        ``(rows, cols, ub, edges, edge_code)``: ``edges`` the ``(2L, 2)`` ``[rows, cols]``
        and ``edge_code`` the unordered pair ``min n + max`` of every edge (the ledger's key).
    """
    pairs = np.ascontiguousarray(pairs, dtype=np.int64).reshape(-1, 2)
    wmax = np.ascontiguousarray(wmax, dtype=np.float64).reshape(-1)
    kern = _jit.kernel("topology_arrays")
    if kern is not None:  # the lines below in one compiled pass
        return kern(np.ascontiguousarray(P, dtype=np.float64), -1.0 if near is None else float(near), pairs,
                    wmax, int(n))
    if near is not None:
        far = _pairs_within(P, near)
        extra = far[~np.isin(far[:, 0] * n + far[:, 1], pairs[:, 0] * n + pairs[:, 1])]
        pairs = np.concatenate([pairs, extra])
        wmax = np.concatenate([wmax, np.zeros(extra.shape[0])])
    rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
    ub = np.concatenate([wmax, wmax])
    edges = np.column_stack([rows, cols]).astype(np.int64)
    return rows, cols, ub, edges, np.minimum(rows, cols) * n + np.maximum(rows, cols)


def _policy_name(policy) -> str:
    return getattr(policy, "name", type(policy).__name__)


class _Clock:
    """Wall-clock seconds by part."""

    PARTS = ("setup", "physics", "los", "channel", "controller", "mapping", "coverage", "bounds", "observers")

    def __init__(self):
        self.s = dict.fromkeys(self.PARTS, 0.0)


class CoSimulation:
    """A scenario's closed loop: policy, mapping, robots in the forest, channel.

    Args:
        config: the :class:`~rhcast.sim.scenario.ScenarioConfig`.
        policy: a :class:`~rhcast.control.policy.Policy` to use instead of the one the
            config names (its ``dt`` must equal ``config.policy.dt``).
        policy_name: name reported for a custom ``policy`` (default its class name).

    Example:
        >>> from rhcast.sim.scenario import load_scenario
        >>> cfg = load_scenario("forest-formation", overrides={"run": {"duration": 5.0}})
        >>> result = CoSimulation(cfg).run(seed=1)   # doctest: +SKIP
    """

    def __init__(self, config: ScenarioConfig, *, policy=None, policy_name: str | None = None):
        if not isinstance(config, ScenarioConfig):
            raise InputError(f"config must be a ScenarioConfig; got {type(config).__name__}")
        if policy is not None and abs(float(getattr(policy, "dt", np.nan)) - config.policy.dt) > 1e-12:
            raise InputError(f"policy.dt must equal config.policy.dt = {config.policy.dt}; "
                             f"got {getattr(policy, 'dt', None)!r}")
        self.config = config
        self._policy = policy
        self.policy_name = policy_name or (config.policy.kind if policy is None else _policy_name(policy))

    def run(self, *, seed: int | None = None, observers: Iterable[Observer] = (),
            progress: Callable[[float, float], None] | None = None) -> CosimResult:
        """Run the scenario once.

        Args:
            seed: root seed (default ``config.run.seed``); forest, placement and channel
                draws all derive from it.
            observers: callables receiving every :mod:`rhcast.records` record in time order.
            progress: called as ``progress(t, duration)`` at every sample.

        Returns:
            The :class:`CosimResult`.

        Raises:
            ConfigError: the world cannot be built (e.g. robots cannot be placed).
            KeyboardInterrupt: Ctrl-C during the run; with observers, the run first emits
                a ``Summary`` of what it simulated so far (its metrics carry
                ``"interrupted": True``), so a log of it is complete up to that point.
        """
        from rhcast.sim.world import World

        cfg = self.config
        seed = cfg.run.seed if seed is None else int(seed)
        if seed < 0:
            raise InputError(f"seed must be an integer >= 0; got {seed}")
        obs = list(observers)
        clock = _Clock()
        tick = time.perf_counter

        def emit(record: rec.Record) -> None:
            t_obs = tick()
            for o in obs:
                o(record)
            clock.s["observers"] += tick() - t_obs

        prime_kernels()  # set-up: numba's compile or load is not the run's time
        start = tick()
        wcfg, anchors = world_config(cfg, seed)
        world = World(wcfg)
        info = world.reset(seed=seed)
        n = cfg.robots.count
        channel = channel_model(cfg)
        mapping = build_mapping(cfg, channel, anchors)
        mapping.reset()
        h = cfg.h
        S = cfg.steps_per_sample
        dt = S * h
        P = info.positions
        near = (SUPERSET_FACTOR * mapping.planning_range(dt)) if isinstance(mapping, FormationMapping) else None
        if self._policy is not None:
            policy = self._policy
        else:
            pairs0, _ = mapping.candidates(P, dt)
            superset = candidate_adjacency(n, _pairs_within(P, near)) if near is not None else None
            policy = build_policy(cfg, n, candidate_adjacency(n, pairs0), superset=superset)
        policy.reset()
        los_start = world.link_seconds  # the world times its link layer (cheaper than a wrapper here)
        ledger = _jit.kernel("ledger_add")  # None: the numpy ledger
        same_points = _jit.kernel("points_equal") or np.array_equal
        predicts = self._policy is None and cfg.policy.kind == "rhc"
        # the bounds only go into DecisionRecords: skip them when nobody listens
        bounds_on = bool(obs) and cfg.run.informed_bounds and not isinstance(policy, CoveragePolicy)
        clock.s["setup"] = tick() - start
        if obs:
            emit(rec.RunInfo(kind="cosim", scenario=cfg.name, seed=seed, config=cfg.to_dict(), n=n,
                             policy=self.policy_name))
            emit(world.forest_record())

        run_start = tick()
        cpu_start = time.process_time()
        K = max(1, int(math.ceil(cfg.run.duration / dt - 1e-9)))
        rec_every = max(1, int(round(cfg.physics_hz / cfg.run.record_hz)))
        replan_every = max(1, int(round(cfg.physics_hz / cfg.mapping.replan_hz)))
        W_box, H_box = cfg.forest.width, cfg.forest.height
        cov_trace: list[float] = []
        intervals: list[rec.IntervalRates] = []
        status_counts: dict[str, int] = {}
        n_tx = 0
        step_index = 0
        last_targets: np.ndarray | None = None
        last_given: np.ndarray | None = None  # the mapping's array last_targets copies
        last_modes: list[str] | None = None
        t_end = 0.0
        informed = np.asarray(info.informed, dtype=bool).copy()
        interrupted = False  # Ctrl-C: the run still ends with its (partial) Summary, then re-raises
        t_now = 0.0
        try:
            for k in range(K):
                t0 = k * dt
                if progress is not None:
                    progress(t0, cfg.run.duration)
                t_c = tick()
                cov_trace.append(coverage_fraction(P, W_box, H_box, cfg.mapping.sensing_radius,
                                                   resolution=cfg.mapping.coverage_resolution))
                clock.s["coverage"] += tick() - t_c
                if obs:
                    emit(rec.Informed(t=t0, informed=informed.copy()))
                if cfg.run.stop_when_informed and informed.all():
                    break
                # the sample: candidates, decision, plan
                t_m = tick()
                pairs, wmax = mapping.candidates(P, dt)
                clock.s["mapping"] += tick() - t_m
                # the near future listed too, at omega_max = 0; both directions of every pair
                rows, cols, ub, edges, edge_code = _topology_arrays(P, near, pairs, wmax, n)
                topo = Topology(n=n, rows=rows, cols=cols, omega_max=ub)
                t_p = tick()
                decision = policy.decide(t0, informed.astype(np.int64), topology=topo)
                clock.s["controller"] += tick() - t_p
                W = np.asarray(decision.W)
                omega = W[rows, cols] if rows.size else np.zeros(0)
                status_counts[decision.status] = status_counts.get(decision.status, 0) + 1
                bounds = None
                if bounds_on and not informed.all():
                    t_b = tick()
                    lo, up = moment_closure.expected_informed_bounds(W, informed.astype(np.int64), [dt], method="rk4",
                                                                     step=dt / 8)
                    bounds = np.array([lo[0], up[0]])
                    clock.s["bounds"] += tick() - t_b
                q_pred = np.asarray(decision.q, dtype=np.float64) if predicts else np.full(n, np.nan)
                if obs:
                    emit(rec.DecisionRecord(t=t0, edges=edges, omega=omega, status=decision.status,
                                            slack=float(decision.slack), cost=float(decision.cost),
                                            iterations=int(decision.iterations), solve_time=float(decision.solve_time),
                                            q=np.asarray(decision.q, dtype=np.float64),
                                            target=np.asarray(decision.target, dtype=np.float64),
                                            message=str(decision.message), informed_bounds=bounds))
                t_m = tick()
                mapping.plan(t0, P, edges, omega, dt)
                clock.s["mapping"] += tick() - t_m
                ledger_links = ledger_pairs = None  # the ledger's cache is per interval (its edges)
                realised = np.zeros(rows.size)
                seen = np.zeros(rows.size)  # realised already passed to mapping.observe
                t_seen = t0
                start_state = informed.copy()
                # the physics steps' own timings add up here, into the clock once per interval
                s_map = s_phys = s_chan = 0.0
                for s in range(S):
                    t = t0 + s * h
                    t_m = tick()
                    if s and s % replan_every == 0:
                        mapping.observe(t_seen, t, edges, omega * (t - t_seen), realised - seen)
                        mapping.replan(t, P)
                        seen, t_seen = realised.copy(), t
                    targets, modes = mapping.targets(t, P)
                    if last_targets is None:
                        changed = True
                    elif type(targets) is np.ndarray and targets.ndim == 2:
                        # a read-only array handed out again cannot have changed
                        changed = not ((targets is last_given and not targets.flags.writeable)
                                       or same_points(targets, last_targets))
                    else:
                        changed = not np.array_equal(targets, last_targets)
                    t_x = tick()
                    s_map += t_x - t_m
                    if changed:
                        world.set_targets(targets)
                        last_targets = np.array(targets, copy=True)
                        last_given = targets
                        t_w = tick()
                        s_phys += t_w - t_x
                        t_x = t_w
                    # the links of t (info.link_state) are held over [t, t + h): the world's
                    # transmissions use them
                    links = info.link_state
                    if obs:
                        if s == 0 or modes != last_modes:
                            emit(rec.Targets(t=t, targets=last_targets.copy(), mode=list(modes)))
                        if step_index % rec_every == 0:
                            emit(rec.Poses(t=t, positions=P, velocities=info.velocities))
                            emit(links.to_record(t))
                        t_x = tick()
                    last_modes = modes
                    lp = links.pairs
                    if lp.size and edge_code.size:
                        # the link layer hands out the same pairs array while the pairs stand
                        # (and the same state while nothing changed): reuse what depends on them
                        if lp is not ledger_pairs:
                            codes = lp[:, 0] * n + lp[:, 1]
                            ledger_pos = np.minimum(np.searchsorted(codes, edge_code), codes.size - 1)
                            ledger_hit = codes[ledger_pos] == edge_code
                            ledger_pairs = lp
                        if ledger is not None:  # compiled: the same operations in one call
                            ledger(realised, links.rate, ledger_pos, ledger_hit, h)
                        else:
                            if links is not ledger_links:
                                ledger_add = np.where(ledger_hit, links.rate[ledger_pos], 0.0) * h
                                ledger_links = links
                            realised += ledger_add
                    t_w = tick()
                    s_chan += t_w - t_x
                    info = world.step()
                    s_phys += tick() - t_w
                    P = info.positions
                    if info.transmissions:
                        n_tx += len(info.transmissions)
                        if obs:
                            for tr in info.transmissions:
                                emit(tr)
                    step_index += 1
                clock.s["mapping"] += s_map
                clock.s["physics"] += s_phys
                clock.s["channel"] += s_chan
                informed = np.asarray(info.informed, dtype=bool).copy()
                t_end = t0 + dt
                interval = rec.IntervalRates(t0=t0, t1=t_end, edges=edges, desired=omega * dt, realised=realised,
                                             q_pred=q_pred, uninformed_at_start=~start_state,
                                             uninformed_at_end=~informed)
                intervals.append(interval)
                t_m = tick()
                mapping.observe(t_seen, t_end, edges, omega * (t_end - t_seen), realised - seen)
                clock.s["mapping"] += tick() - t_m
                if obs:
                    emit(interval)
            else:
                if obs:
                    emit(rec.Informed(t=t_end, informed=informed.copy()))
        except BaseException as exc:  # Ctrl-C, also when compiled code surfaced it as another error
            if not is_interrupt(exc):
                raise
            if not obs:
                if isinstance(exc, KeyboardInterrupt):
                    raise
                raise KeyboardInterrupt from exc
            interrupted = True
            t_end = max(t_end, t_now)
            informed = np.asarray(world.informed_times <= t_end, dtype=bool)
        wall = tick() - run_start
        cpu = time.process_time() - cpu_start
        T = world.informed_times
        timings = dict(clock.s)
        timings["cpu"] = cpu
        timings["los"] = world.link_seconds - los_start
        timings["physics"] -= timings["los"]  # the world's step runs its link layer: report it apart
        result = CosimResult(
            scenario=cfg.name, policy=self.policy_name, seed=seed, n=n, informed_times=T,
            t_inform=inform_times(T), t_end=float(t_end),
            coverage=float(np.mean(cov_trace)) if cov_trace else float("nan"),
            coverage_trace=np.array(cov_trace), rate=rate_ratio(intervals),
            reliability=reliability_from_intervals(intervals), status_counts=status_counts, n_transmissions=n_tx,
            wall_time=wall, realtime_factor=t_end / wall if wall > 0 else float("inf"),
            timings=timings, complete=bool(informed.all()))
        if obs:
            metrics = result.metrics()
            if interrupted:
                metrics["interrupted"] = True
            emit(rec.Summary(t=float(t_end), metrics=metrics))
        if interrupted:
            raise KeyboardInterrupt
        return result


_PRIMED = {"done": False}


def prime_kernels() -> float:
    """Compile (once per machine) or load the compiled kernels now, by a tiny co-simulation.

    A run calls this in its set-up, so that numba's work is not in the timed span (the
    first run on a machine would otherwise report a real-time factor of about 1). The tiny
    run goes through the code paths of the scenarios (link layer, transmissions, robot
    motion, separation targets, the rmc controller and its QPs), so the kernels get the
    argument types they will see. Once per process; nothing when the kernels are off.

    Returns:
        The seconds it took (0 when there was nothing to do).
    """
    from rhcast.comms import _jit
    from rhcast.sim.scenario import load_scenario

    if _PRIMED["done"] or not _jit.jit_active():
        return 0.0
    start = time.perf_counter()
    _PRIMED["done"] = True
    tiny = load_scenario("forest-formation", overrides={
        "forest": {"width": 16.0, "height": 16.0, "density": 0.3},
        "robots": {"count": 4}, "channel": {"range": 8.0},
        "run": {"duration": 3.0, "stop_when_informed": False, "informed_bounds": False}})
    CoSimulation(tiny).run(seed=0)
    # the tiny run need not inform anyone: one step of the world's transmission draw that
    # surely does (the search after the quick test), with the argument types of a world's
    # (a link state's arrays are read-only)
    from rhcast.comms.channel import _transmit

    pairs, rate = np.array([[0, 1], [1, 2]], dtype=np.int64), np.array([1e9, 0.0])
    pairs.setflags(write=False)
    rate.setflags(write=False)
    _transmit(np.array([True, False, False]), pairs, rate, float(tiny.h), np.random.default_rng(0))
    return time.perf_counter() - start


def run_cosim(config: ScenarioConfig, *, seed: int | None = None, observers: Iterable[Observer] = (),
              progress: Callable[[float, float], None] | None = None, policy=None) -> CosimResult:
    """Run a scenario once: ``CoSimulation(config, policy=policy).run(seed=..., ...)``."""
    return CoSimulation(config, policy=policy).run(seed=seed, observers=observers, progress=progress)
