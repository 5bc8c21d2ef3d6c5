"""``rhcast verify``: re-run a logged run from its stored configuration and seed, compare its events.

A log's ``RunInfo`` record holds everything a run is a function of: the full configuration
and the root seed. :func:`verify_log` rebuilds the run from them (a co-simulation,
``kind = "cosim"``, from its :class:`~rhcast.sim.scenario.ScenarioConfig`; a network-only
run, ``kind = "network"``, from the trial parameters of
:func:`rhcast.tools.sweep.network.run_trial`), records the re-run's transmission events
and compares them with the log's, bit for bit (:func:`rhcast.logs.event_difference`).
The re-run lives here, in ``tools``, because ``logs`` imports neither ``sim`` nor
``control``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rhcast.errors import ConfigError, InputError
from rhcast.records import Record, RunInfo, Summary, Transmission

__all__ = ["VerifyResult", "verify_log", "rerun_records", "VERIFIABLE_KINDS"]

#: Run kinds whose logs can be re-run.
VERIFIABLE_KINDS = ("cosim", "network")


@dataclass(frozen=True)
class VerifyResult:
    """Outcome of :func:`verify_log`.

    Attributes:
        path: the log.
        run: the log's :class:`~rhcast.records.RunInfo`.
        logged: transmissions in the log (those compared).
        rerun: transmissions of the re-run (those compared).
        until: for a log that ends early (killed, truncated, interrupted), the simulated
            time up to which the events were compared; ``None`` for a finished run.
        difference: the first event that differs (:class:`~rhcast.logs.Difference`), or
            ``None``.
        notes: what the reader should know (recovered file, other rhcast version, ...).
        wall_time: seconds spent re-running.
    """

    path: Path
    run: RunInfo = field(repr=False)
    logged: int
    rerun: int
    until: float | None
    difference: Any
    notes: tuple[str, ...]
    wall_time: float

    @property
    def same(self) -> bool:
        """True when every compared transmission is identical."""
        return self.difference is None

    def to_json(self) -> dict[str, Any]:
        """JSON-ready form (``rhcast verify --json``)."""
        d = self.difference
        return {"path": str(self.path), "same": self.same, "kind": self.run.kind, "scenario": self.run.scenario,
                "seed": self.run.seed, "policy": self.run.policy, "logged": self.logged, "rerun": self.rerun,
                "until": self.until, "notes": list(self.notes), "wall_time": self.wall_time,
                "difference": None if d is None else {
                    "index": d.index, "t": d.t, "message": d.message,
                    "log": None if d.expected is None else d.expected.to_dict(),
                    "rerun": None if d.actual is None else d.actual.to_dict()}}


def rerun_records(info: RunInfo, *, until: float | None = None) -> list[Record]:
    """Re-run what ``info`` describes; its transmissions (and summary), in order.

    Args:
        info: the run.
        until: a co-simulation is run only to the first sample period reaching this time
            (the events before it do not depend on the run's duration).

    Raises:
        InputError: the kind cannot be re-run, or the run used a policy that its
            configuration does not name (a custom policy object).
        ConfigError: the stored configuration is not valid for this rhcast.
    """
    from rhcast.sim.cosim import Recorder

    keep = Recorder(types=(Transmission, Summary))
    if info.kind == "cosim":
        from rhcast.sim.cosim import run_cosim
        from rhcast.sim.scenario import ScenarioConfig

        try:
            cfg = ScenarioConfig.from_dict(info.config)
        except (ConfigError, ValueError, TypeError) as exc:
            text = "; ".join(str(exc).split("\n"))
            raise ConfigError(f"the log's configuration is not valid for this rhcast: {text}") from None
        if info.policy != cfg.policy.kind:
            raise InputError(f"the run's policy {info.policy!r} is not its configuration's policy.kind "
                             f"{cfg.policy.kind!r}: a run with a custom policy object cannot be re-run from its log")
        if until is not None:
            dt = cfg.policy.dt
            cfg = cfg.updated({"run": {"duration": max(dt, math.ceil(until / dt + 1e-9) * dt)}})
        run_cosim(cfg, seed=info.seed, observers=[keep])
    elif info.kind == "network":
        from rhcast.tools.sweep.network import KIND, run_trial

        params = info.config.get("params") if isinstance(info.config, dict) else None
        if not isinstance(params, dict):
            raise InputError("the network run's configuration has no 'params' table: it cannot be re-run")
        unknown = sorted(set(params) - set(KIND.defaults()))
        if unknown:
            raise ConfigError(f"the log's network parameters {unknown} are unknown to this rhcast: it cannot re-run them")
        params = {**KIND.defaults(), **params}  # parameters added since the log was written: their defaults
        run_trial(params, info.seed, observers=[keep])
    else:
        raise InputError(f"a run of kind {info.kind!r} cannot be re-run; verify knows {', '.join(VERIFIABLE_KINDS)}")
    return keep.records


def verify_log(path: str | Path) -> VerifyResult:
    """Re-run a logged run from its configuration and seed and compare the transmission events.

    For a log that ends early (a killed, truncated or interrupted run) the events are
    compared up to the log's last simulated time; the result says so.

    Args:
        path: the ``.mcap`` log.

    Returns:
        The :class:`VerifyResult` (``same`` or the first ``difference``).

    Raises:
        LogError: the file is missing, not MCAP, unreadable or from a newer schema.
        InputError: the log has no run information, or a run that cannot be re-run.
        ConfigError: its configuration is not valid for this rhcast.
    """
    import rhcast
    from rhcast.logs import event_difference, read_log
    from rhcast.logs.writer import run_environment

    log = read_log(path, topics=(RunInfo.TOPIC, Transmission.TOPIC, "/rhcast/summary"))
    info = log.run
    if info is None:
        raise InputError(f"{path}: the log holds no run information (RunInfo): there is nothing to re-run")
    notes: list[str] = []
    rec = log.recovery
    if not rec.complete:
        notes.append(f"the log is damaged or unfinished: {rec.describe()}")
    env = log.environment or {}
    now = run_environment("")
    if env.get("rhcast_version") not in (None, now["rhcast_version"]) or \
            (env.get("git_describe") and now["git_describe"] and env.get("git_describe") != now["git_describe"]):
        notes.append(f"the log was written by rhcast {env.get('rhcast_version')} (git {env.get('git_describe')}); "
                     f"this is rhcast {rhcast.__version__} (git {now['git_describe']})")
    logged = list(log[Transmission])
    until = None
    finished = log.summary is not None and not log.summary.metrics.get("interrupted", False)
    if not finished:
        # a log that ends early is a prefix of the run: compare the events up to its end
        until = float(rec.last_time if rec.last_time is not None else (log.end_time or 0.0))
        if log.summary is not None:
            until = max(until, float(log.summary.t))
        notes.append(f"compared the events up to t = {until:g} s, where the log ends")
    start = time.perf_counter()
    again = rerun_records(info, until=until)
    wall = time.perf_counter() - start
    redone = [r for r in again if isinstance(r, Transmission) and (until is None or r.t <= until)]
    for bad in rec.damaged:  # events in a chunk lost to damage are not in the log: leave them out
        if bad.t_start is not None and bad.t_end is not None:
            redone = [r for r in redone if not bad.t_start <= r.t <= bad.t_end]
            notes.append(f"left out the events in t = [{bad.t_start:g}, {bad.t_end:g}] s: the log's chunk there "
                         f"is damaged ({bad.reason})")
        else:
            notes.append(f"a damaged stretch of the log ({bad.reason}, {bad.length} bytes at {bad.offset}) has no "
                         f"readable time span: a difference may come from it")
    if info.kind == "network" and not logged and redone and log.counts.get(Transmission.TOPIC, 0) == 0:
        raise InputError(f"{path}: this network log holds no transmission events (it was written before network "
                         f"runs logged them): there is nothing to compare; run the trial again to log them")
    diff = event_difference(logged, redone, time_tol=0.0, labels=("log", "re-run"))
    return VerifyResult(path=Path(path), run=info, logged=len(logged), rerun=len(redone), until=until,
                        difference=diff, notes=tuple(notes), wall_time=wall)
