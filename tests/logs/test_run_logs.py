"""Logs of real runs: co-simulation round trip, verify, golden logs, killed and interrupted ``rhcast run``.

The runs are small (4 robots in a 30 m box, a few simulated seconds) so every test stays
short; they are real co-simulations (and one network trial), not synthetic records.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from rhcast.logs import McapLogger, Tolerances, assert_matches_golden, read_log
from rhcast.logs import writer as writer_module
from rhcast.records import RECORD_TYPES, SCHEMA_VERSION, RunInfo, Summary, Transmission
from rhcast.sim.cosim import CoSimulation, Recorder
from rhcast.sim.scenario import ScenarioConfig
from rhcast.tools.cli import app

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]

#: A small formation: 4 robots, 12 s, the controller in the loop (a few SCP iterations).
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
duration = 12.0
stop_when_informed = false
seed = 5
"""


def tiny_config(**run) -> ScenarioConfig:
    cfg = ScenarioConfig.from_toml_str(TINY, source="test")
    return cfg.updated({"run": run}) if run else cfg


class Counting:
    """An in-memory observer counting records by topic (independently of the logger)."""

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self.records: list = []

    def __call__(self, record) -> None:
        self.counts[record.TOPIC] += 1
        self.records.append(record)


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """A finished log of the tiny run, the records an in-memory observer saw, and the result."""
    path = tmp_path_factory.mktemp("runlogs") / "tiny.mcap"
    seen = Counting()
    with McapLogger(path, command_line="pytest tiny") as log:
        result = CoSimulation(tiny_config()).run(observers=[seen, log])
    return path, seen, result


def test_round_trip_of_a_cosim_run_reads_back_every_topic(logged):
    path, seen, result = logged
    got = read_log(path)
    assert got.recovery.complete and got.end_status == "complete"
    for topic in RECORD_TYPES:
        assert len(got[topic]) == seen.counts[topic], topic
        assert seen.counts[topic] > 0, f"the run emitted no {topic}"
    by_topic: dict[str, list] = {}
    for r in seen.records:
        by_topic.setdefault(r.TOPIC, []).append(r)
    for topic, recs in by_topic.items():
        assert all(a == b for a, b in zip(got[topic], recs)), topic  # field for field, floats bit for bit
    # and the counts the run itself reports
    assert len(got[Transmission]) == result.n_transmissions
    assert got.summary.metrics == result.metrics()
    assert got.run.config == tiny_config().to_dict() and got.run.seed == 5
    # the counts the MCAP library's own index holds agree (the file is indexed)
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    by_id = {c.id: c.topic for c in summary.channels.values()}
    mcap_counts = {by_id[i]: k for i, k in summary.statistics.channel_message_counts.items()}
    for topic in RECORD_TYPES:
        assert mcap_counts[topic] == seen.counts[topic], topic


def _tampered_copy(src: Path, dst: Path, k: int, **change) -> Transmission:
    """Copy every record of ``src`` to ``dst`` with the ``k``-th transmission rewritten."""
    import dataclasses

    log = read_log(src)
    records = sorted((r for topic in RECORD_TYPES for r in log[topic]), key=_order_key(log))
    count = -1
    with McapLogger(dst, command_line="tampered") as out:
        for r in records:
            if isinstance(r, Transmission):
                count += 1
                if count == k:
                    r = dataclasses.replace(r, **change)
                    new = r
            out(r)
    return new


def _order_key(log):
    """Records in their original emission order: the order of the messages in the file."""
    index = {}
    for topic in RECORD_TYPES:
        for i, r in enumerate(log[topic]):
            index[id(r)] = (_time(r), _rank(topic), i)
    return lambda r: index[id(r)]


def _time(r) -> float:
    return float(getattr(r, "t", getattr(r, "t1", 0.0)))


def _rank(topic: str) -> int:
    return {RunInfo.TOPIC: -2, "/rhcast/forest": -1, Summary.TOPIC: 99}.get(topic, 0)


