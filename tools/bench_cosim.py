"""``rhcast bench cosim``: simulated seconds per wall second of the co-simulation, and where the time goes.

Headless (no observers), controller included. Each case is a built-in scenario run on
seeds ``0 .. repeat - 1``, in three modes:

- ``rhc, broadcast``: the scenario as shipped, stopping once everyone is informed, so the
  controller works at every sample of the timed span;
- ``rhc, fixed``: a fixed simulated ``duration`` (``run.stop_when_informed`` off); once
  everyone is informed the controller has nothing to decide and the span is cheaper;
- ``coverage, fixed``: the same span without communication-aware motion: the cost of the
  world (motion, pymunk, link layer, transmissions) and the loop alone.

The table reports the median real-time factor (simulated seconds of the broadcast phase
per wall second), the same per CPU second of the process (on a shared machine the wall
clock also counts the time other jobs held the core; CPU time does not), and the median share of the wall time spent in physics (the world's
step: motion control, pymunk and transmissions), line of sight (the world's link layer),
channel (the rate ledger), the controller, the mapping (targets, coverage, bounds) and
the rest of the loop. Setup (building the world and compiling the controller) is not in
the timed span.
"""

from __future__ import annotations

import platform
from typing import Any

import numpy as np
from rich.table import Table

__all__ = ["CASES", "MODES", "run_bench", "bench_table"]

#: (label, scenario, target real-time factor).
CASES = (
    ("15 robots, 500 trees", "forest-formation", 200.0),
    ("100 robots, 2000 trees", "forest-large", 20.0),
)

#: (label, policy, stop once everyone is informed).
MODES = (("rhc, broadcast", "rhc", True), ("rhc, fixed", "rhc", False), ("coverage, fixed", "coverage", False))

PARTS = ("physics", "los", "channel", "controller", "mapping", "other")


def run_bench(*, repeat: int = 3, duration: float = 60.0, cases=CASES, modes=MODES) -> list[dict[str, Any]]:
    """Time every case and mode ``repeat`` times; one row per (case, mode) with medians.

    Args:
        repeat: runs per row (seeds ``0 .. repeat - 1``).
        duration: simulated seconds of the fixed-duration modes (and the cap of the others).
        cases: ``(label, scenario, target)`` triples.
        modes: ``(label, policy, stop_when_informed)`` triples.
    """
    from rhcast.sim.cosim import run_cosim
    from rhcast.sim.scenario import load_scenario

    rows = []
    for label, name, target in cases:
        for mode, policy, stop in modes:
            cfg = load_scenario(name, overrides={"run": {"duration": float(duration), "stop_when_informed": stop},
                                                 "policy": {"kind": policy}})
            factors, cpu_factors, shares, walls, spans = [], [], [], [], []
            for seed in range(repeat):
                res = run_cosim(cfg, seed=seed)
                s = res.timings
                wall = res.wall_time
                parts = {"physics": s["physics"], "los": s["los"], "channel": s["channel"],
                         "controller": s["controller"], "mapping": s["mapping"] + s["coverage"] + s["bounds"]}
                parts["other"] = max(wall - sum(parts.values()), 0.0)
                factors.append(res.t_end / wall)
                cpu_factors.append(res.t_end / max(s["cpu"], 1e-9))
                shares.append({k: v / wall for k, v in parts.items()})
                walls.append(wall)
                spans.append(res.t_end)
            rows.append({
                "case": label, "mode": mode, "scenario": name, "robots": cfg.robots.count,
                "expected_trees": cfg.forest.density * cfg.forest.width * cfg.forest.height,
                "policy": policy, "predictor": cfg.policy.predictor, "stop_when_informed": stop,
                "sim_seconds_median": float(np.median(spans)), "repeat": repeat,
                "realtime_factor": float(np.median(factors)), "cpu_factor": float(np.median(cpu_factors)),
                "target": target,
                "wall_median": float(np.median(walls)),
                "shares": {k: float(np.median([sh[k] for sh in shares])) for k in PARTS},
                "machine": platform.processor() or platform.machine(),
            })
    return rows


def bench_table(rows: list[dict[str, Any]]) -> Table:
    """The benchmark rows as a table."""
    from rhcast.comms import _jit

    t = Table(title="co-simulation speed (median over seeds; headless; simulated s per wall s)",
              caption=f"compiled kernels: {'on' if _jit.jit_active() else 'off (numpy path)'}")
    for c in ("case", "mode", "sim s", "sim s / wall s", "sim s / CPU s", "target", "physics", "LOS", "channel",
              "controller", "mapping", "other"):
        t.add_column(c, justify="left" if c in ("case", "mode") else "right")
    for r in rows:
        sh = r["shares"]
        t.add_row(r["case"], r["mode"], f"{r['sim_seconds_median']:.0f}", f"{r['realtime_factor']:.1f} x",
                  f"{r['cpu_factor']:.1f} x", f">= {r['target']:.0f} x", *(f"{100 * sh[k]:.0f} %" for k in PARTS))
    return t
