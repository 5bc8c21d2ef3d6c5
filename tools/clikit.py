"""The command-line contract every ``rhcast`` command follows (docs/cli.md).

A command is a typer function registered on an :class:`App`; this module gives it the
shared behaviour, so every command answers the same mistakes with the same words and the
same exit codes:

- exit codes: ``0`` done, ``1`` an unexpected failure (a bug: traceback), ``2`` bad usage or
  bad input, ``130`` interrupted (Ctrl-C);
- a usage error prints the usage line, ``Try '<command> -h' for help.`` and one line
  ``error: Invalid value for '--opt': <what is allowed>; got <value>`` on stderr;
  a :class:`rhcast.RhcastError` (``InputError``, ``ConfigError``) raised inside a command
  prints one line ``error: <message>`` on stderr, never a traceback;
- ranges and choices are checked by the callbacks :func:`in_range`, :func:`rule`,
  :func:`one_of` and :func:`subset_of` (not typer's ``min=``/``max=``), so the message always
  reports the offending value;
- output paths are checked before any computing: :func:`check_out_dir`, :func:`check_out_file`;
- Ctrl-C: wrap the long part in :func:`interruptible`, which says what was kept and exits
  with 130 (without it the command still exits with 130, saying only ``interrupted``);
- ``-h`` is ``--help``, boolean flags show no ``<bool>`` placeholder, and help texts are
  printed literally (``[...]`` is not rich markup);
- output: :func:`say` prints text literally (no markup), :func:`print_table` prints rich
  tables without cutting them, :func:`progress` is the progress display (on stderr).

Example (a new command)::

    app = App(help="...")

    @app.command(help="Run one scenario.")
    def run(config: Path, out: Annotated[Path, typer.Option(help="Log file.")] = Path("run.mcap"),
            steps: Annotated[int, typer.Option(callback=in_range(ge=1), help="Steps (>= 1).")] = 100):
        check_out_file(out, option="--out")
        with interruptible(lambda: f"the log up to now is in {out}"), progress() as bar:
            ...
        say(f"wrote {out}")
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.measure import Measurement
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text
from typer.core import TyperCommand, TyperGroup

from rhcast.errors import InputError, RhcastError, is_interrupt

__all__ = [
    "EXIT_OK", "EXIT_FAILURE", "EXIT_USAGE", "EXIT_INTERRUPTED", "App", "Command", "Group",
    "usage_error", "check_out_dir", "check_out_file", "in_range", "rule", "one_of", "subset_of",
    "interruptible", "say", "print_table", "progress",
]

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

#: Help option names of every command and group.
HELP_OPTIONS = ["-h", "--help"]


# ---------------------------------------------------------------------- output


def say(message: str, *, err: bool = False, style: str | None = None) -> None:
    """Print ``message`` literally (``[...]`` is not markup) on stdout, or stderr with ``err``.

    Args:
        message: the text.
        err: print on stderr (progress notes, interruptions, errors).
        style: optional rich style of the whole line (e.g. ``"yellow"``), shown on terminals only.
    """
    Console(stderr=err, highlight=False).print(Text(message, style=style or ""), soft_wrap=True)


def print_table(table: Table, *, console: Console | None = None) -> None:
    """Print a rich table without cutting any cell.

    In a terminal, columns that do not fit wrap (``overflow="fold"``) instead of ending in an
    ellipsis. When the output is not a terminal (a file, a pipe, a test), the table is printed
    at its natural width, however wide, so logs keep every digit.

    Args:
        table: the table (its columns' ``overflow`` is set to ``"fold"``).
        console: where to print (default: a new console on stdout).
    """
    console = console or Console()
    for column in table.columns:
        column.overflow = "fold"
    if not console.is_terminal:
        wide = console.options.update(width=10_000, max_width=10_000)
        width = Measurement.get(console, wide, table).maximum
        if width > console.width:
            console = Console(file=console.file, width=width, color_system=None, highlight=False)
    console.print(table)


def progress() -> Progress:
    """The progress display of every long command: description, bar, ``k/N``, label, elapsed.

    On stderr and transient (gone when done), so stdout holds only results; nothing at all
    when stderr is not a terminal. Use it as a context manager, with
    ``add_task(description, total=N, label="")`` and ``update(task, advance=1, label=...)``.
    """
    console = Console(stderr=True)
    # off when stderr is not a terminal: rich draws nothing there but a stray blank line
    return Progress(TextColumn("{task.description:<11}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[label]}"), TimeElapsedColumn(),
                    console=console, transient=True, disable=not console.is_terminal)


# ---------------------------------------------------------------------- errors


def usage_error(message: str, option: str | None = None) -> typer.BadParameter:
    """A usage error (exit 2) for ``option``: ``error: Invalid value for '--out': <message>``.

    Raise it from a command body for checks that need more than one option.
    """
    return typer.BadParameter(message, param_hint=None if option is None else f"'{option}'")


def _report_usage_error(exc: typer.TyperException) -> None:
    ctx = getattr(exc, "ctx", None)
    lines = []
    if ctx is not None:
        lines.append(ctx.get_usage())
        if ctx.command.get_help_option(ctx) is not None:
            lines.append(f"Try '{ctx.command_path} {ctx.help_option_names[0]}' for help.")
    lines.append(f"error: {exc.format_message()}")
    typer.echo("\n".join(lines), err=True)


class _Contract:
    """What :class:`Group` and :class:`Command` add to typer's classes (see the module docstring)."""

    def _literal_help(self) -> None:
        # typer renders help as rich markup, which would eat "rhcast[bench]"; flags have no
        # value, so they get an empty placeholder instead of typer's "<bool>"
        for attr in ("help", "short_help", "epilog"):
            text = getattr(self, attr, None)
            if text:
                setattr(self, attr, escape(text))
        for param in getattr(self, "params", ()):
            _literal_param(param)

    def get_help_option(self, ctx: Any) -> Any:
        opt = super().get_help_option(ctx)  # type: ignore[misc]
        if opt is not None:
            _literal_param(opt)
        return opt

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)  # type: ignore[misc]
        except RhcastError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(EXIT_USAGE) from None
        except (typer.Exit, typer.Abort):  # the command line's own exits pass through
            raise
        except BaseException as exc:  # Ctrl-C, also when compiled code surfaced it as another error
            if not is_interrupt(exc):
                raise
            typer.echo("interrupted", err=True)
            raise typer.Exit(EXIT_INTERRUPTED) from None

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True, **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)  # type: ignore[misc]
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)  # type: ignore[misc]
        except typer.TyperException as exc:  # usage errors (2) and typer's other errors
            if type(exc).__name__ == "NoArgsIsHelpError":  # a group without a command: its help
                text = exc.format_message()  # empty when typer printed the rich help already
                if text.strip():
                    typer.echo(text)
                sys.exit(exc.exit_code)
            _report_usage_error(exc)
            sys.exit(exc.exit_code)
        except RhcastError as exc:  # raised by an option callback, before any command ran
            typer.echo(f"error: {exc}", err=True)
            sys.exit(EXIT_USAGE)
        except typer.Abort:
            typer.echo("aborted", err=True)
            sys.exit(EXIT_FAILURE)
        sys.exit(rv if isinstance(rv, int) and not isinstance(rv, bool) else EXIT_OK)


