"""``rhcast bench logs``: the rows are consistent (no speed is asserted)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from rhcast.tools.cli import app

SHORT = """
name = "short"
physics_hz = 20.0
[forest]
width = 30.0
height = 30.0
density = 0.05
[robots]
count = 4
max_speed = 1.0
[channel]
range = 14.0
[policy]
kind = "open-loop"
dt = 1.0
[mapping]
kind = "formation"
coverage_resolution = 1.0
[run]
duration = 4.0
stop_when_informed = false
"""


def test_bench_logs_rows(tmp_path):
    spec = tmp_path / "short.toml"
    spec.write_text(SHORT)
    out = tmp_path / "rows.json"
    res = CliRunner().invoke(app, ["bench", "logs", str(spec), "--repeat", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    (row,) = json.loads(out.read_text())
    assert row["scenario"] == "short" and row["robots"] == 4 and row["simulated"] == 4.0 and row["repeat"] == 1
    assert row["plain"] > 0 and row["logged"] > 0 and row["ratio"] == row["logged"] / row["plain"] - 1
    assert row["file_bytes"] > 0 and row["in_run"] >= 0
    assert abs(row["kb_per_robot_minute"] - row["file_bytes"] / 1e3 / (4 * 4.0 / 60)) < 1e-9
    assert "logging overhead" in res.stdout
