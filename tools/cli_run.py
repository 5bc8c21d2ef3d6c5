"""``rhcast run``, ``rhcast compare`` and ``rhcast bench cosim``: co-simulation from the command line.

Library functions (usable from scripts and tests) come first: :func:`load_config` (a
scenario by name or file, a partial TOML on top, the usual overrides),
:func:`summary_table`, :func:`compare_policies` with :func:`paired_interval`, and
:func:`compare_table`. The typer commands at the bottom are thin wrappers registered in
:mod:`rhcast.tools.cli` and follow the contract of :mod:`rhcast.tools.clikit`.
"""

from __future__ import annotations

import math
import os
import sys
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Iterable, Optional, Sequence

import numpy as np
import typer
from rich.table import Table

from rhcast.errors import ConfigError, InputError
from rhcast.tools.clikit import check_out_file, in_range, interruptible, one_of, print_table, progress, say
from rhcast.tools.io import dumps

__all__ = ["load_config", "summary_table", "paired_interval", "PairedStat", "compare_policies", "compare_summary",
           "compare_table", "run", "compare", "bench_cosim", "RUN_HELP", "COMPARE_HELP", "BENCH_HELP"]

RUN_HELP = "Run a forest co-simulation scenario and print its summary (or --json)."
COMPARE_HELP = "Broadcast time of rhc against open loop and coverage only, paired by seed (95 % CIs)."
BENCH_HELP = "Co-simulation speed: simulated seconds per wall second, with the share of each part."

#: Policies compared by ``rhcast compare`` (the first is the reference).
COMPARE_POLICIES = ("rhc", "open-loop", "coverage")


# ------------------------------------------------------------------------------ configuration
def load_config(name: str, *, config: Path | None = None, seed: int | None = None, robots: int | None = None,
                policy: str | None = None):
    """The scenario ``name`` (built-in name or TOML path), with a partial TOML file and overrides on top.

    Args:
        name: built-in scenario (``rhcast.sim.scenario.scenario_names()``) or a ``.toml`` path.
        config: a TOML file whose tables are deep-merged over the scenario (only the fields
            to change, e.g. ``[robots]\\ncount = 20``); unknown or ill-typed fields are errors.
        seed, robots, policy: the command line's overrides (``run.seed``, ``robots.count``,
            ``policy.kind``).

    Raises:
        ConfigError: unknown scenario or policy, unreadable file, invalid field (named).
    """
    from rhcast.sim.scenario import POLICIES, load_scenario

    if policy is not None and policy not in POLICIES:
        raise ConfigError(f"unknown policy {policy!r}; valid policies: {', '.join(POLICIES)}")
    overrides: dict[str, Any] = {}
    if config is not None:
        p = Path(config)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read config file {str(p)!r}: {exc.strerror or exc}") from None
        try:
            overrides = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    try:
        cfg = load_scenario(name, overrides=overrides or None)
        return cfg.with_overrides(seed=seed, robots=robots, policy=policy)
    except ConfigError as exc:
        # one line (the command line prints "error: <message>"); the problems stay separate
        text = "; ".join(part.strip() for part in str(exc).splitlines() if part.strip())
        text = text.replace(":;", ":")
        if config is not None and "invalid ScenarioConfig" in text:
            text = f"{config} (merged over {name}): {text}"
        raise ConfigError(text) from None


# ------------------------------------------------------------------------------ tables
def _fmt(v, digits: int = 1, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}f}{unit}"


def summary_table(result) -> Table:
    """The run's summary: times to inform, coverage, realised/desired rates, statuses, speed."""
    t = Table(title=f"{result.scenario}  policy={result.policy}  seed={result.seed}  robots={result.n}")
    t.add_column("metric")
    t.add_column("value", justify="right")
    for lv, v in zip((20, 40, 60, 80, 100), result.t_inform):
        t.add_row(f"time to inform {lv} %", "never" if v is None else f"{v:.2f} s")
    t.add_row("coverage (time average)", f"{100 * result.coverage:.1f} %")
    rr = result.rate
    t.add_row("realised / desired rate (pooled)", _fmt(rr.pooled, 3))
    t.add_row("per-link ratio p10 / median / p90",
              f"{_fmt(rr.p10, 2)} / {_fmt(rr.median, 2)} / {_fmt(rr.p90, 2)}  ({rr.n_links} links)")
    t.add_row("controller status", ", ".join(f"{k} {v}" for k, v in sorted(result.status_counts.items())) or "-")
    t.add_row("transmissions", str(result.n_transmissions))
    t.add_row("simulated", f"{result.t_end:.1f} s" + ("" if result.complete else " (not everyone informed)"))
    t.add_row("wall time", f"{result.wall_time:.2f} s")
    t.add_row("real-time factor", f"{result.realtime_factor:.0f} x")
    return t