def _literal_param(param: Any) -> None:
    if getattr(param, "is_flag", False) and getattr(param, "metavar", None) is None:
        param.metavar = ""
    if getattr(param, "help", None) and not getattr(param, "_rhcast_literal", False):
        param.help = escape(param.help)
        param._rhcast_literal = True


class Command(_Contract, TyperCommand):
    """A typer command under the rhcast contract (what :meth:`App.command` registers)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._literal_help()


class Group(_Contract, TyperGroup):
    """A typer group under the rhcast contract (what :class:`App` builds)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._literal_help()


class App(typer.Typer):
    """``typer.Typer`` with the rhcast contract: use it for the root and for every group.

    Defaults: ``-h``/``--help``, help when called without a command, no shell-completion
    options, no locals in tracebacks; commands registered with :meth:`command` are
    :class:`Command` objects.
    """

    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault("cls", Group)
        kwargs.setdefault("context_settings", {"help_option_names": HELP_OPTIONS})
        kwargs.setdefault("no_args_is_help", True)
        kwargs.setdefault("add_completion", False)
        kwargs.setdefault("pretty_exceptions_show_locals", False)
        super().__init__(**kwargs)

    def command(self, name: str | None = None, *, cls: type[TyperCommand] | None = None,
                context_settings: dict[str, Any] | None = None, **kwargs: Any) -> Callable[[Any], Any]:
        """Register a command (as :class:`Command`, with ``-h``); see ``typer.Typer.command``."""
        return super().command(name, cls=cls or Command,
                               context_settings=context_settings or {"help_option_names": HELP_OPTIONS}, **kwargs)


