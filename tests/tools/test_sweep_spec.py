"""Sweep specs: the trials they expand to, and every bad spec refused before anything runs."""

from __future__ import annotations

import itertools

import pytest
from typer.testing import CliRunner

from rhcast.errors import ConfigError
from rhcast.tools.cli import app
from rhcast.tools.paper import CELLS, PaperConfig, SweepConfig, packaged_spec, paper_spec, r_sweep_spec
from rhcast.tools.sweep import get_kind, parse_spec, spec_from_dict, trial_key

GOOD = """
[sweep]
kind = "network"
seeds = [3, 1, 2]

[parameters]
n = 8
p = 0.5

[grid]
r = [0.1, 0.4]
method = ["rmc", "open_loop"]

[[points]]
method = "ctmc"
r = 0.22
"""


def test_a_spec_expands_to_its_grid_and_points_times_seeds_seed_major():
    spec = parse_spec(GOOD, source="good.toml")
    trials = spec.trials()
    configs = [(r, m) for r, m in itertools.product([0.1, 0.4], ["rmc", "open_loop"])] + [(0.22, "ctmc")]
    assert len(trials) == len(configs) * 3
    # seed-major: every configuration of seed 3, then of seed 1, ...
    assert [t.seed for t in trials] == [s for s in (3, 1, 2) for _ in configs]
    assert [(t.params["r"], t.params["method"]) for t in trials[:5]] == configs
    assert [t.origin for t in trials[:5]] == ["grid"] * 4 + ["points[0]"]
    kind = get_kind("network")
    for t in trials:
        assert list(t.params) == [p.name for p in kind.params]  # every parameter, defaults filled in
        assert t.params["n"] == 8 and t.params["mu"] == kind.param("mu").default
        assert t.key == trial_key(kind, dict(t.params), t.seed)
    assert len({t.key for t in trials}) == len(trials)


def test_a_trial_key_depends_on_its_config_and_seed_only():
    a = parse_spec(GOOD).trials()
    b = parse_spec(GOOD.replace("[3, 1, 2]", "[1]").replace('r = [0.1, 0.4]', 'r = [0.4, 0.1, 0.7]')).trials()
    same = {(t.params["r"], t.params["method"], t.seed): t.key for t in a}
    for t in b:
        k = (t.params["r"], t.params["method"], t.seed)
        if k in same:
            assert same[k] == t.key


def test_seed_ranges_with_seeds_and_round_trip():
    spec = parse_spec(GOOD.replace("[3, 1, 2]", "{ start = 2, stop = 6 }"))
    assert spec.seeds == (2, 3, 4, 5)
    assert spec.with_seeds([9]).seeds == (9,)
    assert spec_from_dict(spec.to_dict()).trials() == spec.trials()


def test_grid_arrays_are_unions_of_products():
    text = """
[sweep]
kind = "calibration"
seeds = [0]
[[grid]]
mean = [0, 1]
label = ["a", "b"]
[[grid]]
mean = 5
"""
    trials = parse_spec(text).trials()
    assert [(t.params["mean"], t.params["label"]) for t in trials] == [(0.0, "a"), (0.0, "b"), (1.0, "a"),
                                                                        (1.0, "b"), (5.0, "")]


