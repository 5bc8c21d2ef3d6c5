"""Reading rhcast MCAP logs back into records, recovering whatever survives damage.

:func:`read_log` reads a file sequentially, record by record, instead of trusting its index,
so that it also reads files that were never finished (the writer was killed: no summary
section, no footer), files cut at any byte (the readable prefix, including the complete
messages of a half-written last chunk), and files with a corrupted chunk (bad CRC, zstd
error, impossible lengths: the chunk is skipped, reading resumes at the next chunk, and the
report says how many bytes, seconds and, when the message index survived, messages were
lost). It refuses, with a :class:`~rhcast.logs.LogError`, only what is not an rhcast log at
all: a missing or empty file, a file without the MCAP magic, or a log written with a newer
record schema than this rhcast understands.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any, Iterable, Mapping

import orjson
import zstandard

from rhcast.logs.codec import decode_record
from rhcast.logs.errors import LogError, LogNotFoundError, NewerSchemaError
from rhcast.logs.schemas import ENVIRONMENT_KEY
from rhcast.logs.writer import METADATA_CHANNELS, METADATA_END, METADATA_RHCAST, METADATA_RUN
from rhcast.records import RECORD_TYPES, SCHEMA_VERSION, Forest, Record, RunInfo, Summary

__all__ = ["read_log", "LogContents", "Recovery", "DamagedChunk", "MAGIC"]

#: The eight bytes every MCAP file starts (and, when finished, ends) with.
MAGIC = b"\x89MCAP0\r\n"

_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _MESSAGE_INDEX = 1, 2, 3, 4, 5, 6, 7
_STATISTICS, _METADATA, _DATA_END = 0x0B, 0x0C, 0x0F
_KNOWN_OPCODES = frozenset(range(0x01, 0x10))
_MAX_CHUNK = 1 << 31  # refuse to inflate a (corrupted) size beyond 2 GiB
_RESYNC_PATTERNS = (b"\x04\x00\x00\x00zstd", b"\x03\x00\x00\x00lz4")
_CHUNK_FIXED = 8 + 8 + 8 + 4  # start, end, uncompressed size, crc


class _Bad(Exception):
    """A record whose content cannot be parsed (internal)."""


@dataclass(frozen=True)
class DamagedChunk:
    """A stretch of the file that could not be read and was skipped.

    Attributes:
        offset: byte offset where the damage starts.
        length: bytes skipped.
        reason: what was wrong (``"CRC mismatch"``, ``"zstd: ..."``, ...).
        t_start: first message time of the chunk (from its header, s), if readable.
        t_end: last message time of the chunk, s, if readable.
        messages_lost: messages it held (from the message index after it), if known.
    """

    offset: int
    length: int
    reason: str
    t_start: float | None = None
    t_end: float | None = None
    messages_lost: int | None = None


@dataclass(frozen=True)
class Recovery:
    """How much of a log file was read.

    Attributes:
        status: ``"complete"`` (finished file, footer reached, no damage), ``"unfinished"``
            (no summary section or footer, the data ends on a record boundary: the writer
            was killed or is still running), or ``"truncated"`` (the file ends inside a record).
        file_bytes: size of the file.
        messages: messages recovered (all channels).
        chunks: chunks read in full.
        damaged: stretches skipped in the middle of the file.
        tail_bytes: bytes at the end that could not be used (a cut record).
        tail_messages: messages recovered from a cut last chunk (included in ``messages``).
        tail_seconds_lost: simulated seconds covered by the cut chunk after its last
            recovered message (from the chunk header), if known.
        last_time: simulated time of the last recovered message, s.
        messages_expected: message count stored in a finished file's statistics, if any.
        notes: other remarks (undecodable messages, run info rebuilt from metadata, ...).
    """

    status: str
    file_bytes: int
    messages: int
    chunks: int
    damaged: tuple[DamagedChunk, ...] = ()
    tail_bytes: int = 0
    tail_messages: int = 0
    tail_seconds_lost: float | None = None
    last_time: float | None = None
    messages_expected: int | None = None
    notes: tuple[str, ...] = ()

    @property
    def complete(self) -> bool:
        """True for a finished file read without any loss."""
        return self.status == "complete" and not self.damaged

    @property
    def bytes_lost(self) -> int:
        """Bytes that could not be read (skipped stretches and the cut tail)."""
        return sum(d.length for d in self.damaged) + self.tail_bytes

    @property
    def seconds_lost(self) -> float:
        """Simulated seconds known to be lost (skipped chunks' spans, the cut chunk's rest)."""
        spans = sum((d.t_end - d.t_start) for d in self.damaged if d.t_start is not None and d.t_end is not None)
        return spans + (self.tail_seconds_lost or 0.0)

    def describe(self) -> str:
        """One paragraph for people: what was read and what was lost."""
        upto = "" if self.last_time is None else f", up to t = {self.last_time:.3f} s"
        if self.status == "complete":
            text = f"complete: {self.messages} messages in {self.chunks} chunks{upto}"
        elif self.status == "unfinished":
            text = (f"unfinished (no summary section: the writer was stopped before closing the file): "
                    f"recovered {self.messages} messages from {self.chunks} chunks{upto}")
        else:
            text = (f"truncated: the file ends inside a record ({self.tail_bytes} of {self.file_bytes} bytes "
                    f"unusable); recovered {self.messages} messages from {self.chunks} chunks")
            if self.tail_messages:
                text += f" and {self.tail_messages} from the cut chunk"
            text += upto
            if self.tail_seconds_lost:
                text += f"; the cut chunk held {self.tail_seconds_lost:.3f} s more"
        for d in self.damaged:
            span = "" if d.t_start is None else f", t = {d.t_start:.3f}..{d.t_end:.3f} s"
            lost = "" if d.messages_lost is None else f", {d.messages_lost} messages"
            text += f"; skipped a damaged chunk at byte {d.offset} ({d.length} bytes{span}{lost}: {d.reason})"
        if self.messages_expected is not None and self.messages_expected != self.messages:
            text += f"; the file's statistics list {self.messages_expected} messages"
        for note in self.notes:
            text += f"; {note}"
        return text


@dataclass(frozen=True)
class LogContents:
    """Everything read from one log.

    Attributes:
        path: the file.
        records: rhcast records by topic, in file (= time) order; every record topic is a key.
        counts: messages read per topic, every channel (Foxglove ones included).
        schemas: schema name per topic.
        metadata: MCAP metadata records by name (``rhcast``, ``rhcast.run``, ``rhcast.end``, ...).
        environment: package versions, command line, git describe, ... of the writing process.
        schema_version: record schema version stated by the log (``None``: not an rhcast log).
        start_time: first message time, s (``None`` without messages).
        end_time: last message time, s.
        recovery: the :class:`Recovery` report.
    """

    path: Path
    records: Mapping[str, tuple[Record, ...]]
    counts: Mapping[str, int]
    schemas: Mapping[str, str]
    metadata: Mapping[str, Mapping[str, str]]
    environment: Mapping[str, Any]
    schema_version: int | None
    start_time: float | None
    end_time: float | None
    recovery: Recovery
    _run: RunInfo | None = field(default=None, repr=False)

    def __getitem__(self, key: str | type[Record]) -> tuple[Record, ...]:
        """Records of a topic (``"/rhcast/poses"``) or record class (``Poses``)."""
        topic = key if isinstance(key, str) else key.TOPIC
        if topic not in self.records:
            raise KeyError(f"no record topic {topic!r}; topics: {sorted(self.records)}")
        return self.records[topic]

    @property
    def run(self) -> RunInfo | None:
        """The run's :class:`~rhcast.records.RunInfo` (rebuilt from the metadata if its message was lost)."""
        return self._run

    @property
    def forest(self) -> Forest | None:
        """The :class:`~rhcast.records.Forest`, if logged."""
        found = self.records.get(Forest.TOPIC, ())
        return found[0] if found else None  # type: ignore[return-value]

    @property
    def summary(self) -> Summary | None:
        """The final :class:`~rhcast.records.Summary`, or ``None`` for a run that did not finish."""
        found = self.records.get(Summary.TOPIC, ())
        return found[-1] if found else None  # type: ignore[return-value]

    @property
    def end_status(self) -> str | None:
        """How the writer said the run ended (``complete``, ``interrupted``, ...), if it could."""
        return self.metadata.get(METADATA_END, {}).get("status")

    @property
    def duration(self) -> float:
        """Simulated seconds from the first to the last message (0 without messages)."""
        if self.start_time is None or self.end_time is None:
            return 0.0
        return self.end_time - self.start_time


