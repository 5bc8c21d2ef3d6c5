"""Running sweeps: the same table on every backend, resumption after a kill or Ctrl-C with every
trial exactly once, failures recorded and retried, per-trial logs, table formats and locks."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from rhcast.errors import ConfigError
from rhcast.tools.sweep import (DaskBackend, LocalPool, ResultTable, get_kind, parse_spec, read_table, run_sweep,
                                table_columns)
from rhcast.tools.sweep import table as table_mod
from rhcast.tools.sweep.table import journal_path

NETWORK = """
[sweep]
kind = "network"
seeds = [0, 1]
[parameters]
n = 6
p = 0.6
[grid]
method = ["ctmc", "open_loop"]
"""


def _z(seed: int) -> float:
    """The calibration kind's draw, computed independently of it."""
    return float(np.random.default_rng(np.random.SeedSequence(seed)).standard_normal())


def _reproducible(rows):
    return [{k: v for k, v in r.items() if not k.startswith("wall_")} for r in rows]


def test_local_pool_and_dask_local_cluster_give_the_same_table(tmp_path):
    spec = parse_spec(NETWORK)
    local = run_sweep(spec, table=tmp_path / "local.parquet", backend=LocalPool(2))
    dask = run_sweep(spec, table=tmp_path / "dask.csv", backend=DaskBackend(local_workers=2))
    assert (local.ran, local.failed, dask.ran, dask.failed) == (4, 0, 4, 0)
    assert dask.workers == 2 and "LocalCluster" in dask.backend
    cols_l, rows_l = read_table(tmp_path / "local.parquet")
    cols_d, rows_d = read_table(tmp_path / "dask.csv")
    assert cols_l == cols_d == [c.name for c in table_columns(get_kind("network"))]
    assert _reproducible(rows_l) == _reproducible(rows_d)  # row for row, in spec order, Parquet and CSV
    assert [(r["seed"], r["method"]) for r in rows_l] == [(s, m) for s in (0, 1) for m in ("ctmc", "open_loop")]
    # paired: every method of a seed saw the same graph, source and simulator seed
    for s in (0, 1):
        seen = {(r["graph_seed"], r["source"], r["sim_seed"], r["edges_digest"]) for r in rows_l if r["seed"] == s}
        assert len(seen) == 1
    assert all(r["status"] == "ok" and r["t100"] == max(r["informed_times"]) for r in rows_l)


CALIBRATION = """
[sweep]
kind = "calibration"
seeds = {{ start = 0, stop = {n} }}
[parameters]
work = {work}
mean = 2.0
"""


def _start_cli(spec: Path, table: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rhcast.tools.cli", "sweep", str(spec), "--out", str(table),
                             "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _wait_for_rows(path: Path, k: int, proc: subprocess.Popen, limit: float = 60.0) -> int:
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if path.exists() and (rows := len(path.read_text().splitlines()) - 1) >= k:
            return rows
        time.sleep(0.05)
    raise AssertionError(f"fewer than {k} rows in {path} after {limit} s")


def _check_every_trial_once(table: Path, n: int) -> list[dict]:
    _, rows = read_table(table)
    assert sorted(r["seed"] for r in rows) == list(range(n))
    assert len({r["trial_key"] for r in rows}) == n
    for r in rows:
        assert r["status"] == "ok" and r["value"] == 2.0 + _z(r["seed"])
    return rows


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "SIGINT"])
def test_a_killed_sweep_resumes_with_every_trial_exactly_once(tmp_path, sig):
    # enough trials left after the kill (~4 s of work) that it lands mid-run on a busy machine
    n = 48
    spec_file = tmp_path / "cal.toml"
    spec_file.write_text(CALIBRATION.format(n=n, work=0.1))
    table = tmp_path / "cal.csv"
    proc = _start_cli(spec_file, table)
    _wait_for_rows(journal_path(table), 6, proc)
    os.killpg(proc.pid, sig)  # the whole process group, as a terminal's Ctrl-C (or a job killer) does
    out, err = proc.communicate(timeout=30)
    if sig == signal.SIGINT:
        assert proc.returncode == 130, err
        assert "interrupted: " in err and f"of {n} trials are saved in {table}; run the same command again" in err
        assert table.exists() and not journal_path(table).exists()  # the table holds what finished
        kept = read_table(table)[1]
    else:
        assert proc.returncode == -signal.SIGKILL
        kept = [v for v in _journal_rows(journal_path(table))]
    assert 6 <= len(kept) < n
    res = run_sweep(parse_spec(spec_file.read_text()), table=table, backend=LocalPool(2))
    assert res.resumed == len({r["trial_key"] for r in kept}) and res.ran == n - res.resumed
    rows = _check_every_trial_once(table, n)
    by_key = {r["trial_key"]: r for r in rows}
    for r in kept:  # read back, not run again: the same worker pid and wall-clock seconds
        assert by_key[r["trial_key"]] == r
    assert not journal_path(table).exists() and not table.with_name(table.name + ".lock").exists()


