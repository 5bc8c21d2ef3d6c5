"""The MCAP writer: an observer that stores every record of a run in one MCAP file.

    with McapLogger("runs/forest-0.mcap") as log:
        run(config, observers=[log])          # each record -> log(record)

One channel per record topic (``/rhcast/poses``, ...; JSON messages, JSON-Schema schemas
generated from the record dataclasses), zstd-compressed chunks, log time = simulated time in
nanoseconds. The run metadata (config, seed, package versions, command line, git describe,
schema version) is stored both as MCAP metadata records and in the ``/rhcast/run`` message.
Foxglove channels (``/tf``, ``/scene/*``, ``/log``) are derived from the records so that the
file opens in Foxglove too (``foxglove=False`` leaves them out).

Durability: the current chunk is ended, written and the OS file flushed at least once per
simulated second (``flush_every``), and right after the run info and the forest, so a process
killed with SIGKILL leaves a file that :func:`rhcast.logs.read_log` recovers up to its last
simulated second. :meth:`McapLogger.close` (idempotent) writes the summary section and the
index; call it from ``finally`` (or use the logger as a context manager) so that Ctrl-C also
leaves a finished file. While a record is being written, a SIGINT is held back and delivered
as soon as the write is complete, so a ``KeyboardInterrupt`` never lands in the middle of a
chunk.
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
import os
import platform
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from importlib import metadata as _metadata
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, Mapping

import numpy as np
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

import rhcast
from rhcast.errors import InputError
from rhcast.logs import foxglove as fx
from rhcast.logs.codec import encode_json, encode_record
from rhcast.logs.errors import LogError
from rhcast.logs.schemas import ENVIRONMENT_KEY, foxglove_schema, record_schema_bytes, schema_name
from rhcast.records import (
    RECORD_TYPES, SCHEMA_VERSION, DecisionRecord, Forest, Informed, IntervalRates, Links, Poses, Record,
    RunInfo, Summary, Targets, Transmission,
)

__all__ = ["McapLogger", "WriterStats", "TopicStats", "run_environment", "PACKAGES",
           "METADATA_RHCAST", "METADATA_RUN", "METADATA_CHANNELS", "METADATA_END"]

#: Packages whose versions every log records.
PACKAGES = ("rhcast", "numpy", "scipy", "cvxpy", "clarabel", "pymunk", "mcap", "zstandard", "rerun-sdk")

#: Names of the MCAP metadata records written by :class:`McapLogger`.
METADATA_RHCAST = "rhcast"
METADATA_RUN = "rhcast.run"
METADATA_CHANNELS = "rhcast.channels"
METADATA_END = "rhcast.end"


def _package_version(name: str) -> str:
    if name == "rhcast":
        return rhcast.__version__
    try:
        return _metadata.version(name)
    except _metadata.PackageNotFoundError:
        return "not installed"


@functools.cache
def _git_describe() -> str | None:
    """``git describe --always --dirty`` of the rhcast source checkout, or ``None``.

    Only asked when rhcast runs from a source tree (the folder above the package holds
    ``pyproject.toml`` and ``.git``), so an installed copy inside some other repository
    does not report that repository's state.
    """
    root = Path(rhcast.__file__).resolve().parent.parent
    if not ((root / "pyproject.toml").is_file() and (root / ".git").exists()):
        return None
    try:
        out = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty"],
                             capture_output=True, text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def run_environment(command_line: str | None = None) -> dict[str, Any]:
    """Where a run happens: versions, command line, git describe, Python, platform, UTC time.

    Args:
        command_line: the command to record; ``None`` records ``sys.argv``.

    Returns:
        A JSON-ready dict (stored in the log's metadata and its ``/rhcast/run`` message).
    """
    return {
        "schema_version": SCHEMA_VERSION,
        "rhcast_version": rhcast.__version__,
        "versions": {name: _package_version(name) for name in PACKAGES},
        "python": platform.python_version(),
        "platform": platform.platform(),
        "command_line": shlex.join(sys.argv) if command_line is None else command_line,
        "git_describe": _git_describe(),
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


class _SigintShield:
    """Hold back SIGINT while the logger is inside a write; deliver it right after.

    Installed as the process's SIGINT handler (only from the main thread); it forwards to
    the previous handler at once when no write is in progress, so it changes nothing else.
    Python runs signal handlers in the main thread between bytecodes, which is why a flag
    is enough (masking the signal at the OS level would not help: any other thread may take
    it and the main thread would still raise).
    """

    def __init__(self) -> None:
        self.depth = 0
        self.pending: tuple[int, FrameType | None] | None = None
        self.previous: Any = None
        self.installed = False

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        try:
            self.previous = signal.getsignal(signal.SIGINT)
            signal.signal(signal.SIGINT, self._handler)
        except (ValueError, OSError, TypeError):  # embedded interpreters, exotic platforms
            return
        self.installed = True

    def uninstall(self) -> None:
        if not self.installed:
            return
        self.installed = False
        try:
            if signal.getsignal(signal.SIGINT) == self._handler:
                signal.signal(signal.SIGINT, self.previous)
        except (ValueError, OSError, TypeError):
            pass

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if self.depth > 0:
            self.pending = (signum, frame)
        else:
            self._forward(signum, frame)

    def _forward(self, signum: int, frame: FrameType | None) -> None:
        prev = self.previous
        if callable(prev):
            prev(signum, frame)
        elif prev != signal.SIG_IGN:  # SIG_DFL or unknown: behave like Python's default
            raise KeyboardInterrupt

    def __enter__(self) -> None:
        self.depth += 1

    def __exit__(self, *exc: object) -> None:
        self.depth -= 1
        if self.depth == 0 and self.pending is not None:
            pending, self.pending = self.pending, None
            self._forward(*pending)


@dataclass(frozen=True)
class TopicStats:
    """Writer cost of one topic.

    Attributes:
        messages: messages written on the topic (Foxglove topics: derived messages).
        json_bytes: uncompressed JSON bytes of those messages.
        seconds: wall-clock seconds spent in the logger for records of this topic (for a record
            topic this includes building its derived Foxglove messages).
    """

    messages: int
    json_bytes: int
    seconds: float


@dataclass(frozen=True)
class WriterStats:
    """What a logger has written so far.

    Attributes:
        topics: per-topic :class:`TopicStats`.
        flushes: chunk flushes (durability points).
        flush_seconds: wall-clock seconds spent compressing and writing chunks at flushes.
        file_bytes: bytes in the file so far.
        last_time: simulated time of the last record, s.
    """

    topics: Mapping[str, TopicStats]
    flushes: int
    flush_seconds: float
    file_bytes: int
    last_time: float

    @property
    def seconds(self) -> float:
        """Total wall-clock seconds spent in the logger (records and flushes)."""
        return sum(s.seconds for s in self.topics.values()) + self.flush_seconds


def _record_time(record: Record) -> float | None:
    if isinstance(record, IntervalRates):
        return record.t1
    return getattr(record, "t", None)


class McapLogger:
    """An observer that writes each record it is called with to an MCAP file.

    Args:
        path: output file (parent folders are created; an existing file is replaced).
        command_line: command stored in the metadata; ``None`` stores ``sys.argv``.
        foxglove: also write the Foxglove channels (``/tf``, ``/scene/*``, ``/log``).
        flush_every: simulated seconds between durability flushes (at most 1 keeps the
            one-second guarantee).
        chunk_size: uncompressed bytes after which a chunk is ended early.
        robot_radius: sphere radius of the robots in the Foxglove scene, m.
        fsync: also ``os.fsync`` at every flush (survives power loss, not only a killed
            process; slower).
        protect_sigint: hold back Ctrl-C while a record is being written (see the module
            docstring); only effective when the logger is created in the main thread.

    Raises:
        InputError: ``flush_every``, ``chunk_size`` or ``robot_radius`` is not positive.
        LogError: the file cannot be created.
    """

    def __init__(self, path: str | os.PathLike[str], *, command_line: str | None = None, foxglove: bool = True,
                 flush_every: float = 1.0, chunk_size: int = 1 << 20, robot_radius: float = 0.3,
                 fsync: bool = False, protect_sigint: bool = True) -> None:
        for name, value in (("flush_every", flush_every), ("chunk_size", chunk_size),
                            ("robot_radius", robot_radius)):
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise InputError(f"{name} must be a positive number; got {value!r}")
        self.path = Path(path)
        self._foxglove = bool(foxglove)
        self._flush_every = float(flush_every)
        self._robot_radius = float(robot_radius)
        self._fsync = bool(fsync)
        self._closed = False
        self._shield = _SigintShield()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")  # noqa: SIM115  (closed in close())
        except OSError as exc:
            raise LogError(f"cannot create log file {self.path}: {exc.strerror or exc}") from None
        self._mcap = Writer(self._file, chunk_size=int(chunk_size), compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library=f"rhcast/{rhcast.__version__}; {LIBRARY_IDENTIFIER}")
        self.environment = run_environment(command_line)
        self._mcap.add_metadata(METADATA_RHCAST, {k: v if isinstance(v, str) else json.dumps(v)
                                                  for k, v in self.environment.items()})
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        table = {}
        for topic, cls in RECORD_TYPES.items():
            sid = self._mcap.register_schema(schema_name(cls), "jsonschema", record_schema_bytes(cls))
            self._channels[topic] = self._mcap.register_channel(
                topic, "json", sid, {"rhcast.record": cls.__name__, "rhcast.schema_version": str(SCHEMA_VERSION)})
            table[topic] = {"id": self._channels[topic], "schema": schema_name(cls), "encoding": "json"}
        if self._foxglove:
            schema_ids = {name: self._mcap.register_schema(name, "jsonschema", foxglove_schema(name))
                          for name in sorted(set(fx.TOPICS.values()))}
            for topic, name in fx.TOPICS.items():
                self._channels[topic] = self._mcap.register_channel(topic, "json", schema_ids[name])
                table[topic] = {"id": self._channels[topic], "schema": name, "encoding": "json"}
        # Schemas and channels travel in the first chunk; this table (outside any chunk) lets
        # the reader name the channels even if that chunk is lost.
        self._mcap.add_metadata(METADATA_CHANNELS, {topic: json.dumps(v) for topic, v in table.items()})
        self._file.flush()
        self._counts: dict[str, int] = {}
        self._bytes: dict[str, int] = {}
        self._seconds: dict[str, float] = {}
        self._flushes = 0
        self._flush_seconds = 0.0
        self._last_flush_t = 0.0
        self._last_t = 0.0
        self._summary_seen = False
        self._positions: np.ndarray | None = None
        self._informed: np.ndarray | None = None
        if protect_sigint:
            self._shield.install()

    # -- observer ------------------------------------------------------------------------

    def __call__(self, record: Record) -> None:
        """Write one record (and its derived Foxglove messages); flush if a second has passed.

        Raises:
            InputError: ``record`` is not an :mod:`rhcast.records` record, or its time is
                negative or not finite, or a field cannot be written as JSON.
            LogError: the logger is closed.
        """
        if self._closed:
            raise LogError(f"the logger of {self.path} is closed; records can no longer be written")
        topic = getattr(type(record), "TOPIC", None)
        if topic not in RECORD_TYPES or not isinstance(record, RECORD_TYPES[topic]):
            raise InputError(f"record must be one of rhcast.records {sorted(c.__name__ for c in RECORD_TYPES.values())};"
                             f" got {type(record).__name__}")
        t = _record_time(record)
        if t is None:
            t = self._last_t
        elif not (isinstance(t, (int, float)) and np.isfinite(t) and t >= 0):
            raise InputError(f"{type(record).__name__} time must be a finite number >= 0 s; got {t!r}")
        start = time.perf_counter()
        with self._shield:
            extra = {ENVIRONMENT_KEY: self.environment} if isinstance(record, RunInfo) else None
            self._write(topic, float(t), encode_record(record, extra))
            self._after(record, float(t))
            if self._foxglove:
                self._derive(record, float(t))
            self._last_t = max(self._last_t, float(t))
            self._seconds[topic] = self._seconds.get(topic, 0.0) + time.perf_counter() - start
            if self._last_t - self._last_flush_t >= self._flush_every or isinstance(record, (RunInfo, Forest)):
                self._flush_locked()

    def log_text(self, t: float, message: str, *, level: str = "info", name: str = "rhcast") -> None:
        """Add a line to the ``/log`` channel (``foxglove.Log``); ignored with ``foxglove=False``.

        Args:
            t: simulated time, s.
            message: the text.
            level: ``debug``, ``info``, ``warning``, ``error`` or ``fatal``.
            name: the emitting component.

        Raises:
            InputError: ``level`` is not one of the allowed names.
            LogError: the logger is closed.
        """
        if level not in fx.LEVELS:
            raise InputError(f"level must be one of {list(fx.LEVELS)}; got {level!r}")
        if self._closed:
            raise LogError(f"the logger of {self.path} is closed; records can no longer be written")
        if self._foxglove:
            with self._shield:
                self._write("/log", max(0.0, float(t)), encode_json(fx.log_message(t, message, level=level,
                                                                                   name=name)))

    def _write(self, topic: str, t: float, data: bytes) -> None:
        cid = self._channels[topic]
        ns = int(round(t * 1e9))
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._mcap.add_message(cid, log_time=ns, data=data, publish_time=ns, sequence=seq)
        self._counts[topic] = self._counts.get(topic, 0) + 1
        self._bytes[topic] = self._bytes.get(topic, 0) + len(data)

    def _json(self, topic: str, t: float, msg: Any) -> None:
        self._write(topic, t, encode_json(msg, what=topic, exact=False))

    def _after(self, record: Record, t: float) -> None:
        """State the Foxglove scene needs, and the run metadata record."""
        if isinstance(record, RunInfo):
            self._mcap.add_metadata(METADATA_RUN, {
                "kind": record.kind, "scenario": record.scenario, "seed": str(record.seed), "n": str(record.n),
                "policy": record.policy, "schema_version": str(record.schema_version),
                "config": encode_json(record.config, what="RunInfo.config").decode()})
        elif isinstance(record, Poses):
            self._positions = np.asarray(record.positions, dtype=float)
        elif isinstance(record, Informed):
            self._informed = np.array(record.informed, dtype=bool)
        elif isinstance(record, Transmission):
            if self._informed is not None and 0 <= record.receiver < len(self._informed):
                self._informed[record.receiver] = True
        elif isinstance(record, Summary):
            self._summary_seen = True

    def _derive(self, record: Record, t: float) -> None:
        """Foxglove messages of a record."""
        if isinstance(record, RunInfo):
            self._json("/log", t, fx.log_message(
                t, f"run started: {record.kind} {record.scenario!r}, seed {record.seed}, {record.n} robots, "
                   f"policy {record.policy}"))
        elif isinstance(record, Forest):
            self._json("/tf", t, fx.frame_transform(record.width, record.height))
            self._json("/scene/forest", t, fx.forest_scene(record.width, record.height, record.centers,
                                                           record.radii))
        elif isinstance(record, Poses):
            self._json("/scene/robots", t, fx.robots_scene(t, record.positions, self._informed, self._robot_radius))
        elif isinstance(record, Informed):
            # the sample usually follows the poses of the same instant: recolour them now
            if self._positions is not None and len(self._positions) == len(self._informed):
                self._json("/scene/robots", t, fx.robots_scene(t, self._positions, self._informed,
                                                               self._robot_radius))
        elif isinstance(record, Links):
            if self._positions is not None:
                self._json("/scene/links", t, fx.links_scene(t, self._positions, record.pairs, record.in_range,
                                                             record.los, record.rate, self._robot_radius))
        elif isinstance(record, Targets):
            self._json("/scene/targets", t, fx.targets_scene(t, record.targets, self._positions,
                                                             self._robot_radius))
        elif isinstance(record, DecisionRecord):
            if record.status != "optimal":
                note = f": {record.message}" if record.message else ""
                self._json("/log", t, fx.log_message(
                    t, f"controller {record.status} at t={t:.3f} s (slack {record.slack:.3g}, "
                       f"{record.iterations} iterations){note}", level="warning", name="controller"))
        elif isinstance(record, Summary):
            shown = ", ".join(f"{k}={v}" for k, v in list(record.metrics.items())[:8])
            self._json("/log", t, fx.log_message(t, f"run finished at t={t:.3f} s: {shown}"))

    # -- durability ----------------------------------------------------------------------

    def _flush_locked(self) -> None:
        start = time.perf_counter()
        self._mcap.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._flushes += 1
        self._flush_seconds += time.perf_counter() - start
        self._last_flush_t = self._last_t

    def flush(self) -> None:
        """End the current chunk, write it and flush the OS file now (no-op when closed)."""
        if not self._closed:
            with self._shield:
                self._flush_locked()

    def close(self, *, status: str | None = None) -> Path:
        """Finish the file: end the last chunk, write the summary section and the index.

        Idempotent, and safe on the ``KeyboardInterrupt`` path (a second Ctrl-C during the
        close is held back until the file is finished).

        Args:
            status: how the run ended, stored in the ``rhcast.end`` metadata (for example
                ``"interrupted"``); ``None`` means ``"complete"`` if a ``Summary`` was logged,
                else ``"incomplete"``.

        Returns:
            The log's path.
        """
        if self._closed:
            return self.path
        with self._shield:
            try:
                status = status or ("complete" if self._summary_seen else "incomplete")
                if self._foxglove:
                    self._json("/log", self._last_t, fx.log_message(
                        self._last_t, f"log closed: {status}", level="info" if status == "complete" else "warning"))
                start = time.perf_counter()
                self._mcap.add_metadata(METADATA_END, {
                    "status": status, "t_end": repr(self._last_t), "summary": str(self._summary_seen).lower(),
                    "messages": json.dumps(self._counts)})
                self._mcap.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
                self._flush_seconds += time.perf_counter() - start
            finally:
                self._closed = True
                self._file.close()
                self._shield.uninstall()
        return self.path

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    def stats(self) -> WriterStats:
        """Per-topic message counts, JSON bytes and time spent, flushes and file size so far."""
        topics = {t: TopicStats(self._counts[t], self._bytes.get(t, 0), self._seconds.get(t, 0.0))
                  for t in self._counts}
        size = self.path.stat().st_size if self._closed else self._file.tell()
        return WriterStats(topics=topics, flushes=self._flushes, flush_seconds=self._flush_seconds,
                           file_bytes=size, last_time=self._last_t)

    def __enter__(self) -> "McapLogger":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            status = None
        elif issubclass(exc_type, KeyboardInterrupt):
            status = "interrupted"
        else:
            status = f"failed: {exc_type.__name__}"
        self.close(status=status)

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"open, t={self._last_t:g} s"
        return f"McapLogger({str(self.path)!r}, {state})"