def reliability_rows_table(rows: list[dict], *, confidence: float = 0.95, title: str = "") -> Table:
    """Reliability rows (``bin``, ``count``, ``predicted``, ``observed``, ``ci``) as a table."""
    t = Table(title=title or "reliability: predicted Pr(still uninformed at t + dt) against outcome")
    for c in ("predicted bin", "cases", "mean predicted", "observed", f"{100 * confidence:.0f} % CI"):
        t.add_column(c, justify="right")
    for r in rows:
        t.add_row(f"[{r['bin'][0]:.1f}, {r['bin'][1]:.1f})", str(r["count"]), f"{r['predicted']:.3f}",
                  f"{r['observed']:.3f}", f"[{r['ci'][0]:.3f}, {r['ci'][1]:.3f}]")
    return t


def reliability_table_rich(table) -> Table:
    """A :class:`~rhcast.control.realised.ReliabilityTable` as a table."""
    return reliability_rows_table(table.rows(), confidence=table.confidence)


# ------------------------------------------------------------------------------ compare
@dataclass(frozen=True)
class PairedStat:
    """Mean of ``a - b`` over paired samples with a t confidence interval.

    Attributes:
        mean_a, mean_b: sample means.
        diff: mean of ``a - b``.
        lo, hi: confidence interval of ``diff`` (``nan`` with fewer than 2 pairs).
        n: pairs.
    """

    mean_a: float
    mean_b: float
    diff: float
    lo: float
    hi: float
    n: int


def paired_interval(a: Sequence[float], b: Sequence[float], *, confidence: float = 0.95) -> PairedStat:
    """Paired-difference t interval: ``mean(a - b) +- t_{(1+c)/2, n-1} sd(a - b) / sqrt(n)``."""
    from scipy.stats import t as student

    x = np.asarray(a, dtype=np.float64)
    y = np.asarray(b, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise InputError(f"a and b must be 1-D of the same length; got {x.shape} and {y.shape}")
    d = x - y
    n = d.size
    if n == 0:
        nan = float("nan")
        return PairedStat(nan, nan, nan, nan, nan, 0)
    m = float(d.mean())
    if n < 2:
        return PairedStat(float(x.mean()), float(y.mean()), m, float("nan"), float("nan"), n)
    half = float(student.ppf(0.5 + confidence / 2, n - 1) * d.std(ddof=1) / math.sqrt(n))
    return PairedStat(float(x.mean()), float(y.mean()), m, m - half, m + half, n)


def _run_one(args: tuple) -> dict:
    """Worker: one (scenario config dict, policy, seed) run -> its metrics (picklable).

    A seed whose world cannot be built (a :class:`~rhcast.errors.ConfigError`, e.g. robots
    that do not fit in its forest) gives ``{"error": message}`` instead.
    """
    cfg_dict, policy, seed = args
    from rhcast.sim.cosim import run_cosim
    from rhcast.sim.scenario import ScenarioConfig

    cfg = ScenarioConfig.from_dict(cfg_dict).with_overrides(policy=policy)
    try:
        res = run_cosim(cfg, seed=seed)
    except ConfigError as exc:
        return {"error": str(exc).splitlines()[0], "seed": seed, "policy": policy}
    out = res.metrics()
    out["broadcast_time"] = res.broadcast_time if res.complete else float(res.t_end)
    out["wall_time"] = res.wall_time
    return out


def _init_worker() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops the pool


def compare_policies(cfg, *, seeds: Sequence[int], policies: Sequence[str] = COMPARE_POLICIES, workers: int = 1,
                     on_done=None) -> dict[str, list[dict]]:
    """Run every policy on every seed of one scenario (paired by seed).

    Each run is a pure function of its configuration and seed, so the results do not depend
    on ``workers``; they are returned ordered by seed.

    Args:
        cfg: the :class:`~rhcast.sim.scenario.ScenarioConfig` (its ``policy.kind`` is replaced).
        seeds: root seeds.
        policies: policy kinds to run.
        workers: processes (1 runs in this process).
        on_done: called with each finished run's metrics (progress).

    Returns:
        ``{policy: [metrics per seed, in seed order]}``.
    """
    tasks = [(cfg.to_dict(), p, int(s)) for p in policies for s in seeds]
    results: dict[tuple[str, int], dict] = {}
    if workers <= 1:
        for task in tasks:
            m = _run_one(task)
            results[(task[1], task[2])] = m
            if on_done:
                on_done(m)
    else:
        import multiprocessing as mp

        env = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        os.environ.update({k: "1" for k in env})  # one BLAS thread per worker: the workers are the parallelism
        try:
            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                     initializer=_init_worker) as pool:
                futures = {pool.submit(_run_one, t): t for t in tasks}
                try:
                    from concurrent.futures import as_completed

                    for fut in as_completed(futures):
                        t = futures[fut]
                        m = fut.result()
                        results[(t[1], t[2])] = m
                        if on_done:
                            on_done(m)
                except BaseException:
                    for f in futures:
                        f.cancel()
                    pool.shutdown(wait=False, cancel_futures=True)
                    raise
        finally:
            for k, v in env.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    return {p: [results[(p, int(s))] for s in seeds] for p in policies}


