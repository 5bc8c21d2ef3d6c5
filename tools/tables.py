"""Rich tables of the demo summary and the benchmark rows (presentation only, no computing)."""

from __future__ import annotations

from rich.markup import escape
from rich.table import Table

from rhcast.tools.bench import BenchReport, ClosureRow, ExactRow, StochasticRow
from rhcast.tools.demo import DemoResult

__all__ = ["demo_table", "exact_table", "closure_table", "stochastic_table", "bench_tables"]


def _s(x: float | None) -> str:
    """Seconds with 3 significant digits, or a dash."""
    return "-" if x is None else f"{x:.3g}"


def _met(x: bool | None) -> str:
    return "-" if x is None else ("yes" if x else "no")


def demo_table(result: DemoResult) -> Table:
    """Summary of a demo run: broadcast time, Monte Carlo agreement, RMC containment."""
    cfg = result.config
    table = Table(title=f"rhcast demo: n={cfg.n}, p={cfg.p:g}, graph seed {result.graph_seed}, "
                        f"{cfg.samples} samples")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    table.add_row(escape("exact E[t_b]"), f"{result.expected_tb_exact:.4f}")
    table.add_row(escape("MC mean t_b +/- 95% CI"), f"{result.tb_mean:.4f} +/- {result.tb_ci95:.4f}")
    table.add_row(escape("|MC - exact| E[t_b] (SE)"), f"{result.tb_z:.2f}")
    table.add_row(escape("max |MC - exact| E[S(t)] (SE)"), f"{result.max_z:.2f}")
    table.add_row(escape("max |ECDF - CDF| of t_b"), f"{result.cdf_ks:.4f}")
    inside = "yes" if result.rmc_contains_exact else f"no (by {result.rmc_violation:.2e})"
    table.add_row(escape("exact E[S(t)] inside RMC bounds"), inside)
    return table


def exact_table(rows: list[ExactRow]) -> Table:
    """Part a: exact marginals over one step."""
    table = Table(title="a. exact marginals, dt = 1 (G(n, 0.3), mu = 2 split)")
    for name in ("n", "states", "median s", "min s", "target s", "met"):
        table.add_column(name, justify="right")
    for r in rows:
        table.add_row(str(r.n), f"{r.states:,}", _s(r.median_s), _s(r.min_s), _s(r.target_s), _met(r.met))
    return table


def closure_table(rows: list[ClosureRow]) -> Table:
    """Part b: moment-closure bounds, the default integrator against DOP853 and RK4."""
    table = Table(title="b. moment-closure bounds, t = 1 (mean degree 5, unit rates)",
                  caption="diff: max |bounds - DOP853 bounds| over nodes")
    for name in ("n", "|E|", "method", "median s", "min s", "nfev", "diff", "target", "met"):
        table.add_column(name, justify="left" if name == "method" else "right")
    for r in rows:
        table.add_row(str(r.n), f"{r.edges:,}", r.method, _s(r.median_s), _s(r.min_s), str(r.nfev),
                      f"{r.max_diff:.1e}", _s(r.target_s), _met(r.met))
    return table


def stochastic_table(rows: list[StochasticRow]) -> Table:
    """Part c: one broadcast sample, rhcast against EoN.fast_SIR."""
    table = Table(title="c. stochastic broadcast, one sample (mean degree 5, unit rates)")
    for name in ("n", "|E|", "rhcast median s", "EoN median s", "speed-up", "target", "met"):
        table.add_column(name, justify="right")
    for r in rows:
        speed = "-" if r.speedup is None else f"{r.speedup:.1f}x"
        target = "-" if r.target_speedup is None else f">= {r.target_speedup:g}x"
        table.add_row(str(r.n), f"{r.edges:,}", _s(r.rhcast_median_s), _s(r.eon_median_s), speed, target,
                      _met(r.met))
    return table


def bench_tables(report: BenchReport) -> list[Table]:
    """The three tables of a benchmark report, in order a, b, c."""
    return [exact_table(report.exact), closure_table(report.closure), stochastic_table(report.stochastic)]
