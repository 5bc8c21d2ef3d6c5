"""Speed benchmarks of the propagation models (``rhcast bench models``).

Three parts, each a function that returns frozen rows (median and min wall-clock seconds over
``repeat`` calls, :func:`time.perf_counter`) on seeded graphs:

a. :func:`bench_exact`: exact marginals over one step ``dt = 1`` from node 0, connected
   ``G(n, 0.3)``, receiver-budget even split ``W[i, j] = 2 / deg_in(i)``.
b. :func:`bench_closure`: moment-closure bounds at ``t = 1``, ``G(n, 5 / (n - 1))``, unit rates,
   default DOP853 against fixed-step RK4.
c. :func:`bench_stochastic`: one exact broadcast sample, same graphs, against
   ``EoN.fast_SIR`` (optional extra ``bench``) when it is installed.

Speed targets are reported (``met``), never asserted: benchmarks are not tests.
:func:`run_models` runs all three; :mod:`rhcast.tools.tables` renders them.
"""

from __future__ import annotations

import platform
import statistics
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import scipy

from rhcast import __version__
from rhcast.comms import exact, moment_closure, stochastic
from rhcast.errors import ConfigError
from rhcast.tools import io
from rhcast.tools.graphs import connected_gnp, mean_degree_gnp, receiver_split_rates, unit_rates

__all__ = [
    "BenchConfig", "Timing", "ExactRow", "ClosureRow", "StochasticRow", "BenchReport",
    "time_calls", "bench_exact", "bench_closure", "bench_stochastic", "eon_available", "planned_calls",
    "run_models", "write_report",
]

#: Progress callback: called with a short label after every timed call.
Tick = Callable[[str], None]

#: Speed targets (design brief): seconds for the exact chain and the closure, a ratio for EoN.
EXACT_TARGETS = {15: 0.02, 20: 2.0}
CLOSURE_TARGETS = {10_000: 1.0}
SPEEDUP_TARGETS = {100_000: 20.0}


def _noop(_: str) -> None:
    return None


@dataclass(frozen=True)
class BenchConfig:
    """Sizes, repeats and seed of a benchmark run.

    Attributes:
        exact_sizes: node counts of part a.
        closure_sizes: node counts of part b.
        stochastic_sizes: node counts of part c.
        repeat: timed calls per row (>= 1).
        eon_repeat_large: timed EoN calls for ``n >= eon_large_n`` (EoN takes seconds there).
        eon_large_n: size from which ``eon_repeat_large`` applies.
        mean_degree: expected degree of the sparse graphs of parts b and c.
        seed: seed of every graph and of our samples.
    """

    exact_sizes: tuple[int, ...] = (10, 15, 18, 20)
    closure_sizes: tuple[int, ...] = (100, 1_000, 10_000)
    stochastic_sizes: tuple[int, ...] = (1_000, 10_000, 100_000)
    repeat: int = 5
    eon_repeat_large: int = 3
    eon_large_n: int = 100_000
    mean_degree: float = 5.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.repeat < 1:
            raise ConfigError(f"repeat must be >= 1; got {self.repeat!r}")
        if self.eon_repeat_large < 1:
            raise ConfigError(f"eon_repeat_large must be >= 1; got {self.eon_repeat_large!r}")

    @classmethod
    def quick(cls, repeat: int = 2, seed: int = 0) -> "BenchConfig":
        """Small sizes for a smoke run (a few seconds)."""
        return cls(exact_sizes=(10, 15), closure_sizes=(100, 1_000), stochastic_sizes=(1_000, 10_000),
                   repeat=repeat, eon_repeat_large=1, eon_large_n=10_000, seed=seed)

    def eon_repeat(self, n: int) -> int:
        """Timed EoN calls at size ``n``."""
        return min(self.repeat, self.eon_repeat_large) if n >= self.eon_large_n else self.repeat


@dataclass(frozen=True)
class Timing:
    """Wall-clock seconds of repeated calls.

    Attributes:
        seconds: every call, in order.
    """

    seconds: tuple[float, ...]

    @property
    def median(self) -> float:
        """Median seconds."""
        return float(statistics.median(self.seconds))

    @property
    def min(self) -> float:
        """Fastest call, seconds."""
        return float(min(self.seconds))


def time_calls(fn: Callable[[], Any], repeat: int, tick: Tick = _noop, label: str = "") -> tuple[Timing, Any]:
    """Call ``fn()`` ``repeat`` times and time each call with :func:`time.perf_counter`.

    Args:
        fn: zero-argument callable.
        repeat: number of calls (>= 1).
        tick: called with ``label`` after every call (progress display).
        label: passed to ``tick``.

    Returns:
        ``(Timing, last return value of fn)``.
    """
    out: list[float] = []
    value = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        value = fn()
        out.append(time.perf_counter() - t0)
        tick(label)
    return Timing(tuple(out)), value


