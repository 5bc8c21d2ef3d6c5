"""The ``scenario`` trial kind: its parameters are the scenario's fields, a trial is the
co-simulation of the overridden configuration, tables are the same on a local pool and a Dask
cluster, an interrupted sweep resumes with every trial once, logs are written per trial, and
bad specs fail before anything runs."""

from __future__ import annotations


import numpy as np
import pytest
from typer.testing import CliRunner

from rhcast.errors import ConfigError
from rhcast.sim.scenario import load_scenario
from rhcast.tools.sweep import DaskBackend, LocalPool, get_kind, parse_spec, read_table, run_sweep, table_columns

SPEC = """
[sweep]
kind = "scenario"
seeds = [0, 1]
[parameters]
scenario = "forest-formation"
robots.count = 4
run.duration = 10.0
[grid]
policy.kind = ["rhc", "coverage"]
"""

#: Configuration fields that a scenario trial cannot set (given in a scenario file instead).
NOT_SWEPT = {"name", "run.seed", "robots.points", "robots.center"}


def _reproducible(rows):
    return [{k: v for k, v in r.items() if not k.startswith("wall_")} for r in rows]


def _leaves(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict) and k != "radius":
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}"


def test_every_scalar_field_of_the_scenarios_is_a_parameter():
    names = {p.name for p in get_kind("scenario").params}
    for scenario in ("forest-formation", "forest-patrol", "forest-large"):
        fields = set(_leaves(load_scenario(scenario).to_dict()))
        assert fields - NOT_SWEPT <= names, sorted(fields - NOT_SWEPT - names)
    assert not names & NOT_SWEPT


def test_a_trial_is_the_cosimulation_of_the_overridden_scenario():
    from rhcast.sim.cosim import run_cosim

    kind = get_kind("scenario")
    params = {**kind.defaults(), "robots.count": 5, "run.duration": 15.0, "policy.kind": "open-loop",
              "channel.range": 18.0}
    out = kind.run(params, 3)
    cfg = load_scenario("forest-formation").updated(
        {"robots": {"count": 5}, "run": {"duration": 15.0}, "policy": {"kind": "open-loop"}, "channel": {"range": 18.0}})
    ref = run_cosim(cfg, seed=3)
    assert [out[f"t{f}"] for f in (20, 40, 60, 80, 100)] == list(ref.t_inform)
    assert out["coverage"] == ref.coverage and out["complete"] == ref.complete and out["t_end"] == ref.t_end
    assert out["rate_ratio"] == ref.rate.pooled and out["n_transmissions"] == ref.n_transmissions
    assert {s: out[f"status_{s}"] for s in ref.status_counts} == ref.status_counts
    assert np.array_equal(out["informed_times"], ref.informed_times)
    bound = ref.broadcast_time if ref.complete else ref.t_end
    assert out["t100_bound"] == bound and out["n_robots"] == 5


@pytest.fixture(scope="module")
def local_table(tmp_path_factory):
    path = tmp_path_factory.mktemp("scenario") / "local.parquet"
    res = run_sweep(parse_spec(SPEC), table=path, backend=LocalPool(2))
    assert (res.ran, res.failed) == (4, 0)
    return path


def test_local_pool_and_dask_local_cluster_give_the_same_scenario_table(local_table, tmp_path):
    spec = parse_spec(SPEC)
    dask = run_sweep(spec, table=tmp_path / "dask.csv", backend=DaskBackend(local_workers=2))
    assert (dask.ran, dask.failed, dask.workers) == (4, 0, 2)
    cols_l, rows_l = read_table(local_table)
    cols_d, rows_d = read_table(tmp_path / "dask.csv")
    assert cols_l == cols_d == [c.name for c in table_columns(get_kind("scenario"))]
    assert _reproducible(rows_l) == _reproducible(rows_d)  # row for row, Parquet and CSV, unset parameters null
    assert [(r["seed"], r["policy.kind"]) for r in rows_l] == [(s, p) for s in (0, 1) for p in ("rhc", "coverage")]
    assert all(r["forest.density"] is None and r["robots.count"] == 4 for r in rows_l)
    for r in rows_l:  # the coverage-only policy asks for nothing
        assert r["rate_desired"] == 0.0 or r["policy.kind"] != "coverage"
    # paired by seed: both policies start in the same forest (the informed source is robot 0 at t = 0)
    assert all(r["informed_times"][0] == 0.0 for r in rows_l)


