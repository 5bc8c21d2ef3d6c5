"""The ``rhcast demo``: the three propagation models side by side on one small graph.

On a seeded connected Erdős–Rényi graph with unit rates and source node 0 it computes the
exact ``E[S(t)]`` (2^n-state chain), the robust moment-closure bounds on it, and a Monte Carlo
estimate with a 95 % band; the exact broadcast-time CDF against the empirical one; and the
exact ``E[t_b]`` against the sample mean. :func:`run_demo` returns the numbers,
:mod:`rhcast.tools.demo_plot` draws them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import networkx as nx
import numpy as np

from rhcast import __version__
from rhcast.comms import exact, moment_closure, stochastic
from rhcast.errors import ConfigError
from rhcast.tools import io
from rhcast.tools.graphs import connected_gnp, unit_rates

__all__ = [
    "OPTION_RULES", "DemoConfig", "DemoResult", "check_option", "demo_graph", "run_demo", "to_json", "write_json",
]

#: Two-sided 95 % normal quantile.
Z95 = 1.959963984540054

#: Tolerance when asking whether the exact mean lies inside the RMC bounds (they hold to ~1e-10).
BOUND_TOL = 1e-8

#: Validation of every user-facing option: name -> (predicate, what is allowed).
OPTION_RULES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "n": (lambda v: 2 <= v <= 20, "must be between 2 and 20 (the exact chain has 2^(n-1) states)"),
    "p": (lambda v: 0 < v <= 1, "must be in (0, 1]"),
    "seed": (lambda v: v >= 0, "must be >= 0"),
    "samples": (lambda v: v >= 100, "must be >= 100"),
    "t_max": (lambda v: math.isfinite(v) and v > 0, "must be a finite number > 0"),
    "points": (lambda v: v >= 2, "must be >= 2"),
}


def check_option(name: str, value: Any) -> str | None:
    """Check one demo option against :data:`OPTION_RULES`.

    Args:
        name: option name (a :class:`DemoConfig` field).
        value: its value.

    Returns:
        ``None`` when valid, else the message saying what is allowed.
    """
    ok, allowed = OPTION_RULES[name]
    try:
        valid = bool(ok(value))
    except TypeError:  # e.g. a string where a number is expected (Python callers)
        valid = False
    return None if valid else f"{allowed}; got {value!r}"


@dataclass(frozen=True)
class DemoConfig:
    """Options of the demo, validated on construction.

    Attributes:
        n: number of nodes, 2..20.
        p: Erdős–Rényi edge probability in (0, 1].
        seed: first graph seed and the Monte Carlo seed (>= 0).
        samples: Monte Carlo draws of the broadcast (>= 100).
        t_max: end of the time grid (> 0).
        points: number of grid points from 0 to ``t_max`` (>= 2).

    Raises:
        ConfigError: an option out of range; the message names it.
    """

    n: int = 10
    p: float = 0.35
    seed: int = 0
    samples: int = 5000
    t_max: float = 6.0
    points: int = 61

    def __post_init__(self) -> None:
        for name in OPTION_RULES:
            msg = check_option(name, getattr(self, name))
            if msg is not None:
                raise ConfigError(f"{name} {msg}")


@dataclass(frozen=True)
class DemoResult:
    """Numbers of one demo run (every array on the grid ``t``).

    Attributes:
        config: the options used.
        graph_seed: seed of the connected graph (first of ``seed, seed + 1, ...``).
        edges: undirected edges ``(u, v)``; each carries rate 1 both ways.
        t: time grid, shape ``(T,)``.
        exact_mean: exact ``E[S(t)]``.
        rmc_lower, rmc_upper: moment-closure bounds on ``E[S(t)]``.
        mc_mean, mc_se: Monte Carlo mean of ``S(t)`` and its standard error.
        cdf_exact, cdf_empirical: ``Pr(t_b <= t)`` exact and from the samples.
        broadcast_samples: the sampled broadcast times ``t_b``, shape ``(samples,)``.
        expected_tb_exact: exact ``E[t_b]`` (hitting-time system).
        tb_mean, tb_ci95: sample mean of ``t_b`` and the half-width of its 95 % interval.
    """

    config: DemoConfig
    graph_seed: int
    edges: list[tuple[int, int]]
    t: np.ndarray
    exact_mean: np.ndarray
    rmc_lower: np.ndarray
    rmc_upper: np.ndarray
    mc_mean: np.ndarray
    mc_se: np.ndarray
    cdf_exact: np.ndarray
    cdf_empirical: np.ndarray
    broadcast_samples: np.ndarray
    expected_tb_exact: float
    tb_mean: float
    tb_ci95: float

    @property
    def max_z(self) -> float:
        """Largest ``|MC mean - exact| / SE`` of ``E[S(t)]`` over grid points with ``SE > 0``."""
        se = self.mc_se
        keep = se > 0
        if not keep.any():
            return 0.0
        return float(np.max(np.abs(self.mc_mean[keep] - self.exact_mean[keep]) / se[keep]))

    @property
    def rmc_violation(self) -> float:
        """Largest amount by which the exact ``E[S(t)]`` leaves the RMC bounds (0 if inside)."""
        below = self.rmc_lower - self.exact_mean
        above = self.exact_mean - self.rmc_upper
        return float(max(0.0, below.max(), above.max()))

    @property
    def rmc_contains_exact(self) -> bool:
        """Whether the exact ``E[S(t)]`` lies inside the RMC bounds (to :data:`BOUND_TOL`)."""
        return self.rmc_violation <= BOUND_TOL

    @property
    def cdf_ks(self) -> float:
        """Largest ``|empirical - exact|`` of the broadcast CDF on the grid."""
        return float(np.max(np.abs(self.cdf_empirical - self.cdf_exact)))

    @property
    def tb_z(self) -> float:
        """``|sample mean - exact E[t_b]|`` in standard errors of the mean."""
        se = self.tb_ci95 / Z95
        return float(abs(self.tb_mean - self.expected_tb_exact) / se) if se > 0 else 0.0


def demo_graph(n: int, p: float, seed: int) -> tuple[nx.Graph, int]:
    """The demo graph: the first connected ``G(n, p)`` for seeds ``seed, seed + 1, ...``.

    Returns:
        ``(G, graph_seed)``. Its rate matrix is ``unit_rates(G)`` (``W`` = adjacency).
    """
    return connected_gnp(n, p, seed)


def run_demo(config: DemoConfig) -> DemoResult:
    """Compute every number of the demo.

    Args:
        config: validated options. The Monte Carlo stream is
            ``np.random.default_rng(config.seed)``, so a run is reproducible.

    Raises:
        ConfigError: no connected graph for this ``(n, p)``.
    """
    G, graph_seed = demo_graph(config.n, config.p, config.seed)
    W = unit_rates(G)
    x0 = np.zeros(config.n, dtype=np.int8)
    x0[0] = 1
    t = np.linspace(0.0, config.t_max, config.points)

    lower, upper = moment_closure.expected_informed_bounds(W, x0, t)
    rng = np.random.default_rng(config.seed)
    times = stochastic.sample_broadcast_times(W, x0, config.samples, rng=rng)
    counts = stochastic.informed_counts(times, t)
    tb = times.max(axis=1)
    sqrt_m = math.sqrt(config.samples)

    return DemoResult(
        config=config,
        graph_seed=graph_seed,
        edges=[(int(u), int(v)) for u, v in G.edges()],
        t=t,
        exact_mean=exact.expected_informed(W, x0, t),
        rmc_lower=lower,
        rmc_upper=upper,
        mc_mean=counts.mean(axis=0),
        mc_se=counts.std(axis=0, ddof=1) / sqrt_m,
        cdf_exact=exact.broadcast_cdf(W, x0, t),
        cdf_empirical=(tb[:, None] <= t[None, :]).mean(axis=0),
        broadcast_samples=tb,
        expected_tb_exact=exact.expected_broadcast_time(W, x0),
        tb_mean=float(tb.mean()),
        tb_ci95=float(Z95 * tb.std(ddof=1) / sqrt_m),
    )


def to_json(result: DemoResult) -> dict[str, Any]:
    """The result as plain JSON types (the raw broadcast samples are left out)."""
    arrays = ("t", "exact_mean", "rmc_lower", "rmc_upper", "mc_mean", "mc_se", "cdf_exact", "cdf_empirical")
    return {
        "rhcast_version": __version__,
        "config": asdict(result.config),
        "graph_seed": result.graph_seed,
        "source": 0,
        "rates": "unit (W = adjacency, both directions)",
        "edges": [list(e) for e in result.edges],
        **{k: getattr(result, k).tolist() for k in arrays},
        "mc_lo95": (result.mc_mean - Z95 * result.mc_se).tolist(),
        "mc_hi95": (result.mc_mean + Z95 * result.mc_se).tolist(),
        "expected_tb_exact": result.expected_tb_exact,
        "tb_mean": result.tb_mean,
        "tb_ci95": result.tb_ci95,
        "tb_z": result.tb_z,
        "max_z": result.max_z,
        "cdf_ks": result.cdf_ks,
        "rmc_contains_exact": result.rmc_contains_exact,
        "rmc_violation": result.rmc_violation,
    }


def write_json(result: DemoResult, path: Path) -> Path:
    """Write :func:`to_json` of ``result`` to ``path`` with :func:`rhcast.tools.io.write_json`; returns ``path``."""
    return io.write_json(to_json(result), path)
