"""``rhcast run``, ``rhcast compare``, ``rhcast bench cosim``: outputs and bad input.

Bad input exits with code 2 and one ``error:`` line naming the field or option (no
traceback); ``--json`` is one object whose content, but for the wall-clock figures, is a
function of the configuration and seed; compare results do not depend on the worker count.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from rhcast.sim.scenario import ScenarioConfig, load_scenario, scenario_names
from rhcast.tools import cli_run
from rhcast.tools.cli import app

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]

TINY = """
name = "tiny"
physics_hz = 20.0

[forest]
width = 30.0
height = 30.0
density = 0.05
radius = 0.3

[robots]
count = 4
max_speed = 1.0
placement = "uniform"

[channel]
range = 14.0

[policy]
kind = "rhc"
mu = 2.0
r = 0.5
dt = 1.0
max_iter = 3

[mapping]
kind = "formation"
coverage_resolution = 1.0

[run]
duration = 15.0
"""


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    """Every test runs in its own folder: ``rhcast run`` logs to ``runs/`` by default."""
    monkeypatch.chdir(tmp_path)


@pytest.fixture
def tiny(tmp_path) -> Path:
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    return p


def _error_line(res) -> str:
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, res.stderr
    return lines[0]


def test_unknown_scenario_lists_the_valid_ones():
    line = _error_line(runner.invoke(app, ["run", "forest-nope"]))
    for name in scenario_names():
        assert name in line


def test_unknown_policy_is_a_usage_error_listing_the_choices():
    line = _error_line(runner.invoke(app, ["run", "forest-formation", "--policy", "greedy"]))
    assert "'--policy'" in line and "rhc, open-loop, coverage" in line and "greedy" in line


@pytest.mark.parametrize("text, field", [
    ("[forest]\ndensity = -0.2\n", "forest.density"),
    ("[channel]\nrange = 0.0\n", "channel.range"),
    ("[channel]\nrange = -3.0\n", "channel.range"),
    ("[robots]\ncolour = 'red'\n", "robots.colour"),
    ("[policy]\nmu = 'lots'\n", "policy.mu"),
    ("[mapping]\nkind = 'swarm'\n", "mapping.kind"),
])
def test_bad_fields_in_a_config_file_name_the_field(tmp_path, text, field):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    line = _error_line(runner.invoke(app, ["run", "forest-formation", "--config", str(cfg)]))
    assert field in line


def test_more_robots_than_the_box_can_hold(tmp_path):
    cfg = tmp_path / "crowd.toml"
    cfg.write_text("[forest]\nwidth = 8.0\nheight = 8.0\n[robots]\nplacement = 'uniform'\nradius = 0.5\n")
    line = _error_line(runner.invoke(app, ["run", "forest-formation", "--config", str(cfg), "--robots", "80"]))
    assert "robots.count" in line


def test_negative_seed_and_zero_robots_are_usage_errors():
    assert "'--seed'" in _error_line(runner.invoke(app, ["run", "forest-formation", "--seed", "-1"]))
    assert "'--robots'" in _error_line(runner.invoke(app, ["run", "forest-formation", "--robots", "0"]))


def test_not_toml_is_one_error_line(tmp_path):
    cfg = tmp_path / "x.toml"
    cfg.write_text("this is = = not toml")
    assert "not valid TOML" in _error_line(runner.invoke(app, ["run", "forest-formation", "--config", str(cfg)]))


def test_json_is_one_object_and_a_function_of_config_and_seed(tiny):
    outs = []
    for _ in range(2):
        res = runner.invoke(app, ["run", str(tiny), "--seed", "3", "--json"])
        assert res.exit_code == 0, res.output
        outs.append(json.loads(res.stdout))
    a, b = outs
    for key in ("t_inform", "coverage", "rate_ratio", "status_counts", "realtime_factor", "wall_time", "seed",
                "policy", "scenario"):
        assert key in a
    assert len(a["t_inform"]) == 5 and a["seed"] == 3 and a["policy"] == "rhc" and a["scenario"] == "tiny"
    for d in (a, b):
        d.pop("wall_time")
        d.pop("realtime_factor")
    assert a == b


def test_run_prints_the_summary_and_writes_the_plot_and_log(tiny, tmp_path):
    png, log = tmp_path / "run.png", tmp_path / "run.mcap"
    res = runner.invoke(app, ["run", str(tiny), "--policy", "open-loop", "--plot", str(png), "--log", str(log)])
    assert res.exit_code == 0, res.output
    for text in ("time to inform 100 %", "coverage", "realised / desired", "real-time factor"):
        assert text in res.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from rhcast.logs import read_log

    got = read_log(log)
    assert got.run.scenario == "tiny" and got.run.policy == "open-loop"
    assert got.summary is not None
    tx = got.records.get("/rhcast/transmissions", ())
    assert len(tx) == got.summary.metrics["n_transmissions"]


def test_compare_is_a_resumable_sweep_with_the_same_json(tiny, tmp_path):
    table = tmp_path / "compare.csv"
    args = ["compare", str(tiny), "--seeds", "2", "--config", str(tmp_path / "short.toml"), "--table", str(table),
            "--workers", "2"]
    (tmp_path / "short.toml").write_text("[run]\nduration = 8.0\n")
    first = runner.invoke(app, [*args, "--json"])
    assert first.exit_code == 0, first.output
    again = runner.invoke(app, args)  # every run read back from the table
    assert again.exit_code == 0, again.output
    assert "0 runs, 6 already in the table" in again.output
    summary = json.loads(first.stdout)[str(tiny)]  # keyed by the scenario as given
    assert set(summary["policies"]) == {"rhc", "open-loop", "coverage"} and summary["seeds"] == 2
    third = runner.invoke(app, [*args, "--json"])
    assert json.loads(third.stdout) == json.loads(first.stdout)


def test_run_logs_to_runs_by_default_and_not_with_no_log(tiny, tmp_path):
    import datetime as dt
    import re

    before = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    res = runner.invoke(app, ["run", str(tiny), "--seed", "3"])
    after = dt.datetime.now(dt.timezone.utc)
    assert res.exit_code == 0, res.output
    logs = sorted((tmp_path / "runs").iterdir())
    assert len(logs) == 1
    m = re.fullmatch(r"tiny-3-(\d{8}T\d{6}Z)\.mcap", logs[0].name)
    assert m, logs[0].name
    stamp = dt.datetime.strptime(m.group(1), "%Y%m%dT%H%M%SZ").replace(tzinfo=dt.timezone.utc)
    assert before <= stamp <= after
    assert f"wrote the log {Path('runs') / logs[0].name}" in res.stdout
    from rhcast.logs import read_log

    got = read_log(logs[0])
    assert got.recovery.complete and got.summary is not None and got.run.seed == 3
    # --no-log: nothing new; with --json the log line goes to stderr, stdout stays one object
    res = runner.invoke(app, ["run", str(tiny), "--seed", "4", "--no-log"])
    assert res.exit_code == 0, res.output
    assert sorted((tmp_path / "runs").iterdir()) == logs and "wrote the log" not in res.output
    res = runner.invoke(app, ["run", str(tiny), "--seed", "4", "--json"])
    assert res.exit_code == 0, res.output
    json.loads(res.stdout)
    assert "wrote the log runs" in res.stderr and len(list((tmp_path / "runs").iterdir())) == 2


def test_default_log_path_is_scenario_seed_utc_time():
    import datetime as dt

    t = dt.datetime(2026, 3, 4, 5, 6, 7, tzinfo=dt.timezone.utc)
    assert cli_run.default_log_path("forest-formation", 12, now=t) == Path("runs/forest-formation-12-20260304T050607Z.mcap")
    assert cli_run.default_log_path("my run/1", 0, now=t).name == "my_run_1-0-20260304T050607Z.mcap"


def test_run_writes_the_rerun_recording_from_its_log(tiny, tmp_path):
    rrd, log = tmp_path / "out.rrd", tmp_path / "run.mcap"
    res = runner.invoke(app, ["run", str(tiny), "--log", str(log), "--rrd", str(rrd)])
    assert res.exit_code == 0, res.output
    assert f"rerun {rrd}" in res.stdout and "open it with " in res.stdout
    from rerun.chunk import RrdReader

    from rhcast.logs import read_log

    poses = len(read_log(log)["/rhcast/poses"])
    rows: dict[str, int] = {}
    for chunk in RrdReader(rrd).stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert poses > 0 and rows.get("/world/forest/robots") == poses


def test_log_options_that_contradict_each_other_are_usage_errors(tiny, tmp_path):
    assert "'--no-log'" in _error_line(runner.invoke(app, ["run", str(tiny), "--no-log", "--log", "x.mcap"]))
    assert "'--rrd'" in _error_line(runner.invoke(app, ["run", str(tiny), "--no-log", "--rrd", "x.rrd"]))
    assert ".rrd" in _error_line(runner.invoke(app, ["run", str(tiny), "--rrd", "x.png"]))
    assert not (tmp_path / "runs").exists()


def test_compare_and_bench_reject_bad_options():
    assert "'--seeds'" in _error_line(runner.invoke(app, ["compare", "forest-formation", "--seeds", "1"]))
    assert "'--workers'" in _error_line(runner.invoke(app, ["compare", "forest-formation", "--workers", "0"]))
    assert "forest-formation" in _error_line(runner.invoke(app, ["compare", "forest-nope", "--seeds", "2"]))
    assert "'--repeat'" in _error_line(runner.invoke(app, ["bench", "cosim", "--repeat", "0"]))


@pytest.mark.parametrize("name", ["forest-formation", "forest-patrol", "forest-large"])
def test_scenario_scripts_build_the_builtin_scenarios(name):
    path = ROOT / "tools" / "scenarios" / f"{name.replace('-', '_')}.py"
    spec = importlib.util.spec_from_file_location(f"script_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert isinstance(mod.config(), ScenarioConfig)
    assert mod.config() == load_scenario(name)


def test_scenario_script_runs_the_scenario_and_plots(tmp_path, capsys):
    path = ROOT / "tools" / "scenarios" / "forest_formation.py"
    spec = importlib.util.spec_from_file_location("script_run_formation", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    png = tmp_path / "run.png"
    assert mod.main(["--seed", "1", "--policy", "open-loop", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    from rhcast.sim.cosim import run_cosim

    ref = run_cosim(load_scenario("forest-formation").with_overrides(seed=1, policy="open-loop"))
    assert f"{ref.t_inform[-1]:.2f} s" in out and "time to inform 100 %" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
