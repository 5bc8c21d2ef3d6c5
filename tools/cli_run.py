"""``rhcast run``, ``rhcast compare`` and ``rhcast bench cosim``: co-simulation from the command line.

Library functions (usable from scripts and tests) come first: :func:`load_config` (a
scenario by name or file, a partial TOML on top, the usual overrides),
:func:`summary_table` and :func:`compare_table`. ``rhcast compare`` is a sweep of
``scenario`` trials over the shipped spec ``specs/compare.toml``; its statistics are in
:mod:`rhcast.tools.compare`. The typer commands at the bottom are thin wrappers registered in
:mod:`rhcast.tools.cli` and follow the contract of :mod:`rhcast.tools.clikit`.
"""

from __future__ import annotations

import datetime
import math
import re
import shlex
import sys
import time
import tomllib
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from rich.table import Table

from rhcast.errors import ConfigError, is_interrupt
from rhcast.tools.clikit import (check_out_file, in_range, interruptible, one_of, print_table, progress, say,
                                 usage_error)
from rhcast.tools.io import dumps

__all__ = ["load_config", "summary_table", "compare_summary", "pooled_reliability", "compare_table",
           "default_log_path", "RUNS_DIR", "script_main", "run", "compare", "bench_cosim", "bench_logs", "BENCH_LOGS_HELP",
           "RUN_HELP", "COMPARE_HELP", "BENCH_HELP"]

RUN_HELP = ("Run a forest co-simulation scenario, log it to MCAP (runs/ unless --log or --no-log) and print its "
            "summary (or --json).")
COMPARE_HELP = "Broadcast time of rhc against open loop and coverage only, paired by seed (95 % CIs)."
BENCH_HELP = "Co-simulation speed: simulated seconds per wall second, with the share of each part."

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
from rhcast.tools.compare import compare_summary, pooled_reliability  # noqa: E402  (the statistics, one place)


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


#: Folder of the logs ``rhcast run`` writes when no ``--log`` is given.
RUNS_DIR = Path("runs")


