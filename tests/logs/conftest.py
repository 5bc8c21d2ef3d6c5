"""Shared fixtures: one small synthetic run, its records and its finished log."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import pytest

from rhcast.logs import McapLogger, WriterStats
from rhcast.records import Record
from tests.logs.synthetic import SynthConfig, synthetic_run

SMALL = SynthConfig(n=8, duration=6.0, width=40.0, height=40.0)


@dataclass(frozen=True)
class LoggedRun:
    """A synthetic run, the records it emitted (by topic, in order) and its log."""

    config: SynthConfig
    seed: int
    records: list[Record]
    by_topic: dict[str, list[Record]]
    path: Path
    stats: WriterStats


def write_run(path: Path, config: SynthConfig = SMALL, seed: int = 3, **logger_options) -> LoggedRun:
    """Emit a synthetic run into a :class:`McapLogger` at ``path`` and close it."""
    records = list(synthetic_run(config, seed=seed))
    with McapLogger(path, command_line="pytest synthetic", **logger_options) as log:
        for rec in records:
            log(rec)
    by_topic: dict[str, list[Record]] = defaultdict(list)
    for rec in records:
        by_topic[rec.TOPIC].append(rec)
    return LoggedRun(config, seed, records, dict(by_topic), path, log.stats())


@pytest.fixture(scope="session")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> LoggedRun:
    """A finished log of an 8-robot, 6 s synthetic run (shared, read-only)."""
    return write_run(tmp_path_factory.mktemp("logs") / "small.mcap")