def _met(value: float | None, target: float | None, *, at_least: bool = False) -> bool | None:
    if value is None or target is None:
        return None
    return value >= target if at_least else value <= target


def _source(n: int) -> np.ndarray:
    x0 = np.zeros(n, dtype=np.int8)
    x0[0] = 1
    return x0


@dataclass(frozen=True)
class ExactRow:
    """Part a: exact marginals over one step.

    Attributes:
        n: nodes.
        states: reachable states ``2^(n-1)``.
        graph_seed: seed of the connected graph used.
        median_s, min_s: seconds.
        target_s: target seconds (``None`` if none).
        met: whether ``median_s <= target_s`` (``None`` without a target).
        repeat: timed calls.
    """

    n: int
    states: int
    graph_seed: int
    median_s: float
    min_s: float
    target_s: float | None
    met: bool | None
    repeat: int


def bench_exact(config: BenchConfig, tick: Tick = _noop) -> list[ExactRow]:
    """Time ``exact.marginals(W, e_0, [1.0])`` on connected ``G(n, 0.3)`` with ``mu = 2`` split rates.

    Args:
        config: sizes (``exact_sizes``), ``repeat`` and ``seed``.
        tick: progress callback, called after every timed call.
    """
    rows = []
    for n in config.exact_sizes:
        G, gseed = connected_gnp(n, 0.3, config.seed)
        W = receiver_split_rates(G, mu=2.0)
        x0 = _source(n)
        timing, _ = time_calls(lambda: exact.marginals(W, x0, [1.0]), config.repeat, tick, f"exact n={n}")
        target = EXACT_TARGETS.get(n)
        rows.append(ExactRow(n=n, states=2 ** (n - 1), graph_seed=gseed, median_s=timing.median,
                             min_s=timing.min, target_s=target, met=_met(timing.median, target),
                             repeat=config.repeat))
    return rows


@dataclass(frozen=True)
class ClosureRow:
    """Part b: moment-closure bounds at ``t = 1``.

    Attributes:
        n: nodes.
        edges: undirected edges.
        method: ``"DOP853"`` (rtol 1e-10) or ``"rk4"`` (step 0.01).
        median_s, min_s: seconds.
        nfev: right-hand-side evaluations.
        max_diff: max abs difference of the bounds from the DOP853 ones (0 for DOP853).
        target_s, met: as in :class:`ExactRow`.
        repeat: timed calls.
    """

    n: int
    edges: int
    method: str
    median_s: float
    min_s: float
    nfev: int
    max_diff: float
    target_s: float | None
    met: bool | None
    repeat: int


def bench_closure(config: BenchConfig, tick: Tick = _noop) -> list[ClosureRow]:
    """Time ``moment_closure.solve(W, e_0, [1.0])`` (DOP853 and RK4) on ``G(n, k / (n - 1))``.

    Args:
        config: sizes (``closure_sizes``), ``mean_degree``, ``repeat`` and ``seed``.
        tick: progress callback, called after every timed call.
    """
    rows = []
    for n in config.closure_sizes:
        G = mean_degree_gnp(n, config.mean_degree, config.seed)
        W = unit_rates(G)
        x0 = _source(n)
        ref = None
        for method, kwargs in (("DOP853", {"rtol": 1e-10}), ("rk4", {"step": 0.01})):
            timing, sol = time_calls(lambda: moment_closure.solve(W, x0, [1.0], method=method, **kwargs),
                                     config.repeat, tick, f"closure n={n} {method}")
            if ref is None:
                ref = sol
            diff = float(max(np.abs(sol.lower - ref.lower).max(), np.abs(sol.upper - ref.upper).max()))
            target = CLOSURE_TARGETS.get(n)
            rows.append(ClosureRow(n=n, edges=G.number_of_edges(), method=method, median_s=timing.median,
                                   min_s=timing.min, nfev=sol.nfev, max_diff=diff, target_s=target,
                                   met=_met(timing.median, target), repeat=config.repeat))
    return rows


@dataclass(frozen=True)
class StochasticRow:
    """Part c: one exact broadcast sample, rhcast against EoN.

    Attributes:
        n: nodes.
        edges: undirected edges.
        rhcast_median_s, rhcast_min_s: seconds of ``stochastic.broadcast_times``.
        eon_median_s, eon_min_s: seconds of ``EoN.fast_SIR`` (``None`` without EoN).
        speedup: ``eon_median_s / rhcast_median_s`` (``None`` without EoN).
        target_speedup, met: target ratio and whether it was reached (``None`` if no target).
        repeat, eon_repeat: timed calls of each.
    """

    n: int
    edges: int
    rhcast_median_s: float
    rhcast_min_s: float
    eon_median_s: float | None
    eon_min_s: float | None
    speedup: float | None
    target_speedup: float | None
    met: bool | None
    repeat: int
    eon_repeat: int


