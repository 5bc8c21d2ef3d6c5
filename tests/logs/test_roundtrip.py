"""Writer -> reader round trip: every topic comes back record for record, bit for bit."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import time
from collections import Counter

import numpy as np
import pytest
from mcap.reader import make_reader

from rhcast.errors import InputError
from rhcast.logs import LogError, McapLogger, read_log
from rhcast.logs.codec import decode_record, encode_record
from rhcast.logs.schemas import ARRAY_SHAPES, record_schema
from rhcast.records import (
    RECORD_TYPES, SCHEMA_VERSION, DecisionRecord, Forest, Informed, IntervalRates, Poses, RunInfo, Summary,
    Transmission,
)
from tests.logs.conftest import SMALL, write_run


def test_every_topic_round_trips(small_run):
    log = read_log(small_run.path)
    assert log.recovery.complete, log.recovery.describe()
    for topic in RECORD_TYPES:
        emitted = small_run.by_topic.get(topic, [])
        got = log[topic]
        assert len(got) == len(emitted), topic
        for a, b in zip(emitted, got):
            assert type(a) is type(b) and a == b, (topic, a, b)
    # the stream really exercises every record type and the NaN in IntervalRates.q_pred
    assert all(small_run.by_topic.get(t) for t in RECORD_TYPES)
    assert any(np.isnan(r.q_pred).any() for r in small_run.by_topic[IntervalRates.TOPIC])
    assert log.run == small_run.records[0] and log.summary == small_run.records[-1]


def test_counts_times_and_metadata(small_run):
    log = read_log(small_run.path)
    emitted = Counter(r.TOPIC for r in small_run.records)
    for topic, count in emitted.items():
        assert log.counts[topic] == count
    assert log.start_time == 0.0 and log.end_time == pytest.approx(SMALL.duration)
    assert log.recovery.messages == sum(log.counts.values()) == log.recovery.messages_expected
    # the mcap library's own reader agrees on the message count and the log times
    with open(small_run.path, "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        times = [m.log_time for _, _, m in reader.iter_messages(topics=[Transmission.TOPIC])]
    assert stats.message_count == log.recovery.messages
    assert times == [round(r.t * 1e9) for r in small_run.by_topic[Transmission.TOPIC]]
    env = log.environment
    assert env["schema_version"] == SCHEMA_VERSION and env["command_line"] == "pytest synthetic"
    assert set(env["versions"]) >= {"rhcast", "numpy", "scipy", "cvxpy", "pymunk", "mcap", "rerun-sdk"}
    run_meta = log.metadata["rhcast.run"]
    assert int(run_meta["seed"]) == small_run.seed and json.loads(run_meta["config"])["n"] == SMALL.n
    assert log.metadata["rhcast.end"]["status"] == "complete" and log.end_status == "complete"
    assert log.schema_version == SCHEMA_VERSION


def test_channels_schemas_and_foxglove_messages(small_run):
    with open(small_run.path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.id: s for s in summary.schemas.values()}
        chans = {c.topic: c for c in summary.channels.values()}
        for topic, cls in RECORD_TYPES.items():
            c = chans[topic]
            s = schemas[c.schema_id]
            assert (s.name, s.encoding, c.message_encoding) == (f"rhcast.{cls.__name__}", "jsonschema", "json")
            props = json.loads(s.data)["properties"]
            assert set(props) >= {f.name for f in dataclasses.fields(cls)}
        for topic, name in {"/tf": "foxglove.FrameTransform", "/scene/forest": "foxglove.SceneUpdate",
                            "/scene/robots": "foxglove.SceneUpdate", "/scene/links": "foxglove.SceneUpdate",
                            "/scene/targets": "foxglove.SceneUpdate", "/log": "foxglove.Log"}.items():
            s = schemas[chans[topic].schema_id]
            assert s.name == name and json.loads(s.data)["title"] == name
        msgs = {}
        for _, channel, message in reader.iter_messages(topics=["/scene/robots", "/scene/forest", "/log"]):
            msgs.setdefault(channel.topic, []).append(json.loads(message.data))  # strict JSON: no NaN tokens
    poses = small_run.by_topic[Poses.TOPIC]
    # one update per pose, plus a recolouring at each informed sample
    assert len(msgs["/scene/robots"]) == len(poses) + len(small_run.by_topic[Informed.TOPIC])
    last = msgs["/scene/robots"][-1]["entities"][0]
    xy = np.array([[s["pose"]["position"]["x"], s["pose"]["position"]["y"]] for s in last["spheres"]])
    np.testing.assert_array_equal(xy, poses[-1].positions)
    forest = small_run.by_topic[Forest.TOPIC][0]
    trees = msgs["/scene/forest"][0]["entities"][0]["cylinders"]
    assert len(trees) == len(forest.radii)
    n_warn = sum(d.status != "optimal" for d in small_run.by_topic[DecisionRecord.TOPIC])
    assert sum(m["level"] == 3 for m in msgs["/log"]) == n_warn  # one WARNING per non-optimal step


def test_robot_colours_follow_transmissions(small_run):
    """The Foxglove robots are orange exactly when informed (independently recomputed)."""
    first = np.full(SMALL.n, np.inf)
    first[0] = 0.0
    for tr in small_run.by_topic[Transmission.TOPIC]:
        first[tr.receiver] = min(first[tr.receiver], tr.t)
    with open(small_run.path, "rb") as f:
        scenes = [(m.log_time / 1e9, json.loads(m.data)) for _, _, m in
                  make_reader(f).iter_messages(topics=["/scene/robots"])]
    last = {t: scene for t, scene in scenes}  # the last update at each instant is what is shown
    assert len(last) == len(small_run.by_topic[Poses.TOPIC])
    for t, scene in last.items():
        orange = np.array([s["color"]["g"] == 0.55 for s in scene["entities"][0]["spheres"]])
        np.testing.assert_array_equal(orange, first <= t)


def test_durability_flush_every_simulated_second(tmp_path):
    """An unclosed logger's file, copied at any moment, holds everything but the last second."""
    config = SMALL
    from tests.logs.synthetic import synthetic_run

    log = McapLogger(tmp_path / "live.mcap", protect_sigint=False)
    checked = 0
    try:
        for rec in synthetic_run(config, seed=5):
            log(rec)
            if isinstance(rec, Poses) and rec.t > 0 and round(rec.t * 10) % 7 == 0:
                snap = tmp_path / f"snap{checked}.mcap"
                shutil.copyfile(log.path, snap)
                got = read_log(snap)
                assert got.recovery.status == "unfinished" and not got.recovery.damaged
                assert got.recovery.last_time >= rec.t - 1.0, (rec.t, got.recovery.describe())
                checked += 1
    finally:
        log.close()
    assert checked >= 5
    chunks = read_log(tmp_path / "live.mcap").recovery.chunks
    assert chunks >= config.duration  # at least one chunk per simulated second


