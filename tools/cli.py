"""The ``rhcast`` command line (console script ``rhcast = rhcast.tools.cli:main``).

Commands are thin: they validate options, call a library function of :mod:`rhcast.tools`,
and print rich tables (stdout) and progress (stderr). Heavy modules (matplotlib, the
benchmarks) are imported inside the command that needs them, to keep ``--help`` quick. New commands are added with
``@app.command()`` or, for a group, ``app.add_typer(sub_app, name=...)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Callable, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from rhcast import __version__
from rhcast.errors import ConfigError
from rhcast.tools.demo import check_option

__all__ = ["app", "bench_app", "main"]

app = typer.Typer(
    name="rhcast",
    help="Receding-horizon control of information broadcast in stochastic robot networks.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
)
bench_app = typer.Typer(help="Speed benchmarks (median wall-clock time over repeats).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"rhcast {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version and exit.")
    ] = False,
) -> None:
    """Receding-horizon control of information broadcast in stochastic robot networks."""


def _rule(name: str) -> Callable[[Any], Any]:
    """Typer callback that checks option ``name`` against :data:`rhcast.tools.demo.OPTION_RULES`."""

    def check(value: Any) -> Any:
        msg = check_option(name, value)
        if msg is not None:
            raise typer.BadParameter(msg)
        return value

    return check


@app.command(help="Compare exact, moment-closure and Monte Carlo broadcast on a small random graph.")
def demo(
    n: Annotated[int, typer.Option(callback=_rule("n"), help="Nodes, 2..20 (exact chain).")] = 10,
    p: Annotated[float, typer.Option(callback=_rule("p"), help="Erdős–Rényi edge probability, 0 < p <= 1.")]
    = 0.35,
    seed: Annotated[int, typer.Option(callback=_rule("seed"), help="Graph and Monte Carlo seed.")] = 0,
    samples: Annotated[int, typer.Option(callback=_rule("samples"), help="Monte Carlo runs, >= 100.")] = 5000,
    t_max: Annotated[float, typer.Option(callback=_rule("t_max"), help="End of the time grid.")] = 6.0,
    out: Annotated[Path, typer.Option(help="Output folder for demo.png and demo.json.")] = Path("out/demo"),
) -> None:
    """Run the demo and write ``OUT/demo.png`` and ``OUT/demo.json``; print a summary table.

    Args:
        n: number of nodes.
        p: edge probability.
        seed: first graph seed and the Monte Carlo seed.
        samples: Monte Carlo draws.
        t_max: end of the 61-point time grid.
        out: output folder.
    """
    from rhcast.tools.demo import DemoConfig, run_demo, write_json
    from rhcast.tools.demo_plot import plot_demo
    from rhcast.tools.tables import demo_table

    config = DemoConfig(n=n, p=p, seed=seed, samples=samples, t_max=t_max)
    err = Console(stderr=True)
    with err.status("exact chain, moment closure and Monte Carlo ..."):
        try:
            result = run_demo(config)
        except ConfigError as exc:  # no connected graph for this (n, p)
            raise typer.BadParameter(str(exc), param_hint="'--p'") from exc
    png = plot_demo(result, out / "demo.png")
    js = write_json(result, out / "demo.json")
    console = Console()
    console.print(demo_table(result))
    console.print(f"wrote {png} and {js}")


def _progress() -> Progress:
    return Progress(TextColumn("{task.description:<11}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[label]}"), TimeElapsedColumn(),
                    console=Console(stderr=True), transient=True)


@bench_app.command(help="Time the exact chain, moment closure and stochastic simulation (vs EoN).")
def models(
    repeat: Annotated[Optional[int], typer.Option(min=1, help="Timed calls per row (5; 2 with --quick).")] = None,
    quick: Annotated[bool, typer.Option("--quick", help="Small sizes for a smoke run (< 20 s).")] = False,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the graphs and samples.")] = 0,
    out: Annotated[Optional[Path], typer.Option(help="Also write every row as JSON to this file.")] = None,
) -> None:
    """Run :func:`rhcast.tools.bench.run_models` and print one table per part.

    Args:
        repeat: timed calls per row.
        quick: use :meth:`BenchConfig.quick` sizes.
        seed: graph and sample seed.
        out: JSON file for the rows.
    """
    from rhcast.tools.bench import BenchConfig, eon_available, planned_calls, run_models, write_report
    from rhcast.tools.tables import bench_tables

    if quick:
        config = BenchConfig.quick(repeat=repeat or 2, seed=seed)
    else:
        config = BenchConfig(repeat=repeat or 5, seed=seed)
    console = Console()
    eon = eon_available()
    if not eon:
        console.print("[yellow]note:[/] EoN is not installed (pip install 'rhcast[bench]'); "
                      "part c shows rhcast only.")
    with _progress() as progress:
        ticks = {}
        for part, total in planned_calls(config, eon=eon).items():
            task = progress.add_task(part, total=total, label="")
            ticks[part] = lambda label, task=task: progress.update(task, advance=1, label=label)
        report = run_models(config, ticks=ticks, use_eon=eon)
    for table in bench_tables(report):
        console.print(table)
    if out is not None:
        console.print(f"wrote {write_report(report, out)}")


@bench_app.command(help="Time the controller's steps in closed loop (exact n=15, rmc n=100, onehop).")
def controller(
    runs: Annotated[int, typer.Option(min=1, help="Closed-loop runs per case.")] = 5,
    quick: Annotated[bool, typer.Option("--quick", help="Only the first step of one run per case.")] = False,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the graphs and simulator.")] = 0,
    out: Annotated[Optional[Path], typer.Option(help="Also write every row as JSON to this file.")] = None,
) -> None:
    """Run :func:`rhcast.tools.bench_controller.bench_controller` and print its table.

    Args:
        runs: closed-loop runs per case.
        quick: one first step per case (smoke run).
        seed: graph and simulator seed.
        out: JSON file for the rows.
    """
    import json

    from rhcast.tools.bench_controller import CASES, bench_controller, controller_table

    with _progress() as progress:
        task = progress.add_task("controller", total=len(CASES) * (1 if quick else runs), label="")
        rows = bench_controller(runs, seed=seed, quick=quick,
                                tick=lambda label: progress.update(task, advance=1, label=label))
    Console(width=max(140, Console().width)).print(controller_table(rows))
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps([r.as_dict() for r in rows], indent=2))
        Console().print(f"wrote {out}")


def _cells(value: str) -> str:
    """Typer callback: ``--cells`` is a comma-separated subset of the paper's cells."""
    from rhcast.tools.paper import CELLS

    names = [c.strip() for c in value.split(",") if c.strip()]
    bad = [c for c in names if c not in CELLS]
    if not names or bad or len(set(names)) != len(names):
        raise typer.BadParameter(f"must be a comma-separated subset of {','.join(CELLS)} without repeats; "
                                 f"got {value!r}")
    return value


