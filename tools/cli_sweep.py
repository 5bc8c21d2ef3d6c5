"""``rhcast sweep SPEC.toml`` and ``rhcast sweep plot TABLE``: parameter sweeps from the command line.

``rhcast sweep SPEC.toml`` is short for ``rhcast sweep run SPEC.toml``. The commands are thin
wrappers of :mod:`rhcast.tools.sweep` under the contract of :mod:`rhcast.tools.clikit`
(docs/cli.md): the spec, the table path and the backend options are checked before anything
runs; Ctrl-C stops the workers within about a second, writes the table with every finished
trial, says so and exits with 130; a re-run of the same command resumes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional, Sequence

import typer
from rich.table import Table

from rhcast.errors import ConfigError
from rhcast.tools.clikit import App, Group, check_out_dir, check_out_file, in_range, interruptible, print_table, \
    progress, say

__all__ = ["sweep_app", "run_cmd", "plot_cmd", "paper_cmd", "bench_sweep_cmd", "PAPER_HELP", "PAPER_SHORT_HELP", "BENCH_HELP", "parse_seeds", "summary_table", "format_eta", "progress_label"]


class _DefaultRunGroup(Group):
    """The ``sweep`` group: an argument that is not a command name means ``run`` (``rhcast sweep spec.toml``)."""

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and not args[0].startswith("-"):
            args = ["run", *args]
        return super().parse_args(ctx, args)


sweep_app = App(cls=_DefaultRunGroup,
                help="Parameter sweeps: run a spec's trials on all cores or a Dask cluster into a resumable "
                     "table (rhcast sweep SPEC.toml), and plot an outcome against a parameter "
                     "(rhcast sweep plot TABLE). Spec format: docs/sweeps.md.")


def parse_seeds(text: str) -> list[int]:
    """``"0:50"`` (50 excluded) or ``"1,4,9"`` as a list of seeds.

    Raises:
        ConfigError: anything else (the message reports the value).
    """
    t = text.strip()
    try:
        if ":" in t:
            a, b = t.split(":", 1)
            start, stop = int(a or 0), int(b)
            if not 0 <= start < stop:
                raise ValueError
            return list(range(start, stop))
        seeds = [int(s) for s in t.split(",") if s.strip()]
        if not seeds or min(seeds) < 0:
            raise ValueError
        return seeds
    except ValueError:
        raise ConfigError(f"--seeds: must be START:STOP (STOP excluded) or a comma-separated list of integers "
                          f">= 0; got {text!r}") from None


def format_eta(seconds: float | None) -> str:
    """``"ETA 3m05s"`` (``"ETA -"`` before the first trial)."""
    if seconds is None:
        return "ETA -"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"ETA {h}h{m:02d}m" if h else (f"ETA {m}m{sec:02d}s" if m else f"ETA {sec}s")


def progress_label(event) -> str:
    """The progress bar's label: failures so far and the ETA at this call's pace."""
    failed = f"{event.failed} failed  " if event.failed else ""
    return failed + format_eta(event.eta)


def summary_table(result, outcomes: Sequence[str]) -> Table:
    """Per configuration of the spec: trials ok / failed and mean ± 95 % half-width of ``outcomes``."""
    from rhcast.tools.stats import mean_ci

    spec = result.spec
    kind = spec.trial_kind
    varying = [a for b in spec.blocks for a, _ in b.axes]
    varying = list(dict.fromkeys(varying))
    table = Table(title=f"sweep {spec.name}: {len(spec.seeds)} seeds per configuration "
                        "(mean ± 95 % t half-width over the successful trials)")
    for name in varying or ["configuration"]:
        table.add_column(name)
    table.add_column("ok", justify="right")
    table.add_column("failed", justify="right")
    for o in outcomes:
        table.add_column(o, justify="right")
    by_config: dict[tuple, list] = {}
    for r in result.rows:
        by_config.setdefault(tuple(r[p.name] for p in kind.params), []).append(r)
    for rows in by_config.values():
        ok = [r for r in rows if r["status"] == "ok"]
        cells = [str(rows[0][a]) for a in varying] or ["fixed parameters"]
        stats = []
        for o in outcomes:
            vals = [float(r[o]) for r in ok if r.get(o) is not None]
            if not vals:
                stats.append("-")
                continue
            m, h = mean_ci(vals)
            stats.append(f"{m:.4g}" + ("" if h != h else f" ± {h:.2g}"))  # h != h: NaN, one value
        table.add_row(*cells, str(len(ok)), str(len(rows) - len(ok)), *stats)
    return table


def _default_table(spec) -> Path:
    from rhcast.tools.sweep import default_suffix

    return Path("out") / "sweeps" / f"{spec.name}{default_suffix()}"


@sweep_app.command("run", help="Run the trials of SPEC.toml not yet in the table (rhcast sweep SPEC.toml is "
                                "short for this). Every finished trial is saved at once; a re-run resumes, and "
                                "re-runs failed trials.")
def run_cmd(
    spec_file: Annotated[Path, typer.Argument(metavar="SPEC.toml", help="The sweep spec (docs/sweeps.md).")],
    out: Annotated[Optional[Path], typer.Option("--out", help="The table: .parquet (needs pyarrow) or .csv "
                                                "(default out/sweeps/NAME.parquet, .csv without pyarrow).")] = None,
    workers: Annotated[Optional[int], typer.Option(callback=in_range(ge=1),
                                                   help="Local worker processes, >= 1 (default: every core).")]
    = None,
    scheduler: Annotated[Optional[str], typer.Option(help="Run on this Dask scheduler, e.g. tcp://HOST:8786 "
                                                          "(needs rhcast[dask] on every worker).")] = None,
    dask_local: Annotated[Optional[int], typer.Option(callback=in_range(ge=1),
                                                      help="Run on a local Dask cluster of N workers, >= 1.")]
    = None,
    log_dir: Annotated[Optional[Path], typer.Option(help="Write one MCAP log per trial: DIR/TRIAL_KEY.mcap.")]
    = None,
    seeds: Annotated[Optional[str], typer.Option(help="Replace the spec's seeds: START:STOP or a list 0,3,7.")]
    = None,
) -> None:
    """Run a sweep spec into its table and print a summary per configuration.

    Args:
        spec_file: the spec.
        out: the table file.
        workers: local processes.
        scheduler: Dask scheduler address.
        dask_local: local Dask cluster size.
        log_dir: per-trial MCAP logs.
        seeds: seeds replacing the spec's.
    """
    from rhcast.tools.sweep import load_spec, make_backend, run_sweep
    from rhcast.tools.sweep.table import table_format

    given = [o for o, v in (("--workers", workers), ("--scheduler", scheduler), ("--dask-local", dask_local))
             if v is not None]
    if len(given) > 1:
        raise typer.BadParameter(f"give one of --workers, --scheduler, --dask-local; got {' and '.join(given)}",
                                 param_hint=f"'{given[1]}'")
    spec = load_spec(spec_file)
    if seeds is not None:
        spec = spec.with_seeds(parse_seeds(seeds))
    table = out if out is not None else _default_table(spec)
    check_out_file(table, option="--out")
    try:
        table_format(table)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc), param_hint="'--out'") from None
    if log_dir is not None:
        check_out_dir(log_dir, option="--log-dir")
        problem = spec.trial_kind.log_problem()
        if problem is not None:
            raise typer.BadParameter(problem, param_hint="'--log-dir'")
    backend = make_backend(workers=workers, scheduler=scheduler, dask_local=dask_local)
    total = len(spec.trials())
    state = {"done": 0}

    def kept() -> str:
        if not state["done"]:
            return f"no trial had finished yet ({table} holds nothing new)"
        return (f"{state['done']} of {total} trials are saved in {table}; run the same command again to resume")

    with interruptible(kept), progress() as bars:
        bar = bars.add_task(spec.name[:11], total=total, label="starting")

        def tick(e) -> None:
            state["done"] = e.done
            bars.update(bar, completed=e.done, label=progress_label(e))

        result = run_sweep(spec, table=table, backend=backend, log_dir=log_dir, tick=tick)
    print_table(summary_table(result, spec.trial_kind.summary))
    say(f"{result.ran} trials run, {result.resumed} already in the table, {result.failed} failed; "
        f"{result.backend}, {result.wall_seconds:.1f} s; table: {result.table}"
        + (f"; logs: {log_dir}" if log_dir is not None else ""))
    if result.stale:
        say(f"note: {result.stale} rows had been computed by other code and were run again", err=True)
    if result.failed:
        first = next(r for r in result.rows if r["status"] != "ok")
        say(f"error: {result.failed} of {total} trials failed (their errors are in the table's error and "
            f"traceback columns; run the same command again to retry them); first: seed {first['seed']}: "
            f"{first['error']}", err=True)
        raise typer.Exit(1)


@sweep_app.command("plot", help="Plot an outcome of a sweep table against a swept parameter, one curve per "
                                 "--hue value, with 95 % confidence bands (t-based), as PNG.")
def plot_cmd(
    table: Annotated[Path, typer.Argument(metavar="TABLE", help="A sweep table (.parquet or .csv).")],
    x: Annotated[str, typer.Option("--x", help="Parameter on the x axis, e.g. r.")],
    y: Annotated[str, typer.Option("--y", help="Outcome on the y axis, e.g. t100.")],
    hue: Annotated[Optional[str], typer.Option(help="Column of the curves (default: method or policy.kind, if "
                                                    "the table has it; 'none' for one curve).")] = None,
    where: Annotated[Optional[list[str]], typer.Option(help="Keep rows with NAME=VALUE (repeatable).")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="PNG to write (default: beside the table, "
                                                "TABLE-Y-vs-X.png).")] = None,
    logx: Annotated[bool, typer.Option("--logx", help="Logarithmic x axis.")] = False,
) -> None:
    """Draw ``y`` against ``x`` per ``hue`` from a sweep table.

    Args:
        table: the table.
        x: parameter column.
        y: outcome column.
        hue: curve column.
        where: row filters.
        out: the PNG.
        logx: log x axis.
    """
    from rhcast.tools.sweep import read_table
    from rhcast.tools.sweep.plot import parse_where, plot_sweep, sweep_curves

    png = out if out is not None else table.with_name(f"{table.stem}-{y}-vs-{x}.png")
    check_out_file(png, option="--out")
    columns, rows = read_table(table)
    if hue is None:
        hue = next((c for c in ("method", "policy.kind") if c in columns), None)
    elif hue.lower() == "none":
        hue = None
    for opt, name in (("--x", x), ("--y", y), ("--hue", hue)):
        if name is not None and name not in columns:
            raise typer.BadParameter(f"{name!r} is not a column of {table}; columns: {', '.join(columns)}",
                                     param_hint=f"'{opt}'")
    filters = parse_where(where or [], columns, rows)
    curves = sweep_curves(columns, rows, x=x, y=y, hue=hue, where=filters)
    plot_sweep(curves, png, logx=logx)
    if curves.missing:
        say(f"note: {curves.missing} successful trials have no {y} and are left out", err=True)
    say(f"wrote {png} ({curves.rows} trials, {len(curves.curves)} curve{'s' if len(curves.curves) != 1 else ''})")


# ---------------------------------------------------------------------- rhcast paper

PAPER_HELP = ("Reproduce the paper's Table 1 and Figures 2-3 with many paired trials (--sweep: the "
              "cost-versus-speed sweep over r instead). A sweep of the shipped spec paper-table1.toml "
              "(paper-sweep-r.toml) or of your copy (--spec); every finished trial is saved at once in "
              "OUT/trials.parquet (.csv without pyarrow), and a re-run with the same options runs only the rest.")
PAPER_SHORT_HELP = "Reproduce the paper's Table 1 and Figures 2-3 (--sweep: cost versus speed)."


def paper_cmd(
    trials: Annotated[Optional[int], typer.Option(callback=in_range(ge=1),
                                                  help="Paired trials per cell, >= 1 (the spec's 200; 20 with "
                                                       "--quick; sweep: 30, 8 with --quick).")] = None,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("out/paper"),
    seed: Annotated[int, typer.Option(callback=in_range(ge=0),
                                      help="Root seed of every graph, source and simulation, >= 0.")] = 0,
    workers: Annotated[Optional[int], typer.Option(callback=in_range(ge=1),
                                                   help="Local worker processes, >= 1 (default 2; results do not "
                                                        "depend on it).")] = None,
    scheduler: Annotated[Optional[str], typer.Option(help="Run on this Dask scheduler, tcp://HOST:8786.")] = None,
    dask_local: Annotated[Optional[int], typer.Option(callback=in_range(ge=1),
                                                      help="Run on a local Dask cluster of N workers, >= 1.")] = None,
    quick: Annotated[bool, typer.Option("--quick", help="Fewer trials for a smoke run (< 3 min on 2 cores).")]
    = False,
    cells: Annotated[Optional[str], typer.Option(help="Cells to run, comma-separated (the spec's: 15, 100).")]
    = None,
    sweep: Annotated[bool, typer.Option("--sweep", help="Run the cost-versus-speed sweep over r on the "
                                                        "15-node cell (cost_speed.png/json) instead.")] = False,
    time_convention: Annotated[str, typer.Option(
        callback=lambda v: _one_of_conventions(v),
        help="Time convention of table1.json: continuous (when a stage was reached) or sampled (the "
             "paper's: dt * (ceil(T / dt) + 1)); table1.md shows both.")] = "continuous",
    spec: Annotated[Optional[Path], typer.Option(help="Run this copy of paper-table1.toml (paper-sweep-r.toml "
                                                      "with --sweep) instead of the shipped one.")] = None,
    log_dir: Annotated[Optional[Path], typer.Option(help="Write one MCAP log per trial: DIR/TRIAL_KEY.mcap "
                                                         "(trials resumed from the table are not re-run).")]
    = None,
) -> None:
    """Run the paper's sweep and write ``OUT/table1.json``, ``table1.md``, ``timing.json``,
    ``trials.json``, the figures, and the sweep table ``OUT/trials.parquet``.

    Args:
        trials: paired trials per cell.
        out: output folder.
        seed: root seed.
        workers: local processes.
        scheduler: Dask scheduler address.
        dask_local: local Dask cluster size.
        quick: smoke-run trial counts.
        cells: comma-separated cell names.
        sweep: run the cost-versus-speed sweep instead of Table 1.
        time_convention: convention of ``table1.json``.
        spec: a user's spec file.
        log_dir: per-trial MCAP logs.
    """
    # through the facade, so that tests can stand in for the computation (rhcast.tools.paper.run_paper)
    from rhcast.tools.clikit import subset_of
    from rhcast.tools.paper import (PaperConfig, SweepConfig, cells_of_spec, packaged_spec, run_paper, run_sweep,
                                    summarize, sweep_summary, write_outputs, write_sweep)
    from rhcast.tools.paper_tables import gains_table, sweep_table, table1_table
    from rhcast.tools.sweep import default_suffix, load_spec, make_backend

    check_out_dir(out, option="--out")
    if log_dir is not None:
        check_out_dir(log_dir, option="--log-dir")
    given = [o for o, v in (("--workers", workers), ("--scheduler", scheduler), ("--dask-local", dask_local))
             if v is not None]
    if len(given) > 1:
        raise typer.BadParameter(f"give one of --workers, --scheduler, --dask-local; got {' and '.join(given)}",
                                 param_hint=f"'{given[1]}'")
    base = load_spec(spec) if spec is not None else packaged_spec("paper-sweep-r" if sweep else "paper-table1")
    names = None
    if cells is not None:
        if sweep:
            raise typer.BadParameter("the cost-versus-speed sweep runs the 15-node cell only", param_hint="'--cells'")
        try:
            subset_of([c.name for c in cells_of_spec(base)])(cells)
        except typer.BadParameter as exc:
            raise typer.BadParameter(exc.message, param_hint="'--cells'") from None
        names = [c.strip() for c in cells.split(",") if c.strip()]
    if sweep:
        config = SweepConfig.from_spec(base, trials=trials or (8 if quick else None), seed=seed)
        table = out / f"cost_speed{default_suffix()}"
        total = len(config.r_values) * len(config.methods) * config.trials + config.trials
    else:
        config = PaperConfig.from_spec(base, trials=trials or (20 if quick else None), seed=seed, cells=names)
        table = out / f"trials{default_suffix()}"
        total = sum(config.trials * len(c.methods) for c in config.cells)
    backend = make_backend(workers=workers if given else 2, scheduler=scheduler, dask_local=dask_local)
    state = {"done": 0}

    def kept() -> str:
        if not state["done"]:
            return f"no trial had finished yet (nothing new in {table})"
        return f"{state['done']} of {total} trials are saved in {table}; run the same command again to resume"

    with interruptible(kept):
        with progress() as bars:
            if sweep:
                ids = {"sweep": bars.add_task("sweep", total=total, label=f"r in {list(config.r_values)}")}
            else:
                ids = {c.name: bars.add_task(f"{c.name} nodes", total=config.trials * len(c.methods), label="")
                       for c in config.cells}

            def tick(tag: str) -> None:
                state["done"] += 1
                bars.update(ids[tag], advance=1)

            logs = {"log_dir": log_dir} if log_dir is not None else {}
            if sweep:
                result = run_sweep(config, backend=backend, tick=tick, table=table, **logs)
            else:
                result = run_paper(config, backend=backend, tick=tick, table=table, **logs)
        if state["done"] > result.ran:
            say(f"resumed: {state['done'] - result.ran} of {total} trials were already in {table}", err=True)
        if sweep:
            paths = write_sweep(result, out)
            print_table(sweep_table(sweep_summary(result)))
            say(f"sweep: {config.trials} trials x {len(config.r_values)} r in {result.wall_seconds:.0f} s")
        else:
            paths = write_outputs(result, out, time_convention=time_convention)
            doc = summarize(result, time_convention=time_convention)
            print_table(table1_table(doc))
            if doc["gains"]:
                print_table(gains_table(doc))
            say(f"{config.trials} trials per cell in {result.wall_seconds:.0f} s ({backend.description}); "
                f"full report in {paths['table1.md']}")
    say("wrote " + ", ".join(str(p) for p in [*paths.values(), table])
        + (f"; one log per trial run in {log_dir}" if log_dir is not None else ""))


def _one_of_conventions(value: str) -> str:
    from rhcast.tools.clikit import one_of
    from rhcast.tools.paper_protocol import TIME_CONVENTIONS

    return one_of(TIME_CONVENTIONS)(value)


# ---------------------------------------------------------------------- rhcast bench sweep

BENCH_HELP = ("Throughput of sweeps: trials per second of the paper's 100-node RMC trial, of forest-formation "
              "co-simulations and of trivial trials (the overhead per trial) on 1 and 2 local workers and a "
              "2-worker Dask LocalCluster.")


def bench_sweep_cmd(
    repeat: Annotated[int, typer.Option(callback=in_range(ge=1), help="Runs per case, >= 1 (median).")] = 3,
    quick: Annotated[bool, typer.Option("--quick", help="Few trials per case (a smoke run).")] = False,
    dask: Annotated[bool, typer.Option("--dask/--no-dask", help="Include the Dask LocalCluster case.")] = True,
    workload: Annotated[Optional[list[str]], typer.Option(metavar="NAME", help="Only this workload (repeatable): network-100-rmc, "
                                                               "forest-formation, calibration.")] = None,
    out: Annotated[Optional[Path], typer.Option(help="Also write every row as JSON to this file.")] = None,
) -> None:
    """Run :func:`rhcast.tools.sweep.bench.bench_sweep` and print its table.

    Args:
        repeat: runs per case.
        quick: small trial counts.
        dask: include the Dask case.
        workload: workloads to run (default all).
        out: JSON file for the rows.
    """
    from rhcast.tools.io import write_json
    from rhcast.tools.sweep.bench import BACKENDS, WORKLOADS, bench_sweep

    if out is not None:
        check_out_file(out, option="--out")
    chosen = list(dict.fromkeys(workload)) if workload else list(WORKLOADS)
    unknown = [w for w in chosen if w not in WORKLOADS]
    if unknown:
        raise typer.BadParameter(f"must be one of {', '.join(WORKLOADS)}; got {unknown[0]!r}", param_hint="'--workload'")
    backends = [b for b in BACKENDS if dask or not b.startswith("dask")]
    quick_trials = {"network-100-rmc": 4, "forest-formation": 4, "calibration": 40}
    trials = {w: (quick_trials if quick else WORKLOADS)[w] for w in chosen}
    total = repeat * len(backends) * sum(trials.values())
    with interruptible("nothing was written (the rows are written when every case is done)"), progress() as bars:
        task = bars.add_task("sweep", total=total, label="")
        rows = bench_sweep(tuple(chosen), backends, trials=trials, repeat=repeat,
                           tick=lambda: bars.update(task, advance=1))
    table = Table(title=f"sweep throughput (median of {repeat} runs; steady state excludes start-up)")
    for name in ("workload", "backend", "trials", "wall s", "start-up s", "trials/s", "efficiency", "overhead ms",
                 "CPU s/trial"):
        table.add_column(name, justify="left" if name in ("workload", "backend") else "right")
    for r in rows:
        table.add_row(r.workload, r.backend, str(r.trials), f"{r.wall_s:.2f}", f"{r.startup_s:.2f}", f"{r.rate:.3g}",
                      "-" if r.efficiency is None else f"{100 * r.efficiency:.0f} %",
                      "-" if r.overhead_ms is None else f"{r.overhead_ms:.2f}",
                      "-" if r.cpu_s is None else f"{r.cpu_s:.3g}")
    print_table(table)
    if out is not None:
        say(f"wrote {write_json([r.__dict__ for r in rows], out)}")
