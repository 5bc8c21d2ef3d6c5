"""Damaged logs: killed writers, truncated and corrupted files, and files that are not logs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from rhcast.logs import LogError, LogNotFoundError, NewerSchemaError, read_log
from rhcast.logs import writer as writer_module
from rhcast.records import RECORD_TYPES, SCHEMA_VERSION, Poses, Transmission
from tests.logs.conftest import write_run
from tests.logs.synthetic import SynthConfig, synthetic_run

ROOT = Path(__file__).resolve().parents[2]


def _chunks(path: Path) -> list[tuple[int, int, int]]:
    """``(offset, length, messages)`` of every chunk, from the mcap library's own index and parser."""
    with open(path, "rb") as f:
        index = make_reader(f).get_summary().chunk_indexes
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    counts = [sum(isinstance(r, Message) for r in breakup_chunk(c)) for c in chunks]
    return [(ci.chunk_start_offset, ci.chunk_length, k) for ci, k in zip(index, counts)]


def _assert_prefix(got, full) -> None:
    """Every topic of ``got`` is a prefix of the same topic of ``full``."""
    for topic in RECORD_TYPES:
        a, b = got[topic], full[topic]
        assert len(a) <= len(b) and all(x == y for x, y in zip(a, b)), topic


@pytest.mark.parametrize("pace", [0.25, 0.0], ids=["paced", "full-speed"])
def test_sigkill_loses_at_most_the_last_simulated_second(tmp_path, pace):
    """Paced: the kill lands while the writer sleeps between records; full speed: anywhere in the loop."""
    out = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "tests.logs.synthetic", str(out), "--n", "10",
                             "--duration", "300", "--seed", "11", "--pace", str(pace)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    reported = 0.0
    deadline = time.monotonic() + 120
    try:
        while reported < 4.25 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            reported = float(line.split()[1])
        assert reported >= 4.25, proc.stderr.read()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL

    got = read_log(out)
    rec = got.recovery
    assert rec.status in ("unfinished", "truncated") and not rec.damaged
    # the child had handed everything up to `reported` to the logger before we killed it
    assert rec.last_time >= reported - 1.0, (reported, rec.describe())
    # what survived is exactly the beginning of the (deterministic) run
    expected: dict[str, list] = {t: [] for t in RECORD_TYPES}
    for r in synthetic_run(SynthConfig(n=10, duration=300), seed=11):
        if getattr(r, "t", 0.0) > rec.last_time + 1.0:
            break
        expected[r.TOPIC].append(r)
    _assert_prefix(got, expected)
    assert got[Poses][-1].t >= reported - 1.0
    assert got.summary is None and got.run is not None and got.forest is not None
    print(f"SIGKILL at reported t = {reported:.2f} s; recovered up to t = {rec.last_time:.2f} s "
          f"({reported - rec.last_time:.2f} s lost); {rec.describe()}")


@pytest.fixture(scope="module")
def longer_run(tmp_path_factory):
    """A 12 s run with small chunks (several per second) so cuts land in many places."""
    return write_run(tmp_path_factory.mktemp("rec") / "run.mcap", SynthConfig(n=10, duration=12.0), seed=4,
                     chunk_size=16 * 1024)


