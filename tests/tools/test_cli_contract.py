"""The command-line contract (docs/cli.md), driven through the real entry point.

Every bad-input case goes through ``rhcast.tools.cli.app`` with typer's runner (fast), and a
few through the installed ``rhcast`` script in a subprocess: exit codes, the one-line
``error:`` format, output paths checked before any computing, ``-h``, flags without
placeholders, tables not cut, literal ``[...]``, and a real Ctrl-C on ``rhcast paper``
followed by a resumed run. Heavy functions are replaced by ones that fail the test if
called, which shows that nothing was computed before an error.
"""

from __future__ import annotations

import io as stdio
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import typer
from rich.console import Console
from rich.table import Table
from typer.testing import CliRunner

from rhcast.errors import ConfigError, InputError
from rhcast.tools import bench, bench_controller, clikit, demo, paper
from rhcast.tools.cli import app

runner = CliRunner()

COMMANDS = [["demo"], ["paper"], ["bench", "models"], ["bench", "controller"]]
RHCAST = Path(sys.executable).with_name("rhcast")


def _no_compute(*_args, **_kwargs):
    raise AssertionError("the command computed before rejecting its input")


@pytest.fixture
def no_compute(monkeypatch):
    """Make every command's computation fail the test if it is reached."""
    monkeypatch.setattr(demo, "run_demo", _no_compute)
    monkeypatch.setattr(bench, "run_models", _no_compute)
    monkeypatch.setattr(bench_controller, "bench_controller", _no_compute)
    monkeypatch.setattr(paper, "run_paper", _no_compute)
    monkeypatch.setattr(paper, "run_sweep", _no_compute)


def invoke(args):
    return runner.invoke(app, args)


def assert_usage_error(res, option: str, message: str | None = None):
    """Exit 2, usage and hint lines, one ``error:`` line naming the option, no traceback."""
    assert res.exit_code == 2, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    assert "Traceback" not in res.output
    lines = res.stderr.strip().splitlines()
    assert lines[0].startswith("Usage: rhcast")
    assert re.fullmatch(r"Try 'rhcast [a-z ]+ -h' for help\.", lines[1]), lines[1]
    assert len(lines) == 3 and lines[2].startswith(f"error: Invalid value for '{option}': "), lines
    if message is not None:
        assert message in lines[2], lines[2]
    assert res.stdout == ""
    return lines[2]


# ---------------------------------------------------------------------- help


@pytest.mark.parametrize("cmd", [[], ["bench"], *COMMANDS], ids=lambda c: " ".join(c) or "rhcast")
def test_h_is_help_and_flags_have_no_placeholder(cmd):
    short, long = invoke([*cmd, "-h"]), invoke([*cmd, "--help"])
    assert short.exit_code == 0 and long.exit_code == 0, short.output
    assert short.stdout == long.stdout
    assert "Usage: rhcast" in short.stdout and "-h" in short.stdout
    assert "<bool>" not in short.stdout


def test_flag_lines_show_no_type():
    out = invoke(["paper", "-h"]).stdout
    (quick,) = [line for line in out.splitlines() if "--quick" in line and "Fewer trials" in line]
    assert re.search(r"--quick\s+Fewer trials", quick), quick  # nothing between the flag and its help
    (trials,) = [line for line in out.splitlines() if "--trials" in line]
    assert re.search(r"--trials\s+<int>\s+Paired", trials), trials


# ---------------------------------------------------------------------- bad values


@pytest.mark.parametrize(("args", "option"), [
    (["demo", "--n", "abc"], "--n"),
    (["demo", "--p", "x"], "--p"),
    (["paper", "--trials", "abc"], "--trials"),
    (["paper", "--workers", "1.5"], "--workers"),
    (["bench", "models", "--repeat", "abc"], "--repeat"),
    (["bench", "controller", "--runs", "abc"], "--runs"),
])
def test_not_a_number(no_compute, args, option):
    assert_usage_error(invoke(args), option)