def test_verify_passes_on_a_fresh_run_and_names_the_tampered_event(logged, tmp_path):
    path, seen, _ = logged
    res = runner.invoke(app, ["verify", str(path)])
    assert res.exit_code == 0, res.output
    n_tx = seen.counts[Transmission.TOPIC]
    assert f"same: the {n_tx} transmission events" in res.stdout and "bit for bit" in res.stdout

    k = n_tx // 2
    orig = [r for r in seen.records if isinstance(r, Transmission)][k]
    bad = tmp_path / "tampered.mcap"
    new = _tampered_copy(path, bad, k, t=float(np.nextafter(orig.t, np.inf)))  # one ulp later
    res = runner.invoke(app, ["verify", str(bad)])
    assert res.exit_code == 1, res.output
    out = res.stdout
    assert out.startswith("DIFFERENT: ") and f"transmission #{k} differs" in out
    assert f"log: t = {new.t!r} s, robot {orig.receiver} informed by robot {orig.sender}" in out
    assert f"re-run: t = {orig.t!r} s" in out

    res = runner.invoke(app, ["verify", str(bad), "--json"])
    assert res.exit_code == 1
    import json

    d = json.loads(res.stdout)
    assert d["same"] is False and d["difference"]["index"] == k
    assert d["difference"]["log"]["t"] == new.t and d["difference"]["rerun"]["t"] == orig.t


def test_verify_names_a_transmission_with_other_robots(logged, tmp_path):
    path, seen, _ = logged
    orig = [r for r in seen.records if isinstance(r, Transmission)][0]
    bad = tmp_path / "robots.mcap"
    _tampered_copy(path, bad, 0, sender=(orig.sender + 1) % 4)
    res = runner.invoke(app, ["verify", str(bad)])
    assert res.exit_code == 1 and "transmission #0 differs (different robots)" in res.stdout


def test_golden_helper_passes_on_a_rerun_and_fails_on_a_changed_seed(logged):
    golden, _, _ = logged
    again = Recorder()
    CoSimulation(tiny_config()).run(observers=[again])
    assert_matches_golden(again, golden)  # the records of a run
    assert_matches_golden(golden, golden)  # a log path
    other = Recorder()
    CoSimulation(tiny_config()).run(seed=6, observers=[other])
    with pytest.raises(AssertionError) as info:
        assert_matches_golden(other, golden, tolerances=Tolerances(event_time=1e-6))
    msg = str(info.value)
    assert msg.startswith(f"run does not match golden {golden}:")
    assert "transmission #" in msg and "golden: t = " in msg and "run: t = " in msg
    assert "differ in their seed: golden cosim 'tiny', seed 5" in msg and "run cosim 'tiny', seed 6" in msg


def test_golden_tolerances_on_times_counts_and_metrics(logged):
    import dataclasses

    golden, seen, _ = logged
    recs = list(seen.records)
    k = next(i for i, r in enumerate(recs) if isinstance(r, Transmission))
    shifted = recs.copy()
    shifted[k] = dataclasses.replace(recs[k], t=recs[k].t + 1e-4)
    with pytest.raises(AssertionError, match=r"transmission #0 differs \(times differ by 0.0001 s"):
        assert_matches_golden(shifted, golden)
    assert_matches_golden(shifted, golden, tolerances=Tolerances(event_time=2e-4))
    # a summary metric off by 1 %: caught by default, accepted with rtol 2 %
    s = recs[-1]
    assert isinstance(s, Summary)
    m = dict(s.metrics, coverage=s.metrics["coverage"] * 1.01)
    changed = recs[:-1] + [dataclasses.replace(s, metrics=m)]
    with pytest.raises(AssertionError, match=r"summary metric 'coverage' differs: golden: "):
        assert_matches_golden(changed, golden)
    assert_matches_golden(changed, golden, tolerances=Tolerances(metrics_rtol=0.02))
    assert_matches_golden(changed, golden, tolerances=Tolerances(ignore_metrics=("coverage",)))
    with pytest.raises(ValueError, match="Tolerances.event_time must be a finite number >= 0; got -1"):
        Tolerances(event_time=-1)