def pooled_reliability(runs: Iterable[dict]) -> list[dict]:
    """Sum the reliability rows of many runs (same bins): counts, mean prediction, observed share, Wilson CI."""
    from rhcast.control.realised import wilson_interval

    acc: dict[tuple, list[float]] = {}
    for m in runs:
        for r in m.get("reliability", []):
            key = tuple(r["bin"])
            a = acc.setdefault(key, [0.0, 0.0, 0.0])
            a[0] += r["count"]
            a[1] += r["predicted"] * r["count"]
            a[2] += r["observed"] * r["count"]
    out = []
    for key in sorted(acc):
        c, qs, ks = acc[key]
        lo, hi = wilson_interval(round(ks), c)
        out.append({"bin": list(key), "count": int(c), "predicted": qs / c, "observed": ks / c,
                    "ci": [float(lo), float(hi)]})
    return out


def compare_summary(runs: dict[str, list[dict]], *, reference: str = "rhc") -> dict[str, Any]:
    """Paired statistics of broadcast time (100 %) and coverage against ``reference``.

    A run in which someone was never informed counts with its simulated duration: a lower
    bound on its broadcast time, so the means of such a policy are lower bounds too (the
    share of complete runs is reported beside them). The rate ratio is pooled over every
    run (total realised over total desired hazard); its spread is the median over runs of
    each run's per-link p10 / median / p90.
    """
    # a seed that failed for any policy leaves the pairing (and is reported)
    failed = sorted({m["seed"] for ms in runs.values() for m in ms if "error" in m})
    runs = {p: [m for m in ms if m["seed"] not in failed] for p, ms in runs.items()}
    ref = runs[reference]
    tb_ref = [m["broadcast_time"] for m in ref]
    cov_ref = [m["coverage"] for m in ref]
    out: dict[str, Any] = {"reference": reference, "seeds": len(ref), "failed_seeds": failed, "policies": {}}
    for p, ms in runs.items():
        tb = [m["broadcast_time"] for m in ms]
        cov = [m["coverage"] for m in ms]
        st = paired_interval(tb, tb_ref)
        sc = paired_interval(cov, cov_ref)
        des = sum(m["rate_ratio"]["desired"] for m in ms)
        rea = sum(m["rate_ratio"]["realised"] for m in ms)

        def med(key):
            vals = [m["rate_ratio"][key] for m in ms if m["rate_ratio"][key] is not None]
            return float(np.median(vals)) if vals else None

        out["policies"][p] = {
            "broadcast_time_mean": st.mean_a, "complete": sum(bool(m["complete"]) for m in ms) / len(ms),
            "diff_vs_reference": st.diff, "diff_ci": [st.lo, st.hi],
            "coverage_mean": sc.mean_a, "coverage_diff_vs_reference": sc.diff, "coverage_diff_ci": [sc.lo, sc.hi],
            "rate_ratio_pooled": rea / des if des > 0 else None,
            "rate_ratio_spread": {"p10": med("p10"), "median": med("median"), "p90": med("p90")},
            "status_counts": {k: sum(m["status_counts"].get(k, 0) for m in ms)
                              for k in sorted({k for m in ms for k in m["status_counts"]})},
            "reliability": pooled_reliability(ms),
        }
    return out