def default_log_path(scenario: str, seed: int, *, now: datetime.datetime | None = None,
                     folder: Path = RUNS_DIR) -> Path:
    """Where ``rhcast run`` logs by default: ``runs/<scenario>-<seed>-<UTC YYYYmmddTHHMMSSZ>.mcap``.

    Characters of the scenario name that are unsafe in file names become ``_``.

    Args:
        scenario: the scenario's name (``ScenarioConfig.name``).
        seed: the run's root seed.
        now: the time to stamp (default: now, UTC).
        folder: the folder (default ``runs``, relative to the working directory).
    """
    now = now or datetime.datetime.now(datetime.timezone.utc)
    stamp = now.astimezone(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", scenario).strip("._") or "run"
    return Path(folder) / f"{safe}-{int(seed)}-{stamp}.mcap"


def script_main(cfg, argv: list[str] | None = None, *, description: str = "") -> int:
    """The command line of the copyable scenario scripts in ``tools/scenarios/``.

    Runs ``cfg`` once (``--seed`` and ``--policy`` override it) and prints the summary and
    reliability tables; ``--plot PATH`` also writes the PNG of the run.

    Args:
        cfg: the script's :class:`~rhcast.sim.scenario.ScenarioConfig`.
        argv: the arguments (``sys.argv[1:]`` when ``None``).
        description: the ``--help`` text.

    Returns:
        0 (the exit code).
    """
    import argparse

    from rhcast.sim.cosim import CoSimulation, Recorder
    from rhcast.sim.scenario import POLICIES

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--seed", type=int, default=None, help="root seed (default: run.seed)")
    parser.add_argument("--policy", choices=POLICIES, default=None)
    parser.add_argument("--plot", default=None, help="write a PNG of the run here")
    args = parser.parse_args(argv)
    cfg = cfg.with_overrides(seed=args.seed, policy=args.policy)
    recorder = Recorder() if args.plot else None
    result = CoSimulation(cfg).run(observers=[recorder] if recorder else [])
    print_table(summary_table(result))
    if result.reliability.total:
        print_table(reliability_table_rich(result.reliability))
    if args.plot:
        from rhcast.tools.cosim_plot import plot_run

        print("wrote", plot_run(recorder.records, args.plot, title=f"{cfg.name} ({result.policy})"))
    return 0


def _rerun_command() -> str:
    """How to start the rerun viewer from here: ``rerun`` when it is on PATH, else the one
    installed beside this Python (a virtual environment that is not activated)."""
    import shutil

    if shutil.which("rerun"):
        return "rerun"
    beside = Path(sys.executable).parent / "rerun"
    return shlex.quote(str(beside)) if beside.exists() else "rerun"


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
    log: Annotated[Optional[Path], typer.Option(
        help="MCAP log of every record of the run (default: runs/SCENARIO-SEED-UTCTIME.mcap).")] = None,
    no_log: Annotated[bool, typer.Option("--no-log", help="Write no log.")] = False,
    rrd: Annotated[Optional[Path], typer.Option(
        metavar="OUT.rrd", help="Also replay the log into this rerun recording (open it with: rerun OUT.rrd).")]
    = None,
) -> None:
    """Run one scenario, log it to MCAP (unless --no-log) and print its summary (or JSON).

    Args:
        name: scenario name or TOML path.
        seed: root seed.
        robots: team size.
        policy: policy kind.
        config: partial TOML merged over the scenario.
        json_out: JSON instead of tables.
        plot: PNG output path.
        log: MCAP output path (default :func:`default_log_path`).
        no_log: write no log.
        rrd: rerun recording written from the log after the run.
    """
    if no_log and log is not None:
        raise usage_error("--log and --no-log cannot be combined: choose one", "--no-log")
    if no_log and rrd is not None:
        raise usage_error("--rrd is made from the run's log: drop --no-log", "--rrd")
    if plot is not None:
        check_out_file(plot, option="--plot")
    if rrd is not None:
        if rrd.suffix != ".rrd":
            raise usage_error(f"must name a .rrd file; got {str(rrd)!r}", "--rrd")
        check_out_file(rrd, option="--rrd")
    if log is not None:
        check_out_file(log, option="--log")
    cfg = load_config(name, config=config, seed=seed, robots=robots, policy=policy)
    if log is None and not no_log:
        log = default_log_path(cfg.name, cfg.run.seed)
        check_out_file(log, option="--log")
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

        logger = McapLogger(log, command_line=shlex.join(["rhcast", *sys.argv[1:]]), robot_radius=cfg.robots.radius)
        observers.append(logger)
    bar = _LateProgress(cfg.name, enabled=not json_out)

    def kept() -> str:
        if logger is None:
            return "nothing was written"
        t = logger.stats().last_time
        return (f"the run up to t = {t:.1f} s is in {log} (a finished, indexed log with the partial summary; "
                f"rhcast replay {log} --save OUT.rrd makes its recording)")

    status = None
    with interruptible(kept):
        _prime(json_out)
        try:
            result = CoSimulation(cfg).run(observers=observers, progress=bar)
        except BaseException as exc:
            status = "interrupted" if is_interrupt(exc) else f"failed: {type(exc).__name__}"
            raise
        finally:
            bar.close()
            if logger is not None:
                logger.close(status=status)  # finished and indexed, whatever happened
    if plot is not None:
        from rhcast.tools.cosim_plot import plot_run

        plot_run(rec.records, plot, title=f"{cfg.name}, policy {result.policy}, seed {result.seed}")
    rrd_stats = None
    if rrd is not None:
        from rhcast.logs import read_log
        from rhcast.logs import replay as rp

        with interruptible(f"the log is in {log}; no recording was written"):
            rrd_stats = rp.save_rrd(read_log(log, topics=rp.REPLAY_TOPICS), rrd, robot_radius=cfg.robots.radius)
    if json_out:
        typer.echo(dumps(result.to_json()))
    else:
        print_table(summary_table(result))
        if result.reliability.total:
            print_table(reliability_table_rich(result.reliability))
    err = json_out  # stdout holds only the JSON object
    if plot is not None:
        say(f"wrote {plot}", err=err)
    if log is not None:
        size = log.stat().st_size
        say(f"wrote the log {log} ({size / 1e6:.2f} MB): open it in Foxglove, or with "
            f"rhcast inspect|replay|verify {log}", err=err)
    if rrd is not None:
        say(f"wrote the recording {rrd} ({len(rrd_stats.rows)} entities): open it with {_rerun_command()} {rrd}",
            err=err)