BAD = [
    ("unknown parameter", "[parameters]\nfoo = 1", r"parameters\.foo: unknown parameter of network trials; known: n, p"),
    ("unknown grid axis", "[grid]\nradius = [1, 2]", r"grid\.radius: unknown parameter"),
    ("unknown point key", "[[points]]\nn = 5\nalpha = 1", r"points\[0\]\.alpha: unknown parameter"),
    ("ill-typed value", '[grid]\nn = [5, "six"]', r"grid\.n\[1\]: must be an integer >= 2; got 'six'"),
    ("float for an int", "[parameters]\nn = 5.5", r"parameters\.n: must be an integer >= 2; got 5\.5"),
    ("bool for a float", "[parameters]\nmu = true", r"parameters\.mu: must be a finite number > 0; got True"),
    ("out of range", "[grid]\np = [0.5, 1.5]", r"grid\.p\[1\]: must be a finite number > 0 and <= 1; got 1\.5"),
    ("not a choice", '[parameters]\nmethod = "mpc"', r"parameters\.method: must be one of ctmc, rmc, onehop, "
                                                      r"open_loop; got 'mpc'"),
    ("empty grid", "[grid]", r"grid: empty grid"),
    ("empty axis", "[grid]\nr = []", r"grid\.r: empty axis"),
    ("empty grid list", "grid = []", r"grid: empty list of grids"),
    ("empty points", "points = []", r"points: must be a non-empty array"),
    ("repeated axis value", "[grid]\nr = [0.1, 0.1]", r"grid\.r: value 0\.1 is repeated"),
    ("set twice", "[parameters]\nr = 0.1\n[grid]\nr = [0.2]", r"grid\.r: also set in \[parameters\]"),
    ("repeated configuration", "[grid]\nr = [0.1, 0.2]\n[[points]]\nr = 0.2",
     r"points\[0\] repeats the configuration of grid \(r=0\.2\)"),
    ("cross-parameter rule", '[[points]]\nmethod = "ctmc"\nn = 40',
     r"points\[0\] \(method='ctmc', n=40\): method 'ctmc' \(exact predictor\) needs n <= 23"),
    ("unknown table", "[grids]\nr = [1]", r"unknown table 'grids'"),
]


@pytest.mark.parametrize(("case", "body", "match"), BAD, ids=[b[0] for b in BAD])
def test_bad_specs_name_the_field(case, body, match):
    text = body + '\n[sweep]\nkind = "network"\nseeds = [0, 1]\n'
    with pytest.raises(ConfigError, match=match):
        parse_spec(text, source="bad.toml")
    with pytest.raises(ConfigError, match=r"^bad\.toml: "):
        parse_spec(text, source="bad.toml")


BAD_SWEEP = [
    ("repeated seed", "seeds = [0, 1, 0]", r"sweep\.seeds: seed 0 is repeated"),
    ("empty seed list", "seeds = []", r"sweep\.seeds: the seed list is empty"),
    ("negative seed", "seeds = [0, -1]", r"sweep\.seeds\[1\]: a seed must be an integer >= 0; got -1"),
    ("bad seed range", "seeds = { start = 5, stop = 5 }", r"sweep\.seeds: start and stop must be integers"),
    ("seed range keys", "seeds = { first = 0, stop = 5 }", r"sweep\.seeds: a seed range is"),
    ("no seeds", "", r"sweep\.seeds: missing"),
    ("unknown key", "seeds = [0]\nworkers = 4", r"sweep\.workers: unknown key"),
]


@pytest.mark.parametrize(("case", "body", "match"), BAD_SWEEP, ids=[b[0] for b in BAD_SWEEP])
def test_bad_sweep_tables_name_the_field(case, body, match):
    with pytest.raises(ConfigError, match=match):
        parse_spec('[sweep]\nkind = "network"\n' + body)


def test_bad_kinds_and_toml():
    with pytest.raises(ConfigError, match=r"sweep\.kind: must be one of network, calibration, scenario or 'module:attribute'; "
                                          r"got 'cosim'"):
        parse_spec('[sweep]\nkind = "cosim"\nseeds = [0]')
    with pytest.raises(ConfigError, match=r"sweep\.kind: .*cannot load no_such_module:KIND"):
        parse_spec('[sweep]\nkind = "no_such_module:KIND"\nseeds = [0]')
    with pytest.raises(ConfigError, match=r"sweep\.kind: missing"):
        parse_spec("[sweep]\nseeds = [0]")
    with pytest.raises(ConfigError, match="missing \\[sweep\\] table"):
        parse_spec("[grid]\nr = [1]")
    with pytest.raises(ConfigError, match="not valid TOML"):
        parse_spec("[sweep\nkind=1")