@pytest.mark.parametrize(("args", "option", "message"), [
    (["demo", "--n", "30"], "--n", "must be between 2 and 20 (the exact chain has 2^(n-1) states); got 30"),
    (["demo", "--p", "0"], "--p", "must be in (0, 1]; got 0.0"),
    (["demo", "--seed", "-1"], "--seed", "must be >= 0; got -1"),
    (["demo", "--t-max", "inf"], "--t-max", "must be a finite number > 0; got inf"),
    (["paper", "--trials", "0"], "--trials", "must be >= 1; got 0"),
    (["paper", "--workers", "0"], "--workers", "must be >= 1; got 0"),
    (["paper", "--seed", "-1"], "--seed", "must be >= 0; got -1"),
    (["bench", "models", "--repeat", "0"], "--repeat", "must be >= 1; got 0"),
    (["bench", "models", "--seed", "-1"], "--seed", "must be >= 0; got -1"),
    (["bench", "controller", "--runs", "0"], "--runs", "must be >= 1; got 0"),
    (["bench", "controller", "--seed", "-1"], "--seed", "must be >= 0; got -1"),
])
def test_out_of_range(no_compute, args, option, message):
    assert_usage_error(invoke(args), option, message)


def test_same_mistake_same_words_in_every_command(no_compute):
    # a count of 0 and a negative seed, in every command that has them
    zero = {tuple(c): invoke([*c, o, "0"]) for c, o in
            [(["paper"], "--trials"), (["bench", "models"], "--repeat"), (["bench", "controller"], "--runs")]}
    seed = {tuple(c): invoke([*c, "--seed", "-1"]) for c in COMMANDS}
    for res in zero.values():
        assert re.fullmatch(r"error: Invalid value for '--\w+': must be >= 1; got 0", res.stderr.splitlines()[-1])
    assert len({res.stderr.splitlines()[-1] for res in seed.values()}) == 1
    assert len({res.exit_code for res in [*zero.values(), *seed.values()]}) == 1


@pytest.mark.parametrize("value", ["7", "15,15", "", "15,100,42"])
def test_unknown_choice(no_compute, value):
    line = assert_usage_error(invoke(["paper", "--cells", value]), "--cells")
    assert "must be a comma-separated subset of 15,100 without repeats" in line and repr(value) in line


def test_unknown_option_is_a_usage_error(no_compute):
    res = invoke(["demo", "--nodes", "5"])
    assert res.exit_code == 2 and res.stderr.splitlines()[-1].startswith("error: No such option: --nodes")


@pytest.mark.parametrize(("bounds", "value", "message"), [
    ({"ge": 1}, 0, "must be >= 1; got 0"),
    ({"gt": 0.0}, 0.0, "must be a finite number > 0; got 0.0"),
    ({"gt": 0.0}, float("nan"), "must be a finite number > 0; got nan"),
    ({"le": 5}, 6, "must be <= 5; got 6"),
    ({"ge": 2, "le": 20}, 21, "must be between 2 and 20; got 21"),
    ({"gt": 0, "le": 1}, 2.0, "must be in (0, 1]; got 2.0"),
    ({"ge": 0, "lt": 1}, 1.0, "must be in [0, 1); got 1.0"),
    ({"ge": 0}, float("inf"), "must be a finite number >= 0; got inf"),
])
def test_in_range_messages(bounds, value, message):
    check = clikit.in_range(**bounds)
    with pytest.raises(typer.BadParameter) as info:
        check(value)
    assert info.value.message == message
    assert check(None) is None


def test_in_range_accepts_the_bounds_and_refuses_two_lower_bounds():
    assert clikit.in_range(ge=2, le=20)(2) == 2 and clikit.in_range(ge=2, le=20)(20) == 20
    assert clikit.in_range(ge=0, finite=False)(float("inf")) == float("inf")
    with pytest.raises(InputError, match="at most one lower"):
        clikit.in_range(ge=0, gt=0)