def test_truncated_files_recover_their_readable_prefix(longer_run, tmp_path):
    data = longer_run.path.read_bytes()
    full = read_log(longer_run.path)
    chunks = _chunks(longer_run.path)
    assert len(chunks) >= 12
    mid = chunks[len(chunks) // 2]
    cuts = sorted({20, len(data) // 4, len(data) // 2, mid[0] + int(0.7 * mid[1]), 3 * len(data) // 4,
                   len(data) - 3})
    last = -1.0
    for cut in cuts:
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(data[:cut])
        got = read_log(path)
        rec = got.recovery
        assert rec.status in ("truncated", "unfinished"), (cut, rec.describe())
        assert rec.messages <= full.recovery.messages and rec.file_bytes == cut
        _assert_prefix(got, full)
        t = -1.0 if rec.last_time is None else rec.last_time
        assert t >= last  # more bytes, never less data
        last = t
        if cut == mid[0] + int(0.7 * mid[1]):
            before = sum(k for off, _, k in chunks if off < mid[0])
            assert rec.status == "truncated" and rec.messages >= before and rec.tail_bytes > 0
            assert "truncated" in rec.describe()
    tail = read_log(tmp_path / f"cut{len(data) - 3}.mcap")
    assert tail.recovery.messages == full.recovery.messages  # only the magic was cut
    first = read_log(tmp_path / "cut20.mcap")
    assert first.recovery.messages == 0 and first.counts == {}


def test_cut_inside_a_large_chunk_keeps_its_complete_front(tmp_path):
    """zstd decodes block by block: the complete blocks of a cut chunk still give messages."""
    run = write_run(tmp_path / "big.mcap", SynthConfig(n=25, duration=8.0), seed=2, flush_every=4.0)
    full = read_log(run.path)
    off, length, _ = max(_chunks(run.path), key=lambda c: c[1])
    assert length > 64 * 1024  # several zstd blocks of uncompressed data
    before = sum(k for o, _, k in _chunks(run.path) if o < off)
    path = tmp_path / "cut.mcap"
    path.write_bytes(run.path.read_bytes()[:off + int(0.8 * length)])
    got = read_log(path)
    rec = got.recovery
    assert rec.status == "truncated" and rec.tail_messages > 0
    assert rec.messages == before + rec.tail_messages
    assert rec.tail_seconds_lost is not None and rec.tail_seconds_lost > 0
    assert "cut chunk" in rec.describe()
    _assert_prefix(got, full)


@pytest.mark.parametrize("where", ["data", "header"])
def test_a_corrupted_chunk_is_skipped_and_reading_continues(longer_run, tmp_path, where):
    data = bytearray(longer_run.path.read_bytes())
    full = read_log(longer_run.path)
    chunks = _chunks(longer_run.path)
    k = len(chunks) // 3
    off, length, lost = chunks[k]
    if where == "data":
        for i in range(off + length // 2, off + length // 2 + 32):
            data[i] ^= 0xFF
    else:  # the record length: the reader must find the next chunk by itself
        data[off + 1:off + 9] = (2**62).to_bytes(8, "little")
    path = tmp_path / f"bad-{where}.mcap"
    path.write_bytes(bytes(data))
    got = read_log(path)
    rec = got.recovery
    assert len(rec.damaged) == 1 and rec.damaged[0].offset == off, rec.describe()
    assert not rec.complete
    assert rec.messages == full.recovery.messages - lost
    if where == "data":
        assert rec.status == "complete" and rec.damaged[0].length == length
        assert rec.damaged[0].messages_lost == lost  # from the message index after the chunk
        assert rec.damaged[0].t_start is not None and rec.seconds_lost >= 0
        assert rec.damaged[0].reason in ("CRC mismatch",) or rec.damaged[0].reason.startswith("zstd")
    assert "skipped a damaged chunk" in rec.describe()
    # everything outside the damaged chunk is intact: records from later chunks are there
    assert got[Poses][-1] == full[Poses][-1] and got.summary == full.summary
    assert len(got[Poses]) < len(full[Poses]) or len(got[Transmission]) < len(full[Transmission]) \
        or sum(got.counts.values()) < sum(full.counts.values())


def test_missing_empty_and_non_mcap_files(tmp_path):
    with pytest.raises(LogNotFoundError, match="does not exist"):
        read_log(tmp_path / "nope.mcap")
    with pytest.raises(FileNotFoundError):  # also a FileNotFoundError
        read_log(tmp_path / "nope.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(LogError, match=r"is empty \(0 bytes\)"):
        read_log(tmp_path / "empty.mcap")
    (tmp_path / "text.mcap").write_text("time,x\n0,1\n")
    with pytest.raises(LogError, match="is not an MCAP file: it starts with b'time,x"):
        read_log(tmp_path / "text.mcap")
    (tmp_path / "magic.mcap").write_bytes(b"\x89MCA")
    with pytest.raises(LogError, match="inside the MCAP magic"):
        read_log(tmp_path / "magic.mcap")
    with pytest.raises(LogError, match="is a directory"):
        read_log(tmp_path)


def test_newer_schema_version_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(writer_module, "SCHEMA_VERSION", SCHEMA_VERSION + 1)
    run = write_run(tmp_path / "future.mcap", SynthConfig(n=4, duration=1.0))
    monkeypatch.undo()
    with pytest.raises(NewerSchemaError) as info:
        read_log(run.path)
    msg = str(info.value)
    assert f"schema version {SCHEMA_VERSION + 1}" in msg and f"up to version {SCHEMA_VERSION}" in msg
    assert info.value.file_version == SCHEMA_VERSION + 1 and info.value.supported_version == SCHEMA_VERSION