def test_close_is_idempotent_and_context_statuses(tmp_path):
    log = McapLogger(tmp_path / "a.mcap")
    log(RunInfo(kind="network", scenario="x", seed=1, config={}, n=2, policy="p"))
    assert log.close() == log.close() == tmp_path / "a.mcap"
    with pytest.raises(LogError, match="closed"):
        log(Transmission(t=0.1, receiver=1, sender=0))
    assert read_log(tmp_path / "a.mcap").end_status == "incomplete"

    with pytest.raises(KeyboardInterrupt):
        with McapLogger(tmp_path / "b.mcap") as log:
            log(Transmission(t=0.5, receiver=1, sender=0))
            raise KeyboardInterrupt
    got = read_log(tmp_path / "b.mcap")
    assert got.recovery.complete and got.end_status == "interrupted"
    assert got[Transmission] == (Transmission(t=0.5, receiver=1, sender=0),)


def test_writer_rejects_bad_input(tmp_path):
    with pytest.raises(InputError, match="flush_every"):
        McapLogger(tmp_path / "x.mcap", flush_every=0)
    with McapLogger(tmp_path / "y.mcap") as log:
        with pytest.raises(InputError, match="record must be one of"):
            log({"t": 0.0})  # type: ignore[arg-type]
        with pytest.raises(InputError, match=r"Transmission time must be a finite number >= 0 s; got -1\.0"):
            log(Transmission(t=-1.0, receiver=1, sender=0))
        with pytest.raises(InputError, match="level must be one of"):
            log.log_text(0.0, "hi", level="loud")
    with pytest.raises(LogError, match="cannot create log file"):
        McapLogger(tmp_path / "y.mcap" / "inside-a-file.mcap")