def test_one_of_names_the_choices():
    with pytest.raises(typer.BadParameter, match=r"^must be one of exact, rmc, onehop; got 'mpc'$"):
        clikit.one_of(("exact", "rmc", "onehop"))("mpc")
    assert clikit.one_of(("exact",))("exact") == "exact"


# ---------------------------------------------------------------------- output paths


@pytest.fixture
def a_file(tmp_path):
    f = tmp_path / "results.json"
    f.write_text("keep me\n")
    return f


@pytest.mark.parametrize("cmd", [["demo"], ["paper"]])
def test_out_folder_that_is_a_file(no_compute, a_file, cmd):
    assert_usage_error(invoke([*cmd, "--out", str(a_file)]), "--out", "is a file, not a folder")
    assert a_file.read_text() == "keep me\n"


@pytest.mark.parametrize("cmd", [["demo"], ["paper"]])
def test_out_folder_below_a_file(no_compute, a_file, cmd):
    line = assert_usage_error(invoke([*cmd, "--out", str(a_file / "sub")]), "--out", "cannot create folder")
    assert f"{str(a_file)!r} is a file" in line


@pytest.mark.parametrize("cmd", [["bench", "models"], ["bench", "controller"]])
def test_out_file_that_is_a_folder(no_compute, tmp_path, cmd):
    assert_usage_error(invoke([*cmd, "--out", str(tmp_path)]), "--out", "is a folder, not a file")


@pytest.mark.parametrize("cmd", [["bench", "models"], ["bench", "controller"]])
def test_out_file_below_a_file(no_compute, a_file, cmd):
    assert_usage_error(invoke([*cmd, "--out", str(a_file / "rows.json")]), "--out", "cannot create file")


def _unwritable_folder(tmp_path: Path) -> Path:
    """A folder this process cannot write: chmod for a normal user; sysfs refuses even root."""
    if os.geteuid() != 0:
        d = tmp_path / "locked"
        d.mkdir()
        d.chmod(0o500)
        return d
    for d in (Path("/sys"), Path("/proc")):
        if d.is_dir() and clikit._probe_folder(d) is not None:
            return d
    pytest.skip("no folder here refuses writes to root")


@pytest.mark.parametrize(("cmd", "name"), [(["demo"], "new"), (["paper"], "new"), (["demo"], ""),
                                           (["bench", "models"], "rows.json"),
                                           (["bench", "controller"], "rows.json")])
def test_out_path_that_cannot_be_written(no_compute, tmp_path, cmd, name):
    locked = _unwritable_folder(tmp_path)
    target = locked / name if name else locked
    line = assert_usage_error(invoke([*cmd, "--out", str(target)]), "--out")
    assert "not writable" in line and str(locked) in line
    assert not (locked / "new").exists()


def test_path_checks_create_nothing(tmp_path):
    target = tmp_path / "a" / "b"
    assert clikit.check_out_dir(target) == target and not (tmp_path / "a").exists()
    assert clikit.check_out_file(target / "x.json") == target / "x.json" and not (tmp_path / "a").exists()
    assert list(tmp_path.iterdir()) == []  # the probe file is gone too


# ---------------------------------------------------------------------- errors inside a command


@pytest.mark.parametrize("exc", [InputError("x must have 0/1 entries; got 2 at index 3"),
                                 ConfigError("unknown key 'robts' in [scenario]; allowed: robots, seed")])
def test_library_error_is_one_line(monkeypatch, exc):
    def fail(*_a, **_k):
        raise exc

    monkeypatch.setattr(bench_controller, "bench_controller", fail)
    res = invoke(["bench", "controller", "--quick"])
    assert res.exit_code == 2
    assert res.stderr == f"error: {exc}\n"
    assert "Traceback" not in res.output


