"""What ``read_log`` reports, on files written here with the ``mcap`` library directly, so
that each check of the reader can be met alone: the schema version stated in one place only,
messages that do not decode, messages on channels nobody defined, a run message lost with its
metadata kept, the environment from the message or from the file's metadata, and the times."""

from __future__ import annotations

import json

import orjson
import pytest
from mcap.writer import Writer

from rhcast.logs import NewerSchemaError, read_log
from rhcast.logs.codec import encode_record
from rhcast.logs.schemas import record_schema_bytes, schema_name
from rhcast.logs.writer import METADATA_CHANNELS, METADATA_RHCAST, METADATA_RUN
from rhcast.records import RECORD_TYPES, SCHEMA_VERSION, RunInfo, Transmission

RUN = RunInfo(kind="network", scenario="crafted", seed=4, config={"x": 1}, n=3, policy="rhc")


def _craft(path, messages, *, channel_version=SCHEMA_VERSION, env=None, run_meta=None, orphan=None, table=None,
           skip=()):
    """A file with one channel per record topic (``channel_version`` in their metadata),
    ``messages`` as ``(record or (topic, raw bytes), t)``, the ``rhcast`` metadata ``env``
    (values JSON-encoded unless strings) and the ``rhcast.run`` metadata ``run_meta``;
    ``orphan``: a number of messages on a channel id that no channel record defines;
    ``table``: the channel table metadata to write, ``{id: (topic, schema)}``; ``skip``: record
    topics that get no channel record."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        ids = {}
        for topic, cls in RECORD_TYPES.items():
            if topic in skip:
                continue
            sid = w.register_schema(schema_name(cls), "jsonschema", record_schema_bytes(cls))
            ids[topic] = w.register_channel(topic, "json", sid, {"rhcast.record": cls.__name__,
                                                                 "rhcast.schema_version": str(channel_version)})
        if env is not None:
            w.add_metadata(METADATA_RHCAST, {k: v if isinstance(v, str) else json.dumps(v) for k, v in env.items()})
        if run_meta is not None:
            w.add_metadata(METADATA_RUN, run_meta)
        if table is not None:
            w.add_metadata(METADATA_CHANNELS, {topic: json.dumps({"id": cid, "schema": schema, "encoding": "json"})
                                               for cid, (topic, schema) in table.items()})
        for item, t in messages:
            topic, data = (item.TOPIC, encode_record(item)) if not isinstance(item, tuple) else item
            ns = round(t * 1e9)
            w.add_message(ids.get(topic, 999), log_time=ns, data=data, publish_time=ns)
        for k in range(orphan or 0):
            w.add_message(999, log_time=round((5.0 + k) * 1e9), data=b"{}", publish_time=0)
        w.finish()
    return path


def _run_bytes(**changes) -> bytes:
    obj = orjson.loads(encode_record(RUN))
    obj.update(changes)
    return orjson.dumps(obj)


def test_path_schemas_times_and_counts(tmp_path):
    msgs = [(RUN, 0.0), (Transmission(t=0.25, receiver=1, sender=0), 0.25),
            (Transmission(t=3.0, receiver=2, sender=1), 3.0)]
    path = _craft(tmp_path / "a.mcap", msgs)
    got = read_log(path)
    assert got.path == path
    assert got.schemas == {topic: schema_name(cls) for topic, cls in RECORD_TYPES.items()}
    assert got.start_time == 0.0 and got.end_time == 3.0 and got.recovery.last_time == 3.0
    assert got.counts == {RunInfo.TOPIC: 1, Transmission.TOPIC: 2}
    assert got.recovery.messages_expected == 3 and got.recovery.notes == ()
    assert got.run == RUN


def test_a_late_start_time_is_the_first_messages(tmp_path):
    path = _craft(tmp_path / "b.mcap", [(Transmission(t=1.5, receiver=1, sender=0), 1.5),
                                        (Transmission(t=2.75, receiver=2, sender=0), 2.75)])
    got = read_log(path)
    assert got.start_time == 1.5 and got.end_time == 2.75 and got.duration == 1.25


@pytest.mark.parametrize("where", ["channel", "message", "metadata"])
def test_a_newer_schema_version_in_one_place_is_refused(tmp_path, where):
    newer = SCHEMA_VERSION + 1
    if where == "channel":
        path = _craft(tmp_path / "c.mcap", [(RUN, 0.0)], channel_version=newer)
    elif where == "metadata":
        path = _craft(tmp_path / "c.mcap", [(RUN, 0.0)], env={"schema_version": newer})
    else:
        path = _craft(tmp_path / "c.mcap", [((RunInfo.TOPIC, _run_bytes(schema_version=newer)), 0.0)])
    with pytest.raises(NewerSchemaError, match=rf"^{path} was written with record schema version {newer}; "):
        read_log(path)


def test_the_schema_version_comes_from_the_metadata_or_else_the_run(tmp_path):
    got = read_log(_craft(tmp_path / "d.mcap", [(RUN, 0.0)], env={"schema_version": SCHEMA_VERSION - 1}))
    assert got.schema_version == SCHEMA_VERSION - 1  # the metadata's, not the run's
    older = RunInfo(**{**RUN.__dict__, "schema_version": SCHEMA_VERSION - 1}) if SCHEMA_VERSION > 1 else RUN
    got = read_log(_craft(tmp_path / "e.mcap", [(older, 0.0)]))
    assert got.schema_version == older.schema_version


def test_messages_that_do_not_decode_are_skipped_with_a_note_naming_the_first(tmp_path):
    msgs = [(RUN, 0.0), ((Transmission.TOPIC, b"{not json"), 0.5),
            ((Transmission.TOPIC, b'{"t": 1.0, "receiver": 1}'), 1.0),
            (Transmission(t=1.5, receiver=2, sender=0), 1.5)]
    got = read_log(_craft(tmp_path / "f.mcap", msgs))
    assert got[Transmission] == (Transmission(t=1.5, receiver=2, sender=0),)
    assert got.counts[Transmission.TOPIC] == 3
    (note,) = got.recovery.notes
    assert note.startswith(f"2 messages could not be decoded ({Transmission.TOPIC}: JSONDecodeError: ")


def test_messages_on_undefined_channels_are_counted_in_a_note(tmp_path):
    got = read_log(_craft(tmp_path / "g.mcap", [(RUN, 0.0)], orphan=3))
    assert "3 messages on channels whose definition was lost were skipped" in got.recovery.notes
    assert got.end_time == 0.0  # skipped messages set no time


def test_a_lost_run_message_is_rebuilt_from_the_metadata(tmp_path):
    meta = {"kind": RUN.kind, "scenario": RUN.scenario, "seed": str(RUN.seed), "n": str(RUN.n),
            "policy": RUN.policy, "schema_version": str(SCHEMA_VERSION), "config": json.dumps(RUN.config)}
    path = _craft(tmp_path / "h.mcap", [(Transmission(t=0.5, receiver=1, sender=0), 0.5)], run_meta=meta)
    got = read_log(path)
    assert got.run == RUN
    assert "run info rebuilt from the file's metadata (its message was lost)" in got.recovery.notes
    got = read_log(path, topics=[Transmission.TOPIC])  # the run not asked for: not rebuilt
    assert got.run is None and got.recovery.notes == ()
    assert read_log(path, topics=[RunInfo.TOPIC]).run == RUN  # asked for by name: rebuilt
    broken = _craft(tmp_path / "i.mcap", [], run_meta={**meta, "seed": "four"})
    assert read_log(broken).run is None and read_log(broken).recovery.notes == ()


def test_the_environment_from_the_run_message_wins_over_the_metadata(tmp_path):
    env_msg = {"command_line": "from the message", "versions": {"numpy": "1"}}
    env_meta = {"command_line": "from the metadata", "versions": {"numpy": "2"}, "python": "3.11"}
    msgs = [((RunInfo.TOPIC, _run_bytes(environment=env_msg)), 0.0)]
    got = read_log(_craft(tmp_path / "j.mcap", msgs, env=env_meta))
    assert got.environment == env_msg
    assert got.run == RUN  # the environment is not part of the record
    got = read_log(_craft(tmp_path / "k.mcap", [(RUN, 0.0)], env=env_meta))
    assert got.environment == env_meta  # strings as they are, the rest parsed back from JSON


def test_strings_of_the_metadata_environment_stay_strings(tmp_path):
    # the writer stores strings as they are: a Python version or an all-digit git hash that
    # looks like a number is still a string; only the non-string entries are JSON
    env = {"python": "3.11", "git_describe": "1234567", "command_line": "7", "schema_version": SCHEMA_VERSION,
           "versions": {"numpy": "2.4"}}
    got = read_log(_craft(tmp_path / "l.mcap", [(RUN, 0.0)], env=env))
    assert got.environment == env
    got = read_log(_craft(tmp_path / "m.mcap", [(RUN, 0.0)], env={**env, "git_describe": None}))
    assert got.environment["git_describe"] is None


def test_without_any_environment_it_is_empty_and_a_cut_file_expects_no_count(tmp_path):
    path = _craft(tmp_path / "n.mcap", [(Transmission(t=0.5, receiver=1, sender=0), 0.5)])
    got = read_log(path)
    assert got.environment == {} and got.recovery.messages_expected == 1
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 40])  # the summary and footer gone: no statistics to trust
    got = read_log(cut)
    assert got[Transmission] == (Transmission(t=0.5, receiver=1, sender=0),)
    assert got.recovery.messages_expected is None


def test_channels_lost_with_their_chunk_are_named_by_the_writers_table(tmp_path):
    # the channel record of the transmissions is missing; the table in the metadata names it
    msgs = [(RUN, 0.0), (Transmission(t=0.5, receiver=1, sender=0), 0.5)]
    path = _craft(tmp_path / "o.mcap", msgs, skip=(Transmission.TOPIC,),
                  table={999: (Transmission.TOPIC, "from-the-table")})
    got = read_log(path)
    assert got[Transmission] == (Transmission(t=0.5, receiver=1, sender=0),)
    assert got.schemas[Transmission.TOPIC] == "from-the-table"
    assert got.recovery.notes == ()