def compare_table(scenario: str, summary: dict[str, Any]) -> Table:
    """One scenario's comparison as a table."""
    ref = summary["reference"]
    skipped = summary.get("failed_seeds") or []
    note = f" ({len(skipped)} seeds could not be built: {skipped})" if skipped else ""
    t = Table(title=f"{scenario}: {summary['seeds']} seeds, paired by seed against {ref} (95 % CI){note}")
    for c in ("policy", "complete", "broadcast time (s)", f"minus {ref} (s)", "coverage", f"coverage minus {ref}",
              "rate ratio (pooled)"):
        t.add_column(c, justify="right")
    for p, s in summary["policies"].items():
        same = p == ref
        t.add_row(p, f"{100 * s['complete']:.0f} %", f"{s['broadcast_time_mean']:.1f}",
                  "-" if same else f"{s['diff_vs_reference']:+.1f} [{s['diff_ci'][0]:+.1f}, {s['diff_ci'][1]:+.1f}]",
                  f"{100 * s['coverage_mean']:.1f} %",
                  "-" if same else (f"{100 * s['coverage_diff_vs_reference']:+.1f} "
                                    f"[{100 * s['coverage_diff_ci'][0]:+.1f}, {100 * s['coverage_diff_ci'][1]:+.1f}] pt"),
                  _fmt(s["rate_ratio_pooled"], 2))
    return t


# ------------------------------------------------------------------------------ commands
class _LateProgress:
    """A progress bar that appears only once a run has taken ``after`` seconds, on a terminal."""

    def __init__(self, label: str, *, enabled: bool, after: float = 2.0):
        self.label, self.enabled, self.after = label, enabled and sys.stderr.isatty(), after
        self.start = time.perf_counter()
        self.bar = None
        self.task = None

    def __call__(self, t: float, total: float) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            if time.perf_counter() - self.start < self.after:
                return
            from rhcast.tools.clikit import progress

            self.bar = progress()
            self.bar.start()
            self.task = self.bar.add_task(self.label, total=int(round(total)), label="sim s")
        self.bar.update(self.task, completed=int(t))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def run(
    name: Annotated[str, typer.Argument(help="Scenario: forest-formation, forest-patrol, forest-large, or a .toml file.")],
    seed: Annotated[Optional[int], typer.Option(callback=in_range(ge=0),
                                                help="Root seed, >= 0 (default: the scenario's run.seed).")] = None,
    robots: Annotated[Optional[int], typer.Option(callback=in_range(ge=1),
                                                  help="Number of robots, >= 1 (overrides robots.count).")] = None,
    policy: Annotated[str, typer.Option(callback=one_of(("rhc", "open-loop", "coverage")),
                                        help="rhc, open-loop or coverage.")] = "rhc",
    config: Annotated[Optional[Path], typer.Option(help="TOML file merged over the scenario (fields to change).")]
    = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object on stdout instead of tables.")]
    = False,
    plot: Annotated[Optional[Path], typer.Option(help="Write a PNG of the forest, trajectories and links.")] = None,
    log: Annotated[Optional[Path], typer.Option(help="Write every record of the run to this MCAP file.")] = None,
) -> None:
    """Run one scenario and print its summary (or JSON).

    Args:
        name: scenario name or TOML path.
        seed: root seed.
        robots: team size.
        policy: policy kind.
        config: partial TOML merged over the scenario.
        json_out: JSON instead of tables.
        plot: PNG output path.
        log: MCAP output path.
    """
    if plot is not None:
        check_out_file(plot, option="--plot")
    if log is not None:
        check_out_file(log, option="--log")
    cfg = load_config(name, config=config, seed=seed, robots=robots, policy=policy)
    from rhcast import records
    from rhcast.sim.cosim import CoSimulation, Recorder

    observers: list = []
    rec = None
    if plot is not None:
        rec = Recorder(types=(records.RunInfo, records.Forest, records.Poses, records.Links, records.Transmission))
        observers.append(rec)
    logger = None
    if log is not None:
        from rhcast.logs import McapLogger

        logger = McapLogger(log, command_line=" ".join(sys.argv), robot_radius=cfg.robots.radius)
        observers.append(logger)
    bar = _LateProgress(cfg.name, enabled=not json_out)
    kept = f"the log up to now is in {log}" if log is not None else "nothing was written"
    try:
        with interruptible(kept):
            result = CoSimulation(cfg).run(observers=observers, progress=bar)
    finally:
        bar.close()
        if logger is not None:
            logger.close()
    if plot is not None:
        from rhcast.tools.cosim_plot import plot_run

        plot_run(rec.records, plot, title=f"{cfg.name}, policy {result.policy}, seed {result.seed}")
    if json_out:
        typer.echo(dumps(result.to_json()))
        return
    print_table(summary_table(result))
    if result.reliability.total:
        print_table(reliability_table_rich(result.reliability))
    for p in (plot, log):
        if p is not None:
            say(f"wrote {p}")