# -- low-level parsing ---------------------------------------------------------------------

def _str(buf: bytes | memoryview, p: int) -> tuple[str, int]:
    if p + 4 > len(buf):
        raise _Bad("string length past the end of the record")
    (n,) = struct.unpack_from("<I", buf, p)
    if p + 4 + n > len(buf):
        raise _Bad("string past the end of the record")
    return bytes(buf[p + 4:p + 4 + n]).decode("utf-8", errors="replace"), p + 4 + n


def _map(buf: bytes | memoryview, p: int) -> tuple[dict[str, str], int]:
    if p + 4 > len(buf):
        raise _Bad("map length past the end of the record")
    (n,) = struct.unpack_from("<I", buf, p)
    end = p + 4 + n
    if end > len(buf):
        raise _Bad("map past the end of the record")
    p += 4
    out = {}
    while p < end:
        k, p = _str(buf, p)
        v, p = _str(buf, p)
        out[k] = v
    return out, end


def _schema(body: memoryview) -> tuple[int, str, str]:
    (sid,) = struct.unpack_from("<H", body, 0)
    name, p = _str(body, 2)
    encoding, p = _str(body, p)
    return sid, name, encoding


def _channel(body: memoryview) -> tuple[int, int, str, str, dict[str, str]]:
    cid, sid = struct.unpack_from("<HH", body, 0)
    topic, p = _str(body, 4)
    enc, p = _str(body, p)
    meta, _ = _map(body, p)
    return cid, sid, topic, enc, meta