def test_keyboard_interrupt_in_a_command_exits_130(monkeypatch, tmp_path):
    def interrupt(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr(demo, "run_demo", interrupt)
    res = invoke(["demo", "--out", str(tmp_path / "d")])
    assert res.exit_code == 130
    assert res.stderr.strip().splitlines()[-1] == "interrupted: nothing was written"
    assert not (tmp_path / "d").exists()


def test_contract_of_a_new_command(tmp_path):
    """What a future command gets from clikit alone (the pattern of ``run`` and ``sweep``)."""
    new = clikit.App(help="test app")

    @new.command()
    def go(steps: int = typer.Option(3, callback=clikit.in_range(ge=1), help="Steps, >= 1."),
           fast: bool = typer.Option(False, "--fast", help="Skip [slow] parts."),
           out: Path = typer.Option(tmp_path / "o.json")) -> None:
        clikit.check_out_file(out, option="--out")
        if steps == 2:
            raise InputError("steps=2 is reserved; got 2")
        with clikit.interruptible(lambda: f"{steps} steps kept"):
            if steps == 3:
                raise KeyboardInterrupt
        if steps == 4:
            raise KeyboardInterrupt  # outside interruptible: still 130
        clikit.say(f"done [{steps}]")

    @new.command()
    def other() -> None:
        """Second command, so ``go`` stays a subcommand."""

    assert runner.invoke(new, ["go", "--steps", "5"]).stdout == "done [5]\n"
    assert runner.invoke(new, ["go", "--steps", "0"]).stderr.splitlines()[-1] == \
        "error: Invalid value for '--steps': must be >= 1; got 0"
    assert runner.invoke(new, ["go", "--steps", "2"]).stderr == "error: steps=2 is reserved; got 2\n"
    res = runner.invoke(new, ["go"])
    assert res.exit_code == 130 and res.stderr == "interrupted: 3 steps kept\n"
    res = runner.invoke(new, ["go", "--steps", "4"])
    assert res.exit_code == 130 and res.stderr == "interrupted\n"
    res = runner.invoke(new, ["go", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "is a folder, not a file" in res.stderr
    helped = runner.invoke(new, ["go", "-h"]).stdout
    assert "Skip [slow] parts." in helped and "<bool>" not in helped


# ---------------------------------------------------------------------- output


def test_brackets_in_messages_are_printed(monkeypatch):
    monkeypatch.setattr(bench, "_import_eon", lambda: None)
    monkeypatch.setattr(bench, "run_models", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    res = invoke(["bench", "models", "--quick"])
    assert "pip install 'rhcast[bench]'" in res.stdout
    assert res.exit_code == 130 and res.stderr.startswith("interrupted: nothing was written")


def _wide_table() -> Table:
    table = Table(title="wide")
    names = [f"column number {k}" for k in range(12)]
    for name in names:
        table.add_column(name, justify="right")
    table.add_row(*[f"{1.23456789e-5 * (k + 1):.9e}" for k in range(12)])
    return table


def test_tables_are_not_cut_outside_a_terminal():
    buf = stdio.StringIO()
    clikit.print_table(_wide_table(), console=Console(file=buf, width=80))
    text = buf.getvalue()
    assert "…" not in text
    for k in range(12):
        assert f"column number {k}" in text and f"{1.23456789e-5 * (k + 1):.9e}" in text
    assert max(len(line) for line in text.splitlines()) > 80


def test_tables_wrap_in_a_narrow_terminal():
    table = _wide_table()
    cells = [c for col in table.columns for c in [col.header, *col._cells]]
    buf = stdio.StringIO()
    clikit.print_table(table, console=Console(file=buf, width=60, force_terminal=True, color_system=None))
    text = buf.getvalue()
    assert "…" not in text and max(len(line) for line in text.splitlines()) <= 60
    # folded, not cut: every digit of every header and cell is still printed
    digits = sum(ch.isdigit() for c in cells for ch in c)
    assert sum(ch.isdigit() for ch in text) == digits


# ---------------------------------------------------------------------- the installed script


needs_script = pytest.mark.skipif(not RHCAST.exists(), reason="rhcast script not installed beside python")


@needs_script
def test_script_reports_errors_without_traceback(tmp_path):
    bad = subprocess.run([str(RHCAST), "demo", "--n", "abc"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert bad.stderr.splitlines()[-1].startswith("error: Invalid value for '--n': ")
    f = tmp_path / "f"
    f.write_text("")
    path = subprocess.run([str(RHCAST), "paper", "--out", str(f)], capture_output=True, text=True, timeout=60)
    assert path.returncode == 2 and "Traceback" not in path.stderr and "is a file, not a folder" in path.stderr


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@needs_script
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc to see the worker processes")
def test_ctrl_c_on_paper_keeps_finished_trials_and_a_rerun_resumes(tmp_path):
    # rhcast paper is a sweep: a trial is one method of one paired trial (2 x 3 = 6 here),
    # saved in the sweep table OUT/trials.parquet (its journal while running)
    from rhcast.tools.sweep import read_table

    out = tmp_path / "paper"
    cmd = [str(RHCAST), "paper", "--cells", "15", "--trials", "2", "--workers", "1", "--out", str(out)]
    table = out / "trials.parquet"
    journal = out / "trials.parquet.partial.jsonl"
    # a new session, so the Ctrl-C goes to the whole process group as a terminal sends it
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not (journal.exists() and len(journal.read_text().splitlines()) >= 2):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no trial finished"
            time.sleep(0.1)
        workers = [k for k in _children(proc.pid) if "spawn_main" in Path(f"/proc/{k}/cmdline").read_text()]
        assert workers
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)  # not the ~4 s the running trial would take
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    m = re.search(r"interrupted: (\d) of 6 trials are saved in .*trials\.parquet; run the same command again to "
                  r"resume", err)
    assert m, err
    assert not any(_alive(k) for k in workers), "a worker outlived the command"
    assert not (out / "table1.json").exists()
    assert table.exists() and not journal.exists()  # the table was written with what finished
    saved = read_table(table)[1]
    assert len(saved) == int(m.group(1)) >= 1 and all(r["seed"] == 0 for r in saved[:1])

    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert f"resumed: {len(saved)} of 6 trials were already in" in again.stderr
    assert not journal.exists()
    trials = json.loads((out / "trials.json").read_text())["15"]
    assert [t["index"] for t in trials] == [0, 1]
    rows = {r["trial_key"]: r for r in read_table(table)[1]}
    assert len(rows) == 6
    for r in saved:  # read back, not recomputed (same wall-clock seconds)
        assert rows[r["trial_key"]] == r
    assert json.loads((out / "table1.json").read_text())["n_trials"] == {"15": 2}


def test_a_ctrl_c_surfacing_as_another_error_exits_130():
    """A Ctrl-C inside compiled code (numba loading a cached kernel) can surface as a
    ``SystemError`` caused by the ``KeyboardInterrupt``: still an interrupt, exit code 130."""
    new = clikit.App(help="test app")

    def wrapped_ctrl_c():
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("<built-in function x> returned a result with an exception set") from exc

    @new.command()
    def go(inside: bool = typer.Option(False, "--inside")) -> None:
        if inside:
            with clikit.interruptible("half of it is kept"):
                wrapped_ctrl_c()
        wrapped_ctrl_c()

    @new.command()
    def broken() -> None:
        raise SystemError("a real failure")

    res = runner.invoke(new, ["go", "--inside"])
    assert res.exit_code == 130 and res.stderr == "interrupted: half of it is kept\n"
    res = runner.invoke(new, ["go"])
    assert res.exit_code == 130 and res.stderr == "interrupted\n"
    res = runner.invoke(new, ["broken"])
    assert res.exit_code == 1 and isinstance(res.exception, SystemError)
