"""What the MCAP logger records about the run's environment and about its own work, on the
cases a mutation run found unpinned: each value against its definition computed here."""

from __future__ import annotations

import datetime as dt
import json
import importlib.metadata
import platform
import shlex
import sys

import numpy as np
import orjson
import pytest

import rhcast
from rhcast.logs import codec, read_log
from rhcast.logs.writer import METADATA_END, PACKAGES, McapLogger, _package_version, run_environment
from rhcast.records import SCHEMA_VERSION, Informed, Poses, RunInfo, Summary, Transmission


def _version(name: str) -> str:
    if name == "rhcast":
        return rhcast.__version__
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def test_the_run_environment_holds_each_fact_under_its_name():
    before = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    env = run_environment("rhcast run forest-formation --seed 3")
    after = dt.datetime.now(dt.timezone.utc)
    assert set(env) == {"schema_version", "rhcast_version", "versions", "python", "platform", "command_line",
                        "git_describe", "created_utc"}
    assert env["schema_version"] == SCHEMA_VERSION
    assert env["rhcast_version"] == rhcast.__version__
    assert env["versions"] == {name: _version(name) for name in PACKAGES}
    assert env["python"] == platform.python_version()
    assert env["platform"] == platform.platform()
    assert env["command_line"] == "rhcast run forest-formation --seed 3"
    assert env["git_describe"] is None or isinstance(env["git_describe"], str)
    created = dt.datetime.fromisoformat(env["created_utc"])
    assert created.utcoffset() == dt.timedelta(0) and before <= created <= after
    assert run_environment()["command_line"] == shlex.join(sys.argv)


def test_package_versions_name_rhcast_itself_and_missing_packages():
    assert _package_version("rhcast") == rhcast.__version__
    assert _package_version("numpy") == importlib.metadata.version("numpy")
    assert _package_version("surely-no-such-package-rhcast") == "not installed"


def test_the_environment_reaches_the_log(tmp_path):
    path = tmp_path / "env.mcap"
    with McapLogger(path, command_line="rhcast test") as log:
        log(RunInfo(kind="network", scenario="s", seed=1, config={}, n=2, policy="rhc"))
    env = read_log(path).environment
    assert env["command_line"] == "rhcast test" and env["rhcast_version"] == rhcast.__version__
    assert env["versions"] == {name: _version(name) for name in PACKAGES}


def test_stats_count_messages_bytes_and_time_per_topic(tmp_path):
    path = tmp_path / "stats.mcap"
    records = [Transmission(t=0.5, receiver=1, sender=0), Informed(t=1.0, informed=np.array([True, True])),
               Transmission(t=1.25, receiver=2, sender=1)]
    log = McapLogger(path, foxglove=False)
    for r in records:
        log(r)
    st = log.stats()
    assert set(st.topics) == {Transmission.TOPIC, Informed.TOPIC}
    for topic in st.topics:
        mine = [r for r in records if r.TOPIC == topic]
        assert st.topics[topic].messages == len(mine)
        assert st.topics[topic].json_bytes == sum(len(codec.encode_record(r)) for r in mine)
        assert isinstance(st.topics[topic].seconds, float) and st.topics[topic].seconds > 0.0
    assert st.last_time == 1.25
    assert isinstance(st.flush_seconds, float) and st.flush_seconds >= 0.0
    log.close()
    st = log.stats()
    assert st.file_bytes == path.stat().st_size
    assert st.last_time == 1.25


@pytest.mark.parametrize(("summary", "status", "expected"), [
    (False, None, "incomplete"), (True, None, "complete"), (True, "interrupted", "interrupted")])
def test_the_end_metadata_holds_the_status_and_the_last_time(tmp_path, summary, status, expected):
    path = tmp_path / "t.mcap"
    log = McapLogger(path, foxglove=False)
    log(Transmission(t=2.5, receiver=1, sender=0))
    if summary:
        log(Summary(t=3.0, metrics={"n": 1}))
    log.close(status=status)
    got = read_log(path)
    assert got[Transmission] == (Transmission(t=2.5, receiver=1, sender=0),)
    assert got.end_status == expected
    assert float(got.metadata[METADATA_END]["t_end"]) == (3.0 if summary else 2.5)