def test_cli_refuses_a_bad_spec_before_running(tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text('[sweep]\nkind = "calibration"\nseeds = [0, 0]\n')
    table = tmp_path / "t.csv"
    res = CliRunner().invoke(app, ["sweep", str(spec), "--out", str(table)])
    assert res.exit_code == 2
    assert "error: " in res.output and "sweep.seeds: seed 0 is repeated" in res.output
    assert not table.exists() and not list(tmp_path.glob("t.csv*"))
    res = CliRunner().invoke(app, ["sweep", str(tmp_path / "missing.toml")])
    assert res.exit_code == 2 and "cannot read spec" in res.output
    spec.write_text('[sweep]\nkind = "calibration"\nseeds = [0]\n')
    res = CliRunner().invoke(app, ["sweep", str(spec), "--out", str(tmp_path / "t.xlsx")])
    assert res.exit_code == 2 and "'--out'" in res.output and ".parquet or .csv" in res.output
    res = CliRunner().invoke(app, ["sweep", str(spec), "--workers", "2", "--dask-local", "2"])
    assert res.exit_code == 2 and "give one of --workers, --scheduler, --dask-local" in res.output


def test_the_shipped_paper_specs_are_the_paper_configurations():
    # the shipped TOML files define CELLS and the sweep's defaults; the configurations built in
    # code give the very same trials (same keys: same parameters and seeds)
    table1 = packaged_spec("paper-table1")
    assert [t.key for t in table1.trials()] == [t.key for t in paper_spec(PaperConfig()).trials()]
    assert PaperConfig.from_spec(table1) == PaperConfig()
    assert len(table1.trials()) == 200 * 5
    sweep = packaged_spec("paper-sweep-r")
    assert SweepConfig().cell == CELLS["15"]
    assert [t.key for t in sweep.trials()] == [t.key for t in r_sweep_spec(SweepConfig()).trials()]
    # trial k of the cost-versus-speed sweep is trial k of Table 1's 15-node cell (same draws)
    t1 = {(t.params["method"], t.seed): t for t in table1.trials() if t.params["tag"] == "15"}
    for t in sweep.trials():
        if t.params["method"] == "open_loop":
            assert {k: v for k, v in t.params.items() if k != "tag"} == \
                   {k: v for k, v in t1[("open_loop", t.seed)].params.items() if k != "tag"}
    packaged_spec("calibration").trials()


def test_docs_list_every_parameter_and_outcome_of_the_built_in_kinds():
    from pathlib import Path

    from rhcast.tools.sweep import KINDS

    doc = (Path(__file__).resolve().parents[2] / "docs" / "sweeps.md").read_text(encoding="utf-8")
    for name in KINDS:
        kind = get_kind(name)
        assert f"`{name}`" in doc
        for column in [p.name for p in kind.params] + [c.name for c in kind.outcomes]:
            assert f"`{column}`" in doc, f"docs/sweeps.md does not document {name} column {column!r}"


def test_with_parameters_sets_fixed_values_and_refuses_axes():
    spec = parse_spec(GOOD)
    wider = spec.with_parameters(mu=3, root_seed=5)
    assert {t.params["mu"] for t in wider.trials()} == {3.0} and {t.params["root_seed"] for t in wider.trials()} == {5}
    assert all(a.key != b.key for a, b in zip(spec.trials(), wider.trials()))
    with pytest.raises(ConfigError, match=r"grid\.r: also set in \[parameters\]"):
        spec.with_parameters(r=0.3)


def test_progress_label_and_eta():
    from rhcast.tools.cli_sweep import format_eta, parse_seeds

    assert [format_eta(s) for s in (None, 4.4, 65, 3725)] == ["ETA -", "ETA 4s", "ETA 1m05s", "ETA 1h02m"]
    assert parse_seeds("2:5") == [2, 3, 4] and parse_seeds("7, 1") == [7, 1]
    for bad in ("5:2", "-1", "a", ""):
        with pytest.raises(ConfigError, match="--seeds: must be START:STOP"):
            parse_seeds(bad)
