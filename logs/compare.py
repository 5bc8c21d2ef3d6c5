"""Comparing runs record by record: reproducibility checks and golden-log regression tests.

- :func:`event_difference`: the first transmission that differs between two runs (exact,
  or within a time tolerance); what ``rhcast verify`` reports.
- :func:`golden_difference` / :func:`assert_matches_golden`: a run against a stored golden
  log, within stated :class:`Tolerances`: the transmission events (times, receivers,
  senders), the informed count at every sample, and the summary metrics.

A run is given as a log path, a :class:`~rhcast.logs.LogContents`, or the records a run
emitted (a list of :mod:`rhcast.records` records, or an observer with a ``records`` list
such as :class:`rhcast.sim.cosim.Recorder`). Only :mod:`rhcast.records` is needed, so a
regression test can compare a run in memory without writing it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from rhcast.errors import InputError
from rhcast.logs.reader import LogContents, read_log
from rhcast.records import RECORD_TYPES, Informed, Record, RunInfo, Summary, Transmission

__all__ = ["Tolerances", "Difference", "event_difference", "golden_difference", "assert_matches_golden",
           "run_records"]

#: Summary metrics that measure the machine, not the run; never compared.
WALL_CLOCK_METRICS = ("wall_time", "realtime_factor")


@dataclass(frozen=True)
class Tolerances:
    """How far a run may be from its golden log and still match.

    The defaults accept the last-digit differences that another CPU, BLAS or compiler may
    cause in floating-point results, and nothing else: every event must be the same
    transmission (receiver and sender) at the same time to within ``event_time``.

    Attributes:
        event_time: largest allowed ``|t - t_golden|`` of a transmission (and of a sample
            time), s. ``0`` asks for bit-identical times.
        informed: largest allowed difference in the number of informed robots at a sample.
        metrics_rtol, metrics_atol: a summary metric ``x`` matches ``g`` when
            ``|x - g| <= metrics_atol + metrics_rtol * |g|`` (``math.isclose``); strings,
            booleans and ``None`` must be equal, NaN matches NaN.
        ignore_metrics: metric names not compared (at any depth: ``"reliability"`` skips
            the whole table); the wall-clock metrics are never compared.
    """

    event_time: float = 1e-9
    informed: int = 0
    metrics_rtol: float = 1e-9
    metrics_atol: float = 1e-12
    ignore_metrics: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in ("event_time", "metrics_rtol", "metrics_atol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"Tolerances.{name} must be a finite number >= 0; got {v!r}")
        if not (isinstance(self.informed, int) and not isinstance(self.informed, bool) and self.informed >= 0):
            raise InputError(f"Tolerances.informed must be an integer >= 0; got {self.informed!r}")
        if isinstance(self.ignore_metrics, str) or not all(isinstance(k, str) for k in self.ignore_metrics):
            raise InputError(f"Tolerances.ignore_metrics must be a tuple of metric names; got {self.ignore_metrics!r}")


@dataclass(frozen=True)
class Difference:
    """The first place where a run and its reference differ.

    Attributes:
        what: ``"transmission"``, ``"informed"``, ``"metric"`` or ``"summary"``.
        index: position of the record in its topic (``None`` for metrics).
        t: simulated time of the difference, s (``None`` if not timed).
        key: the metric's path (``"rate_ratio.pooled"``, ``"t_inform[4]"``) or ``""``.
        expected: the reference's value (a record, a number, ...; ``None`` if it has none).
        actual: the run's value (``None`` if it has none).
        message: one readable paragraph saying all of the above.
    """

    what: str
    index: int | None
    t: float | None
    key: str
    expected: Any
    actual: Any
    message: str

    def __str__(self) -> str:
        return self.message


def run_records(run_or_log: Any) -> dict[str, list[Record]]:
    """The records of a run by topic, from a log path, a ``LogContents`` or the records themselves.

    Args:
        run_or_log: a ``.mcap`` path (``str`` or path-like; read with
            :func:`~rhcast.logs.read_log`), a :class:`~rhcast.logs.LogContents`, an
            iterable of records, an object with a ``records`` list (a recorder), or a
            mapping topic -> records (what this function returns).

    Raises:
        LogError: the log cannot be read.
        InputError: anything else.
    """
    if isinstance(run_or_log, (str, os.PathLike)):
        run_or_log = read_log(run_or_log)
    if isinstance(run_or_log, LogContents):
        return {topic: list(recs) for topic, recs in run_or_log.records.items()}
    if isinstance(run_or_log, Mapping) and all(k in RECORD_TYPES for k in run_or_log):
        return {topic: list(recs) for topic, recs in run_or_log.items()}  # already by topic
    recs = getattr(run_or_log, "records", run_or_log)
    if isinstance(recs, Mapping) or not isinstance(recs, Iterable):
        raise InputError(f"run_or_log must be a log path, a LogContents or the records of a run; "
                         f"got {type(run_or_log).__name__}")
    out: dict[str, list[Record]] = {}
    for r in recs:
        if not isinstance(r, Record):
            raise InputError(f"run_or_log must hold rhcast.records records; got a {type(r).__name__}")
        out.setdefault(r.TOPIC, []).append(r)
    return out


def _tx(r: Transmission | None) -> str:
    if r is None:
        return "no such transmission"
    return f"t = {r.t!r} s, robot {r.receiver} informed by robot {r.sender}"


def event_difference(expected: Sequence[Transmission], actual: Sequence[Transmission], *,
                     time_tol: float = 0.0, labels: tuple[str, str] = ("log", "re-run")) -> Difference | None:
    """The first transmission event that differs, or ``None`` when both runs have the same events.

    Events are compared in order: the ``k``-th of each must have the same receiver and
    sender and times within ``time_tol`` (``0``: bit for bit, ``t == t'``); a run with more
    events differs at the first extra one.

    Args:
        expected, actual: the two runs' :class:`~rhcast.records.Transmission` records.
        time_tol: largest allowed time difference, s.
        labels: names of ``expected`` and ``actual`` in the message.
    """
    a, b = labels
    for k in range(max(len(expected), len(actual))):
        e = expected[k] if k < len(expected) else None
        x = actual[k] if k < len(actual) else None
        same = (e is not None and x is not None and e.receiver == x.receiver and e.sender == x.sender
                and (e.t == x.t if time_tol == 0 else abs(e.t - x.t) <= time_tol))
        if same:
            continue
        t = e.t if e is not None else x.t  # type: ignore[union-attr]
        if e is not None and x is not None:
            why = ("different robots" if (e.receiver, e.sender) != (x.receiver, x.sender) else
                   f"times differ by {x.t - e.t:.3g} s" + (f" (tolerance {time_tol:g} s)" if time_tol else ""))
        else:
            why = f"the {a if e is None else b} has only {k} transmissions"
        msg = (f"transmission #{k} differs ({why}): {a}: {_tx(e)}; {b}: {_tx(x)}"
               f" ({len(expected)} transmissions in the {a}, {len(actual)} in the {b})")
        return Difference("transmission", k, t, "", e, x, msg)
    return None


def _informed_difference(expected: Sequence[Informed], actual: Sequence[Informed], tol: Tolerances,
                         labels: tuple[str, str]) -> Difference | None:
    a, b = labels
    for k in range(max(len(expected), len(actual))):
        e = expected[k] if k < len(expected) else None
        x = actual[k] if k < len(actual) else None
        if e is None or x is None:
            have = a if x is None else b
            r = e if e is not None else x
            return Difference("informed", k, r.t, "", e, x,  # type: ignore[union-attr]
                              f"informed sample #{k} at t = {r.t!r} s is only in the {have} "  # type: ignore[union-attr]
                              f"({len(expected)} samples in the {a}, {len(actual)} in the {b})")
        ce, cx = int(e.informed.sum()), int(x.informed.sum())
        if abs(e.t - x.t) > tol.event_time or abs(ce - cx) > tol.informed:
            return Difference("informed", k, e.t, "", ce, cx,
                              f"informed sample #{k} differs: {a}: {ce} robots informed at t = {e.t!r} s; "
                              f"{b}: {cx} at t = {x.t!r} s (tolerance {tol.informed} robots, {tol.event_time:g} s)")
    return None


def _flatten(value: Any, prefix: str, out: dict[str, Any], ignore: set[str]) -> None:
    if isinstance(value, Mapping):
        for k, v in value.items():
            if str(k) in ignore:
                continue
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out, ignore)
    elif isinstance(value, (list, tuple)):
        out[f"{prefix}#len"] = len(value)
        for i, v in enumerate(value):
            _flatten(v, f"{prefix}[{i}]", out, ignore)
    else:
        out[prefix] = value


def _same_value(e: Any, x: Any, tol: Tolerances) -> bool:
    num = (int, float)
    if isinstance(e, bool) or isinstance(x, bool) or not (isinstance(e, num) and isinstance(x, num)):
        return type(e) is type(x) and e == x or (e is None and x is None)
    if math.isnan(e) or math.isnan(x):
        return math.isnan(e) and math.isnan(x)
    return math.isclose(x, e, rel_tol=tol.metrics_rtol, abs_tol=tol.metrics_atol)


def _metrics_difference(expected: Summary | None, actual: Summary | None, tol: Tolerances,
                        labels: tuple[str, str]) -> Difference | None:
    a, b = labels
    if expected is None or actual is None:
        if expected is None and actual is None:
            return None
        missing = a if expected is None else b
        return Difference("summary", None, None, "", expected, actual,
                          f"the {missing} has no summary (the run did not finish)")
    ignore = set(WALL_CLOCK_METRICS) | set(tol.ignore_metrics)
    fe: dict[str, Any] = {}
    fx: dict[str, Any] = {}
    _flatten(expected.metrics, "", fe, ignore)
    _flatten(actual.metrics, "", fx, ignore)
    for key in list(fe) + [k for k in fx if k not in fe]:
        e, x = fe.get(key, KeyError), fx.get(key, KeyError)
        if e is KeyError or x is KeyError:
            return Difference("metric", None, expected.t, key, None if e is KeyError else e,
                              None if x is KeyError else x,
                              f"summary metric {key!r} is only in the {a if x is KeyError else b}")
        if not _same_value(e, x, tol):
            where = key.removesuffix("#len")
            what = f"length of {where!r}" if key.endswith("#len") else f"summary metric {key!r}"
            return Difference("metric", None, expected.t, key, e, x,
                              f"{what} differs: {a}: {e!r}; {b}: {x!r} "
                              f"(tolerance rtol {tol.metrics_rtol:g}, atol {tol.metrics_atol:g})")
    return None


def _one(recs: dict[str, list[Record]], cls: type) -> Any:
    got = recs.get(cls.TOPIC, [])
    return got[-1] if got else None


def golden_difference(run_or_log: Any, golden: Any, *, tolerances: Tolerances = Tolerances()) -> Difference | None:
    """The first difference between a run and its golden log, or ``None`` if it matches.

    Compared in this order, each record stream in emission order: the transmission events
    (:func:`event_difference` with ``tolerances.event_time``), the informed count at every
    sample, then the summary metrics (flattened: ``rate_ratio.pooled``, ``t_inform[4]``).

    Args:
        run_or_log: the run (see :func:`run_records`).
        golden: the golden run, usually the path of its log (same forms).
        tolerances: what counts as the same (:class:`Tolerances`).

    Raises:
        LogError: a log cannot be read.
        InputError: bad arguments.
    """
    if not isinstance(tolerances, Tolerances):
        raise InputError(f"tolerances must be a rhcast.logs.Tolerances; got {type(tolerances).__name__}")
    run, gold = run_records(run_or_log), run_records(golden)
    labels = ("golden", "run")
    tx = event_difference(gold.get(Transmission.TOPIC, []), run.get(Transmission.TOPIC, []),
                          time_tol=tolerances.event_time, labels=labels)
    if tx is not None:
        return tx
    inf = _informed_difference(gold.get(Informed.TOPIC, []), run.get(Informed.TOPIC, []), tolerances, labels)
    if inf is not None:
        return inf
    return _metrics_difference(_one(gold, Summary), _one(run, Summary), tolerances, labels)


def _identity(info: RunInfo | None) -> str:
    if info is None:
        return "(no run info)"
    return f"{info.kind} {info.scenario!r}, seed {info.seed}, {info.n} robots, policy {info.policy}"


def assert_matches_golden(run_or_log: Any, golden_path: Any, *, tolerances: Tolerances = Tolerances()) -> None:
    """Assert that a run matches a stored golden log, for headless regression tests.

    Args:
        run_or_log: the run: a log path, a :class:`~rhcast.logs.LogContents`, or the
            records it emitted (a list, or a recorder with a ``records`` list).
        golden_path: the golden log (usually a path; the same forms are accepted).
        tolerances: what counts as the same (:class:`Tolerances`; the defaults allow only
            floating-point noise).

    Raises:
        AssertionError: the run differs; the message names the first difference (the
            transmission with its time and robots, the sample, or the metric, with both
            values) and the two runs' identities when they differ.
        LogError: a log cannot be read (missing, not MCAP, newer schema, ...).

    Example:
        >>> assert_matches_golden("runs/new.mcap", "tests/golden/formation-0.mcap",   # doctest: +SKIP
        ...                       tolerances=Tolerances(event_time=1e-6))
    """
    run, gold = run_records(run_or_log), run_records(golden_path)
    diff = golden_difference(run, gold, tolerances=tolerances)
    if diff is None:
        return
    ri, gi = _one(run, RunInfo), _one(gold, RunInfo)
    lines = [f"run does not match golden {golden_path if isinstance(golden_path, (str, os.PathLike)) else ''}"
             .rstrip() + ":", f"  {diff.message}"]
    if ri is not None and gi is not None and (ri.seed, ri.config) != (gi.seed, gi.config):
        what = "seed" if ri.seed != gi.seed else "configuration"
        lines.append(f"  note: the runs differ in their {what}: golden {_identity(gi)}; run {_identity(ri)}")
    raise AssertionError("\n".join(lines))
