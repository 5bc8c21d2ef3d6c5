"""Where trials run: a local process pool (default) or a Dask cluster.

Both backends run :func:`rhcast.tools.sweep.worker.execute` on one trial at a time in worker
processes and hand rows back as they finish, in any order; since a trial is a pure function
of its configuration and seed, the rows do not depend on the backend or the worker count.

- :class:`LocalPool`: ``spawn``-ed processes (no fork of a threaded parent), one BLAS thread
  each, SIGINT ignored in the workers (the parent handles Ctrl-C and terminates them at once).
  A worker that dies (killed, out of memory) breaks the pool: a new pool is started and the
  trials in flight are submitted again; one that was in :data:`MAX_ATTEMPTS` broken pools is
  run alone, so only the trial that kills its worker is recorded as failed.
- :class:`DaskBackend`: a ``distributed.Client`` on a running scheduler (``tcp://HOST:PORT``)
  or on a ``LocalCluster`` of ``n`` single-threaded worker processes. Before anything runs,
  every worker reports the code digest of the trial kind it would run, and a worker with
  other code (another rhcast checkout or version) stops the sweep with an error.

Backends are used by :func:`rhcast.tools.sweep.runner.run_sweep`: ``start(kind)``,
``submit(tasks)``, then ``results(timeout)`` until ``pending() == 0``, then ``stop()``.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import threading
import time
import uuid
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Iterator, Protocol, Sequence

from rhcast.errors import ConfigError
from rhcast.tools.sweep.worker import THREAD_ENV, TrialTask, execute, init_worker, load_code

__all__ = ["Backend", "LocalPool", "DaskBackend", "WorkerDied", "available_cores", "make_backend", "MAX_ATTEMPTS"]

#: Broken local pools a trial may be in before it is run alone (where a death is its own).
MAX_ATTEMPTS = 2


class WorkerDied(RuntimeError):
    """The process running a trial died (killed, out of memory, crashed) before returning its row."""


class Backend(Protocol):
    """What :func:`~rhcast.tools.sweep.runner.run_sweep` needs of a backend."""

    #: a short description for messages (``"local pool, 2 workers"``)
    description: str
    #: worker processes (for the report; may be known only after :meth:`start`)
    workers: int

    def start(self, kind: str) -> None:
        """Start the workers for trials of kind ``kind``."""

    def submit(self, tasks: Sequence[TrialTask]) -> None:
        """Queue ``tasks``."""

    def results(self, timeout: float) -> list[tuple[TrialTask, Any]]:
        """Trials finished since the last call: ``(task, row or exception)``; waits at most ``timeout``."""

    def pending(self) -> int:
        """Trials submitted and not yet returned by :meth:`results`."""

    def stop(self, *, now: bool = False) -> None:
        """Release the workers; ``now``: cancel queued trials and terminate running ones."""


def available_cores() -> int:
    """Cores this process may run on (``sched_getaffinity``, else ``os.cpu_count``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover (not Linux)
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def single_thread_env() -> Iterator[None]:
    """Set :data:`~rhcast.tools.sweep.worker.THREAD_ENV` to 1 (unless the user set them) while
    worker processes start: spawned workers inherit the environment, so their BLAS/OpenMP
    pools start with one thread before numpy is imported there. Restored on exit."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    for k in THREAD_ENV:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def sigint_ignored() -> Iterator[None]:
    """Ignore SIGINT in this process for the block (main thread only; elsewhere a no-op).

    Processes spawned inside the block inherit the ignored disposition, and a Python started
    with SIGINT ignored keeps it ignored, so a worker never raises KeyboardInterrupt, not even
    while it is still importing (before its initializer runs).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class LocalPool:
    """Trials on ``workers`` spawned local processes (default: every core this process may use).

    At most two trials per worker are handed to the pool at a time (the rest wait here), so
    when a worker dies only the few trials in flight are affected: they are run again in a
    fresh pool, and a trial whose pool broke twice is then run alone in a pool of its own;
    if that one dies too, the trial is the culprit and its row records :class:`WorkerDied`.

    Args:
        workers: processes (>= 1), or ``None`` for :func:`available_cores`.

    Raises:
        ConfigError: ``workers`` is not an integer >= 1.
    """

    #: trials handed to the pool per worker (keeps every worker busy between two polls)
    IN_FLIGHT = 2

    def __init__(self, workers: int | None = None) -> None:
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise ConfigError(f"workers must be an integer >= 1; got {workers!r}")
        self.workers = int(workers) if workers is not None else available_cores()
        self.description = f"local pool, {self.workers} worker{'s' if self.workers != 1 else ''}"
        self._kind: str | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._queue: deque[TrialTask] = deque()
        self._futures: dict[Any, TrialTask] = {}
        self._attempts: dict[str, int] = {}
        self._suspects: deque[TrialTask] = deque()
        self._solo_pool: ProcessPoolExecutor | None = None
        self._solo: tuple[Any, TrialTask] | None = None

    def _new_pool(self, size: int) -> ProcessPoolExecutor:
        ctx = multiprocessing.get_context("spawn")
        # workers are spawned inside submit(): they start with one BLAS thread and SIGINT ignored
        with single_thread_env(), sigint_ignored():
            return ProcessPoolExecutor(max_workers=max(1, size), mp_context=ctx,
                                       initializer=init_worker, initargs=(self._kind,))

    def _submit(self, pool: ProcessPoolExecutor, task: TrialTask) -> Any:
        self._attempts[task.key] = self._attempts.get(task.key, 0) + 1
        with single_thread_env(), sigint_ignored():
            return pool.submit(execute, task)

    def _fill(self) -> None:
        while self._queue and len(self._futures) < self.IN_FLIGHT * self.workers:
            if self._pool is None:
                self._pool = self._new_pool(min(self.workers, len(self._queue)))
            task = self._queue.popleft()
            self._futures[self._submit(self._pool, task)] = task
        if self._solo is None and self._suspects:
            if self._solo_pool is None:
                self._solo_pool = self._new_pool(1)
            task = self._suspects.popleft()
            self._solo = (self._submit(self._solo_pool, task), task)

    def start(self, kind: str) -> None:
        """Remember the kind; the processes start with the first :meth:`submit`."""
        self._kind = kind

    def submit(self, tasks: Sequence[TrialTask]) -> None:
        """Queue ``tasks`` (the pool starts now, with at most one process per task)."""
        self._queue.extend(tasks)
        self._fill()

    def pending(self) -> int:
        """Trials not yet returned."""
        return len(self._queue) + len(self._futures) + len(self._suspects) + (self._solo is not None)

    def results(self, timeout: float) -> list[tuple[TrialTask, Any]]:
        """Finished trials (rows, or :class:`WorkerDied` for the trial that killed its worker)."""
        waiting = list(self._futures) + ([self._solo[0]] if self._solo is not None else [])
        if not waiting:
            return []
        done, _ = wait(waiting, timeout=timeout, return_when=FIRST_COMPLETED)
        out: list[tuple[TrialTask, Any]] = []
        broken: list[TrialTask] = []
        for fut in done:
            if self._solo is not None and fut is self._solo[0]:
                task = self._solo[1]
                self._solo = None
                try:
                    out.append((task, fut.result()))
                except BrokenProcessPool:  # alone in its pool: this trial killed the worker
                    self._stop_pool(self._solo_pool)
                    self._solo_pool = None
                    out.append((task, WorkerDied(f"the worker process running this trial died, in a pool of its "
                                                 f"own after {self._attempts[task.key] - 1} broken pools "
                                                 "(killed, out of memory, or crashed)")))
                except Exception as exc:
                    out.append((task, exc))
                continue
            task = self._futures.pop(fut)
            try:
                out.append((task, fut.result()))
            except BrokenProcessPool:
                broken.append(task)
            except Exception as exc:  # execute() never raises; this is pickling or the like
                out.append((task, exc))
        if broken:
            # the pool is dead: every trial in flight fails the same way; start a new pool
            broken += [self._futures.pop(f) for f in list(self._futures)]
            self._stop_pool(self._pool)
            self._pool = None
            for t in broken:
                if self._attempts[t.key] >= MAX_ATTEMPTS:
                    self._suspects.append(t)
                else:
                    self._queue.appendleft(t)
        self._fill()
        return out

    @staticmethod
    def _stop_pool(pool: ProcessPoolExecutor | None) -> None:
        """Cancel what has not started and terminate the workers now (running trials are lost).

        ``shutdown(cancel_futures=True)`` alone would wait for the running trials; the executor
        has no public way to terminate its workers before Python 3.14, hence ``_processes``.
        """
        if pool is None:
            return
        with sigint_ignored():  # a second Ctrl-C must not interrupt the clean-up
            procs = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=5)
                if p.is_alive():  # pragma: no cover (SIGTERM is not blocked by the workers)
                    p.kill()
                    p.join()

    def stop(self, *, now: bool = False) -> None:
        """Shut the pools down; ``now`` terminates the workers without waiting for running trials."""
        pools = [self._pool, self._solo_pool]
        self._pool = self._solo_pool = None
        self._queue.clear()
        if now:
            self._futures.clear()
            self._suspects.clear()
            self._solo = None
        for pool in pools:
            if pool is None:
                continue
            if now:
                self._stop_pool(pool)
            else:
                pool.shutdown(wait=True)