def test_an_interrupted_scenario_sweep_resumes_with_every_trial_exactly_once(local_table, tmp_path):
    spec = parse_spec(SPEC)
    table = tmp_path / "cut.csv"
    seen = []

    def stop_after_two(event):
        seen.append(event)
        if len(seen) == 2:
            raise KeyboardInterrupt  # what Ctrl-C does inside run_sweep

    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, table=table, backend=LocalPool(2), tick=stop_after_two)
    kept = read_table(table)[1]
    assert 2 <= len(kept) < 4 and all(r["status"] == "ok" for r in kept)
    res = run_sweep(spec, table=table, backend=LocalPool(2))
    assert res.resumed == len(kept) and res.ran == 4 - len(kept)
    rows = read_table(table)[1]
    assert sorted(r["trial_key"] for r in rows) == sorted(t.key for t in spec.trials())  # each once
    assert _reproducible(rows) == _reproducible(read_table(local_table)[1])


def test_scenario_trials_log_one_mcap_each(tmp_path):
    from rhcast.logs import read_log
    from rhcast.records import RunInfo, Summary, Transmission
    from rhcast.tools.sweep import log_path

    spec = parse_spec(SPEC.replace("seeds = [0, 1]", "seeds = [5]"))
    res = run_sweep(spec, backend=LocalPool(2), log_dir=tmp_path / "logs")
    assert res.failed == 0 and len(list((tmp_path / "logs").iterdir())) == 2
    for t, row in zip(spec.trials(), res.rows):
        log = read_log(log_path(tmp_path / "logs", t))
        (info,) = log.records[RunInfo.TOPIC]
        (summary,) = log.records[Summary.TOPIC]
        assert info.seed == 5 and info.policy == row["policy.kind"]
        assert len(log.records.get(Transmission.TOPIC, ())) == row["n_transmissions"]
        assert summary.metrics["coverage"] == row["coverage"]


BAD = [
    ("robots.cont = 4", r"parameters\.robots\.cont: unknown parameter of scenario trials; did you mean robots\.count"),
    ("robots.count = 0", r"parameters\.robots\.count: must be an integer >= 1 and <= 10000; got 0"),
    ("robots.count = 4.5", r"parameters\.robots\.count: must be an integer"),
    ('policy.kind = "greedy"', r"parameters\.policy\.kind: must be one of rhc, open-loop, coverage; got 'greedy'"),
    ("forest.density = -0.1", r"parameters\.forest\.density: must be a finite number >= 0; got -0\.1"),
    ('scenario = "forest-nope"', r"unknown scenario 'forest-nope'; valid scenarios: forest-formation"),
    ("run.seed = 3", r"parameters\.run\.seed: unknown parameter"),
    ("robots.points = [[1.0, 2.0]]", r"parameters\.robots\.points: unknown parameter"),
    ("channel.range = 0.5", r"mapping\.gap: 2 \* robots\.radius \+ gap = 1 m must be below channel\.range = 0\.5"),
    ('policy.predictor = "exact"\nrobots.count = 30', r"policy\.predictor: 'exact' is allowed up to 15 robots"),
    ("[grid]\nrobots.count = []", r"grid\.robots\.count: empty axis"),
    ("[grid]\nrobots.count = [4, 4]", r"grid\.robots\.count: value 4 is repeated"),
]


@pytest.mark.parametrize("body,match", BAD, ids=[b.split("\n")[-1][:24] for b, _ in BAD])
def test_bad_scenario_specs_fail_before_running(body, match):
    text = '[sweep]\nkind = "scenario"\nseeds = [0]\n[parameters]\n' + body
    with pytest.raises(ConfigError, match=match):
        parse_spec(text, source="bad.toml")


def test_the_command_line_refuses_a_bad_scenario_spec_without_running(tmp_path):
    from rhcast.tools.cli import app

    spec = tmp_path / "bad.toml"
    spec.write_text(SPEC.replace("robots.count = 4", "robots.count = 4\nrobots.max_speed = 0.0"))
    res = CliRunner().invoke(app, ["sweep", str(spec), "--out", str(tmp_path / "t.csv")])
    assert res.exit_code == 2 and "parameters.robots.max_speed: must be a finite number > 0" in res.stderr
    assert not (tmp_path / "t.csv").exists()


def test_unset_parameters_keep_the_scenario_values():
    from rhcast.tools.sweep.scenario import overrides_to_params, scenario_config

    kind = get_kind("scenario")
    assert scenario_config(kind.defaults()) == load_scenario("forest-formation")
    cfg = scenario_config({**kind.defaults(), "scenario": "forest-patrol", "forest.radius": 0.4,
                           "policy.jacobian_hops": "1"})
    assert cfg.forest.radius.value == 0.4 and cfg.policy.jacobian_hops == 1
    assert cfg.mapping == load_scenario("forest-patrol").mapping
    assert overrides_to_params({"robots": {"count": 6}, "policy": {"kind": "rhc"}, "forest": {"radius": 0.2}}) == \
        {"robots.count": 6, "policy.kind": "rhc", "forest.radius": 0.2}
    with pytest.raises(ConfigError, match=r"run\.seed: cannot be set per trial \(the trial's seed"):
        overrides_to_params({"run": {"seed": 1}})