# ---------------------------------------------------------------------- option checks


def _fmt(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _range_text(ge: float | None, gt: float | None, le: float | None, lt: float | None) -> str:
    lo = None if ge is None and gt is None else (f">= {_fmt(ge)}" if ge is not None else f"> {_fmt(gt)}")
    hi = None if le is None and lt is None else (f"<= {_fmt(le)}" if le is not None else f"< {_fmt(lt)}")
    if ge is not None and le is not None:
        return f"between {_fmt(ge)} and {_fmt(le)}"
    if lo and hi:
        left = "[" if ge is not None else "("
        right = "]" if le is not None else ")"
        return f"in {left}{_fmt(ge if ge is not None else gt)}, {_fmt(le if le is not None else lt)}{right}"
    return lo or hi or "a number"


def in_range(*, ge: float | None = None, gt: float | None = None, le: float | None = None,
             lt: float | None = None, finite: bool = True) -> Callable[[Any], Any]:
    """Typer callback: the option's number must lie in the given bounds (``None`` passes).

    Messages: ``must be >= 1; got 0``, ``must be between 2 and 20; got 30``,
    ``must be in (0, 1]; got 2``, ``must be a finite number > 0; got inf`` (floats with
    ``finite``).

    Args:
        ge, gt, le, lt: inclusive / exclusive lower and upper bounds (at most one of each side).
        finite: floats must also be finite (``nan`` and ``inf`` are refused).
    """
    if ge is not None and gt is not None or le is not None and lt is not None:
        raise InputError(f"in_range: give at most one lower (ge, gt) and one upper (le, lt) bound; "
                         f"got ge={ge!r}, gt={gt!r}, le={le!r}, lt={lt!r}")
    text = _range_text(ge, gt, le, lt)

    def check(value: Any) -> Any:
        if value is None:
            return value
        is_float = isinstance(value, float)
        ok = not (is_float and finite and not math.isfinite(value))
        ok = ok and (ge is None or value >= ge) and (gt is None or value > gt)
        ok = ok and (le is None or value <= le) and (lt is None or value < lt)
        if not ok:
            what = f"a finite number {text}" if is_float and finite and text[0] in "<>" else text
            raise typer.BadParameter(f"must be {what}; got {value!r}")
        return value

    return check


def rule(check: Callable[[Any], str | None]) -> Callable[[Any], Any]:
    """Typer callback from a validator that returns ``None`` (valid) or the message (invalid).

    The message should read ``must be ...; got <value>`` (as :func:`rhcast.tools.demo.check_option`).
    """

    def callback(value: Any) -> Any:
        msg = check(value)
        if msg is not None:
            raise typer.BadParameter(msg)
        return value

    return callback


def one_of(choices: Iterable[str]) -> Callable[[Any], Any]:
    """Typer callback: the option must be one of ``choices`` (``must be one of a, b; got 'x'``)."""
    allowed = tuple(choices)

    def check(value: Any) -> Any:
        if value is not None and value not in allowed:
            raise typer.BadParameter(f"must be one of {', '.join(allowed)}; got {value!r}")
        return value

    return check


def subset_of(choices: Iterable[str]) -> Callable[[Any], Any]:
    """Typer callback: a comma-separated, non-empty subset of ``choices`` without repeats.

    Returns the value unchanged; split it with ``[c.strip() for c in value.split(",") if c.strip()]``.
    """
    allowed = tuple(choices)

    def check(value: Any) -> Any:
        if value is None:
            return value
        names = [c.strip() for c in value.split(",") if c.strip()]
        if not names or any(c not in allowed for c in names) or len(set(names)) != len(names):
            raise typer.BadParameter(f"must be a comma-separated subset of {','.join(allowed)} without repeats; "
                                     f"got {value!r}")
        return value

    return check


# ---------------------------------------------------------------------- output paths


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _probe_folder(folder: Path) -> str | None:
    """Create and delete a file in ``folder``; the OS error text if that fails."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".rhcast-probe-", dir=folder)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def _check_can_create(path: Path, folder: Path, what: str) -> None:
    """``path`` (a ``what``) can be created in ``folder`` (created too if missing), or say why not."""
    base = _nearest_existing(folder.absolute())
    if not base.is_dir():
        raise ValueError(f"cannot create {what} {str(path)!r}: {str(base)!r} is a file, not a folder")
    why = _probe_folder(base)
    if why is not None:
        if base == path.absolute():
            raise ValueError(f"{what} {str(path)!r} is not writable ({why})")
        verb = "write" if path.exists() else "create"
        raise ValueError(f"cannot {verb} {what} {str(path)!r}: {str(base)!r} is not writable ({why})")


def check_out_dir(path: Path | str, option: str = "--out") -> Path:
    """Check, before any computing, that ``path`` can be the output folder of a command.

    An existing folder must be writable; a missing one must be creatable (its nearest
    existing ancestor a writable folder). Nothing is created: only a probe file is written
    and deleted.

    Args:
        path: the folder the command will write into.
        option: the option the path came from, for the message.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        typer.BadParameter: (exit 2) ``path`` is an existing file, or cannot be created or
            written; the message names ``option`` and the path.
    """
    path = Path(path)
    try:
        if path.exists() and not path.is_dir():
            raise ValueError(f"{str(path)!r} is a file, not a folder")
        _check_can_create(path, path, "folder")
    except ValueError as exc:
        raise usage_error(str(exc), option) from None
    return path


def check_out_file(path: Path | str, option: str = "--out") -> Path:
    """Check, before any computing, that ``path`` can be written as an output file.

    Its folder must exist and be writable, or be creatable: the writers replace the file
    atomically (:func:`rhcast.tools.io.write_json`), so this holds for an existing file too.
    Nothing is created: only a probe file is written and deleted.

    Args:
        path: the file the command will write.
        option: the option the path came from, for the message.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        typer.BadParameter: (exit 2) ``path`` is an existing folder, or cannot be created or
            written; the message names ``option`` and the path.
    """
    path = Path(path)
    try:
        if path.is_dir():
            raise ValueError(f"{str(path)!r} is a folder, not a file")
        # the writers replace the file atomically (a temporary file beside it, then a rename),
        # so what matters is the folder, also when the file exists
        _check_can_create(path, path.parent, "file")
    except ValueError as exc:
        raise usage_error(str(exc), option) from None
    return path


# ---------------------------------------------------------------------- interruption


class interruptible(contextlib.ContextDecorator):  # noqa: N801 (used like a function)
    """Turn Ctrl-C inside the block (or decorated function) into a message and exit code 130.

    Args:
        kept: what was kept, for the message ``interrupted: <kept>`` on stderr: a string, or a
            function called at interruption time (e.g. to count the finished items).

    Example:
        >>> with interruptible(lambda: f"{len(journal)} finished trials are saved"):  # doctest: +SKIP
        ...     run_everything()
    """

    def __init__(self, kept: str | Callable[[], str] = "nothing was written") -> None:
        self.kept = kept

    def __enter__(self) -> "interruptible":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> bool:
        if exc_type is None or not is_interrupt(exc):
            return False
        kept = self.kept() if callable(self.kept) else self.kept
        typer.echo(f"interrupted: {kept}", err=True)
        raise typer.Exit(EXIT_INTERRUPTED) from None