def _chunk_header(body: memoryview) -> tuple[int, int, int, int, str, int, int]:
    """``(start, end, usize, crc, compression, data offset, data length)`` of a chunk body."""
    if len(body) < _CHUNK_FIXED + 4:
        raise _Bad("chunk header cut")
    start, end, usize, crc = struct.unpack_from("<QQQI", body, 0)
    comp, p = _str(body, _CHUNK_FIXED)
    if p + 8 > len(body):
        raise _Bad("chunk header cut")
    (dlen,) = struct.unpack_from("<Q", body, p)
    return start, end, usize, crc, comp, p + 8, dlen


def _inflate(comp: str, data: bytes | memoryview, usize: int) -> bytes:
    if usize > _MAX_CHUNK:
        raise _Bad(f"implausible uncompressed size {usize}")
    if comp == "zstd":
        try:
            return zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
        except zstandard.ZstdError as exc:
            raise _Bad(f"zstd: {exc}") from None
    if comp == "":
        return bytes(data)
    if comp == "lz4":
        try:
            import lz4.frame  # type: ignore[import-not-found]
        except ImportError:
            raise _Bad("lz4 chunk and the lz4 package is not installed") from None
        return lz4.frame.decompress(bytes(data))
    raise _Bad(f"unknown compression {comp!r}")


def _inflate_partial(comp: str, data: bytes | memoryview) -> bytes:
    """As much as can be decompressed from the start of a cut chunk."""
    if comp == "":
        return bytes(data)
    if comp == "zstd":
        try:
            return zstandard.ZstdDecompressor().decompressobj().decompress(bytes(data))
        except zstandard.ZstdError:
            return b""
    return b""


