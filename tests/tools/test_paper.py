"""``rhcast paper``: table shape, stage times, pairing, worker-count independence, figures, CLI.

Tiny trial counts and a reduced ``"100"`` cell (30 nodes) keep this fast; no test asserts a
wall-clock time (benchmarks report, tests do not).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from rhcast.errors import ConfigError
from rhcast.tools import paper
from rhcast.tools.cli import app
from rhcast.tools.paper import (CELLS, FRACTIONS, PaperConfig, SweepConfig, load_result, run_paper, run_sweep,
                                stage_times, summarize, sweep_summary, table1_markdown, trial_tasks, write_outputs,
                                write_sweep)
from rhcast.tools.sweep import read_table

PNG = b"\x89PNG\r\n\x1a\n"

#: Cell "100" shrunk to 20 nodes (p = 0.3 keeps it connected often) so the tests stay fast.
SMALL_100 = replace(CELLS["100"], n=20, p=0.3)
CONFIG = PaperConfig(trials=3, seed=0, cells=(CELLS["15"], SMALL_100))


@pytest.fixture(scope="module")
def result():
    return run_paper(CONFIG, workers=2)


@pytest.fixture(scope="module")
def doc(result):
    return summarize(result)


def test_table1_json_has_the_required_shape(doc):
    assert set(doc["15"]) == {"ctmc", "rmc", "open_loop"}
    assert set(doc["100"]) == {"rmc", "open_loop"}
    for key in ("15", "100"):
        for m, row in doc[key].items():
            assert len(row) == len(FRACTIONS) and all(isinstance(v, float) for v in row)
            assert set(doc["ci95"][key]) == set(doc[key])
            assert len(doc["ci95"][key][m]) == len(FRACTIONS)
            assert all(v is not None and v >= 0 for v in doc["ci95"][key][m])
    assert doc["n_trials"] == {"15": 3, "100": 3}
    assert set(doc["gains"]["15"]) == {"ctmc", "rmc"} and set(doc["gains"]["100"]) == {"rmc"}
    # the paper's Table 1 (docs/paper.md quotes it rounded to 2 decimals)
    np.testing.assert_allclose(doc["paper"]["table1"]["15"]["ctmc"], [2.06, 2.41, 2.80, 3.77, 4.59], atol=0.005)
    np.testing.assert_allclose(doc["paper"]["table1"]["100"]["open_loop"], [0.25, 0.33, 0.46, 0.64, 2.98],
                               atol=0.005)
    assert "receiver" in doc["semantics"].lower()
    json.dumps(doc, allow_nan=False)  # plain JSON, no NaN or inf


def test_stage_times_are_non_decreasing_and_100_is_the_broadcast_time(result, doc):
    for key, recs in result.trials.items():
        for m, row in doc[key].items():
            assert np.all(np.diff(row) >= 0)
            tb = [r.methods[m].broadcast_time for r in recs]
            assert row[-1] == pytest.approx(np.mean(tb), rel=1e-12)
            for r in recs:
                assert np.all(np.diff(r.methods[m].stage_times) >= 0)
                assert r.methods[m].complete


def test_stage_times_use_the_integer_ceiling():
    # n = 15: 20 % is ceil(3) = 3 nodes (0.2 * 15 is 3.0000000000000004 in floating point)
    t = np.arange(15, dtype=float)
    np.testing.assert_array_equal(stage_times(t), [2.0, 5.0, 8.0, 11.0, 14.0])
    # n = 7: ceil(1.4) = 2, ceil(2.8) = 3, ceil(4.2) = 5, ceil(5.6) = 6, 7
    np.testing.assert_array_equal(stage_times(np.arange(7.0)[::-1]), [1.0, 2.0, 4.0, 5.0, 6.0])


def test_methods_of_a_trial_are_paired(result):
    for key, recs in result.trials.items():
        assert [r.index for r in recs] == list(range(CONFIG.trials))
        for r in recs:
            seen = {(m.graph_seed, m.source, m.sim_seed, m.edges_digest, m.n_edges) for m in r.methods.values()}
            assert len(seen) == 1, f"trial {r.index} of cell {key}: methods saw different inputs {seen}"
            (graph_seed, source, sim_seed, _, n_edges), = seen
            assert (graph_seed, source, sim_seed) == (r.graph_seed, r.source, r.sim_seed)
            # undirected graph: an even number of directed decision edges
            assert n_edges % 2 == 0
            for m in r.methods.values():
                assert m.informed_times[source] == 0.0


def test_paper_gains_match_the_paper_table():
    # the paper's Section 4 text (39.6 %, 27.3 %, 218.7 %) against its Table 1; the text truncates
    # to 0.1 % (RMC: 0.27359 is printed 27.3 %)
    for cell, gains in paper.PAPER_GAINS.items():
        table = paper.PAPER_TABLE1[cell]
        for m, g in gains.items():
            assert 0 <= (table["open_loop"][-1] - table[m][-1]) / table[m][-1] - g < 1e-3


def test_trials_differ_and_do_not_depend_on_the_trial_count():
    few, many = trial_tasks(CELLS["15"], 2, seed=5), trial_tasks(CELLS["15"], 6, seed=5)
    assert few == many[:2]
    assert len({(t.graph_seed, t.sim_seed) for t in many}) == 6
    assert trial_tasks(CELLS["100"], 2, seed=5)[0].graph_seed != few[0].graph_seed


def test_output_does_not_depend_on_the_number_of_workers(tmp_path, result):
    small = replace(CONFIG, trials=2)
    one = write_outputs(run_paper(small, workers=1), tmp_path / "w1", figures=False)
    two = write_outputs(run_paper(small, workers=2), tmp_path / "w2", figures=False)
    assert one["table1.json"].read_text() == two["table1.json"].read_text()
    # and trial k is the same as in the 3-trial run
    doc_small = json.loads(one["table1.json"].read_text())
    assert doc_small["n_trials"] == {"15": 2, "100": 2}
    trial1 = json.loads(one["trials.json"].read_text())["15"][1]["methods"]["rmc"]["informed_times"]
    np.testing.assert_array_equal(trial1, result.trials["15"][1].methods["rmc"].informed_times)


def test_write_outputs_figures_and_markdown(tmp_path, result):
    paths = write_outputs(result, tmp_path)
    for name in ("fig2a_15_bar.png", "fig2b_15_diff.png", "fig3a_100_bar.png", "fig3b_100_diff.png"):
        data = paths[name].read_bytes()
        assert data[:8] == PNG and len(data) > 5000, name
    md = paths["table1.md"].read_text()
    assert "| Topology | Model | 20% | 40% | 60% | 80% | 100% |" in md
    assert "[4.59]" in md and "39.6 %" in md and "218.7 %" in md
    doc = json.loads(paths["table1.json"].read_text())
    assert doc["figures"]["15"]["interval"] == 1.0833
    trials = json.loads(paths["trials.json"].read_text())
    assert len(trials["15"]) == 3 and set(trials["15"][0]["methods"]) == {"ctmc", "rmc", "open_loop"}
    timing = json.loads(paths["timing.json"].read_text())
    assert set(timing["solve_time_median"]["15"]) == {"ctmc", "rmc", "open_loop"}
    # a saved run reads back to the same summary (re-plot without recomputing)
    back = load_result(tmp_path)
    assert json.dumps(summarize(back)) == json.dumps(doc)
    assert back.workers == 2


def test_load_result_names_a_missing_run(tmp_path):
    with pytest.raises(ConfigError, match="does not hold a readable rhcast paper run"):
        load_result(tmp_path)


def test_markdown_of_the_summary_names_every_row(doc):
    md = table1_markdown(doc)
    for label in ("CTMC", "RMC", "Open-Loop", "Semantics", "all-optimal", "relaxed"):
        assert label in md


def test_gain_and_bound_entries(doc, result):
    g = doc["gains"]["15"]["rmc"]["100%"]
    recs = result.trials["15"]
    o = np.mean([r.methods["open_loop"].broadcast_time for r in recs])
    c = np.mean([r.methods["rmc"].broadcast_time for r in recs])
    assert g["gain"] == pytest.approx((o - c) / c)
    lo, hi = g["ci95"]
    assert lo <= hi
    b = doc["bound"]["15"]
    assert b["bound"] == pytest.approx(paper.expected_broadcast_time_bound(14, 0.22, 1.0))
    assert 0.0 <= b["ctmc"]["share_all_optimal"] <= 1.0 and "open_loop" not in b
    for key in ("15", "100"):
        for m, s in doc["status_share"][key].items():
            assert sum(s.values()) == pytest.approx(1.0)
        assert doc["status_share"][key]["open_loop"]["optimal"] == 1.0


def test_sweep_writes_json_and_png(tmp_path):
    config = SweepConfig(trials=2, r_values=(0.1, 0.4), methods=("rmc",))
    res = run_sweep(config, workers=2)
    doc = sweep_summary(res)
    assert doc["r"] == [0.1, 0.4] and len(doc["methods"]["rmc"]) == 2
    # the open loop ran on the same graphs, sources and seeds as the controlled runs
    for recs in res.by_r:
        assert [(r.graph_seed, r.source, r.sim_seed) for r in recs] == \
               [(r.graph_seed, r.source, r.sim_seed) for r in res.open_loop]
    paths = write_sweep(res, tmp_path)
    assert paths["cost_speed.png"].read_bytes()[:8] == PNG
    assert json.loads(paths["cost_speed.json"].read_text())["n_trials"] == 2


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"trials": 0}, "trials must be"), ({"seed": -1}, "seed must be"), ({"cells": ()}, "cells must be")],
)
def test_paper_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        PaperConfig(**kwargs)


def test_cell_and_worker_validation():
    with pytest.raises(ConfigError, match="methods must be"):
        replace(CELLS["15"], methods=("mpc",))
    with pytest.raises(ConfigError, match="workers must be"):
        run_paper(PaperConfig(trials=1, cells=(CELLS["15"],)), workers=0)
    with pytest.raises(ConfigError, match="r_values"):
        SweepConfig(r_values=(0.0,))


runner = CliRunner()


def test_cli_paper_small_run(tmp_path):
    out = tmp_path / "tmp"
    result = runner.invoke(app, ["paper", "--trials", "2", "--cells", "15", "--out", str(out)])
    assert result.exit_code == 0, result.output
    data = json.loads((out / "table1.json").read_text())
    assert set(data["15"]) == {"ctmc", "rmc", "open_loop"} and "100" not in data
    assert data["n_trials"] == {"15": 2}
    assert (out / "fig2a_15_bar.png").read_bytes()[:8] == PNG
    assert "Table 1" in result.output
    assert not math.isnan(data["15"]["open_loop"][-1])
    # the pinned numbers (golden/make_paper_golden.py made the file with this very command):
    # every key equal but the version; the config may gain keys
    golden = json.loads((Path(__file__).parent / "golden" / "paper_15_trials2_seed0.json").read_text())
    assert set(golden) <= set(data) and set(data) - set(golden) <= {"time_convention", "conventions"}
    for key, value in golden.items():
        if key == "config":  # settings may have been added (e.g. a new controller option), none changed
            assert all(data[key][k] == v for k, v in value.items() if k != "controller")
            assert all(data[key]["controller"][k] == v for k, v in value["controller"].items())
        elif key != "rhcast_version":
            assert data[key] == value, key


def test_cli_paper_rejects_unknown_cell(tmp_path):
    result = runner.invoke(app, ["paper", "--cells", "15,42", "--out", str(tmp_path)])
    assert result.exit_code != 0
    assert "'--cells'" in result.output
    assert not (tmp_path / "table1.json").exists()


#: A 6-node cell: trials take a tenth of a second, so interruption and resumption are cheap to test.
TINY = replace(CELLS["15"], name="tiny", n=6, p=0.6)


def test_interrupted_run_resumes_to_the_same_outputs(tmp_path):
    # the paper runs as a sweep: its unit of resumption is one row of the sweep table (one
    # method of one paired trial), 5 paired trials x 3 methods = 15 rows
    config = PaperConfig(trials=5, seed=3, cells=(TINY,))
    whole = write_outputs(run_paper(config, workers=1), tmp_path / "whole", figures=False)

    path = tmp_path / "resumed" / "trials.csv"
    seen = []

    def interrupt_after_two(cell):
        seen.append(cell)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_paper(config, workers=1, tick=interrupt_after_two, table=path)
    kept = {r["trial_key"]: r for r in read_table(path)[1]}
    assert len(kept) == 2
    result = run_paper(config, workers=1, table=path)
    assert result.ran == 13
    rows = {r["trial_key"]: r for r in read_table(path)[1]}
    assert len(rows) == 15
    resumed = write_outputs(result, tmp_path / "resumed", figures=False)

    assert resumed["table1.json"].read_text() == whole["table1.json"].read_text()
    fresh = {t["index"]: t for t in json.loads(whole["trials.json"].read_text())["tiny"]}
    again = {t["index"]: t for t in json.loads(resumed["trials.json"].read_text())["tiny"]}
    wall = ("seconds", "cpu_seconds", "solve_times")  # wall-clock fields differ between any two runs

    def reproducible(t):
        return {k: ({m: {f: v for f, v in r.items() if f not in wall} for m, r in v.items()} if k == "methods" else v)
                for k, v in t.items() if k not in wall}

    assert sorted(again) == list(range(5))
    for k in range(5):
        assert reproducible(again[k]) == reproducible(fresh[k])
    # the two kept rows were read back, not run again (their wall-clock seconds are the saved ones)
    for key, rec in kept.items():
        assert rows[key] == rec


def test_rows_of_another_code_version_are_run_again(tmp_path, monkeypatch):
    from rhcast.tools.sweep import runner

    config = PaperConfig(trials=1, seed=0, cells=(TINY,))
    path = tmp_path / "trials.csv"
    assert run_paper(config, workers=1, table=path).ran == 3
    assert run_paper(config, workers=1, table=path).ran == 0
    monkeypatch.setattr(runner, "code_digest", lambda kind: "edited")
    assert run_paper(config, workers=1, table=path).ran == 3