@app.command(help="Reproduce the paper's Table 1 and Figures 2-3 with many paired trials "
                  "(--sweep: the cost-versus-speed sweep over r instead).")
def paper(
    trials: Annotated[Optional[int], typer.Option(min=1, help="Paired trials per cell (200; 20 with --quick; "
                                                              "sweep: 30, 8 with --quick).")] = None,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("out/paper"),
    seed: Annotated[int, typer.Option(min=0, help="Root seed of every graph, source and simulation.")] = 0,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes (results do not depend on it).")] = 2,
    quick: Annotated[bool, typer.Option("--quick", help="Fewer trials for a smoke run (< 3 min on 2 cores).")]
    = False,
    cells: Annotated[str, typer.Option(callback=_cells, help="Cells to run, comma-separated: 15, 100.")]
    = "15,100",
    sweep: Annotated[bool, typer.Option("--sweep", help="Run the cost-versus-speed sweep over r on the "
                                                        "15-node cell (cost_speed.png/json) instead.")] = False,
) -> None:
    """Run :func:`rhcast.tools.paper.run_paper` (or :func:`~rhcast.tools.paper.run_sweep`) and write
    ``OUT/table1.json``, ``table1.md``, ``timing.json``, ``trials.json`` and the four figures.

    Args:
        trials: paired trials per cell.
        out: output folder.
        seed: root seed.
        workers: worker processes.
        quick: smoke-run trial counts.
        cells: comma-separated cell names.
        sweep: run the cost-versus-speed sweep instead of Table 1.
    """
    from rhcast.tools.paper import (CELLS, PaperConfig, SweepConfig, run_paper, run_sweep, summarize,
                                    sweep_summary, write_outputs, write_sweep)
    from rhcast.tools.paper_tables import gains_table, sweep_table, table1_table

    console = Console()
    if sweep:
        config = SweepConfig(trials=trials or (8 if quick else 30), seed=seed)
        total = config.trials * (len(config.r_values) + 1)
        with _progress() as progress:
            task = progress.add_task("sweep", total=total, label=f"r in {list(config.r_values)}")
            result = run_sweep(config, workers=workers, tick=lambda _: progress.update(task, advance=1))
        paths = write_sweep(result, out)
        console.print(sweep_table(sweep_summary(result)))
        console.print(f"sweep: {config.trials} trials x {len(config.r_values)} r in {result.wall_seconds:.0f} s")
    else:
        names = [c.strip() for c in cells.split(",") if c.strip()]
        config = PaperConfig(trials=trials or (20 if quick else 200), seed=seed,
                             cells=tuple(CELLS[c] for c in names))
        with _progress() as progress:
            bars = {c: progress.add_task(f"{c} nodes", total=config.trials, label="") for c in names}
            result = run_paper(config, workers=workers, tick=lambda c: progress.update(bars[c], advance=1))
        paths = write_outputs(result, out)
        doc = summarize(result)
        console.print(table1_table(doc))
        if doc["gains"]:
            console.print(gains_table(doc))
        console.print(f"{config.trials} trials per cell in {result.wall_seconds:.0f} s ({workers} workers); "
                      f"full report in {paths['table1.md']}")
    console.print("wrote " + ", ".join(str(p) for p in paths.values()))


from rhcast.tools.cli_logs import INSPECT_HELP, REPLAY_HELP, inspect_cmd, replay_cmd  # noqa: E402

app.command("inspect", help=INSPECT_HELP)(inspect_cmd)
app.command("replay", help=REPLAY_HELP)(replay_cmd)


def main() -> None:
    """Console-script entry point: run :data:`app`."""
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