class _Scan:
    """State of one sequential pass over a file."""

    def __init__(self, data: bytes, path: Path) -> None:
        self.data = data
        self.path = path
        self.schemas: dict[int, tuple[str, str]] = {}
        self.channels: dict[int, tuple[str, int, str, dict[str, str]]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.messages: list[tuple[int, int, bytes]] = []  # (channel id, log time ns, data)
        self.chunks = 0
        self.damaged: list[DamagedChunk] = []
        self.status = "unfinished"
        self.tail_bytes = 0
        self.tail_messages = 0
        self.tail_seconds: float | None = None
        self.stats_count: int | None = None
        self.footer_at: int | None = None
        self._lost_from: DamagedChunk | None = None  # damaged chunk whose message index follows
        self.notes: list[str] = []

    # records inside a chunk, or loose in the data section
    def _inner(self, buf: bytes | memoryview, *, partial: bool = False) -> list[tuple[int, int, bytes]]:
        """Schemas, channels and messages of a chunk's records (all or nothing unless ``partial``)."""
        view = memoryview(buf)
        out: list[tuple[int, int, bytes]] = []
        staged_schemas, staged_channels = {}, {}
        p, n = 0, len(view)
        while p < n:
            if p + 9 > n:
                if partial:
                    break
                raise _Bad("record header cut inside the chunk")
            op = view[p]
            (length,) = struct.unpack_from("<Q", view, p + 1)
            end = p + 9 + length
            if end > n:
                if partial:
                    break
                raise _Bad("record longer than its chunk")
            body = view[p + 9:end]
            if op == _MESSAGE:
                if length < 22:
                    raise _Bad("message record too short")
                cid, _seq, log_time, _pub = struct.unpack_from("<HIQQ", body, 0)
                out.append((cid, log_time, bytes(body[22:])))
            elif op == _SCHEMA:
                sid, name, enc = _schema(body)
                staged_schemas[sid] = (name, enc)
            elif op == _CHANNEL:
                cid, sid, topic, enc, meta = _channel(body)
                staged_channels[cid] = (topic, sid, enc, meta)
            elif op not in _KNOWN_OPCODES and op < 0x80:
                raise _Bad(f"unknown record opcode {op:#x} inside the chunk")
            p = end
        self.schemas.update(staged_schemas)
        self.channels.update(staged_channels)
        return out

    def _read_chunk(self, body: memoryview) -> list[tuple[int, int, bytes]]:
        _start, _end, usize, crc, comp, off, dlen = _chunk_header(body)
        if off + dlen != len(body):
            raise _Bad("chunk data length does not match the record length")
        raw = _inflate(comp, body[off:off + dlen], usize)
        if len(raw) != usize:
            raise _Bad(f"chunk inflates to {len(raw)} bytes, header says {usize}")
        if crc and zlib.crc32(raw) != crc:
            raise _Bad("CRC mismatch")
        return self._inner(raw)

    def _valid_chunk_at(self, cand: int) -> bool:
        data = self.data
        if cand < 0 or cand + 9 > len(data) or data[cand] != _CHUNK:
            return False
        (length,) = struct.unpack_from("<Q", data, cand + 1)
        if cand + 9 + length > len(data):
            return False
        try:
            self._read_chunk_probe(memoryview(data)[cand + 9:cand + 9 + length])
        except (_Bad, struct.error):
            return False
        return True

    def _read_chunk_probe(self, body: memoryview) -> None:
        _s, _e, usize, crc, comp, off, dlen = _chunk_header(body)
        if off + dlen != len(body):
            raise _Bad("length mismatch")
        raw = _inflate(comp, body[off:off + dlen], usize)
        if len(raw) != usize or (crc and zlib.crc32(raw) != crc):
            raise _Bad("content mismatch")

    def _resync(self, start: int) -> int | None:
        """Offset of the next readable chunk (or of a finished file's summary) after ``start``."""
        data = self.data
        best = None
        for pat in _RESYNC_PATTERNS:
            i = data.find(pat, start)
            while i != -1:
                cand = i - (1 + 8 + _CHUNK_FIXED)
                if cand >= start and self._valid_chunk_at(cand):
                    best = cand if best is None else min(best, cand)
                    break
                i = data.find(pat, i + 1)
        summary = self._summary_start()
        if summary is not None and summary >= start and (best is None or summary < best):
            best = summary
        return best

    def _summary_start(self) -> int | None:
        """Where a finished file's footer says the summary section starts (``None`` if no footer)."""
        data = self.data
        foot = len(data) - len(MAGIC) - 29
        if foot < len(MAGIC) or data[-len(MAGIC):] != MAGIC or data[foot] != _FOOTER:
            return None
        (length,) = struct.unpack_from("<Q", data, foot + 1)
        if length != 20:
            return None
        (start,) = struct.unpack_from("<Q", data, foot + 9)
        return start if len(MAGIC) <= start < foot else foot

    def _tail(self, pos: int) -> None:
        """The file ends inside the record at ``pos``: keep what a cut chunk still yields."""
        data = self.data
        self.status = "truncated"
        self.tail_bytes = len(data) - pos
        if pos + 9 > len(data) or data[pos] != _CHUNK:
            return
        body = memoryview(data)[pos + 9:]
        try:
            start, end, _usize, _crc, comp, off, _dlen = _chunk_header(body)
            msgs = self._inner(_inflate_partial(comp, body[off:]), partial=True)
        except (_Bad, struct.error):
            return
        self.messages.extend(msgs)
        self.tail_messages = len(msgs)
        last = max((m[1] for m in msgs), default=start)
        self.tail_seconds = max(0.0, (end - last) / 1e9)

    def scan(self) -> None:
        data = self.data
        view = memoryview(data)
        n = len(data)
        pos = len(MAGIC)
        data_end = False
        while pos < n:
            if pos + 9 > n:
                self._tail(pos)
                return
            op = data[pos]
            (length,) = struct.unpack_from("<Q", data, pos + 1)
            end = pos + 9 + length
            if op not in _KNOWN_OPCODES or end > n:
                nxt = self._resync(pos + 1)
                if nxt is None:
                    self._tail(pos)
                    return
                self.damaged.append(DamagedChunk(pos, nxt - pos, "unreadable record header"))
                self._lost_from = None
                pos = nxt
                continue
            body = view[pos + 9:end]
            try:
                self._record(op, body, pos, end - pos)
            except (_Bad, struct.error) as exc:
                if op == _CHUNK:
                    self._damaged_chunk(body, pos, end - pos, str(exc) or "unreadable chunk")
                else:
                    self.damaged.append(DamagedChunk(pos, end - pos, f"unreadable record (opcode {op:#x}): {exc}"))
            if op == _DATA_END:
                data_end = True
            if op == _FOOTER:
                self.footer_at = pos
                self.status = "complete" if data[end:end + len(MAGIC)] == MAGIC else "truncated"
                if self.status == "truncated":
                    self.tail_bytes = n - end
                return
            pos = end
        if data_end:
            self.notes.append("the summary section is missing or cut; every data chunk was read")

    def _damaged_chunk(self, body: memoryview, pos: int, length: int, reason: str) -> None:
        t0 = t1 = None
        try:
            start, end, *_ = _chunk_header(body)
            if start <= end:
                t0, t1 = start / 1e9, end / 1e9
        except (_Bad, struct.error):
            pass
        d = DamagedChunk(pos, length, reason, t0, t1, None)
        self.damaged.append(d)
        self._lost_from = d

    def _record(self, op: int, body: memoryview, pos: int, length: int) -> None:
        if op == _CHUNK:
            msgs = self._read_chunk(body)
            self.messages.extend(msgs)
            self.chunks += 1
            self._lost_from = None
        elif op == _MESSAGE_INDEX:
            if self._lost_from is not None:  # counts of the chunk just skipped
                _cid, rlen = struct.unpack_from("<HI", body, 0)
                d = self._lost_from
                i = self.damaged.index(d)
                self.damaged[i] = d = DamagedChunk(d.offset, d.length, d.reason, d.t_start, d.t_end,
                                                   (d.messages_lost or 0) + rlen // 16)
                self._lost_from = d
        elif op == _MESSAGE:
            cid, _seq, log_time, _pub = struct.unpack_from("<HIQQ", body, 0)
            self.messages.append((cid, log_time, bytes(body[22:])))
        elif op == _SCHEMA:
            sid, name, enc = _schema(body)
            self.schemas[sid] = (name, enc)
        elif op == _CHANNEL:
            cid, sid, topic, enc, meta = _channel(body)
            self.channels[cid] = (topic, sid, enc, meta)
        elif op == _METADATA:
            name, p = _str(body, 0)
            meta, _ = _map(body, p)
            self.metadata[name] = meta
            if name == METADATA_RHCAST:
                _check_version(meta.get("schema_version"), self.path)
        elif op == _STATISTICS:
            (count,) = struct.unpack_from("<Q", body, 0)
            self.stats_count = count


def _check_version(value: Any, path: Path) -> None:
    try:
        version = int(value)
    except (TypeError, ValueError):
        return
    if version > SCHEMA_VERSION:
        raise NewerSchemaError(
            f"{path} was written with record schema version {version}; this rhcast reads up to version "
            f"{SCHEMA_VERSION}: upgrade rhcast to read it", file_version=version, supported_version=SCHEMA_VERSION)


def _open(path: str | PathLike[str]) -> tuple[Path, bytes]:
    p = Path(path)
    if not p.exists():
        raise LogNotFoundError(f"log file {p} does not exist")
    if p.is_dir():
        raise LogError(f"{p} is a directory, not a log file")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise LogError(f"cannot read {p}: {exc.strerror or exc}") from None
    if not data:
        raise LogError(f"{p} is empty (0 bytes): the run was stopped before it wrote anything")
    if not data.startswith(MAGIC):
        if MAGIC.startswith(data):
            raise LogError(f"{p} ends after {len(data)} bytes, inside the MCAP magic: nothing to recover")
        raise LogError(f"{p} is not an MCAP file: it starts with {data[:8]!r}, expected the MCAP magic {MAGIC!r}")
    return p, data


def read_log(path: str | PathLike[str], *, topics: Iterable[str] | None = None) -> LogContents:
    """Read an rhcast MCAP log (finished, unfinished, truncated or partly corrupted).

    Args:
        path: the ``.mcap`` file.
        topics: record topics to decode (``None``: all); other channels are only counted.

    Returns:
        The records per topic, the metadata and a :class:`Recovery` report.

    Raises:
        LogNotFoundError: the file does not exist.
        NewerSchemaError: the log was written with a newer record schema version.
        LogError: the file is empty, a directory, or not an MCAP file.
    """
    p, data = _open(path)
    scan = _Scan(data, p)
    scan.scan()
    notes = list(scan.notes)

    # channels whose records were lost with a damaged chunk: the writer's table names them
    table = {}
    for topic, raw in scan.metadata.get(METADATA_CHANNELS, {}).items():
        try:
            entry = json.loads(raw)
            table[int(entry["id"])] = (topic, str(entry.get("schema", "")), str(entry.get("encoding", "json")))
        except (ValueError, KeyError, TypeError):
            continue
    names: dict[int, tuple[str, str, str]] = {}
    for cid, (topic, sid, enc, meta) in scan.channels.items():
        names[cid] = (topic, scan.schemas.get(sid, ("", ""))[0], enc)
        if topic in RECORD_TYPES:
            _check_version(meta.get("rhcast.schema_version"), p)
    for cid, entry in table.items():
        names.setdefault(cid, entry)

    wanted = set(RECORD_TYPES) if topics is None else set(topics)
    unknown_topics = wanted - set(RECORD_TYPES)
    if unknown_topics:
        raise LogError(f"topics must be record topics {sorted(RECORD_TYPES)}; got {sorted(unknown_topics)}")
    decoded: dict[str, list[Record]] = {t: [] for t in RECORD_TYPES}
    counts: dict[str, int] = {}
    environment: dict[str, Any] = {}
    orphans = 0
    bad: dict[str, int] = {}
    first_error: str | None = None
    t_min = t_max = None
    for cid, log_time, payload in scan.messages:
        entry = names.get(cid)
        if entry is None:
            orphans += 1
            continue
        topic, schema, enc = entry
        counts[topic] = counts.get(topic, 0) + 1
        t_min = log_time if t_min is None else min(t_min, log_time)
        t_max = log_time if t_max is None else max(t_max, log_time)
        cls = RECORD_TYPES.get(topic)
        if cls is None or topic not in wanted or enc != "json":
            continue
        try:
            obj = orjson.loads(payload)
            if cls is RunInfo:
                env = obj.pop(ENVIRONMENT_KEY, None)
                if isinstance(env, dict):
                    environment = env
                _check_version(obj.get("schema_version"), p)
            decoded[topic].append(decode_record(cls, obj))
        except NewerSchemaError:
            raise
        except (ValueError, KeyError, TypeError, orjson.JSONDecodeError) as exc:
            bad[topic] = bad.get(topic, 0) + 1
            if first_error is None:
                first_error = f"{topic}: {type(exc).__name__}: {exc}"
    if orphans:
        notes.append(f"{orphans} messages on channels whose definition was lost were skipped")
    if bad:
        notes.append(f"{sum(bad.values())} messages could not be decoded ({first_error})")

    meta_env = scan.metadata.get(METADATA_RHCAST, {})
    if not environment and meta_env:
        environment = _environment_from_metadata(meta_env)
    version = _int_or_none(meta_env.get("schema_version"))
    run = decoded[RunInfo.TOPIC][0] if decoded[RunInfo.TOPIC] else None
    if run is None and METADATA_RUN in scan.metadata and (topics is None or RunInfo.TOPIC in wanted):
        run = _run_from_metadata(scan.metadata[METADATA_RUN])
        if run is not None:
            notes.append("run info rebuilt from the file's metadata (its message was lost)")
    if version is None and run is not None:
        version = run.schema_version

    recovery = Recovery(
        status=scan.status, file_bytes=len(data), messages=len(scan.messages), chunks=scan.chunks,
        damaged=tuple(scan.damaged), tail_bytes=scan.tail_bytes, tail_messages=scan.tail_messages,
        tail_seconds_lost=scan.tail_seconds, last_time=None if t_max is None else t_max / 1e9,
        messages_expected=scan.stats_count if scan.status == "complete" else None, notes=tuple(notes))
    schemas = {entry[0]: entry[1] for entry in names.values()}
    return LogContents(
        path=p, records={t: tuple(v) for t, v in decoded.items()}, counts=counts, schemas=schemas,
        metadata=scan.metadata, environment=environment, schema_version=version,
        start_time=None if t_min is None else t_min / 1e9, end_time=None if t_max is None else t_max / 1e9,
        recovery=recovery, _run=run)


def _environment_from_metadata(meta: Mapping[str, str]) -> dict[str, Any]:
    """The run environment from the file's ``rhcast`` metadata, where the writer stores strings
    as they are and everything else as JSON: only the entries that are not strings are parsed
    (a Python version ``"3.11"`` or an all-digit git hash stays a string)."""
    out: dict[str, Any] = {}
    for k, v in meta.items():
        if k in ("schema_version", "versions"):
            try:
                out[k] = json.loads(v)
            except ValueError:
                out[k] = v
        elif k == "git_describe":  # a string, or None (written as JSON null)
            out[k] = None if v == "null" else v
        else:
            out[k] = v
    return out


def _int_or_none(value: Any) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


def _run_from_metadata(meta: Mapping[str, str]) -> RunInfo | None:
    from rhcast.logs.codec import restore_non_finite

    try:
        return RunInfo(kind=meta["kind"], scenario=meta["scenario"], seed=int(meta["seed"]),
                       config=restore_non_finite(json.loads(meta["config"])), n=int(meta["n"]),
                       policy=meta["policy"], schema_version=int(meta.get("schema_version", SCHEMA_VERSION)))
    except (KeyError, ValueError, TypeError):
        return None