class DaskBackend:
    """Trials on a Dask cluster: a scheduler address, or a ``LocalCluster`` of ``local_workers``.

    A worker that dies is replaced by Dask, and its trials run elsewhere; a trial on which
    workers keep dying fails with ``KilledWorker`` (Dask's ``allowed-failures``), and a result
    lost with a worker after it finished is computed again (up to :attr:`MAX_SUBMISSIONS`).

    Args:
        scheduler: ``tcp://HOST:PORT`` of a running ``dask scheduler`` (its workers must have
            rhcast, the same version and code, installed).
        local_workers: start a ``LocalCluster`` of this many single-threaded worker processes
            instead (>= 1).
        connect_timeout: seconds to wait for the scheduler.

    Raises:
        ConfigError: neither or both of ``scheduler`` / ``local_workers``, or dask is missing.
    """

    #: submissions of one trial before a lost result is recorded as its error
    MAX_SUBMISSIONS = 3

    def __init__(self, scheduler: str | None = None, *, local_workers: int | None = None,
                 connect_timeout: float = 10.0) -> None:
        if (scheduler is None) == (local_workers is None):
            raise ConfigError("give either scheduler (tcp://HOST:PORT) or local_workers, not both or neither")
        if local_workers is not None and (isinstance(local_workers, bool) or not isinstance(local_workers, int)
                                          or local_workers < 1):
            raise ConfigError(f"local_workers must be an integer >= 1; got {local_workers!r}")
        if scheduler is not None and (not isinstance(scheduler, str) or "://" not in scheduler):
            raise ConfigError(f"scheduler must be an address like tcp://HOST:8786; got {scheduler!r}")
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise ConfigError("the Dask backend needs dask.distributed: pip install 'rhcast[dask]'") from None
        self.scheduler = scheduler
        self.local_workers = local_workers
        self.connect_timeout = float(connect_timeout)
        self.workers = local_workers or 0
        self.description = (f"Dask LocalCluster, {local_workers} worker{'s' if local_workers != 1 else ''}"
                            if local_workers else f"Dask scheduler {scheduler}")
        self._client: Any = None
        self._cluster: Any = None
        self._futures: dict[Any, TrialTask] = {}
        self._done: Any = None
        self._attempts: dict[str, int] = {}
        self._token = uuid.uuid4().hex[:8]

    def start(self, kind: str) -> None:
        """Connect (or start the local cluster) and check every worker's code digest.

        Raises:
            ConfigError: the scheduler cannot be reached, it has no workers, or a worker runs
                other code for this kind.
        """
        import logging

        import dask
        from distributed import Client, LocalCluster

        try:
            if self.local_workers is not None:
                # one task per worker at a time: a worker's death then takes only its own trial
                # with it (Dask counts every task on a dead worker towards KilledWorker)
                with single_thread_env(), sigint_ignored(), dask.config.set(
                        {"distributed.scheduler.worker-saturation": 1.0}):
                    self._cluster = LocalCluster(n_workers=self.local_workers, threads_per_worker=1, processes=True,
                                                 dashboard_address=None, silence_logs=logging.CRITICAL)
                self._client = Client(self._cluster, timeout=self.connect_timeout)
            else:
                self._client = Client(self.scheduler, timeout=self.connect_timeout)
        except OSError as exc:
            self.stop(now=True)
            raise ConfigError(f"cannot reach the Dask scheduler {self.scheduler}: {exc}") from None
        if self.local_workers is None:
            self._client.wait_for_workers(1, timeout=self.connect_timeout)
        mine = load_code(kind)
        try:
            theirs = self._client.run(load_code, kind)
        except Exception as exc:
            self.stop(now=True)
            raise ConfigError(f"the Dask workers cannot load {kind} trials: {type(exc).__name__}: {exc}") from None
        other = sorted(addr for addr, digest in theirs.items() if digest != mine)
        if other:
            self.stop(now=True)
            raise ConfigError(f"Dask workers {', '.join(other)} run other rhcast code for {kind} trials than this "
                              "client (install the same checkout or version on every worker)")
        self.workers = len(theirs)
        if self.local_workers is None:
            self.description = f"Dask scheduler {self.scheduler}, {self.workers} workers"

    def submit(self, tasks: Sequence[TrialTask]) -> None:
        """Queue ``tasks`` on the cluster (``pure=False``: never served from a cache)."""
        from distributed import as_completed

        if self._done is None:
            # results come with the futures, fetched in batches (not one round trip per trial)
            self._done = as_completed(with_results=True, raise_errors=False)
        for t in tasks:
            self._attempts[t.key] = self._attempts.get(t.key, 0) + 1
            # a readable key, unique to this client and attempt (another client may run the same trial)
            key = f"rhcast-trial-seed{t.seed}-{t.key[:12]}-{self._token}-{self._attempts[t.key]}"
            fut = self._client.submit(execute, t, pure=False, key=key)
            self._futures[fut] = t
            self._done.add(fut)

    def pending(self) -> int:
        """Trials not yet returned."""
        return len(self._futures)

    def results(self, timeout: float) -> list[tuple[TrialTask, Any]]:
        """Finished trials (rows, or the exception, e.g. ``KilledWorker`` after repeated worker deaths)."""
        if not self._futures or self._done is None:
            return []
        # as_completed keeps its own queue of finished futures: taking a batch is O(batch),
        # where waiting on the list of every pending future would be O(pending) per call
        deadline = time.monotonic() + timeout
        while not self._done.has_ready() and time.monotonic() < deadline:
            time.sleep(min(0.01, timeout))
        if not self._done.has_ready():
            return []
        out = []
        again = []
        for fut, res in self._done.next_batch(block=False):
            task = self._futures.pop(fut, None)
            fut.release()
            if task is None:
                continue
            if fut.status == "error":  # raise_errors=False hands (type, exception, traceback)
                exc = res[1] if isinstance(res, tuple) and len(res) == 3 else None
                res = exc if isinstance(exc, BaseException) else RuntimeError("Dask task failed")
            elif fut.status != "finished":  # "lost": its result died with a worker; run it again
                if self._attempts[task.key] < self.MAX_SUBMISSIONS:
                    again.append(task)
                    continue
                res = RuntimeError(f"the Dask task of this trial was {fut.status} {self._attempts[task.key]} times")
            out.append((task, res))
        self.submit(again)
        return out

    def stop(self, *, now: bool = False) -> None:
        """Cancel what is left and close the client (and the local cluster)."""
        client, cluster = self._client, self._cluster
        self._client = self._cluster = None
        with sigint_ignored():
            if client is not None:
                if self._futures:
                    with contextlib.suppress(Exception):
                        client.cancel(list(self._futures), force=True)
                self._futures.clear()
                self._done = None
                with contextlib.suppress(Exception):
                    client.close(timeout=2 if now else 10)
            if cluster is not None:
                with contextlib.suppress(Exception):
                    cluster.close(timeout=2 if now else 10)


def make_backend(*, workers: int | None = None, scheduler: str | None = None,
                 dask_local: int | None = None) -> LocalPool | DaskBackend:
    """The backend of the command-line options: at most one of ``workers``, ``scheduler`` and
    ``dask_local`` (none: a local pool on every core).

    Raises:
        ConfigError: more than one given, or an invalid value.
    """
    given = [n for n, v in (("workers", workers), ("scheduler", scheduler), ("dask_local", dask_local))
             if v is not None]
    if len(given) > 1:
        raise ConfigError(f"give at most one of workers, scheduler and dask_local; got {', '.join(given)}")
    if scheduler is not None:
        return DaskBackend(scheduler)
    if dask_local is not None:
        return DaskBackend(local_workers=dask_local)
    return LocalPool(workers)
