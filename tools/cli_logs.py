"""Command-line commands for run logs: ``rhcast inspect``, ``rhcast replay`` and ``rhcast verify``.

Each command is a plain function with typer-annotated options, registered in
:mod:`rhcast.tools.cli` with one line. They follow the command-line contract of
:mod:`rhcast.tools.clikit` (docs/cli.md): a bad or missing file (a ``LogError``, an
``InputError``) prints one line on stderr and exits with code 2, Ctrl-C exits with 130, an
output path is checked before any work, never a traceback. Heavy modules (rerun) are
imported inside the command that needs them.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from rhcast.tools.clikit import check_out_file, in_range, usage_error

__all__ = ["inspect_cmd", "replay_cmd", "verify_cmd", "inspect_report", "INSPECT_HELP", "REPLAY_HELP", "VERIFY_HELP"]

INSPECT_HELP = "Summarise a run log (.mcap): topics, counts, duration, config, seed, outcome, recovery."
REPLAY_HELP = ("Replay a run log in rerun: --save OUT.rrd (headless), --spawn (desktop viewer) or "
               "--serve (web viewer, prints its URL).")


def inspect_report(path: Path) -> dict[str, Any]:
    """Everything ``rhcast inspect`` shows, as a JSON-ready dict.

    Raises:
        LogError: the file is missing, empty, not MCAP, or from a newer schema version.
    """
    from rhcast.logs import read_log

    log = read_log(path)
    rec = log.recovery
    run = log.run
    summary = log.summary
    if summary is not None:
        outcome = {"finished": True, "status": log.end_status or "complete", "t": summary.t,
                   "metrics": summary.metrics, "text": "finished"}
    else:
        status = log.end_status or ("unfinished" if rec.status != "complete" else "no summary")
        outcome = {"finished": False, "status": status, "t": log.end_time, "metrics": None,
                   "text": f"{status}: {rec.describe()}" if rec.status != "complete" else
                   f"{status}: the run ended without a summary"}
    return {
        "path": str(log.path),
        "file_bytes": rec.file_bytes,
        "schema_version": log.schema_version,
        "run": None if run is None else {"kind": run.kind, "scenario": run.scenario, "n": run.n,
                                          "policy": run.policy},
        "seed": None if run is None else run.seed,
        "config": None if run is None else run.config,
        "environment": dict(log.environment),
        "start_time": log.start_time,
        "end_time": log.end_time,
        "duration": log.duration,
        "topics": {t: {"schema": log.schemas.get(t, ""), "messages": c} for t, c in sorted(log.counts.items())},
        "outcome": outcome,
        "recovery": {**dataclasses.asdict(rec), "complete": rec.complete, "bytes_lost": rec.bytes_lost,
                     "seconds_lost": rec.seconds_lost, "text": rec.describe()},
    }


def _print_report(report: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    size = report["file_bytes"]
    console.print(f"[bold]{report['path']}[/]  ({size / 1e6:.2f} MB, schema version {report['schema_version']})")
    run = report["run"]
    if run is not None:
        console.print(f"run       {run['kind']} {run['scenario']!r}, seed {report['seed']}, {run['n']} robots, "
                      f"policy {run['policy']}")
    env = report["environment"]
    if env:
        console.print(f"written   rhcast {env.get('rhcast_version', '?')}, git {env.get('git_describe') or '-'}, "
                      f"{env.get('created_utc', '?')}", highlight=False)
        if env.get("command_line"):
            console.print(f"command   {env['command_line']}", highlight=False, markup=False)
    if report["start_time"] is not None:
        console.print(f"duration  {report['duration']:.3f} s simulated (t = {report['start_time']:.3f} .. "
                      f"{report['end_time']:.3f} s)")
    out = report["outcome"]
    if out["finished"]:
        metrics = ", ".join(f"{k}={v}" for k, v in out["metrics"].items())
        console.print(f"outcome   finished at t = {out['t']:.3f} s: {metrics}", highlight=False, markup=False)
    else:
        console.print(f"outcome   {out['text']}", highlight=False, markup=False)
    console.print(f"recovery  {report['recovery']['text']}", highlight=False, markup=False)
    table = Table("topic", "schema", "messages", title="topics")
    for topic, info in report["topics"].items():
        table.add_row(topic, info["schema"], str(info["messages"]))
    console.print(table)
    if report["config"] is not None:
        console.print("config", json.dumps(report["config"], indent=2, sort_keys=True), highlight=False,
                      markup=False)


def inspect_cmd(
    log: Annotated[Path, typer.Argument(metavar="RUN.mcap", help="The run log to inspect.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object on stdout instead.")] = False,
) -> None:
    """Print a run log's topics, counts, duration, config, seed, outcome and recovery report.

    Args:
        log: the ``.mcap`` file.
        as_json: print one JSON object (non-finite floats as the strings NaN/Infinity).
    """
    report = inspect_report(log)
    if as_json:
        from rhcast.logs.codec import encode_json

        sys.stdout.write(encode_json(report, what="report").decode() + "\n")
    else:
        _print_report(report)


def replay_cmd(
    log: Annotated[Path, typer.Argument(metavar="RUN.mcap", help="The run log to replay.")],
    save: Annotated[Optional[Path], typer.Option("--save", metavar="OUT.rrd",
                                                 help="Write a rerun recording (headless).")] = None,
    spawn: Annotated[bool, typer.Option("--spawn", help="Open the desktop rerun viewer.")] = False,
    serve: Annotated[bool, typer.Option("--serve", help="Serve the web viewer; print its URL and serve "
                                                        "until Ctrl-C.")] = False,
    grpc_port: Annotated[int, typer.Option(callback=in_range(ge=1, le=65535), help="Port of the data server (--spawn, --serve).")]
    = 9876,
    web_port: Annotated[int, typer.Option(callback=in_range(ge=1, le=65535), help="Port of the web viewer page (--serve).")] = 9090,
    robot_radius: Annotated[Optional[float], typer.Option(
                                                          help="Drawn robot radius, m (default: from the "
                                                               "run's config, else 0.3).")] = None,
) -> None:
    """Turn a run log into a rerun recording, a desktop viewer or a served web viewer.

    Args:
        log: the ``.mcap`` file.
        save: ``.rrd`` output.
        spawn: open the desktop viewer.
        serve: serve the web viewer until Ctrl-C.
        grpc_port: port of the gRPC data server.
        web_port: port of the web page.
        robot_radius: drawn robot radius.
    """
    if not (save or spawn or serve):
        raise usage_error("choose at least one of --save OUT.rrd, --spawn or --serve")
    if spawn and serve:
        raise usage_error("--spawn and --serve cannot be combined: choose one viewer")
    if save is not None:
        if save.suffix != ".rrd":
            raise usage_error(f"must name a .rrd file; got {str(save)!r}", "--save")
        check_out_file(save, option="--save")
    from rhcast.logs import read_log
    from rhcast.logs import replay as rp

    start = time.perf_counter()
    contents = read_log(log, topics=rp.REPLAY_TOPICS)
    if not contents.recovery.complete:
        typer.echo(f"note: {contents.recovery.describe()}", err=True)
    if serve:
        rec, url, stats = rp.serve_web(contents, grpc_port=grpc_port, web_port=web_port, save=save,
                                       robot_radius=robot_radius)
        typer.echo(url)
        sys.stdout.flush()
        typer.echo(f"serving {log} ({len(stats.rows)} entities); press Ctrl-C to stop", err=True)
        try:
            while True:
                time.sleep(0.2)
        except KeyboardInterrupt:
            rec.disconnect()
            typer.echo("stopped serving", err=True)
            raise typer.Exit(130) from None
    if spawn:
        stats = rp.spawn_viewer(contents, port=grpc_port, save=save, robot_radius=robot_radius)
        typer.echo(f"sent {log} to the rerun viewer ({len(stats.rows)} entities)")
    else:
        stats = rp.save_rrd(contents, save, robot_radius=robot_radius)  # type: ignore[arg-type]
    if save is not None:
        typer.echo(f"wrote {save} ({len(stats.rows)} entities) in {time.perf_counter() - start:.1f} s; "
                   f"open it with: rerun {save}")


VERIFY_HELP = ("Re-run a logged run from its stored configuration and seed and check that its transmission "
               "events are the same bit for bit (exit 0), or report the first that differs (exit 1).")


def verify_cmd(
    log: Annotated[Path, typer.Argument(metavar="RUN.mcap", help="The run log to verify.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object on stdout instead.")] = False,
) -> None:
    """Re-run the log's run and compare the transmission events; exit 0 same, 1 different, 2 bad input.

    Args:
        log: the ``.mcap`` file.
        as_json: print one JSON object (keys ``path``, ``same``, ``kind``, ``scenario``,
            ``seed``, ``policy``, ``logged``, ``rerun``, ``until``, ``notes``, ``wall_time``,
            ``difference``).
    """
    from rhcast.tools.clikit import interruptible, say
    from rhcast.tools.verify import verify_log

    with interruptible("nothing was written"):
        result = verify_log(log)
    if as_json:
        from rhcast.logs.codec import encode_json

        sys.stdout.write(encode_json(result.to_json(), what="report").decode() + "\n")
    else:
        run = result.run
        for note in result.notes:
            say(f"note: {note}", err=True)
        what = (f"{run.kind} {run.scenario!r}, seed {run.seed}, policy {run.policy}, {run.n} "
                f"{'nodes' if run.kind == 'network' else 'robots'}; "
                f"re-run in {result.wall_time:.1f} s")
        if result.same:
            say(f"same: the {result.logged} transmission events of {log} are reproduced bit for bit ({what})")
        else:
            say(f"DIFFERENT: {result.difference.message} ({what})")
    if not result.same:
        raise typer.Exit(1)