def _journal_rows(path: Path) -> list[dict]:
    import json

    out = []
    for line in path.read_text().splitlines()[1:]:
        try:
            out.append(json.loads(line)["value"])
        except ValueError:  # the line being written when the process was killed
            pass
    return out


KINDS = '''
import os
from pathlib import Path
from rhcast.records import RunInfo, Summary
from rhcast.tools.sweep.kinds import Column, Param, TrialKind

def _flaky(params, seed, *, observers=()):
    marker = Path(params["marker"])
    if marker.exists() and seed % 2 == 0:
        raise RuntimeError(f"flaky seed {seed}")
    if marker.exists() and params["crash"] and seed == 1:
        os._exit(3)  # the worker process dies
    for obs in observers:
        obs(RunInfo(kind="network", scenario="test", seed=seed, config=dict(params), n=1, policy="none"))
        obs(Summary(t=1.0, metrics={"value": 10.0 * seed}))
    return {"value": 10.0 * seed}

FLAKY = TrialKind(
    name="flaky", version=1,
    params=(Param("marker", "str", "", "fail while this file exists"),
            Param("crash", "bool", False, "kill the worker of seed 1 while the marker exists")),
    outcomes=(Column("value", "float", "10 seed"),), run=_flaky, help="test kind", logs=lambda: None)
'''


@pytest.fixture(scope="session")
def kinds_dir(tmp_path_factory):
    """One folder for the test kinds' module (imported once per process, like any module)."""
    folder = tmp_path_factory.mktemp("kinds")
    (folder / "sweep_test_kinds.py").write_text(textwrap.dedent(KINDS))
    return folder


@pytest.fixture
def flaky(tmp_path, kinds_dir, monkeypatch):
    """A trial kind of one's own (``module:attribute``), importable by the spawned workers too."""
    monkeypatch.syspath_prepend(str(kinds_dir))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(kinds_dir), os.environ.get("PYTHONPATH", "")]))
    marker = tmp_path / "marker"
    marker.write_text("fail")
    return marker


def _flaky_spec(marker: Path, *, crash: bool = False, seeds: int = 6):
    return parse_spec(f'[sweep]\nkind = "sweep_test_kinds:FLAKY"\nseeds = {{ start = 0, stop = {seeds} }}\n'
                      f'[parameters]\nmarker = "{marker}"\ncrash = {str(crash).lower()}\n')


def test_failed_trials_are_recorded_and_retried_on_resume(tmp_path, flaky):
    spec = _flaky_spec(flaky)
    table = tmp_path / "flaky.csv"
    res = run_sweep(spec, table=table, backend=LocalPool(2))
    assert (res.ran, res.failed) == (6, 3)
    rows = {r["seed"]: r for r in read_table(table)[1]}
    assert sorted(rows) == list(range(6))
    for s, r in rows.items():
        if s % 2 == 0:
            assert r["status"] == "error" and r["error"] == f"RuntimeError: flaky seed {s}"
            assert "Traceback" in r["traceback"] and r["value"] is None
        else:
            assert r["status"] == "ok" and r["value"] == 10.0 * s and r["error"] is None
    flaky.unlink()
    again = run_sweep(spec, table=table, backend=LocalPool(2))
    assert (again.ran, again.resumed, again.failed) == (3, 3, 0)
    rows = read_table(table)[1]
    assert sorted(r["seed"] for r in rows) == list(range(6)) and all(r["status"] == "ok" for r in rows)


def test_a_worker_that_dies_fails_its_trial_only(tmp_path, flaky):
    res = run_sweep(_flaky_spec(flaky, crash=True, seeds=4), table=tmp_path / "crash.csv", backend=LocalPool(2))
    by_seed = {r["seed"]: r for r in res.rows}
    assert by_seed[1]["status"] == "error" and by_seed[1]["error"].startswith("WorkerDied: ")
    assert by_seed[3]["status"] == "ok"  # the pool was restarted for the others
    assert [by_seed[s]["status"] for s in (0, 2)] == ["error", "error"]  # the flaky ones