def test_non_finite_values_round_trip_as_strict_json():
    rec = DecisionRecord(t=1.0, edges=np.array([[0, 1]]), omega=np.array([np.inf]), status="fallback",
                         slack=math.nan, cost=-math.inf, iterations=0, solve_time=0.0,
                         q=np.array([np.nan, 0.5]), target=np.array([0.5]), informed_bounds=np.array([0.0, np.inf]))
    data = encode_record(rec)
    obj = json.loads(data, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert obj["slack"] == "NaN" and obj["cost"] == "-Infinity" and obj["omega"] == ["Infinity"]
    back = decode_record(DecisionRecord, obj)
    assert math.isnan(back.slack) and back.cost == -math.inf and back.omega[0] == math.inf
    np.testing.assert_array_equal(back.q, rec.q)
    summary = Summary(t=2.0, metrics={"broadcast_time": math.nan, "nested": {"x": [1.0, math.inf]}, "s": "NaNa"})
    back = decode_record(Summary, json.loads(encode_record(summary)))
    assert math.isnan(back.metrics["broadcast_time"]) and back.metrics["nested"]["x"] == [1.0, math.inf]
    assert back.metrics["s"] == "NaNa"


def test_floats_round_trip_bit_for_bit():
    rng = np.random.default_rng(7)
    x = rng.random((50, 2)) * 10.0 ** rng.uniform(-300, 300, size=(50, 2))
    rec = Poses(t=0.1 + 0.2, positions=x, velocities=-x)
    back = decode_record(Poses, json.loads(encode_record(rec)))
    assert back == rec and back.t == 0.1 + 0.2


def test_schemas_declare_every_array_field():
    for cls in RECORD_TYPES.values():
        schema = record_schema(cls)
        for name, dtype in cls.ARRAYS.items():
            assert f"{cls.__name__}.{name}" in ARRAY_SHAPES
            assert "shape" in json.dumps(schema["properties"][name])
    props = record_schema(Informed)["properties"]
    assert props["informed"]["items"]["type"] == "boolean"
    bounds = record_schema(DecisionRecord)["properties"]["informed_bounds"]
    assert {"type": "null"} in bounds["anyOf"]


def test_topic_filter_and_writer_stats(small_run, tmp_path):
    log = read_log(small_run.path, topics=[Transmission.TOPIC])
    assert len(log[Transmission]) == len(small_run.by_topic[Transmission.TOPIC]) and log[Poses] == ()
    assert log.counts[Poses.TOPIC] == len(small_run.by_topic[Poses.TOPIC])  # counted, not decoded
    with pytest.raises(LogError, match="topics must be record topics"):
        read_log(small_run.path, topics=["/nope"])
    stats = small_run.stats
    assert stats.topics[Poses.TOPIC].messages == len(small_run.by_topic[Poses.TOPIC])
    assert stats.file_bytes == small_run.path.stat().st_size and stats.flushes >= SMALL.duration
    lean = write_run(tmp_path / "lean.mcap", foxglove=False)
    assert "/scene/robots" not in read_log(lean.path).counts
    assert lean.path.stat().st_size < small_run.path.stat().st_size


@pytest.fixture
def python_sigint():
    """Python's own SIGINT handler for the test (a test runner may have installed its own,
    which need not raise KeyboardInterrupt), the runner's put back afterwards."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def test_ctrl_c_inside_a_write_is_delivered_after_the_record(tmp_path, python_sigint):
    """A SIGINT that arrives mid-write is held back: the record is complete, then KeyboardInterrupt."""
    log = McapLogger(tmp_path / "sigint.mcap")
    original = log._mcap.add_message

    def interrupted_add_message(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)  # Python would raise at the next bytecode, i.e. right here
        time.sleep(0.05)
        return original(*args, **kwargs)

    log._mcap.add_message = interrupted_add_message
    with pytest.raises(KeyboardInterrupt):
        log(Transmission(t=0.25, receiver=1, sender=0))
    log._mcap.add_message = original
    log.close(status="interrupted")
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored on close
    got = read_log(tmp_path / "sigint.mcap")
    assert got.recovery.complete and got.end_status == "interrupted"
    assert got[Transmission] == (Transmission(t=0.25, receiver=1, sender=0),)
