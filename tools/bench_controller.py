"""Controller speed benchmark: solve time per receding-horizon step in closed loop.

``rhcast bench controller`` runs seeded closed-loop broadcasts (paper protocol graphs,
receiver budget, per-node constraint) and reports the median, 90th percentile and maximum
wall-clock time of :meth:`RecedingHorizonController.decide`, the convex solves per step and
the share of step statuses. Targets (issue 3): ``exact`` at n = 15 under 200 ms, ``rmc`` at
n = 100 under 20 ms (a tenth to a fifth of dt). Times are measured, never asserted.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable

import networkx as nx
import numpy as np
from rich.table import Table

from rhcast.control import RecedingHorizonController, run_network
from rhcast.tools.graphs import connected_gnp

__all__ = ["ControllerRow", "CASES", "bench_controller", "controller_table"]


@dataclass(frozen=True)
class ControllerCase:
    """One benchmarked configuration (the paper's two cells)."""

    n: int
    p: float
    mu: float
    dt: float
    r: float
    predictor: str
    target_s: float | None


#: (n, p, mu, dt, r) as in docs/paper.md, one row per predictor.
CASES = (
    ControllerCase(15, 0.3, 2.0, 1.0, 0.22, "exact", 0.2),
    ControllerCase(15, 0.3, 2.0, 1.0, 0.22, "rmc", None),
    ControllerCase(15, 0.3, 2.0, 1.0, 0.22, "onehop", None),
    ControllerCase(100, 0.05, 4.0, 0.1, 2.8, "rmc", 0.02),
    ControllerCase(100, 0.05, 4.0, 0.1, 2.8, "onehop", None),
)


@dataclass(frozen=True)
class ControllerRow:
    """Measured solve times of one case over all steps of all runs."""

    n: int
    predictor: str
    runs: int
    steps: int
    median_s: float
    p90_s: float
    max_s: float
    mean_iterations: float
    optimal_share: float
    relaxed_share: float
    fallback_share: float
    target_s: float | None
    met: bool | None

    def as_dict(self) -> dict:
        """Plain-data view for JSON."""
        return asdict(self)


def bench_controller(runs: int = 5, *, seed: int = 0, quick: bool = False,
                     tick: Callable[[str], None] = lambda _: None) -> list[ControllerRow]:
    """Time every controller step of ``runs`` closed-loop broadcasts per case.

    Args:
        runs: closed-loop runs per case (graph ``seed + k``, source node 0).
        seed: first graph and simulator seed.
        quick: only the first step of one run per case (a smoke run).
        tick: progress callback, called with a label after every run.
    """
    rows = []
    for case in CASES:
        times, iters, statuses = [], [], []
        for k in range(1 if quick else runs):
            G, _ = connected_gnp(case.n, case.p, seed + 1000 * k)
            A = nx.to_numpy_array(G)
            ctrl = RecedingHorizonController(A, mu=case.mu, r=case.r, dt=case.dt, predictor=case.predictor)
            x0 = np.eye(case.n, dtype=int)[0]
            if quick:
                decisions = [ctrl.decide(0.0, x0)]
            else:
                decisions = run_network(ctrl, x0, rng=seed + k, t_max=200 * case.dt).decisions
            times += [d.solve_time for d in decisions]
            iters += [d.iterations for d in decisions]
            statuses += [d.status for d in decisions]
            tick(f"{case.predictor} n={case.n}")
        med = float(np.median(times))
        rows.append(ControllerRow(
            n=case.n, predictor=case.predictor, runs=1 if quick else runs, steps=len(times), median_s=med,
            p90_s=float(np.percentile(times, 90)), max_s=float(np.max(times)),
            mean_iterations=float(np.mean(iters)),
            optimal_share=statuses.count("optimal") / len(statuses),
            relaxed_share=statuses.count("relaxed") / len(statuses),
            fallback_share=statuses.count("fallback") / len(statuses),
            target_s=case.target_s, met=None if case.target_s is None else med <= case.target_s,
        ))
    return rows


def controller_table(rows: list[ControllerRow]) -> Table:
    """Rich table of :func:`bench_controller` rows."""
    table = Table(title="controller solve time per step (closed loop, receiver budget, per-node)")
    for name in ("n", "predictor", "runs", "steps", "median s", "p90 s", "max s", "iters/step",
                 "optimal", "relaxed", "fallback", "target s", "met"):
        table.add_column(name, justify="left" if name == "predictor" else "right")
    for r in rows:
        table.add_row(str(r.n), r.predictor, str(r.runs), str(r.steps), f"{r.median_s:.3g}", f"{r.p90_s:.3g}",
                      f"{r.max_s:.3g}", f"{r.mean_iterations:.2f}", f"{r.optimal_share:.0%}",
                      f"{r.relaxed_share:.0%}", f"{r.fallback_share:.0%}",
                      "-" if r.target_s is None else f"{r.target_s:g}",
                      "-" if r.met is None else ("yes" if r.met else "no"))
    return table