# ---------------------------------------------------------------------- bad input for verify


def _error(res) -> str:
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and res.output.startswith("error: "), res.output
    return res.output


def test_verify_bad_input_exits_2_with_one_line(logged, tmp_path, monkeypatch):
    path, _, _ = logged
    assert "does not exist" in _error(runner.invoke(app, ["verify", str(tmp_path / "missing.mcap")]))
    (tmp_path / "notes.mcap").write_text("not a log\n")
    assert "is not an MCAP file" in _error(runner.invoke(app, ["verify", str(tmp_path / "notes.mcap")]))
    head = tmp_path / "head.mcap"  # cut before the run information: nothing to re-run
    head.write_bytes(path.read_bytes()[:40])
    assert "holds no run information" in _error(runner.invoke(app, ["verify", str(head)]))
    monkeypatch.setattr(writer_module, "SCHEMA_VERSION", SCHEMA_VERSION + 1)
    with McapLogger(tmp_path / "future.mcap") as log:
        for r in read_log(path)[RunInfo]:
            log(r)
    monkeypatch.undo()
    assert f"schema version {SCHEMA_VERSION + 1}" in _error(runner.invoke(app, ["verify",
                                                                              str(tmp_path / "future.mcap")]))


def test_verify_of_a_truncated_log_compares_what_is_left(logged, tmp_path):
    path, seen, _ = logged
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    for share in (0.6, 0.5, 0.4, 0.3):  # a cut inside the run's records (the summary is lost too)
        cut.write_bytes(data[: int(len(data) * share)])
        if read_log(cut).summary is None:
            break
    left = read_log(cut)
    assert left.summary is None and 0 < len(left[Transmission]) <= seen.counts[Transmission.TOPIC]
    res = runner.invoke(app, ["verify", str(cut)])
    assert res.exit_code == 0, res.output
    assert "note: the log is damaged or unfinished" in res.stderr and "compared the events up to t = " in res.stderr
    assert f"same: the {len(left[Transmission])} transmission events" in res.stdout


# ---------------------------------------------------------------------- network runs


def test_network_trial_logs_its_transmissions_and_verifies(tmp_path):
    from rhcast.tools.sweep.network import KIND, run_trial

    params = dict(KIND.defaults(), n=8, p=0.5, method="open_loop", t_max=30.0)
    path = tmp_path / "net.mcap"
    with McapLogger(path) as log:
        out = run_trial(params, 3, observers=[log])
    got = read_log(path)
    tx = got[Transmission]
    T = np.array(out["informed_times"])
    # one event per informed node, at its informed time, from a node informed before it
    assert len(tx) == int(np.isfinite(T).sum()) - 1
    for r in tx:
        assert T[r.receiver] == r.t and T[r.sender] < r.t
    assert [r.t for r in tx] == sorted(r.t for r in tx)
    res = runner.invoke(app, ["verify", str(path)])
    assert res.exit_code == 0, res.output
    assert f"same: the {len(tx)} transmission events" in res.stdout and "network" in res.stdout


# ---------------------------------------------------------------------- real rhcast run processes


