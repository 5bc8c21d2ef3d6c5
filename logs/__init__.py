"""MCAP logs of rhcast runs: writing, reading (with recovery), inspection and rerun replay.

- :class:`McapLogger`: the observer that writes a run's records to an MCAP file.
- :func:`read_log`: typed records back, with a :class:`Recovery` report for damaged files.
- :func:`assert_matches_golden` (with :class:`Tolerances`): a run against a stored golden
  log, for regression tests; :func:`event_difference`: the first transmission that differs.
- :mod:`rhcast.logs.replay`: a rerun recording of a log (``rhcast replay``); imported on
  demand because it loads rerun.

See ``docs/logs.md`` for the topics, the durability guarantees and the command line.
"""

from rhcast.logs.compare import (Difference, Tolerances, assert_matches_golden, event_difference, golden_difference,
                                 run_records)
from rhcast.logs.errors import LogError, LogNotFoundError, NewerSchemaError
from rhcast.logs.reader import DamagedChunk, LogContents, Recovery, read_log
from rhcast.logs.writer import McapLogger, TopicStats, WriterStats, run_environment

__all__ = [
    "McapLogger", "WriterStats", "TopicStats", "run_environment",
    "read_log", "LogContents", "Recovery", "DamagedChunk",
    "LogError", "LogNotFoundError", "NewerSchemaError",
    "assert_matches_golden", "golden_difference", "event_difference", "Tolerances", "Difference", "run_records",
]