def test_a_dask_worker_that_dies_fails_its_trial_only(tmp_path, flaky):
    res = run_sweep(_flaky_spec(flaky, crash=True, seeds=4), backend=DaskBackend(local_workers=2))
    by_seed = {r["seed"]: r for r in res.rows}
    assert by_seed[1]["status"] == "error" and by_seed[1]["error"].startswith("KilledWorker: ")
    assert by_seed[3]["status"] == "ok" and by_seed[3]["value"] == 30.0
    assert by_seed[0]["error"] == "RuntimeError: flaky seed 0"


def test_log_dir_writes_one_mcap_per_trial(tmp_path, flaky):
    from rhcast.logs import read_log
    from rhcast.records import Summary
    from rhcast.tools.sweep import log_path

    flaky.unlink()
    spec = _flaky_spec(flaky, seeds=3)
    res = run_sweep(spec, backend=LocalPool(2), log_dir=tmp_path / "logs")
    assert res.failed == 0
    for t in spec.trials():
        log = read_log(log_path(tmp_path / "logs", t))
        (summary,) = log.records[Summary.TOPIC]
        assert summary.metrics == {"value": 10.0 * t.seed}


def test_network_trials_log_to_mcap_and_rerun_from_their_log(tmp_path):
    from typer.testing import CliRunner

    from rhcast.logs import read_log
    from rhcast.records import DecisionRecord, Informed, RunInfo, Summary
    from rhcast.tools.cli import app
    from rhcast.tools.sweep.network import run_trial

    spec = tmp_path / "net.toml"
    spec.write_text(NETWORK.replace("[0, 1]", "[4]").replace('["ctmc", "open_loop"]', '["rmc"]'))
    res = CliRunner().invoke(app, ["sweep", str(spec), "--out", str(tmp_path / "net.csv"), "--workers", "1",
                                   "--log-dir", str(tmp_path / "logs")])
    assert res.exit_code == 0, res.output
    (row,) = read_table(tmp_path / "net.csv")[1]
    log = read_log(tmp_path / "logs" / f"{row['trial_key']}.mcap")
    (info,) = log.records[RunInfo.TOPIC]
    (summary,) = log.records[Summary.TOPIC]
    assert info.seed == 4 and info.config["params"] == {p.name: row[p.name] for p in get_kind("network").params}
    assert len(log.records[DecisionRecord.TOPIC]) == row["n_decisions"]
    assert log.records[Informed.TOPIC][-1].informed.all()
    assert summary.metrics["t100"] == row["t100"] and summary.metrics["sim_seed"] == row["sim_seed"]
    # the configuration and seed stored in the log re-run the trial to the same outcomes
    again = run_trial(info.config["params"], info.seed)
    assert {k: v for k, v in again.items() if not k.startswith("wall_")} == \
           {k: row[k] for k in again if not k.startswith("wall_")}


def test_a_table_holds_one_kind_and_one_writer(tmp_path):
    cal = parse_spec(CALIBRATION.format(n=2, work=0.0))
    table = tmp_path / "t.csv"
    run_sweep(cal, table=table, backend=LocalPool(1))
    with pytest.raises(ConfigError, match="holds calibration trials, not network"):
        run_sweep(parse_spec(NETWORK), table=table, backend=LocalPool(1))
    with ResultTable(table, get_kind("calibration")):
        with pytest.raises(ConfigError, match="is being written by another sweep"):
            run_sweep(cal, table=table, backend=LocalPool(1))
    # rows of another spec stay in the table; this spec's come first
    more = cal.with_seeds([5, 0])
    assert run_sweep(more, table=table, backend=LocalPool(1)).ran == 1
    assert [r["seed"] for r in read_table(table)[1]] == [5, 0, 1]


def test_csv_without_pyarrow(tmp_path, monkeypatch):
    monkeypatch.setattr(table_mod, "pyarrow_available", lambda: False)
    assert table_mod.default_suffix() == ".csv"
    with pytest.raises(ConfigError, match=r"Parquet needs pyarrow \(pip install 'rhcast\[parquet\]'\)"):
        table_mod.table_format(tmp_path / "t.parquet")
    # every column type survives the CSV round trip exactly, nulls and empty strings included
    kind = get_kind("network")
    row = {c.name: None for c in table_columns(kind)}
    row.update({"trial_key": "k", "kind": "network", "status": "ok", "seed": 3, **kind.defaults(), "t20": 0.1 + 0.2,
                "complete": False, "informed_times": [0.0, None, 1e-300], "statuses": ["optimal", "relaxed"]})
    table_mod.write_table([row], tmp_path / "t.csv", kind)
    assert read_table(tmp_path / "t.csv")[1] == [row]