def compare(
    names: Annotated[list[str], typer.Argument(help="Scenario(s), or 'all' for every built-in one.")],
    seeds: Annotated[int, typer.Option(callback=in_range(ge=2),
                                       help="Seeds per policy (paired across policies), >= 2.")] = 50,
    first_seed: Annotated[int, typer.Option(callback=in_range(ge=0),
                                            help="First seed, >= 0 (seeds are first_seed, first_seed + 1, ...).")] = 0,
    workers: Annotated[Optional[int], typer.Option(callback=in_range(ge=1),
                                                   help="Local worker processes, >= 1 (default 2; results do not "
                                                        "depend on it).")] = None,
    robots: Annotated[Optional[int], typer.Option(callback=in_range(ge=1),
                                                  help="Number of robots, >= 1 (sets robots.count).")] = None,
    config: Annotated[Optional[Path], typer.Option(help="TOML file of scenario fields fixed for every trial "
                                                        "(only the fields to change).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object on stdout instead of tables.")]
    = False,
    out: Annotated[Optional[Path], typer.Option(help="Also write every run's metrics and the summary as JSON.")]
    = None,
    table: Annotated[Optional[Path], typer.Option(help="The sweep table, created or resumed: .parquet or .csv "
                                                       "(default out/sweeps/compare.parquet, .csv without "
                                                       "pyarrow).")] = None,
    log_dir: Annotated[Optional[Path], typer.Option(help="Write one MCAP log per run: DIR/TRIAL_KEY.mcap.")]
    = None,
    scheduler: Annotated[Optional[str], typer.Option(help="Run on this Dask scheduler, e.g. tcp://HOST:8786.")]
    = None,
    dask_local: Annotated[Optional[int], typer.Option(callback=in_range(ge=1),
                                                      help="Run on a local Dask cluster of N workers, >= 1.")]
    = None,
    spec: Annotated[Optional[Path], typer.Option(help="Run this copy of the shipped compare.toml spec.")] = None,
) -> None:
    """Broadcast time of rhc against open loop and coverage only, paired by seed, per scenario.

    A sweep of the spec ``compare.toml`` (``--spec`` for a copy) into a resumable table: a
    killed or interrupted comparison is completed by running the same command again.

    Args:
        names: scenarios.
        seeds: number of seeds.
        first_seed: first seed.
        workers: local processes.
        robots: team size.
        config: partial scenario TOML fixed for every trial.
        json_out: JSON instead of tables.
        out: JSON output path.
        table: the sweep table.
        log_dir: per-run MCAP logs.
        scheduler: Dask scheduler address.
        dask_local: local Dask cluster size.
        spec: a comparison spec.
    """
    from rhcast.sim.scenario import scenario_names
    from rhcast.tools.cli_sweep import progress_label
    from rhcast.tools.clikit import check_out_dir
    from rhcast.tools.compare import POLICY_PARAM, REFERENCE, compare_groups, compare_spec
    from rhcast.tools.io import write_json
    from rhcast.tools.sweep import load_spec, make_backend, run_sweep
    from rhcast.tools.sweep.scenario import overrides_to_params
    from rhcast.tools.sweep.table import default_suffix, table_format

    given = [o for o, v in (("--workers", workers), ("--scheduler", scheduler), ("--dask-local", dask_local))
             if v is not None]
    if len(given) > 1:
        raise typer.BadParameter(f"give one of --workers, --scheduler, --dask-local; got {' and '.join(given)}",
                                 param_hint=f"'{given[1]}'")
    if out is not None:
        check_out_file(out, option="--out")
    if log_dir is not None:
        check_out_dir(log_dir, option="--log-dir")
    fixed: dict[str, Any] = {}
    if config is not None:
        try:
            doc = tomllib.loads(config.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(f"cannot read config file {str(config)!r}: {exc.strerror or exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{config}: not valid TOML: {exc}") from None
        fixed.update(overrides_to_params(doc, where=str(config)))
    if robots is not None:
        fixed["robots.count"] = robots
    todo = list(scenario_names()) if names == ["all"] else list(dict.fromkeys(names))
    base = load_spec(spec) if spec is not None else None
    sweep = compare_spec(todo, seeds=range(first_seed, first_seed + seeds), parameters=fixed, base=base)  # all
    # configurations are checked here, before anything runs
    reference = str(sweep.report.get("reference", REFERENCE))
    path = table if table is not None else Path("out") / "sweeps" / f"{sweep.name}{default_suffix()}"
    check_out_file(path, option="--table")
    try:
        table_format(path)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc), param_hint="'--table'") from None
    backend = make_backend(workers=workers if given else 2, scheduler=scheduler, dask_local=dask_local)
    total = len(sweep.trials())
    state = {"done": 0}

    def kept() -> str:
        if not state["done"]:
            return f"no run had finished yet ({path} holds nothing new)"
        return f"{state['done']} of {total} runs are saved in {path}; run the same command again to resume"

    with interruptible(kept), progress() as bars:
        bar = bars.add_task("compare", total=total, label="starting")

        def tick(e) -> None:
            state["done"] = e.done
            bars.update(bar, completed=e.done, label=progress_label(e))

        result = run_sweep(sweep, table=path, backend=backend, log_dir=log_dir, tick=tick)
    results: dict[str, Any] = {}
    for label, runs in compare_groups(sweep, result.rows).items():
        results[label] = {"summary": compare_summary(runs, reference=reference), "runs": runs}
        if not json_out:
            summary = results[label]["summary"]
            print_table(compare_table(label, summary))
            rel = summary["policies"][reference]["reliability"]
            if rel:
                print_table(reliability_rows_table(rel, title=f"{label}: {reference} reliability, pooled over seeds"))
    if out is not None:
        write_json(results, out)
    if json_out:
        typer.echo(dumps({k: v["summary"] for k, v in results.items()}))
        return
    say(f"{result.ran} runs, {result.resumed} already in the table; {result.backend}, {result.wall_seconds:.1f} s; "
        f"table: {result.table}" + (f"; logs: {log_dir}" if log_dir is not None else "")
        + (f"; wrote {out}" if out is not None else ""))
    errors = [r for r in result.rows if r["status"] != "ok"]
    if errors:
        say(f"note: {len(errors)} runs failed (left out of the pairing; their errors are in the table; the same "
            f"command retries them); first: {errors[0][POLICY_PARAM]} seed {errors[0]['seed']}: {errors[0]['error']}",
            err=True)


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


