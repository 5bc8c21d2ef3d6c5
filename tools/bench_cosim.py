"""``rhcast bench cosim``: simulated seconds per wall second of the co-simulation, and where the time goes.

Headless (no observers), controller included. Each case runs a built-in scenario for a
fixed simulated duration (``run.stop_when_informed`` off, so every run simulates the same
span) on seeds ``0 .. repeat - 1``; the table reports the median real-time factor and
the median share of the broadcast phase spent in physics (pymunk step and motion
control), line of sight (link layer), channel (transmissions and the rate ledger), the
controller, the mapping (targets, coverage, moment-closure bounds) and the rest of the
loop. The warm-up drive to the anchors is not part of the timed phase.
"""

from __future__ import annotations

import platform
from typing import Any

import numpy as np
from rich.table import Table

__all__ = ["CASES", "run_bench", "bench_table"]

#: (label, scenario, target real-time factor).
CASES = (
    ("15 robots, 500 trees", "forest-formation", 200.0),
    ("100 robots, 2000 trees", "forest-large", 20.0),
)


def run_bench(*, repeat: int = 3, duration: float = 60.0, cases=CASES) -> list[dict[str, Any]]:
    """Time every case ``repeat`` times; one row per case with medians.

    Args:
        repeat: runs per case (seeds ``0 .. repeat - 1``).
        duration: simulated seconds per run.
        cases: ``(label, scenario, target)`` triples.
    """
    from rhcast.sim.cosim import run_cosim
    from rhcast.sim.scenario import load_scenario

    rows = []
    for label, name, target in cases:
        cfg = load_scenario(name, overrides={"run": {"duration": float(duration), "stop_when_informed": False}})
        factors, shares, walls = [], [], []
        for seed in range(repeat):
            res = run_cosim(cfg, seed=seed)
            s = res.timings
            wall = res.wall_time
            parts = {"physics": s["physics"], "los": s["los"], "channel": s["channel"],
                     "controller": s["controller"], "mapping": s["mapping"] + s["coverage"] + s["bounds"]}
            parts["other"] = max(wall - sum(parts.values()), 0.0)
            factors.append(res.t_end / wall)
            shares.append({k: v / wall for k, v in parts.items()})
            walls.append(wall)
        rows.append({
            "case": label, "scenario": name, "robots": cfg.robots.count,
            "expected_trees": cfg.forest.density * cfg.forest.width * cfg.forest.height,
            "policy": cfg.policy.kind, "predictor": cfg.policy.predictor, "sim_seconds": float(duration),
            "repeat": repeat, "realtime_factor": float(np.median(factors)), "target": target,
            "wall_median": float(np.median(walls)),
            "shares": {k: float(np.median([sh[k] for sh in shares])) for k in shares[0]},
            "machine": platform.processor() or platform.machine(),
        })
    return rows


def bench_table(rows: list[dict[str, Any]]) -> Table:
    """The benchmark rows as a table."""
    t = Table(title="co-simulation speed (median over runs; headless, controller included)")
    cols = ("case", "policy", "sim s / wall s", "target", "physics", "LOS", "channel", "controller", "mapping",
            "other")
    for c in cols:
        t.add_column(c, justify="left" if c == "case" else "right")
    for r in rows:
        sh = r["shares"]
        t.add_row(r["case"], f"{r['policy']} ({r['predictor']})", f"{r['realtime_factor']:.0f} x",
                  f">= {r['target']:.0f} x", *(f"{100 * sh[k]:.0f} %" for k in
                                               ("physics", "los", "channel", "controller", "mapping", "other")))
    return t
