"""Run a sweep: the spec's trials on a backend, into a resumable table (docs/sweeps.md).

:func:`run_sweep` skips the trials the table already holds (same trial key, status ``ok``,
same code digest), runs the others on the backend, and appends every row to the table's
journal as it arrives; the table file is rewritten every ``checkpoint_seconds``, on any
exception (Ctrl-C included) and at the end. A failed trial is a row with ``status = "error"``
and its error; it is run again by the next :func:`run_sweep` on the same table. So a sweep
that was killed, interrupted or had failures is completed by running it again, and ends
with every trial exactly once.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from rhcast.errors import ConfigError
from rhcast.tools.sweep.backends import Backend, LocalPool
from rhcast.tools.sweep.kinds import code_digest
from rhcast.tools.sweep.spec import SweepSpec, Trial
from rhcast.tools.sweep.table import ResultTable
from rhcast.tools.sweep.worker import TrialTask, make_row

__all__ = ["TrialEvent", "SweepResult", "run_sweep", "log_path"]


@dataclass(frozen=True)
class TrialEvent:
    """A trial of the spec is done (passed to ``tick``).

    Attributes:
        trial: the trial.
        row: its row.
        resumed: the row was already in the table (not run by this call).
        done: trials of the spec done so far (resumed included).
        total: trials of the spec.
        ran: trials run (finished) by this call so far.
        to_run: trials this call runs in all.
        failed: trials of this call that failed so far.
        elapsed: seconds since this call started running trials.
    """

    trial: Trial
    row: Mapping[str, Any]
    resumed: bool
    done: int
    total: int
    ran: int
    to_run: int
    failed: int
    elapsed: float

    @property
    def eta(self) -> float | None:
        """Seconds left at the mean pace of this call's finished trials (``None`` before the first)."""
        if self.ran == 0:
            return None
        return self.elapsed / self.ran * (self.to_run - self.ran)


@dataclass(frozen=True)
class SweepResult:
    """What :func:`run_sweep` did.

    Attributes:
        spec: the spec.
        rows: one row per trial of the spec, in spec order (``status`` ``ok`` or ``error``).
        table: the table file, or ``None`` (in memory only).
        ran: trials run by this call.
        resumed: trials read back from the table.
        failed: trials of ``rows`` with ``status = "error"``.
        stale: rows found computed by other code, run again.
        wall_seconds: wall-clock seconds of the call.
        backend: description of the backend.
        workers: worker processes of the backend.
    """

    spec: SweepSpec
    rows: tuple[Mapping[str, Any], ...]
    table: Path | None
    ran: int
    resumed: int
    failed: int
    stale: int
    wall_seconds: float
    backend: str
    workers: int

    def ok_rows(self) -> list[Mapping[str, Any]]:
        """Rows of the trials that succeeded."""
        return [r for r in self.rows if r["status"] == "ok"]


def log_path(log_dir: Path | str, trial: Trial) -> Path:
    """The MCAP log of ``trial`` under ``log_dir``: ``LOG_DIR/<trial_key>.mcap``."""
    return Path(log_dir) / f"{trial.key}.mcap"


Tick = Callable[[TrialEvent], None]


def _noop(_: TrialEvent) -> None:
    return None


def run_sweep(spec: SweepSpec, *, table: Path | str | None = None, backend: Backend | None = None,
              log_dir: Path | str | None = None, tick: Tick = _noop, checkpoint_seconds: float = 60.0,
              poll: float = 0.2) -> SweepResult:
    """Run every trial of ``spec`` not already in ``table``, on ``backend``.

    Args:
        spec: the validated spec.
        table: the table file (``.parquet`` or ``.csv``), created or resumed; ``None`` keeps the
            rows in memory only (nothing to resume).
        backend: where trials run (default :class:`~rhcast.tools.sweep.backends.LocalPool` on
            every core); started and stopped here.
        log_dir: write an MCAP log per trial, ``LOG_DIR/<trial_key>.mcap`` (:func:`log_path`).
        tick: called with a :class:`TrialEvent` for every trial of the spec, resumed ones first.
        checkpoint_seconds: rewrite the table file at most this often while running.
        poll: seconds between checks for finished trials (bounds the reaction to Ctrl-C).

    Returns:
        :class:`SweepResult` with every trial's row.

    Raises:
        ConfigError: the table cannot be used (another kind, another sweep writing to it), or
            ``log_dir`` with a kind that cannot log.
        KeyboardInterrupt: after stopping the workers and writing the table with every
            finished trial.
    """
    start = time.perf_counter()
    kind = spec.trial_kind
    if log_dir is not None:
        problem = kind.log_problem()
        if problem is not None:
            raise ConfigError(f"--log-dir: {problem}")
    trials = spec.trials()
    order = [t.key for t in trials]
    digest = code_digest(spec.kind)
    backend = backend if backend is not None else LocalPool()
    store = ResultTable(table, kind) if table is not None else None
    rows: dict[str, Mapping[str, Any]] = {}
    stale = 0
    if store is not None:
        store.open()
        for t in trials:
            row = store.finished(t.key, digest)
            if row is not None:
                rows[t.key] = row
            elif (old := store.get(t.key)) is not None and old.get("status") == "ok":
                stale += 1
    todo = [t for t in trials if t.key not in rows]
    resumed = len(rows)
    ran = failed = done = 0
    clock = time.perf_counter()

    def event(t: Trial, row: Mapping[str, Any], was_resumed: bool) -> TrialEvent:
        nonlocal done
        done += 1
        return TrialEvent(trial=t, row=row, resumed=was_resumed, done=done, total=len(trials), ran=ran,
                          to_run=len(todo), failed=failed, elapsed=time.perf_counter() - clock)

    try:
        for t in trials:
            if t.key in rows:
                tick(event(t, rows[t.key], True))
        if todo:
            by_key = {t.key: t for t in todo}
            tasks = [TrialTask(spec.kind, dict(t.params), t.seed, t.key,
                               None if log_dir is None else str(log_path(log_dir, t))) for t in todo]
            backend.start(spec.kind)
            clock = time.perf_counter()
            backend.submit(tasks)
            last_write = time.perf_counter()
            while backend.pending():
                for task, res in backend.results(poll):
                    if not isinstance(res, Mapping):  # the backend's own failure (worker died, ...)
                        tb = "".join(traceback.format_exception(res))
                        res = make_row(kind, task, None, status="error", error=f"{type(res).__name__}: {res}", tb=tb)
                    if store is not None:
                        store.add(res)
                        res = store.get(task.key)
                    rows[task.key] = res
                    ran += 1
                    failed += res["status"] != "ok"
                    tick(event(by_key[task.key], res, False))
                if store is not None and time.perf_counter() - last_write >= checkpoint_seconds:
                    store.write(order=order)
                    last_write = time.perf_counter()
    except BaseException:
        backend.stop(now=True)
        if store is not None:
            store.close(order=order)
        raise
    backend.stop()
    if store is not None:
        store.close(order=order)
    out = tuple(rows[k] for k in order)
    return SweepResult(spec=spec, rows=out, table=None if store is None else store.path, ran=ran, resumed=resumed,
                       failed=sum(r["status"] != "ok" for r in out), stale=stale,
                       wall_seconds=time.perf_counter() - start, backend=backend.description,
                       workers=backend.workers)
