"""Throughput of the sweep machinery (``rhcast bench sweep``): trials per second on one core,
on every core and on a 2-worker Dask ``LocalCluster``, and the overhead per trial.

Workloads: ``network-100-rmc`` (the paper's 100-node RMC-controlled network trial),
``forest-formation`` (one ``scenario`` trial of the built-in scenario as shipped: rhc, 15
robots, 500 trees, its default 120 s budget, ending once everyone is informed) and
``calibration`` (no work: the machinery's own cost).

Each case runs a fresh sweep into a fresh table (so the journal and table writes are
counted) and times it from the tick of every finished trial:

- ``startup_s``: from the call to the first finished trial (worker start-up, imports, the
  first trial itself);
- ``rate``: steady-state trials per second, ``(N - 1) / (t_last - t_first)`` over the
  finished trials, which leaves the start-up out;
- ``efficiency`` (multi-worker cases): ``rate / (workers * rate on one worker)``;
- ``overhead_ms``: for ``calibration`` trials with no work, the machinery's own cost per
  trial (dispatch, pickling, the row, the journal line), ``1000 * workers / rate``;
- ``cpu_s``: median CPU seconds of one trial in its worker (``wall_cpu_seconds``), which a
  busy shared machine disturbs much less than the wall-clock rates.

The median over ``repeat`` runs is reported, the backends taking turns within each repeat;
wall-clock numbers, never asserted in tests.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from rhcast.tools.sweep.backends import DaskBackend, LocalPool
from rhcast.tools.sweep.runner import TrialEvent, run_sweep
from rhcast.tools.sweep.spec import SweepSpec, spec_from_dict

__all__ = ["BenchRow", "bench_spec", "bench_sweep", "BACKENDS", "WORKLOADS"]

#: Backends by name: ``(label, factory)``.
BACKENDS: dict[str, tuple[str, Callable[[], object]]] = {
    "local-1": ("local pool, 1 worker", lambda: LocalPool(1)),
    "local-2": ("local pool, 2 workers", lambda: LocalPool(2)),
    "dask-2": ("Dask LocalCluster, 2 workers", lambda: DaskBackend(local_workers=2)),
}


def bench_spec(workload: str, trials: int) -> SweepSpec:
    """The spec of a workload: ``network-100-rmc`` (the paper's 100-node RMC trial),
    ``forest-formation`` (the scenario as shipped) or ``calibration`` (no work: the overhead),
    with ``trials`` seeds."""
    if workload == "network-100-rmc":
        params = {"n": 100, "p": 0.05, "mu": 4.0, "dt": 0.1, "r": 2.8, "t_max": 50.0, "method": "rmc", "stream": 1}
        d = {"sweep": {"kind": "network", "seeds": {"start": 0, "stop": trials}}, "parameters": params}
    elif workload == "forest-formation":
        d = {"sweep": {"kind": "scenario", "seeds": {"start": 0, "stop": trials}},
             "parameters": {"scenario": "forest-formation"}}
    elif workload == "calibration":
        d = {"sweep": {"kind": "calibration", "seeds": {"start": 0, "stop": trials}}}
    else:
        from rhcast.errors import ConfigError

        raise ConfigError(f"workload must be one of {', '.join(WORKLOADS)}; got {workload!r}")
    return spec_from_dict(d, source=f"<bench {workload}>", name=workload)


#: Workloads and their default trial counts.
WORKLOADS = {"network-100-rmc": 16, "forest-formation": 24, "calibration": 400}


@dataclass(frozen=True)
class BenchRow:
    """One workload on one backend (medians over the repeats).

    Attributes:
        workload: workload name.
        backend: backend label.
        workers: worker processes.
        trials: trials per run.
        repeat: runs.
        wall_s: median wall-clock seconds of a run (start-up included).
        startup_s: median seconds to the first finished trial.
        rate: median steady-state trials per second.
        efficiency: ``rate / (workers * rate of one local worker)`` (``None`` for that case).
        overhead_ms: machinery cost per trial (calibration workload only).
        cpu_s: median CPU seconds per trial in the worker.
    """

    workload: str
    backend: str
    workers: int
    trials: int
    repeat: int
    wall_s: float
    startup_s: float
    rate: float
    efficiency: float | None = None
    overhead_ms: float | None = None
    cpu_s: float | None = None


def _run_once(workload: str, backend: str, spec: SweepSpec, tick: Callable[[], None] | None):
    """``(wall, startup, rate, cpu seconds of the trials, workers)`` of one fresh run."""
    stamps: list[float] = []

    def on(e: TrialEvent) -> None:
        stamps.append(time.perf_counter())
        if tick is not None:
            tick()

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        res = run_sweep(spec, table=Path(tmp) / "bench.csv", backend=BACKENDS[backend][1](), tick=on)
        wall = time.perf_counter() - start
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 else float("nan")
    cpus = [r["wall_cpu_seconds"] for r in res.rows if r.get("wall_cpu_seconds") is not None]
    return wall, stamps[0] - start, rate, cpus, res.workers


def bench_sweep(workloads: Sequence[str] = tuple(WORKLOADS), backends: Sequence[str] = tuple(BACKENDS), *,
                trials: dict[str, int] | None = None, repeat: int = 3,
                tick: Callable[[], None] | None = None) -> list[BenchRow]:
    """Every workload on every backend, ``repeat`` times, the backends taking turns within each
    repeat (so a change of load on a shared machine hits every backend alike); medians, and
    efficiencies against the one-worker local pool."""
    rows = []
    for w in workloads:
        n = (trials or {}).get(w, WORKLOADS[w])
        spec = bench_spec(w, n)
        runs: dict[str, list] = {b: [] for b in backends}
        for _ in range(repeat):
            for b in backends:
                runs[b].append(_run_once(w, b, spec, tick))
        case = {}
        for b, rs in runs.items():
            workers = rs[-1][4]
            rate = statistics.median(r[2] for r in rs)
            cpus = [c for r in rs for c in r[3]]
            case[b] = BenchRow(w, BACKENDS[b][0], workers, n, repeat, statistics.median(r[0] for r in rs),
                               statistics.median(r[1] for r in rs), rate, None,
                               1000.0 * workers / rate if w == "calibration" else None,
                               statistics.median(cpus) if cpus else None)
        base = case["local-1"].rate if "local-1" in case else None
        for b, r in case.items():
            eff = None if base is None or b == "local-1" else r.rate / (r.workers * base)
            rows.append(BenchRow(**{**r.__dict__, "efficiency": eff}))
    return rows
