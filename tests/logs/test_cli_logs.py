"""``rhcast inspect`` and ``rhcast replay``: output, JSON, and the bad-input contract (exit 2, no traceback)."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from typer.testing import CliRunner

from rhcast.logs import writer as writer_module
from rhcast.records import SCHEMA_VERSION, DecisionRecord, Summary
from rhcast.tools.cli import app
from tests.logs.conftest import write_run
from tests.logs.synthetic import SynthConfig

runner = CliRunner()


def test_inspect_prints_topics_outcome_and_recovery(small_run):
    result = runner.invoke(app, ["inspect", str(small_run.path)])
    assert result.exit_code == 0, result.output
    out = result.output
    assert "cosim 'synthetic', seed 3, 8 robots" in out
    assert "duration  6.000 s simulated" in out and "outcome   finished at t = 6.000 s" in out
    assert "recovery  complete" in out and "/rhcast/transmissions" in out and '"n": 8' in out


def test_inspect_json_is_one_object_with_the_run(small_run):
    result = runner.invoke(app, ["inspect", str(small_run.path), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output)
    counts = Counter(r.TOPIC for r in small_run.records)
    assert {t: v["messages"] for t, v in doc["topics"].items() if t.startswith("/rhcast/")} == dict(counts)
    assert doc["seed"] == 3 and doc["config"]["n"] == 8 and doc["duration"] == pytest.approx(6.0)
    summary = small_run.records[-1]
    assert isinstance(summary, Summary)
    assert doc["outcome"]["finished"] and doc["outcome"]["metrics"] == json.loads(json.dumps(summary.metrics))
    assert doc["recovery"]["complete"] and doc["recovery"]["bytes_lost"] == 0
    assert doc["environment"]["command_line"] == "pytest synthetic"


def test_inspect_unfinished_file_reports_recovery(small_run, tmp_path):
    data = small_run.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    result = runner.invoke(app, ["inspect", str(cut), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output)
    assert doc["outcome"]["finished"] is False and doc["outcome"]["text"].startswith("unfinished: truncated")
    assert doc["recovery"]["status"] == "truncated" and doc["recovery"]["tail_bytes"] > 0
    text = runner.invoke(app, ["inspect", str(cut)]).output
    assert "outcome   unfinished: truncated" in text


def _bad_files(tmp_path: Path, monkeypatch) -> dict[str, tuple[Path, str]]:
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "notes.mcap").write_text("not a log\n")
    monkeypatch.setattr(writer_module, "SCHEMA_VERSION", SCHEMA_VERSION + 1)
    future = write_run(tmp_path / "future.mcap", SynthConfig(n=3, duration=0.5)).path
    monkeypatch.undo()
    return {
        "missing": (tmp_path / "missing.mcap", "does not exist"),
        "empty": (tmp_path / "empty.mcap", "is empty"),
        "not mcap": (tmp_path / "notes.mcap", "is not an MCAP file"),
        "newer": (future, f"schema version {SCHEMA_VERSION + 1}; this rhcast reads up to version {SCHEMA_VERSION}"),
    }


def test_bad_files_exit_2_with_one_line(tmp_path, monkeypatch):
    for name, (path, message) in _bad_files(tmp_path, monkeypatch).items():
        for args in (["inspect", str(path)], ["inspect", str(path), "--json"],
                     ["replay", str(path), "--save", str(tmp_path / "x.rrd")]):
            result = runner.invoke(app, args)
            assert result.exit_code == 2, (name, args, result.output)
            assert message in result.output and "Traceback" not in result.output, (name, result.output)
            assert result.output.startswith("error: ") and result.output.count("\n") == 1, result.output


def test_bad_file_in_a_real_process_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "rhcast.tools.cli", "inspect", str(tmp_path / "none.mcap")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip() == f"error: log file {tmp_path / 'none.mcap'} does not exist"


def test_replay_option_errors(small_run, tmp_path):
    cases = [([], "choose at least one of --save OUT.rrd, --spawn or --serve"),
             (["--spawn", "--serve"], "cannot be combined"),
             (["--save", str(tmp_path / "out.txt")], "Invalid value for '--save': must name a .rrd file")]
    for extra, message in cases:
        result = runner.invoke(app, ["replay", str(small_run.path), *extra])
        assert result.exit_code == 2 and message in result.output, result.output


def test_decision_warnings_reach_the_foxglove_log(small_run):
    n_bad = sum(d.status != "optimal" for d in small_run.by_topic[DecisionRecord.TOPIC])
    result = runner.invoke(app, ["inspect", str(small_run.path), "--json"])
    doc = json.loads(result.output)
    # run start, one warning per non-optimal step, summary, close
    assert doc["topics"]["/log"]["messages"] == n_bad + 3
