"""Logging overhead of a co-simulation run (``rhcast bench logs``).

Each scenario is run ``repeat`` times without observers and ``repeat`` times with an MCAP
logger (alternating, after one warm-up run), and the medians of the whole call (setup, run,
closing the file) are compared. Wall-clock ratios between runs are noisy on a shared
machine, so the logged runs also report, from their own clock (``CosimResult.timings``),
what logging adds inside one run: the time in the observers (building the records the
logger writes and writing them) and the moment-closure bounds (computed only when someone
observes), against the rest of the run.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

from rich.table import Table

__all__ = ["LogOverhead", "log_overhead", "overhead_table"]


@dataclass(frozen=True)
class LogOverhead:
    """One scenario's logging overhead.

    Attributes:
        scenario: its name.
        robots: team size.
        simulated: simulated seconds of the run.
        repeat: timed runs of each kind.
        plain: median wall seconds of a run without observers.
        logged: median wall seconds of a run with the MCAP logger (closing the file included).
        ratio: ``logged / plain - 1``.
        in_run: median share of a logged run's time spent on logging (observers and bounds),
            relative to the rest of that run.
        close: median seconds of closing the log (summary section and index).
        file_bytes: size of the log.
        kb_per_robot_minute: ``file_bytes / 1000 / (robots * simulated / 60)``.
    """

    scenario: str
    robots: int
    simulated: float
    repeat: int
    plain: float
    logged: float
    ratio: float
    in_run: float
    close: float
    file_bytes: int
    kb_per_robot_minute: float

    def as_dict(self) -> dict:
        """JSON-ready form."""
        return asdict(self)


def log_overhead(names: Sequence[str] = ("forest-formation",), *, repeat: int = 3,
                 tick: Callable[[str], None] = lambda _: None) -> list[LogOverhead]:
    """Time each scenario with and without its MCAP log (see the module docstring).

    Args:
        names: scenario names or TOML paths.
        repeat: timed runs of each kind per scenario.
        tick: called with the scenario name after every timed run.
    """
    from rhcast.logs import McapLogger
    from rhcast.sim.cosim import run_cosim
    from rhcast.sim.scenario import load_scenario

    rows = []
    with tempfile.TemporaryDirectory(prefix="rhcast-bench-logs-") as tmp:
        for name in names:
            cfg = load_scenario(name)
            run_cosim(cfg)  # warm-up: imports, caches
            plain, logged, shares, closes = [], [], [], []
            path = Path(tmp) / "run.mcap"
            res = None
            for _ in range(repeat):
                t = time.perf_counter()
                run_cosim(cfg)
                plain.append(time.perf_counter() - t)
                tick(name)
                t = time.perf_counter()
                log = McapLogger(path, command_line="rhcast bench logs")
                try:
                    res = run_cosim(cfg, observers=[log])
                finally:
                    c = time.perf_counter()
                    log.close()
                    closes.append(time.perf_counter() - c)
                logged.append(time.perf_counter() - t)
                extra = res.timings["observers"] + res.timings["bounds"]
                shares.append(extra / max(res.wall_time - extra, 1e-12))
                tick(name)
            size = path.stat().st_size
            p, g = statistics.median(plain), statistics.median(logged)
            rows.append(LogOverhead(
                scenario=cfg.name, robots=res.n, simulated=res.t_end, repeat=repeat, plain=p, logged=g,
                ratio=g / p - 1.0, in_run=statistics.median(shares), close=statistics.median(closes),
                file_bytes=size, kb_per_robot_minute=size / 1e3 / (res.n * res.t_end / 60.0)))
    return rows


def overhead_table(rows: Sequence[LogOverhead]) -> Table:
    """The rows as a table."""
    t = Table(title="logging overhead: medians of the whole run with and without its MCAP log")
    for c in ("scenario", "robots", "simulated", "runs", "without log", "with log", "ratio - 1",
              "logging inside the run", "close", "file", "per robot-minute"):
        t.add_column(c, justify="right")
    for r in rows:
        t.add_row(r.scenario, str(r.robots), f"{r.simulated:.1f} s", str(r.repeat), f"{r.plain:.2f} s",
                  f"{r.logged:.2f} s", f"{100 * r.ratio:+.1f} %", f"{100 * r.in_run:.1f} %", f"{r.close * 1e3:.0f} ms",
                  f"{r.file_bytes / 1e6:.2f} MB", f"{r.kb_per_robot_minute:.0f} kB")
    return t