def compare(
    names: Annotated[list[str], typer.Argument(help="Scenario(s), or 'all' for every built-in one.")],
    seeds: Annotated[int, typer.Option(callback=in_range(ge=2),
                                       help="Seeds per policy (paired across policies), >= 2.")] = 50,
    first_seed: Annotated[int, typer.Option(callback=in_range(ge=0),
                                            help="First seed, >= 0 (seeds are first_seed, first_seed + 1, ...).")] = 0,
    workers: Annotated[int, typer.Option(callback=in_range(ge=1),
                                         help="Worker processes, >= 1 (results do not depend on it).")] = 2,
    robots: Annotated[Optional[int], typer.Option(callback=in_range(ge=1),
                                                  help="Number of robots, >= 1 (overrides robots.count).")] = None,
    config: Annotated[Optional[Path], typer.Option(help="TOML file merged over every scenario.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object on stdout instead of tables.")]
    = False,
    out: Annotated[Optional[Path], typer.Option(help="Also write every run's metrics and the summary as JSON.")]
    = None,
) -> None:
    """Broadcast time of rhc against open loop and coverage only, paired by seed, per scenario.

    Args:
        names: scenarios.
        seeds: number of seeds.
        first_seed: first seed.
        workers: processes.
        robots: team size.
        config: partial TOML merged over every scenario.
        json_out: JSON instead of tables.
        out: JSON output path.
    """
    from rhcast.sim.scenario import scenario_names
    from rhcast.tools.io import write_json

    if out is not None:
        check_out_file(out, option="--out")
    todo = list(scenario_names()) if names == ["all"] else names
    cfgs = [load_config(nm, config=config, robots=robots) for nm in todo]  # all checked before any run
    seed_list = list(range(first_seed, first_seed + seeds))
    results: dict[str, Any] = {}
    show = not json_out and sys.stderr.isatty()
    with interruptible(lambda: f"finished scenarios: {', '.join(results) or 'none'} (nothing was written)"):
        for nm, cfg in zip(todo, cfgs):
            bar = progress() if show else None
            task = None
            if bar is not None:
                bar.start()
                task = bar.add_task(nm, total=len(seed_list) * len(COMPARE_POLICIES), label="runs")
            try:
                runs = compare_policies(cfg, seeds=seed_list, workers=workers,
                                        on_done=(lambda m: bar.update(task, advance=1)) if bar else None)
            finally:
                if bar is not None:
                    bar.stop()
            results[nm] = {"summary": compare_summary(runs), "runs": runs}
            if not json_out:
                print_table(compare_table(nm, results[nm]["summary"]))
                rel = results[nm]["summary"]["policies"]["rhc"]["reliability"]
                if rel:
                    print_table(reliability_rows_table(rel, title=f"{nm}: rhc reliability, pooled over seeds"))
    if out is not None:
        write_json(results, out)
    if json_out:
        typer.echo(dumps({k: v["summary"] for k, v in results.items()}))
    elif out is not None:
        say(f"wrote {out}")


def bench_cosim(
    repeat: Annotated[int, typer.Option(callback=in_range(ge=1), help="Timed runs per case (median), >= 1.")] = 3,
    duration: Annotated[float, typer.Option(callback=in_range(gt=0), help="Simulated seconds per run, > 0.")]
    = 60.0,
    quick: Annotated[bool, typer.Option("--quick", help="One short run per case (a smoke test).")] = False,
    out: Annotated[Optional[Path], typer.Option(help="Also write the rows as JSON to this file.")] = None,
) -> None:
    """Simulated seconds per wall second, headless, controller included, with the time shares.

    Args:
        repeat: runs per case.
        duration: simulated seconds per run.
        quick: one 10 s run per case.
        out: JSON file for the rows.
    """
    from rhcast.tools.bench_cosim import bench_table, run_bench
    from rhcast.tools.io import write_json

    if out is not None:
        check_out_file(out, option="--out")
    with interruptible("nothing was written"):
        rows = run_bench(repeat=1 if quick else repeat, duration=min(duration, 10.0) if quick else duration)
    print_table(bench_table(rows))
    if out is not None:
        write_json(rows, out)
        say(f"wrote {out}")