def _start_run(tmp_path: Path, log: Path) -> subprocess.Popen:
    cfg = tmp_path / "long.toml"
    cfg.write_text(TINY.replace("duration = 12.0", "duration = 100000.0"))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "rhcast.tools.cli", "run", str(cfg), "--log", str(log)],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(log: Path, proc: subprocess.Popen, t_min: float) -> float:
    """Poll the log until the reader recovers records up to ``t_min``; the time reached."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if log.exists() and log.stat().st_size > 2000:
            try:
                last = read_log(log, topics=()).recovery.last_time
            except Exception:  # noqa: BLE001 - a file being written; try again
                last = None
            if last is not None and last >= t_min:
                return last
        time.sleep(0.05)
    raise AssertionError(f"the run did not reach t = {t_min} s: {proc.stderr.read() if proc.poll() else ''}")


def _prefix_of_fresh_run(got, until: float) -> None:
    fresh = Recorder()
    CoSimulation(tiny_config(duration=until + 2.0)).run(observers=[fresh])  # the same run, made shorter
    assert got.run.config == tiny_config(duration=100000.0).to_dict() and got.run.seed == 5
    for topic in RECORD_TYPES:
        if topic in (Summary.TOPIC, RunInfo.TOPIC):
            continue
        a = [_no_wall(r) for r in got[topic]]
        b = [_no_wall(r) for r in fresh.records if r.TOPIC == topic]
        assert 0 < len(a) <= len(b) and all(x == y for x, y in zip(a, b)), topic


def _no_wall(r):
    """The record without its wall-clock field (a decision's solve time)."""
    import dataclasses

    return dataclasses.replace(r, solve_time=0.0) if hasattr(r, "solve_time") else r


def test_sigkill_of_rhcast_run_leaves_its_run_up_to_the_last_second(tmp_path):
    log = tmp_path / "killed.mcap"
    proc = _start_run(tmp_path, log)
    try:
        seen = _wait_for(log, proc, 3.0)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    got = read_log(log)
    rec = got.recovery
    assert rec.status in ("unfinished", "truncated") and not rec.damaged and got.summary is None
    assert rec.last_time >= seen
    # the writer flushes every simulated second: the records recovered are every record of
    # the run up to the last flush, and each recovered second is complete
    _prefix_of_fresh_run(got, rec.last_time)
    informed_t = [r.t for r in got["/rhcast/informed"]]
    assert informed_t == [float(k) for k in range(len(informed_t))]
    assert informed_t[-1] >= rec.last_time - 1.0
    res = runner.invoke(app, ["verify", str(log)])
    assert res.exit_code == 0, res.output


def test_ctrl_c_of_rhcast_run_finishes_the_log_with_its_summary(tmp_path):
    log = tmp_path / "stopped.mcap"
    proc = _start_run(tmp_path, log)
    try:
        _wait_for(log, proc, 2.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert f"interrupted: the run up to t = " in err and str(log) in err and "Traceback" not in err
    got = read_log(log)
    assert got.recovery.complete and got.recovery.status == "complete"  # finished and indexed
    assert got.end_status == "interrupted"
    s = got.summary
    assert s is not None and s.metrics["interrupted"] is True and s.t >= 2.0
    assert s.metrics["n_transmissions"] == len(got[Transmission])
    _prefix_of_fresh_run(got, s.t)
    res = runner.invoke(app, ["verify", str(log)])
    assert res.exit_code == 0, res.output
    # verify compares up to where the log ends: the last sample of the summary or, when the
    # interrupt fell between samples, the last physics records after it
    m = re.search(r"compared the events up to t = ([0-9.e+-]+) s", res.stderr)
    assert m and s.t <= float(m.group(1)) <= s.t + 1.0, res.stderr


def test_verify_of_a_log_with_a_corrupted_chunk_leaves_its_events_out(logged, tmp_path):
    from mcap.reader import make_reader

    path, seen, _ = logged
    first = next(r for r in seen.records if isinstance(r, Transmission))
    ns = round(first.t * 1e9)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    ci = next(c for c in chunks if c.message_start_time <= ns <= c.message_end_time)
    data = bytearray(path.read_bytes())
    mid = ci.chunk_start_offset + ci.chunk_length // 2
    data[mid:mid + 8] = bytes(b ^ 0xFF for b in data[mid:mid + 8])  # inside the compressed records
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    got = read_log(bad)
    assert got.recovery.damaged and len(got[Transmission]) < seen.counts[Transmission.TOPIC]
    res = runner.invoke(app, ["verify", str(bad)])
    assert res.exit_code == 0, res.output
    assert "left out the events in t = [" in res.stderr and "is damaged" in res.stderr
    assert f"same: the {len(got[Transmission])} transmission events" in res.stdout
