"""Controller speed benchmark: wall-clock time of every receding-horizon step in closed loop.

``rhcast bench controller`` times :meth:`RecedingHorizonController.decide` over every step
of seeded closed-loop runs (20 per case by default) and reports, per case, the median, 90th
percentile and maximum step time, the convex solves per step, the share of step statuses,
and where the time went: the share of the summed step times spent in predictions (``q``
only), Jacobians (``q`` and its gradient), convex solves, cvxpy compiles and the rest
(:attr:`Decision.timings <rhcast.control.Decision.timings>`).

Two kinds of cases (:data:`CASES`):

- ``fixed``: the paper's cells (docs/paper.md): a fresh connected Erdős–Rényi graph per
  run, receiver budget, per-node constraint, source node 0, run on the exact simulator
  (:func:`~rhcast.control.run_network`) until everyone is informed;
- ``moving``: a co-simulation-like team: ``n`` points doing a random walk in a square
  (reflected at the walls), the candidate links at every sample are the pairs within range
  ``R`` (both directions) with caps falling linearly with distance, ``link`` budget; the
  controller gets a new :class:`~rhcast.control.Topology` at every step (the candidate set
  changes at almost every step) and the informed state advances by one exact sample of
  the broadcast under the decided rates. Runs stop when everyone is informed or after
  :data:`MOVING_STEPS` samples.

Targets are wall-clock budgets relative to ``dt`` (a step must fit well inside its sample
period); they are reported, never asserted, and a shared machine misses them. Every step's
CPU time (``time.process_time`` around ``decide``) is reported beside its wall-clock time:
on a machine shared with other jobs the wall-clock time of a step includes the time the
process waited for a core, its CPU time much less so, which makes before/after comparisons
possible under load (the targets are still judged on wall-clock time).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable

import time

import networkx as nx
import numpy as np
from rich.table import Table

from rhcast.comms.stochastic import broadcast_times
from rhcast.control import RecedingHorizonController, Topology, run_network
from rhcast.tools.graphs import connected_gnp

__all__ = ["ControllerCase", "ControllerRow", "CASES", "PHASES", "MOVING_STEPS", "bench_controller",
           "controller_table", "moving_team"]

#: Phases of a step, as keyed in :attr:`Decision.timings <rhcast.control.Decision.timings>`;
#: ``other`` is the step's time outside them.
PHASES = ("predict", "jacobian", "solve", "compile", "other")

#: Samples per run of a ``moving`` case at most.
MOVING_STEPS = 15


@dataclass(frozen=True)
class ControllerCase:
    """One benchmarked configuration.

    Attributes:
        kind: ``"fixed"`` (paper graph, :func:`run_network`) or ``"moving"`` (a new topology
            every step, see the module docstring).
        n, mu, dt, r, predictor: the controller's settings.
        p: Erdős–Rényi edge probability (``fixed``), or the mean number of neighbours within
            range (``moving``).
        budget: budget model.
        targets: ``(median, p90, max)`` step-time budgets in seconds (``None``: not a target).
    """

    kind: str
    n: int
    p: float
    mu: float
    dt: float
    r: float
    predictor: str
    budget: str = "receiver"
    targets: tuple[float | None, float | None, float | None] = (None, None, None)


#: The paper's two cells, one row per predictor, then moving teams of 15 and 100 robots.
CASES = (
    ControllerCase("fixed", 15, 0.3, 2.0, 1.0, 0.22, "exact", targets=(0.02, 0.2, 0.5)),
    ControllerCase("fixed", 15, 0.3, 2.0, 1.0, 0.22, "rmc"),
    ControllerCase("fixed", 15, 0.3, 2.0, 1.0, 0.22, "onehop"),
    ControllerCase("fixed", 100, 0.05, 4.0, 0.1, 2.8, "rmc", targets=(0.02, 0.02, 0.05)),
    ControllerCase("fixed", 100, 0.05, 4.0, 0.1, 2.8, "onehop"),
    ControllerCase("moving", 15, 5.0, 2.0, 1.0, 0.22, "exact", budget="link"),
    ControllerCase("moving", 15, 5.0, 2.0, 1.0, 0.22, "rmc", budget="link"),
    ControllerCase("moving", 100, 5.0, 2.0, 1.0, 0.22, "rmc", budget="link", targets=(0.05, 0.2, None)),
)


@dataclass(frozen=True)
class ControllerRow:
    """Measured step times of one case over all steps of all runs.

    Attributes:
        kind, n, predictor, budget, dt: the case.
        runs, steps: closed-loop runs, and decisions timed over all of them.
        median_s, p90_s, max_s: step wall-clock time statistics (seconds).
        cpu_median_s, cpu_p90_s, cpu_max_s: the same statistics of the steps' CPU times.
        mean_iterations: convex solves per step.
        optimal_share, relaxed_share, fallback_share: shares of the step statuses.
        phase_shares: share of the summed step time per phase of :data:`PHASES` (empty when
            the controller does not report timings).
        target_median_s, target_p90_s, target_max_s: the case's budgets (``None``: none).
        met: every budget of the case met (``None`` when it has none).
    """

    kind: str
    n: int
    predictor: str
    budget: str
    dt: float
    runs: int
    steps: int
    median_s: float
    p90_s: float
    max_s: float
    cpu_median_s: float
    cpu_p90_s: float
    cpu_max_s: float
    mean_iterations: float
    optimal_share: float
    relaxed_share: float
    fallback_share: float
    phase_shares: dict
    target_median_s: float | None
    target_p90_s: float | None
    target_max_s: float | None
    met: bool | None

    def as_dict(self) -> dict:
        """Plain-data view for JSON."""
        return asdict(self)


def moving_team(n: int, mean_neighbours: float, *, rng, steps: int = MOVING_STEPS, cap: float = 2.0,
                speed: float = 0.25):
    """Candidate links of ``n`` points on a random walk: one :class:`Topology` per sample.

    The points start uniform in a square of side ``sqrt(pi n / mean_neighbours)`` (so a
    point has ``mean_neighbours`` others within the range ``R = 1`` on average) and move by
    ``speed * R`` per sample in a uniformly random direction, reflected at the walls. At
    each sample the candidates are the pairs closer than ``R`` (both directions), capped at
    ``cap * (1 - d / R)``.

    Args:
        n: points.
        mean_neighbours: expected number of points within range of a point.
        rng: numpy Generator (keyword-only).
        steps: samples.
        cap: rate cap of a pair at distance 0.
        speed: displacement per sample, in units of the range.

    Returns:
        A list of ``steps`` topologies.
    """
    side = float(np.sqrt(np.pi * n / mean_neighbours))
    pos = rng.uniform(0.0, side, size=(n, 2))
    out = []
    for _ in range(steps):
        d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
        near = (d < 1.0) & ~np.eye(n, dtype=bool)
        rows, cols = np.nonzero(near)
        out.append(Topology(n=n, rows=rows, cols=cols, omega_max=cap * (1.0 - d[rows, cols])))
        angle = rng.uniform(0.0, 2.0 * np.pi, size=n)
        pos = pos + speed * np.column_stack([np.cos(angle), np.sin(angle)])
        pos = np.abs(pos)  # reflect at 0 and at the far wall
        pos = np.where(pos > side, 2.0 * side - pos, pos)
    return out


class _CpuTimed:
    """A policy that forwards to ``policy`` and records the CPU time of every ``decide``."""

    def __init__(self, policy):
        self.policy = policy
        self.cpu: list[float] = []

    @property
    def dt(self) -> float:
        return self.policy.dt

    def reset(self) -> None:
        self.policy.reset()

    def decide(self, t, x, **kw):
        start = time.process_time()
        d = self.policy.decide(t, x, **kw)
        self.cpu.append(time.process_time() - start)
        return d

    __call__ = decide


def _fixed_run(case: ControllerCase, seed: int, k: int, quick: bool) -> tuple[list, list]:
    G, _ = connected_gnp(case.n, case.p, seed + 1000 * k)
    A = nx.to_numpy_array(G)
    ctrl = _CpuTimed(RecedingHorizonController(A, mu=case.mu, r=case.r, dt=case.dt, predictor=case.predictor,
                                               budget=case.budget))
    x0 = np.eye(case.n, dtype=int)[0]
    if quick:
        return [ctrl.decide(0.0, x0)], ctrl.cpu
    return list(run_network(ctrl, x0, rng=seed + k, t_max=200 * case.dt).decisions), ctrl.cpu


def _moving_run(case: ControllerCase, seed: int, k: int, quick: bool) -> tuple[list, list]:
    rng = np.random.default_rng([seed, k])
    topologies = moving_team(case.n, case.p, rng=rng, steps=1 if quick else MOVING_STEPS, cap=case.mu)
    ctrl = _CpuTimed(RecedingHorizonController(np.zeros((case.n, case.n)), mu=case.mu, r=case.r, dt=case.dt,
                                               predictor=case.predictor, budget=case.budget))
    ctrl.reset()
    x = np.eye(case.n, dtype=bool)[0]
    decisions = []
    for step, topo in enumerate(topologies):
        d = ctrl.decide(step * case.dt, x, topology=topo)
        decisions.append(d)
        x = x | (broadcast_times(d.W, x, rng=rng) <= case.dt)
        if x.all():
            break
    return decisions, ctrl.cpu


def _shares(decisions: list) -> dict:
    timings = [getattr(d, "timings", None) for d in decisions]
    if any(t is None for t in timings):
        return {}
    total = float(sum(d.solve_time for d in decisions))
    acc = {p: float(sum(t.get(p, 0.0) for t in timings)) for p in PHASES[:-1]}
    acc["other"] = max(total - sum(acc.values()), 0.0)
    return {p: (v / total if total > 0 else 0.0) for p, v in acc.items()}


def bench_controller(runs: int = 20, *, seed: int = 0, quick: bool = False,
                     tick: Callable[[str], None] = lambda _: None,
                     cases: tuple[ControllerCase, ...] = CASES) -> list[ControllerRow]:
    """Time every controller step of ``runs`` closed-loop runs per case.

    Args:
        runs: closed-loop runs per case (``fixed``: graph seed ``seed + 1000 k`` and simulator
            seed ``seed + k``; ``moving``: stream ``[seed, k]``).
        seed: first graph and simulator seed.
        quick: only the first step of one run per case (a smoke run).
        tick: progress callback, called with a label after every run.
        cases: the cases (default :data:`CASES`).

    Returns:
        One :class:`ControllerRow` per case.
    """
    rows = []
    for case in cases:
        decisions, cpu = [], []
        for k in range(1 if quick else runs):
            run = _fixed_run if case.kind == "fixed" else _moving_run
            ds, cs = run(case, seed, k, quick)
            decisions += ds
            cpu += cs
            tick(f"{case.kind} {case.predictor} n={case.n}")
        times = np.array([d.solve_time for d in decisions])
        cpu_times = np.array(cpu)
        statuses = [d.status for d in decisions]
        stats = (float(np.median(times)), float(np.percentile(times, 90)), float(np.max(times)))
        checks = [v <= t for v, t in zip(stats, case.targets) if t is not None]
        rows.append(ControllerRow(
            kind=case.kind, n=case.n, predictor=case.predictor, budget=case.budget, dt=case.dt,
            runs=1 if quick else runs, steps=len(times), median_s=stats[0], p90_s=stats[1], max_s=stats[2],
            cpu_median_s=float(np.median(cpu_times)), cpu_p90_s=float(np.percentile(cpu_times, 90)),
            cpu_max_s=float(np.max(cpu_times)),
            mean_iterations=float(np.mean([d.iterations for d in decisions])),
            optimal_share=statuses.count("optimal") / len(statuses),
            relaxed_share=statuses.count("relaxed") / len(statuses),
            fallback_share=statuses.count("fallback") / len(statuses),
            phase_shares=_shares(decisions),
            target_median_s=case.targets[0], target_p90_s=case.targets[1], target_max_s=case.targets[2],
            met=all(checks) if checks else None,
        ))
    return rows


def _target(v: float | None) -> str:
    return "-" if v is None else f"{v:g}"


def controller_table(rows: list[ControllerRow]) -> Table:
    """Rich table of :func:`bench_controller` rows (times in ms; phases in % of the step time;
    ``cpu``: median / p90 / max CPU ms)."""
    from rhcast.comms import _jit

    table = Table(title="controller solve time per step (closed loop; fixed: paper graphs, receiver budget; "
                        "moving: a new topology every step, link budget)",
                  caption=f"compiled kernels: {'on' if _jit.jit_active() else 'off (numpy path)'}")
    for name in ("case", "n", "predictor", "dt", "runs", "steps", "median ms", "p90 ms", "max ms", "cpu ms", "iters",
                 "optimal", "relaxed", "predict", "jacobian", "solve", "compile", "other", "targets ms", "met"):
        table.add_column(name, justify="left" if name in ("case", "predictor") else "right")
    for r in rows:
        shares = [f"{r.phase_shares[p]:.0%}" if r.phase_shares else "-" for p in PHASES]
        targets = "/".join(_target(None if t is None else 1e3 * t)
                           for t in (r.target_median_s, r.target_p90_s, r.target_max_s))
        table.add_row(r.kind, str(r.n), r.predictor, f"{r.dt:g}", str(r.runs), str(r.steps),
                      f"{1e3 * r.median_s:.3g}", f"{1e3 * r.p90_s:.3g}", f"{1e3 * r.max_s:.3g}",
                      "/".join(f"{1e3 * v:.3g}" for v in (r.cpu_median_s, r.cpu_p90_s, r.cpu_max_s)),
                      f"{r.mean_iterations:.2f}", f"{r.optimal_share:.0%}", f"{r.relaxed_share:.0%}", *shares,
                      targets, "-" if r.met is None else ("yes" if r.met else "no"))
    return table