def _log_lines(path):
    """``(level, message)`` of every ``/log`` message, read with the mcap library itself."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(orjson.loads(m.data)["level"], orjson.loads(m.data)["message"])
                for _, _, m in make_reader(f).iter_messages(topics=["/log"])]


@pytest.mark.parametrize(("summary", "status", "level"), [(True, None, 2), (False, None, 3), (True, "interrupted", 3)])
def test_closing_says_how_the_run_ended_in_the_metadata_and_on_the_log_channel(tmp_path, summary, status, level):
    # foxglove.Log levels: 1 debug, 2 info, 3 warning (the schema's numbers)
    path = tmp_path / "end.mcap"
    log = McapLogger(path, fsync=True)  # fsync: the file is synced at the close
    log(RunInfo(kind="network", scenario="s", seed=1, config={}, n=2, policy="rhc"))  # flushed at once
    log(Transmission(t=0.5, receiver=1, sender=0))
    if summary:
        log(Summary(t=1.0, metrics={}))
    before = log.stats()
    log.close(status=status)
    after = log.stats()
    end = read_log(path).metadata[METADATA_END]
    expected = status or ("complete" if summary else "incomplete")
    assert end["status"] == expected
    assert end["summary"] == ("true" if summary else "false")
    counts = json.loads(end["messages"])
    assert counts[Transmission.TOPIC] == 1 and counts[RunInfo.TOPIC] == 1
    assert counts == {t: s.messages for t, s in after.topics.items()}
    assert _log_lines(path)[-1] == (level, f"log closed: {expected}")
    # derived Foxglove topics cost no time of their own (it is counted on their record's topic)
    assert after.topics["/log"].seconds == 0.0 and after.topics[RunInfo.TOPIC].seconds > 0.0
    assert before.flushes >= 1 and before.flush_seconds > 0.0
    assert before.flush_seconds < after.flush_seconds < before.flush_seconds + 60.0


def test_the_run_message_itself_carries_the_environment(tmp_path):
    # (the reader falls back to the file's metadata; the message must carry it too, for
    # tools that read only the channel)
    from mcap.reader import make_reader

    path = tmp_path / "run.mcap"
    with McapLogger(path, foxglove=False, command_line="rhcast x") as log:
        log(RunInfo(kind="network", scenario="s", seed=1, config={}, n=2, policy="rhc"))
    with open(path, "rb") as f:
        (msg,) = [orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[RunInfo.TOPIC])]
    assert msg["environment"]["command_line"] == "rhcast x"
    assert msg["environment"]["versions"] == {name: _version(name) for name in PACKAGES}


def test_time_per_topic_and_flush_time_accumulate_and_stay_small(tmp_path):
    log = McapLogger(tmp_path / "acc.mcap", foxglove=False, flush_every=0.25)
    assert log.stats().flush_seconds == 0.0 and log.stats().flushes == 0
    log(Transmission(t=0.5, receiver=1, sender=0))  # a flush: 0.5 s have passed
    s1 = log.stats()
    log(Transmission(t=1.0, receiver=2, sender=1))  # and another
    s2 = log.stats()
    t1, t2 = s1.topics[Transmission.TOPIC].seconds, s2.topics[Transmission.TOPIC].seconds
    assert 0.0 < t1 < t2 < 1.0  # microseconds each, added up
    assert s1.flushes == 1 and s2.flushes == 2
    assert 0.0 < s1.flush_seconds < s2.flush_seconds < 10.0
    log.close()


def test_an_exception_in_the_with_block_is_the_end_status(tmp_path):
    path = tmp_path / "fail.mcap"
    with pytest.raises(ValueError):
        with McapLogger(path, foxglove=False) as log:
            log(Transmission(t=0.5, receiver=1, sender=0))
            raise ValueError("boom")
    assert read_log(path).end_status == "failed: ValueError"


@pytest.mark.parametrize("fsync", [None, False, True])
def test_fsync_is_called_at_every_flush_and_at_the_close_only_when_asked(tmp_path, monkeypatch, fsync):
    import rhcast.logs.writer as writer

    calls = []
    monkeypatch.setattr(writer.os, "fsync", lambda fd: calls.append(fd))
    options = {} if fsync is None else {"fsync": fsync}  # None: the default, off
    log = McapLogger(tmp_path / "sync.mcap", foxglove=False, **options)
    log(RunInfo(kind="network", scenario="s", seed=1, config={}, n=2, policy="rhc"))  # flushed at once
    log.close()
    assert len(calls) == (2 if fsync else 0)


def test_without_a_robot_radius_the_scenes_draw_robots_of_0_3_m(tmp_path):
    # the documented fallback when the caller does not say (the replay's too: docs/logs.md)
    from mcap.reader import make_reader

    from rhcast.logs import foxglove as fx

    path = tmp_path / "r.mcap"
    P = np.array([[1.0, 2.0], [3.0, 4.0]])
    with McapLogger(path) as log:
        log(Poses(t=0.0, positions=P, velocities=np.zeros((2, 2))))
    with open(path, "rb") as f:
        (scene,) = [orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/scene/robots"])]
    assert scene == orjson.loads(codec.encode_json(fx.robots_scene(0.0, P, None, 0.3), exact=False))


def test_a_file_that_cannot_be_created_is_named_with_the_reason_only(tmp_path):
    (tmp_path / "plain").write_text("not a folder")
    from rhcast.logs import LogError

    with pytest.raises(LogError) as err:
        McapLogger(tmp_path / "plain" / "x.mcap")
    msg = str(err.value)
    assert msg.startswith(f"cannot create log file {tmp_path / 'plain' / 'x.mcap'}: ") and "[Errno" not in msg


def test_repr_and_a_flush_on_demand(tmp_path):
    path = tmp_path / "f.mcap"
    log = McapLogger(path, foxglove=False, flush_every=1e9)
    log(Transmission(t=0.5, receiver=1, sender=0))
    assert repr(log) == f"McapLogger({str(path)!r}, open, t=0.5 s)"
    before = log.stats().flushes
    log.flush()  # the record is in the file now: an unfinished log shows it
    assert log.stats().flushes == before + 1
    assert read_log(path)[Transmission] == (Transmission(t=0.5, receiver=1, sender=0),)
    log.close()
    assert repr(log) == f"McapLogger({str(path)!r}, closed)"
    log.flush()  # no-op once closed
    assert log.stats().flushes == before + 1


@pytest.fixture
def own_sigint():
    """A SIGINT handler of the test's own that records its calls, the runner's put back after."""
    import signal

    calls = []
    before = signal.signal(signal.SIGINT, lambda signum, frame: calls.append((signum, frame)))
    yield calls
    signal.signal(signal.SIGINT, before)


def test_a_sigint_outside_a_write_goes_to_the_previous_handler_at_once(tmp_path, own_sigint):
    import os
    import signal

    log = McapLogger(tmp_path / "s.mcap", foxglove=False)
    os.kill(os.getpid(), signal.SIGINT)
    assert [c[0] for c in own_sigint] == [signal.SIGINT] and own_sigint[0][1] is not None  # with its frame
    log.close()


def test_an_ignored_sigint_stays_ignored_while_logging(tmp_path):
    import os
    import signal

    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        log = McapLogger(tmp_path / "i.mcap", foxglove=False)
        os.kill(os.getpid(), signal.SIGINT)  # nothing happens: the previous handler ignored it
        log(Transmission(t=0.5, receiver=1, sender=0))
        log.close()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)