BENCH_LOGS_HELP = "Logging overhead: a scenario's run time with and without its MCAP log (medians)."


def bench_logs(
    names: Annotated[Optional[list[str]], typer.Argument(help="Scenarios (default: forest-formation).")] = None,
    repeat: Annotated[int, typer.Option(callback=in_range(ge=1), help="Timed runs of each kind, >= 1.")] = 3,
    out: Annotated[Optional[Path], typer.Option(help="Also write the rows as JSON to this file.")] = None,
) -> None:
    """Time runs with and without their MCAP log and print the overhead.

    Args:
        names: scenarios.
        repeat: timed runs of each kind.
        out: JSON file for the rows.
    """
    from rhcast.tools.bench_logs import log_overhead, overhead_table
    from rhcast.tools.io import write_json

    if out is not None:
        check_out_file(out, option="--out")
    todo = names or ["forest-formation"]
    for nm in todo:
        load_config(nm)  # every scenario checked before anything runs
    with interruptible("nothing was written"), progress() as bars:
        task = bars.add_task("bench logs", total=2 * repeat * len(todo), label="")
        rows = log_overhead(todo, repeat=repeat, tick=lambda label: bars.update(task, advance=1, label=label))
    print_table(overhead_table(rows))
    if out is not None:
        write_json([r.as_dict() for r in rows], out)
        say(f"wrote {out}")


def _prime(quiet: bool) -> None:
    """Load the compiled kernels before the run, saying so on a terminal while it takes
    (the first run on a machine compiles them: 10-20 s, once)."""
    from rhcast.sim.cosim import prime_kernels

    if quiet or not sys.stderr.isatty():
        prime_kernels()
        return
    from rich.console import Console

    with Console(stderr=True).status("loading the compiled kernels (the first run on a machine compiles them, "
                                     "10-20 s once)", spinner="dots"):
        prime_kernels()