def _import_eon() -> Any | None:
    try:
        with warnings.catch_warnings():  # EoN imports a deprecated scipy.ndimage namespace
            warnings.simplefilter("ignore", DeprecationWarning)
            import EoN  # optional extra "bench"
    except ImportError:
        return None
    return EoN


def eon_available() -> bool:
    """Whether the optional EoN package (extra ``bench``) can be imported."""
    return _import_eon() is not None


def bench_stochastic(config: BenchConfig, tick: Tick = _noop, *, use_eon: bool = True) -> list[StochasticRow]:
    """Time ``stochastic.broadcast_times`` and, if available, ``EoN.fast_SIR`` (gamma ~ 0, i.e. SI).

    Both start from node 0 with unit rates on the same ``G(n, k / (n - 1))``. Graph conversion to
    a rate matrix is not timed (EoN takes the networkx graph as is).

    Args:
        config: sizes (``stochastic_sizes``), ``mean_degree``, repeats and ``seed``.
        tick: progress callback, called after every timed call.
        use_eon: set ``False`` to skip EoN even when it is installed.
    """
    eon = _import_eon() if use_eon else None
    rows = []
    for n in config.stochastic_sizes:
        G = mean_degree_gnp(n, config.mean_degree, config.seed)
        W = unit_rates(G)
        x0 = _source(n)
        rng = np.random.default_rng(config.seed)
        ours, _ = time_calls(lambda: stochastic.broadcast_times(W, x0, rng=rng), config.repeat, tick,
                             f"rhcast n={n}")
        theirs, speedup, k = None, None, 0
        if eon is not None:
            k = config.eon_repeat(n)
            erng = np.random.default_rng(config.seed)
            theirs, _ = time_calls(
                lambda: eon.fast_SIR(G, tau=1.0, gamma=1e-12, initial_infecteds=[0], rng=erng), k, tick,
                f"EoN n={n}")
            speedup = theirs.median / ours.median
        target = SPEEDUP_TARGETS.get(n)
        rows.append(StochasticRow(
            n=n, edges=G.number_of_edges(), rhcast_median_s=ours.median, rhcast_min_s=ours.min,
            eon_median_s=None if theirs is None else theirs.median,
            eon_min_s=None if theirs is None else theirs.min, speedup=speedup, target_speedup=target,
            met=_met(speedup, target, at_least=True), repeat=config.repeat, eon_repeat=k))
    return rows


@dataclass(frozen=True)
class BenchReport:
    """All rows of one ``bench models`` run.

    Attributes:
        config: sizes and repeats used.
        exact, closure, stochastic: rows of parts a, b, c.
        eon: whether EoN was available and compared.
        meta: versions and platform.
    """

    config: BenchConfig
    exact: list[ExactRow]
    closure: list[ClosureRow]
    stochastic: list[StochasticRow]
    eon: bool
    meta: dict[str, str] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """Plain JSON types: config, meta and every row."""
        return asdict(self)


def planned_calls(config: BenchConfig, *, eon: bool) -> dict[str, int]:
    """Number of timed calls of each part (for a progress bar)."""
    stoch = sum(config.repeat + (config.eon_repeat(n) if eon else 0) for n in config.stochastic_sizes)
    return {"exact": len(config.exact_sizes) * config.repeat,
            "closure": 2 * len(config.closure_sizes) * config.repeat,
            "stochastic": stoch}


def run_models(config: BenchConfig | None = None, *, ticks: dict[str, Tick] | None = None,
               use_eon: bool = True) -> BenchReport:
    """Run parts a, b and c.

    Args:
        config: what to run; default :class:`BenchConfig()` (the full benchmark).
        ticks: optional progress callbacks per part (keys ``exact``, ``closure``, ``stochastic``).
        use_eon: compare with EoN when it is installed.

    Example:
        >>> report = run_models(BenchConfig.quick(repeat=1))  # doctest: +SKIP
        >>> [r.n for r in report.exact]  # doctest: +SKIP
        [10, 15]
    """
    config = config or BenchConfig()
    ticks = ticks or {}
    eon = use_eon and eon_available()
    meta = {"rhcast": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "machine": platform.machine(), "platform": platform.platform()}
    if eon:
        meta["EoN"] = str(getattr(_import_eon(), "__version__", "?"))
    return BenchReport(
        config=config,
        exact=bench_exact(config, ticks.get("exact", _noop)),
        closure=bench_closure(config, ticks.get("closure", _noop)),
        stochastic=bench_stochastic(config, ticks.get("stochastic", _noop), use_eon=eon),
        eon=eon,
        meta=meta,
    )


def write_report(report: BenchReport, path: Path) -> Path:
    """Write ``report.to_json()`` to ``path`` with :func:`rhcast.tools.io.write_json`; returns ``path``."""
    return io.write_json(report.to_json(), path)

