"""The MCAP file the logger writes, read with the ``mcap`` library itself (not rhcast's reader):
header, schemas and channels, metadata, message times and sequence numbers, chunks and their
compression, flushes, the ``/log`` channel, and the logger's input checks."""

from __future__ import annotations

import json
import math

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader

import rhcast
from rhcast.errors import InputError
from rhcast.logs import LogError
from rhcast.logs.writer import METADATA_CHANNELS, METADATA_RHCAST, McapLogger
from rhcast.records import RECORD_TYPES, SCHEMA_VERSION, Informed, Poses, RunInfo, Transmission


def _open(path):
    f = open(path, "rb")  # noqa: SIM115 - closed by the caller
    return f, make_reader(f)


def _records(n: int = 12):
    """Records every 0.25 s, of three kinds (no Foxglove-deriving state needed)."""
    out = []
    for k in range(n):
        t = 0.25 * (k + 1)
        out.append(Transmission(t=t, receiver=k + 1, sender=k) if k % 2 else
                   Informed(t=t, informed=np.arange(3) <= k))
    return out


def test_header_schemas_channels_and_metadata(tmp_path):
    path = tmp_path / "a.mcap"
    with McapLogger(path, command_line="rhcast test") as log:
        for r in _records(4):
            log(r)
    f, reader = _open(path)
    with f:
        header = reader.get_header()
        assert header.profile == ""
        assert header.library.startswith(f"rhcast/{rhcast.__version__}; ")
        summary = reader.get_summary()
        by_topic = {c.topic: c for c in summary.channels.values()}
        for topic, cls in RECORD_TYPES.items():
            ch = by_topic[topic]
            assert ch.message_encoding == "json"
            assert ch.metadata == {"rhcast.record": cls.__name__, "rhcast.schema_version": str(SCHEMA_VERSION)}
            assert summary.schemas[ch.schema_id].encoding == "jsonschema"
        foxglove = [c for t, c in by_topic.items() if t not in RECORD_TYPES]
        assert {"/log", "/tf"} <= {c.topic for c in foxglove}
        assert all(c.message_encoding == "json" and summary.schemas[c.schema_id].encoding == "jsonschema"
                   for c in foxglove)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    env = meta[METADATA_RHCAST]
    assert env["command_line"] == "rhcast test"  # strings as they are, the rest as JSON
    assert json.loads(env["schema_version"]) == SCHEMA_VERSION
    assert json.loads(env["versions"])["rhcast"] == rhcast.__version__
    table = {t: json.loads(v) for t, v in meta[METADATA_CHANNELS].items()}
    assert set(table) == set(by_topic)
    for topic, entry in table.items():
        ch = by_topic[topic]
        assert entry == {"id": ch.id, "schema": summary.schemas[ch.schema_id].name, "encoding": "json"}


def test_message_times_and_sequence_numbers(tmp_path):
    path = tmp_path / "b.mcap"
    records = _records(10)
    with McapLogger(path, foxglove=False) as log:
        for r in records:
            log(r)
    f, reader = _open(path)
    with f:
        got = [(c.topic, m.log_time, m.publish_time, m.sequence, orjson.loads(m.data)["t"])
               for _, c, m in reader.iter_messages(log_time_order=False)]
    for topic in (Transmission.TOPIC, Informed.TOPIC):
        mine = [g for g in got if g[0] == topic]
        assert [g[3] for g in mine] == list(range(len(mine)))  # per channel, from 0
        assert all(g[1] == g[2] == round(g[4] * 1e9) for g in mine)
    assert [g[4] for g in got] == [r.t for r in records]


def test_chunks_are_zstd_compressed_and_the_chunk_size_is_honoured(tmp_path):
    sizes = {}
    for size in (1 << 20, 256):
        path = tmp_path / f"c{size}.mcap"
        with McapLogger(path, foxglove=False, chunk_size=size, flush_every=1e9) as log:
            for k in range(40):
                log(Poses(t=0.1 * k, positions=np.full((5, 2), float(k)), velocities=np.zeros((5, 2))))
        f, reader = _open(path)
        with f:
            idx = reader.get_summary().chunk_indexes
        assert idx and all(c.compression == "zstd" for c in idx)
        sizes[size] = len(idx)
    assert sizes[256] > 5 * sizes[1 << 20]  # small chunks: many of them


@pytest.mark.parametrize("every", [0.5, 1.0])
def test_a_flush_whenever_flush_every_seconds_have_passed(tmp_path, every):
    records = _records(12)  # t = 0.25 .. 3.0
    log = McapLogger(tmp_path / "d.mcap", foxglove=False, flush_every=every)
    last, expected = 0.0, 0
    for r in records:
        log(r)
        if r.t - last >= every:  # the rule, written out: a flush once flush_every has passed
            expected, last = expected + 1, r.t
    assert log.stats().flushes == expected
    log(RunInfo(kind="network", scenario="s", seed=0, config={}, n=3, policy="rhc"))  # always flushed
    assert log.stats().flushes == expected + 1
    log.close()


def test_log_text_lines(tmp_path):
    path = tmp_path / "e.mcap"
    log = McapLogger(path)
    log.log_text(1.5, "hello", level="warning", name="tester")
    log.log_text(-2.0, "before the start")  # written at t = 0
    with pytest.raises(InputError, match=r"level must be one of \['debug', 'info', 'warning', 'error', 'fatal'\]; "
                                         r"got 'loud'"):
        log.log_text(0.0, "x", level="loud")
    log.close()
    with pytest.raises(LogError, match=r"the logger of .*e\.mcap is closed"):
        log.log_text(0.0, "late")
    f, reader = _open(path)
    with f:
        lines = [(m.log_time, orjson.loads(m.data)) for _, _, m in reader.iter_messages(topics=["/log"])]
    texts = [(t, d["message"], d["level"], d["name"]) for t, d in lines]
    assert (1_500_000_000, "hello", 3, "tester") in texts
    assert (0, "before the start", 2, "rhcast") in texts
    quiet = tmp_path / "f.mcap"
    with McapLogger(quiet, foxglove=False) as log:
        log.log_text(1.0, "nobody hears this")
    f, reader = _open(quiet)
    with f:
        assert list(reader.iter_messages(topics=["/log"])) == []


def test_records_are_checked(tmp_path):
    log = McapLogger(tmp_path / "g.mcap", foxglove=False)
    with pytest.raises(InputError, match=r"^record must be one of rhcast.records \['DecisionRecord', .*got dict$"):
        log({"t": 0.0})
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(InputError, match=r"^Transmission time must be a finite number >= 0 s; got "):
            log(Transmission(t=bad, receiver=1, sender=0))
    log.close()
    with pytest.raises(LogError, match=r"is closed; records can no longer be written"):
        log(Transmission(t=1.0, receiver=1, sender=0))


@pytest.mark.parametrize("field", ["flush_every", "chunk_size", "robot_radius"])
@pytest.mark.parametrize("value", [0, -1.0, math.nan, "1"])
def test_options_must_be_positive_numbers(tmp_path, field, value):
    with pytest.raises(InputError, match=rf"^{field} must be a positive number; got {value!r}$"):
        McapLogger(tmp_path / "h.mcap", **{field: value})


def test_the_folder_is_created_and_an_impossible_path_is_a_log_error(tmp_path):
    path = tmp_path / "new" / "deeper" / "i.mcap"
    McapLogger(path, foxglove=False).close()
    assert path.is_file()
    (tmp_path / "plain").write_text("a file, not a folder")
    with pytest.raises(LogError, match=r"^cannot create log file .*plain/j\.mcap: "):
        McapLogger(tmp_path / "plain" / "j.mcap")
