"""The README works as written: its Python blocks run, and its commands name real commands.

The Python blocks are executed in order in one namespace (they continue one another), in a
temporary working directory. The shell lines of the "Command line" section are parsed, not
listed here: each is resolved against the real ``rhcast`` command tree (every subcommand
and option it names must exist) and its command's ``--help`` is run through the entry
point, so the test follows the CLI as commands are added.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import typer.main
from typer.testing import CliRunner

from rhcast.tools.cli import app

README = Path(__file__).resolve().parents[2] / "README.md"

#: First tokens that make a line of the "Command line" section a command to check.
PROGRAMS = (".venv/bin/rhcast", "rhcast")

_FENCE = re.compile(r"^```(?P<lang>[\w+-]*)[ \t]*\n(?P<body>.*?)^```[ \t]*$", re.M | re.S)


class ReadmeCommandError(AssertionError):
    """A README command line names a subcommand or option that the CLI does not have."""


def _readme() -> str:
    return README.read_text(encoding="utf-8")


def python_blocks(text: str) -> list[tuple[int, str]]:
    """``(line number, source)`` of every fenced ```` ```python ```` block, in order."""
    return [(text.count("\n", 0, m.start()) + 2, m.group("body"))
            for m in _FENCE.finditer(text) if m.group("lang") == "python"]


def section(text: str, title: str) -> str:
    """The body of the level-2 section ``## title`` (up to the next level-2 heading)."""
    m = re.search(rf"^## {re.escape(title)}[ \t]*\n(.*?)(?=^## |\Z)", text, re.M | re.S)
    if m is None:
        raise AssertionError(f"README has no '## {title}' section")
    return m.group(1)


def command_lines(text: str) -> list[str]:
    """Shell lines of the "Command line" section that run the ``rhcast`` program."""
    lines = []
    for m in _FENCE.finditer(section(text, "Command line")):
        for raw in m.group("body").splitlines():
            line = raw.strip().removeprefix("$ ")
            if line.split(maxsplit=1)[:1] and line.split(maxsplit=1)[0] in PROGRAMS:
                lines.append(line)
    return lines


def _subcommands(cmd) -> dict | None:
    """Subcommands by name if ``cmd`` is a group (typer's click objects, read by duck typing)."""
    commands = getattr(cmd, "commands", None)
    return commands if isinstance(commands, dict) else None


def _option(cmd, token: str, help_names: tuple[str, ...]):
    """The option of ``cmd`` that ``token`` names; ``True`` for a help option; ``None`` if unknown."""
    name = token.split("=", 1)[0]
    if name in help_names:
        return True
    for param in cmd.params:
        if param.param_type_name == "option" and name in (*param.opts, *param.secondary_opts):
            return param
    return None


def _takes_value(param) -> bool:
    return param is not True and not (getattr(param, "is_flag", False) or getattr(param, "count", False))


def resolve(argv: list[str]) -> list[str]:
    """The subcommand path of ``argv`` (program name first), checked against the CLI.

    Walks the command tree of :data:`rhcast.tools.cli.app`: while the current command is a
    group, a word must be one of its subcommands; every ``--option`` must belong to the
    command it follows (a value after an option that takes one is skipped). Positional
    arguments of the final command are not checked.

    Raises:
        ReadmeCommandError: an unknown subcommand or option.
    """
    cmd = typer.main.get_command(app)
    path: list[str] = []
    help_names = tuple(cmd.context_settings.get("help_option_names", ("--help",)))
    args = iter(argv[1:])
    for token in args:
        where = " ".join(["rhcast", *path])
        if token.startswith("-") and token != "-":
            param = _option(cmd, token, help_names)
            if param is None:
                raise ReadmeCommandError(f"{shlex.join(argv)!r}: {token.split('=', 1)[0]!r} is not an option "
                                         f"of '{where}'")
            if _takes_value(param) and "=" not in token:
                next(args, None)
            continue
        subs = _subcommands(cmd)
        if subs is None:
            continue  # a positional argument of the final command
        if token not in subs:
            raise ReadmeCommandError(f"{shlex.join(argv)!r}: {token!r} is not a subcommand of '{where}' "
                                     f"(it has: {', '.join(subs)})")
        cmd = subs[token]
        path.append(token)
        help_names = tuple(cmd.context_settings.get("help_option_names", help_names))
    return path


# ---------------------------------------------------------------------- Python blocks


def test_python_blocks_run_in_order_in_one_namespace(tmp_path, monkeypatch):
    blocks = python_blocks(_readme())
    assert blocks, "README has no ```python blocks"
    monkeypatch.chdir(tmp_path)  # anything a block writes lands in the temporary folder
    namespace: dict = {"__name__": "__readme__"}
    for line, source in blocks:
        exec(compile(source, f"README.md:{line}", "exec"), namespace)  # noqa: S102 - the README's own code


# ---------------------------------------------------------------------- command lines

COMMANDS = command_lines(_readme())


def test_command_line_section_lists_commands():
    assert COMMANDS, "the README's Command line section has no rhcast command"
    assert any(len(resolve(shlex.split(c, comments=True))) >= 1 for c in COMMANDS)


@pytest.mark.parametrize("line", COMMANDS, ids=[" ".join(shlex.split(c, comments=True)[1:]) or "(root)"
                                                 for c in COMMANDS])
def test_readme_command_exists_and_its_help_works(line):
    argv = shlex.split(line, comments=True)
    path = resolve(argv)
    result = CliRunner().invoke(app, [*path, "--help"])
    assert result.exit_code == 0, f"{line!r}: `rhcast {' '.join(path)} --help` exited {result.exit_code}\n{result.output}"
    assert "Traceback" not in result.output
    assert result.exception is None
    assert "Usage" in result.output


def test_resolver_rejects_unknown_subcommands_and_options():
    with pytest.raises(ReadmeCommandError, match="'no-such-command' is not a subcommand"):
        resolve(["rhcast", "no-such-command"])
    with pytest.raises(ReadmeCommandError, match="is not a subcommand of 'rhcast bench'"):
        resolve(["rhcast", "bench", "no-such-benchmark"])
    with pytest.raises(ReadmeCommandError, match="'--no-such-option' is not an option of 'rhcast paper'"):
        resolve(["rhcast", "paper", "--no-such-option"])
    # option values are skipped, flags are not followed by a value
    assert resolve(["rhcast", "paper", "--trials", "3", "--quick", "--out", "x"]) == ["paper"]
    assert resolve(["rhcast", "--help"]) == []


def test_console_script_is_installed_as_the_readme_says():
    """The README's first command through the installed console script, as a user runs it."""
    script = Path(sys.executable).with_name("rhcast")
    if not script.exists():
        pytest.skip(f"no console script next to {sys.executable} (package not installed in this environment)")
    argv = shlex.split(COMMANDS[0], comments=True)
    path = resolve(argv)
    proc = subprocess.run([str(script), *path, "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    assert "Usage" in proc.stdout
