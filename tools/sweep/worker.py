"""What runs in a worker process: one trial in, one table row out (never an exception).

:func:`execute` is the only function the backends send to their workers (local processes or
Dask workers). It resolves the trial kind by reference, runs the trial, and returns the row:
the trial's key, kind, status, seed, every parameter, every outcome (normalised to plain
types: floats, ints, strings, booleans and lists of them; ``NaN`` and ``inf`` become
``None``), the rhcast version and code digest of the worker, and the ``wall_`` measurements.
A trial that raises gives a row with ``status = "error"``, the error and its traceback, and
null outcomes, so one bad trial never stops a sweep.
"""

from __future__ import annotations

import math
import os
import socket
import time
import traceback
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from rhcast import __version__
from rhcast.errors import InputError
from rhcast.tools.sweep.kinds import TrialKind, code_digest, get_kind

__all__ = ["TrialTask", "execute", "normalise", "make_row", "init_worker", "load_code", "THREAD_ENV"]

#: Thread-count variables set to 1 in worker processes (the workers are the parallelism).
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class TrialTask:
    """One trial as sent to a worker (picklable, small).

    Attributes:
        kind: kind reference (name or ``"module:attribute"``).
        params: every parameter.
        seed: the seed.
        key: the trial key.
        log_path: MCAP file for the trial's records, or ``None``.
    """

    kind: str
    params: Mapping[str, Any]
    seed: int
    key: str
    log_path: str | None = None


def normalise(value: Any, type_: str, name: str) -> Any:
    """``value`` as the plain type of a column of type ``type_`` (``None`` for missing/non-finite).

    Raises:
        InputError: the value does not fit the column.
    """
    if value is None:
        return None
    try:
        if type_ == "float":
            x = float(value)
            return x if math.isfinite(x) else None
        if type_ == "int":
            if isinstance(value, (float, np.floating)) and not float(value).is_integer():
                raise ValueError("not an integer")
            return int(value)
        if type_ == "bool":
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError("not a boolean")
            return bool(value)
        if type_ == "str":
            return str(value)
        if type_ == "list[float]":
            return [normalise(v, "float", name) for v in np.asarray(value, dtype=np.float64).ravel().tolist()]
        if type_ == "list[str]":
            return [None if v is None else str(v) for v in value]
    except (TypeError, ValueError) as exc:
        raise InputError(f"outcome {name!r} ({type_}): cannot store {value!r} ({exc})") from None
    raise InputError(f"outcome {name!r}: unknown column type {type_!r}")


def make_row(kind: TrialKind, task: TrialTask, outcomes: Mapping[str, Any] | None, *, status: str = "ok",
             error: str | None = None, tb: str | None = None, seconds: float = math.nan,
             cpu_seconds: float = math.nan) -> dict[str, Any]:
    """The table row of a finished trial (columns of :func:`~rhcast.tools.sweep.kinds.table_columns`).

    Raises:
        InputError: ``outcomes`` holds a name that is not an outcome of ``kind``, or a value
            that does not fit its column.
    """
    outcomes = dict(outcomes or {})
    types = {c.name: c.type for c in kind.outcomes}
    unknown = sorted(set(outcomes) - set(types))
    if unknown:
        raise InputError(f"trial kind {kind.name!r} returned outcomes that are not its columns: {unknown}")
    row: dict[str, Any] = {"trial_key": task.key, "kind": kind.name, "status": status, "error": error,
                           "traceback": tb, "seed": int(task.seed)}
    for p in kind.params:
        row[p.name] = task.params[p.name]
    for c in kind.outcomes:
        row[c.name] = normalise(outcomes.get(c.name), c.type, c.name)
    row.update({"rhcast_version": __version__, "code_digest": code_digest(task.kind),
                "wall_seconds": normalise(seconds, "float", "wall_seconds"),
                "wall_cpu_seconds": normalise(cpu_seconds, "float", "wall_cpu_seconds"),
                "wall_host": socket.gethostname()})
    return row


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def execute(task: TrialTask) -> dict[str, Any]:
    """Run one trial and return its row; a failure is a row with ``status = "error"``, never an exception.

    With ``task.log_path`` an :class:`~rhcast.logs.McapLogger` observes the run and is closed
    (with the failure as its end status, if any) before the row is returned.
    """
    kind = get_kind(task.kind)
    start, cpu = time.perf_counter(), time.process_time()
    logger = None
    try:
        observers: tuple[Any, ...] = ()
        if task.log_path is not None:
            from rhcast.logs import McapLogger

            options = dict(kind.log_options(task.params)) if kind.log_options is not None else {}
            logger = McapLogger(task.log_path, command_line=f"rhcast sweep trial {task.key} (seed {task.seed})",
                                protect_sigint=False, **options)
            observers = (logger,)
        outcomes = kind.run(dict(task.params), int(task.seed), observers=observers)
        if logger is not None:
            logger.close()
        row = make_row(kind, task, outcomes, seconds=time.perf_counter() - start,
                       cpu_seconds=time.process_time() - cpu)
    except Exception as exc:  # a failed trial is a row of the table, not the end of the sweep
        if logger is not None:
            logger.close(status=f"failed: {type(exc).__name__}")
        row = make_row(kind, task, None, status="error", error=_error_text(exc), tb=traceback.format_exc(),
                       seconds=time.perf_counter() - start, cpu_seconds=time.process_time() - cpu)
    return row


def init_worker(kind: str) -> None:
    """Initializer of local worker processes: SIGINT ignored (the parent handles Ctrl-C and stops
    the workers), one BLAS/OpenMP thread, and the kind's code imported now, so the whole sweep
    runs one snapshot of it (the one its code digest describes)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for k in THREAD_ENV:
        os.environ.setdefault(k, "1")
    load_code(kind)


def load_code(kind: str) -> str:
    """Import kind ``kind`` and every module of the packages its results depend on; return its
    code digest (computed from the files just imported)."""
    import contextlib
    import importlib
    import pkgutil

    k = get_kind(kind)
    for name in k.code:
        if ":" in name:  # data files, read by the trial itself
            continue
        mod = importlib.import_module(name)
        for info in pkgutil.iter_modules(getattr(mod, "__path__", [])):
            with contextlib.suppress(ImportError):  # an optional dependency: reported by the trial that needs it
                importlib.import_module(f"{name}.{info.name}")
    return code_digest(kind)
