"""The ``rhcast`` command line (console script ``rhcast = rhcast.tools.cli:main``).

Commands are thin: they validate options, check output paths, call a library function of
:mod:`rhcast.tools`, and print rich tables (stdout) and progress (stderr). Every command
follows the contract of :mod:`rhcast.tools.clikit` (docs/cli.md): exit codes 0/1/2/130,
``error: ...`` on stderr, output paths checked before computing, Ctrl-C stops promptly and
says what was kept. Heavy modules (matplotlib, the benchmarks, the controller) are imported
inside the command that needs them, to keep ``--help`` quick. New commands are added with
``@app.command()`` or, for a group, ``app.add_typer(clikit.App(...), name=...)``.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from rhcast import __version__
from rhcast.errors import ConfigError
from rhcast.tools.clikit import (App, check_out_dir, check_out_file, in_range, interruptible, print_table, progress,
                                 rule, say)
from rhcast.tools.demo import check_option

__all__ = ["app", "bench_app", "main"]

app = App(name="rhcast", help="Receding-horizon control of information broadcast in stochastic robot networks.")
bench_app = App(help="Speed benchmarks (median wall-clock time over repeats).")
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


def _demo_rule(name: str):
    """Typer callback checking demo option ``name`` against :data:`rhcast.tools.demo.OPTION_RULES`."""
    return rule(partial(check_option, name))


@app.command(help="Compare exact, moment-closure and Monte Carlo broadcast on a small random graph.")
def demo(
    n: Annotated[int, typer.Option(callback=_demo_rule("n"), help="Nodes, 2..20 (exact chain).")] = 10,
    p: Annotated[float, typer.Option(callback=_demo_rule("p"), help="Erdős–Rényi edge probability, 0 < p <= 1.")]
    = 0.35,
    seed: Annotated[int, typer.Option(callback=_demo_rule("seed"), help="Graph and Monte Carlo seed, >= 0.")] = 0,
    samples: Annotated[int, typer.Option(callback=_demo_rule("samples"), help="Monte Carlo runs, >= 100.")] = 5000,
    t_max: Annotated[float, typer.Option(callback=_demo_rule("t_max"), help="End of the time grid, > 0.")] = 6.0,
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

    check_out_dir(out, option="--out")
    config = DemoConfig(n=n, p=p, seed=seed, samples=samples, t_max=t_max)
    with interruptible("nothing was written"), Console(stderr=True).status(
            "exact chain, moment closure and Monte Carlo ..."):
        try:
            result = run_demo(config)
        except ConfigError as exc:  # no connected graph for this (n, p)
            raise typer.BadParameter(str(exc), param_hint="'--p'") from exc
    png = plot_demo(result, out / "demo.png")
    js = write_json(result, out / "demo.json")
    print_table(demo_table(result))
    say(f"wrote {png} and {js}")


@bench_app.command(help="Time the exact chain, moment closure and stochastic simulation (vs EoN).")
def models(
    repeat: Annotated[Optional[int], typer.Option(callback=in_range(ge=1),
                                                  help="Timed calls per row, >= 1 (5; 2 with --quick).")] = None,
    quick: Annotated[bool, typer.Option("--quick", help="Small sizes for a smoke run (< 20 s).")] = False,
    seed: Annotated[int, typer.Option(callback=in_range(ge=0), help="Seed of the graphs and samples, >= 0.")] = 0,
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

    if out is not None:
        check_out_file(out, option="--out")
    if quick:
        config = BenchConfig.quick(repeat=repeat or 2, seed=seed)
    else:
        config = BenchConfig(repeat=repeat or 5, seed=seed)
    eon = eon_available()
    if not eon:
        say("note: EoN is not installed (pip install 'rhcast[bench]'); part c shows rhcast only.", style="yellow")
    with interruptible("nothing was written (the rows are written when every part is done)"), progress() as bars:
        ticks = {}
        for part, total in planned_calls(config, eon=eon).items():
            task = bars.add_task(part, total=total, label="")
            ticks[part] = lambda label, task=task: bars.update(task, advance=1, label=label)
        report = run_models(config, ticks=ticks, use_eon=eon)
    for table in bench_tables(report):
        print_table(table)
    if out is not None:
        say(f"wrote {write_report(report, out)}")


@bench_app.command(help="Time the controller's steps in closed loop (paper cells: exact n=15, rmc n=100, onehop; "
                        "moving teams of 15 and 100 with a new topology every step), with the time per phase.")
def controller(
    runs: Annotated[int, typer.Option(callback=in_range(ge=1), help="Closed-loop runs per case, >= 1.")] = 20,
    quick: Annotated[bool, typer.Option("--quick", help="Only the first step of one run per case.")] = False,
    seed: Annotated[int, typer.Option(callback=in_range(ge=0), help="Seed of the graphs and simulator, >= 0.")] = 0,
    out: Annotated[Optional[Path], typer.Option(help="Also write every row as JSON to this file.")] = None,
) -> None:
    """Run :func:`rhcast.tools.bench_controller.bench_controller` and print its table.

    Args:
        runs: closed-loop runs per case.
        quick: one first step per case (smoke run).
        seed: graph and simulator seed.
        out: JSON file for the rows.
    """
    from rhcast.tools.bench_controller import CASES, bench_controller, controller_table
    from rhcast.tools.io import write_json

    if out is not None:
        check_out_file(out, option="--out")
    with interruptible("nothing was written (the rows are written when every case is done)"), progress() as bars:
        task = bars.add_task("controller", total=len(CASES) * (1 if quick else runs), label="")
        rows = bench_controller(runs, seed=seed, quick=quick,
                                tick=lambda label: bars.update(task, advance=1, label=label))
    print_table(controller_table(rows))
    if out is not None:
        say(f"wrote {write_json([r.as_dict() for r in rows], out)}")


from rhcast.tools.cli_logs import INSPECT_HELP, REPLAY_HELP, inspect_cmd, replay_cmd  # noqa: E402

app.command("inspect", help=INSPECT_HELP)(inspect_cmd)
app.command("replay", help=REPLAY_HELP)(replay_cmd)

from rhcast.tools.cli_sweep import BENCH_HELP, PAPER_HELP, PAPER_SHORT_HELP, bench_sweep_cmd, paper_cmd, sweep_app  # noqa: E402,E501

app.add_typer(sweep_app, name="sweep")
app.command("paper", help=PAPER_HELP, short_help=PAPER_SHORT_HELP)(paper_cmd)
bench_app.command("sweep", help=BENCH_HELP)(bench_sweep_cmd)

from rhcast.tools.cli_run import BENCH_HELP as COSIM_BENCH_HELP, COMPARE_HELP, RUN_HELP, bench_cosim, compare, run  # noqa: E402,E501

app.command("run", help=RUN_HELP)(run)
app.command("compare", help=COMPARE_HELP)(compare)
bench_app.command("cosim", help=COSIM_BENCH_HELP)(bench_cosim)


def main() -> None:
    """Console-script entry point: run :data:`app`."""
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
