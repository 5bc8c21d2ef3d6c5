"""Command line: help, demo outputs and their consistency, option errors, bench smoke run.

No test asserts a wall-clock time (benchmarks report targets, tests do not).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from rhcast import __version__
from rhcast.comms import exact
from rhcast.errors import ConfigError
from rhcast.tools import bench
from rhcast.tools.bench import BenchConfig, Timing, bench_stochastic
from rhcast.tools.cli import app
from rhcast.tools.demo import DemoConfig, demo_graph, run_demo, to_json
from rhcast.tools.graphs import receiver_split_rates, unit_rates

runner = CliRunner()


def test_help_lists_subcommands():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0, result.output
    assert "demo" in result.output
    assert "bench" in result.output


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert __version__ in result.output


def test_demo_writes_self_consistent_outputs(tmp_path):
    result = runner.invoke(app, ["demo", "--n", "6", "--samples", "500", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    png = tmp_path / "demo.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((tmp_path / "demo.json").read_text())

    # rebuild the graph the demo used and recompute the exact numbers
    G, graph_seed = demo_graph(6, data["config"]["p"], data["config"]["seed"])
    assert graph_seed == data["graph_seed"]
    assert sorted(map(tuple, data["edges"])) == sorted(map(tuple, map(sorted, G.edges())))
    W = unit_rates(G)
    x0 = np.eye(6, dtype=int)[0]
    assert data["expected_tb_exact"] == pytest.approx(exact.expected_broadcast_time(W, x0), rel=1e-12)
    t = np.array(data["t"])
    assert t.size == data["config"]["points"] and t[-1] == pytest.approx(data["config"]["t_max"])
    np.testing.assert_allclose(data["exact_mean"], exact.expected_informed(W, x0, t), rtol=1e-12)
    np.testing.assert_allclose(data["cdf_exact"], exact.broadcast_cdf(W, x0, t), atol=1e-12)

    # internal consistency of the JSON
    ex, lo, up = (np.array(data[k]) for k in ("exact_mean", "rmc_lower", "rmc_upper"))
    assert data["rmc_contains_exact"] is True
    assert np.all(lo <= ex + 1e-8) and np.all(ex <= up + 1e-8)
    mc, se = np.array(data["mc_mean"]), np.array(data["mc_se"])
    assert mc[0] == 1.0 and np.all((mc >= 1) & (mc <= 6))
    np.testing.assert_allclose(data["mc_lo95"], mc - 1.959963984540054 * se)
    keep = se > 0
    assert data["max_z"] == pytest.approx(np.max(np.abs(mc[keep] - ex[keep]) / se[keep]))
    emp = np.array(data["cdf_empirical"])
    assert np.all(np.diff(emp) >= 0) and emp[0] == 0.0 and emp[-1] <= 1.0
    assert data["tb_ci95"] > 0
    assert "exact E[t_b]" in result.output


def test_demo_is_deterministic():
    cfg = DemoConfig(n=5, samples=200, points=11)
    assert to_json(run_demo(cfg)) == to_json(run_demo(cfg))


@pytest.mark.parametrize(
    ("args", "option"),
    [(["--n", "1"], "--n"), (["--n", "21"], "--n"), (["--p", "2"], "--p"), (["--p", "0"], "--p"),
     (["--samples", "99"], "--samples"), (["--t-max", "0"], "--t-max")],
)
def test_demo_bad_option_names_it(tmp_path, args, option):
    result = runner.invoke(app, ["demo", *args, "--out", str(tmp_path)])
    assert result.exit_code != 0
    assert f"'{option}'" in result.output
    assert not (tmp_path / "demo.json").exists()


def test_demo_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="samples must be >= 100"):
        DemoConfig(samples=10)
    with pytest.raises(ConfigError, match="^n must be between 2 and 20"):
        DemoConfig(n=30)


def test_bench_models_quick_prints_tables_and_json(tmp_path):
    out = tmp_path / "bench.json"
    result = runner.invoke(app, ["bench", "models", "--quick", "--out", str(out)])
    assert result.exit_code == 0, result.output
    for title in ("a. exact marginals", "b. moment-closure", "c. stochastic"):
        assert title in result.output
    data = json.loads(out.read_text())
    cfg = BenchConfig.quick()
    assert [r["n"] for r in data["exact"]] == list(cfg.exact_sizes)
    assert [r["method"] for r in data["closure"]] == ["RK45-kinks", "DOP853", "rk4"] * len(cfg.closure_sizes)
    assert [r["n"] for r in data["stochastic"]] == list(cfg.stochastic_sizes)
    for row in data["exact"] + data["closure"]:
        assert 0 < row["min_s"] <= row["median_s"]
    assert all(r["max_diff"] == 0.0 for r in data["closure"] if r["method"] == "DOP853")


def test_bench_without_eon_shows_a_note(monkeypatch):
    monkeypatch.setattr(bench, "_import_eon", lambda: None)
    result = runner.invoke(app, ["bench", "models", "--quick", "--repeat", "1"])
    assert result.exit_code == 0, result.output
    assert "EoN is not installed" in result.output


def test_bench_stochastic_rows_without_eon():
    rows = bench_stochastic(BenchConfig(stochastic_sizes=(200,), repeat=2), use_eon=False)
    (row,) = rows
    assert row.n == 200 and row.repeat == 2 and row.eon_repeat == 0
    assert row.eon_median_s is None and row.speedup is None and row.met is None


def test_bench_config_rejects_zero_repeat():
    with pytest.raises(ConfigError, match="repeat"):
        BenchConfig(repeat=0)


def test_timing_median_and_min():
    timing = Timing((3.0, 1.0, 2.0, 10.0))
    assert timing.median == 2.5 and timing.min == 1.0


def test_receiver_split_rates_spend_the_budget():
    G, _ = demo_graph(8, 0.4, 3)
    W = receiver_split_rates(G, mu=2.0)
    np.testing.assert_allclose(np.asarray(W.sum(axis=1)).ravel(), 2.0)
    assert np.array_equal(W.toarray() > 0, unit_rates(G).toarray() > 0)


def test_bench_controller_quick_writes_rows(tmp_path):
    out = tmp_path / "ctrl.json"
    res = runner.invoke(app, ["bench", "controller", "--quick", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "controller solve time per step" in res.output
    rows = json.loads(out.read_text())
    assert [(r["kind"], r["n"], r["predictor"]) for r in rows] == [
        ("fixed", 15, "exact"), ("fixed", 15, "rmc"), ("fixed", 15, "onehop"), ("fixed", 100, "rmc"),
        ("fixed", 100, "onehop"), ("moving", 15, "exact"), ("moving", 15, "rmc"), ("moving", 100, "rmc")]
    for r in rows:
        assert r["steps"] == 1 and r["optimal_share"] + r["relaxed_share"] + r["fallback_share"] == 1.0
        # the phase split covers the step time
        assert set(r["phase_shares"]) == {"predict", "jacobian", "solve", "compile", "other"}
        assert sum(r["phase_shares"].values()) == pytest.approx(1.0) or r["median_s"] == 0.0
