"""A rerun recording of an rhcast log: the forest, the robots and links over time, and plots.

Everything is sent on the ``sim_time`` timeline (a duration timeline, simulated seconds), in
bulk with ``send_columns`` (one call per entity for the whole run), so a 100-robot minute
replays in about a second. Entities:

==============================  ============================================================
``world/forest``                 the forest frame: a y flip, so that y points up (static)
``world/forest/trees``           trees as filled discs of their radius (static)
``world/forest/bounds``          the forest box (static)
``world/forest/trajectories``           each robot's whole path, one faint line per robot (static)
``world/forest/robots``                 robots at every ``Poses``: orange informed, blue uninformed
``world/forest/links``                  links in range at every ``Links``: green in line of sight,
                                 red blocked; width grows with the rate
``world/forest/targets``                motion targets at every ``Targets``
``plots/informed/count``         robots informed (exact: from the transmissions), a step line
``plots/informed/sampled``       informed count the policy saw at each sample
``plots/informed/predicted``     ``n - sum(q)``: the decision's prediction for ``t + dt``
``plots/informed/bounds``        moment-closure bounds on ``E[S(t + dt)]``, where logged
``plots/omega``                  per robot, the sum of the desired rates into it (``sum_j omega_ij``)
``plots/controller/status``      0 optimal, 1 relaxed, 2 fallback (other statuses 3, 4, ...)
``plots/controller/slack``       constraint slack of each decision
``plots/controller/solve_time``  wall-clock seconds of each decision
``log/controller``               a line per decision that was not optimal
``log/run``                      run start and the summary metrics
==============================  ============================================================

Predictions and bounds are plotted at the time they are about, ``t + dt``. rerun's 2D views
draw y downwards (image convention); the ``world/forest`` transform flips it, so the forest
appears as in a y-up plot while the entities keep the log's coordinates (metres).
"""

from __future__ import annotations

import time
import urllib.parse
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from rhcast.errors import InputError
from rhcast.logs.reader import LogContents, read_log
from rhcast.records import DecisionRecord, Forest, Informed, Links, Poses, RunInfo, Summary, Targets, Transmission

__all__ = ["REPLAY_TOPICS", "send_log", "default_blueprint", "save_rrd", "spawn_viewer", "serve_web", "ReplayStats",
           "web_viewer_url", "STATUS_CODES", "TIMELINE"]

TIMELINE = "sim_time"
#: Record topics a replay draws (``read_log(path, topics=REPLAY_TOPICS)`` skips the others).
REPLAY_TOPICS = tuple(c.TOPIC for c in (RunInfo, Forest, Poses, Links, Transmission, Informed, DecisionRecord,
                                        Targets, Summary))
#: Plot value of each controller status; unknown statuses get the next integers.
STATUS_CODES = {"optimal": 0, "relaxed": 1, "fallback": 2}

_TREE = (77, 140, 64, 255)
_BOUNDS = (150, 150, 150, 255)
_INFORMED = (255, 140, 26, 255)
_UNINFORMED = (64, 128, 242, 255)
_LOS = (51, 204, 77, 255)
_BLOCKED = (230, 51, 51, 160)
_TARGET = (190, 190, 190, 200)
_TRAIL = (160, 160, 200, 90)


@dataclass(frozen=True)
class ReplayStats:
    """What :func:`send_log` sent.

    Attributes:
        rows: temporal rows per entity path (static entities count 1).
        seconds: wall-clock seconds spent building and sending.
    """

    rows: Mapping[str, int]
    seconds: float


def _rr() -> Any:
    import rerun as rr

    return rr


def _load(log: LogContents | str | PathLike[str]) -> LogContents:
    return log if isinstance(log, LogContents) else read_log(log, topics=REPLAY_TOPICS)


def _robot_radius(log: LogContents, override: float | None) -> float:
    if override is not None:
        if not (np.isfinite(override) and override > 0):
            raise InputError(f"robot_radius must be a positive number of metres; got {override!r}")
        return float(override)
    config = log.run.config if log.run is not None else {}
    for key in ("robot_radius",):
        if isinstance(config.get(key), (int, float)) and config[key] > 0:
            return float(config[key])
    robots = config.get("robots")
    if isinstance(robots, dict) and isinstance(robots.get("radius"), (int, float)) and robots["radius"] > 0:
        return float(robots["radius"])
    return 0.3


def _first_informed(log: LogContents, n: int) -> np.ndarray:
    """Time each robot became informed (inf: never), from samples and transmissions."""
    first = np.full(n, np.inf)
    for rec in log[Informed]:
        assert isinstance(rec, Informed)
        flags = np.asarray(rec.informed, dtype=bool)[:n]
        idx = np.flatnonzero(flags)
        first[idx] = np.minimum(first[idx], rec.t)
    for rec in log[Transmission]:
        assert isinstance(rec, Transmission)
        if 0 <= rec.receiver < n:
            first[rec.receiver] = min(first[rec.receiver], rec.t)
    return first


def _decision_horizon(times: np.ndarray, config: Mapping[str, Any]) -> np.ndarray:
    """``dt`` of each decision: the gap to the next one (the last repeats the median gap)."""
    if len(times) == 0:
        return times
    gaps = np.diff(times)
    fallback = float(np.median(gaps)) if len(gaps) else float(config.get("dt", 0.0) or 0.0)
    return np.append(gaps, fallback)


def _n_robots(log: LogContents) -> int:
    if log.run is not None:
        return int(log.run.n)
    poses = log[Poses]
    return len(poses[0].positions) if poses else 0  # type: ignore[attr-defined]


def send_log(log: LogContents | str | PathLike[str], recording: Any, *,
             robot_radius: float | None = None) -> ReplayStats:
    """Send a log's contents to a rerun recording stream (whatever its sinks are).

    Args:
        log: a :class:`~rhcast.logs.LogContents` or the path of a log.
        recording: a ``rerun.RecordingStream``.
        robot_radius: drawn robot radius, m (default: the run's ``robot_radius``, else 0.3).

    Returns:
        Rows sent per entity and the time it took.

    Raises:
        LogError: the log cannot be read (see :func:`rhcast.logs.read_log`).
        InputError: ``robot_radius`` is not positive.
    """
    rr = _rr()
    start = time.perf_counter()
    log = _load(log)
    radius = _robot_radius(log, robot_radius)
    rows: dict[str, int] = {}
    n = _n_robots(log)

    def static(path: str, archetype: Any) -> None:
        recording.log(path, archetype, static=True)
        rows[path] = 1

    def columns(path: str, times: np.ndarray, cols: Any) -> None:
        rr.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(times, dtype=float))],
                        columns=cols, recording=recording)
        rows[path] = len(times)

    run = log.run
    if run is not None:
        static("log/run", rr.TextLog(f"{run.kind} run {run.scenario!r}: seed {run.seed}, {run.n} robots, policy "
                                     f"{run.policy}; log {log.path.name}: {log.recovery.describe()}", level="INFO"))
    recording.log("world/forest", rr.Transform3D(mat3x3=[[1, 0, 0], [0, -1, 0], [0, 0, 1]]), static=True)
    forest = log.forest
    if forest is not None:
        static("world/forest/trees", rr.Points2D(np.asarray(forest.centers).reshape(-1, 2),
                                                 radii=np.asarray(forest.radii, dtype=np.float32), colors=_TREE))
        static("world/forest/bounds", rr.Boxes2D(mins=[0.0, 0.0], sizes=[forest.width, forest.height],
                                                 colors=_BOUNDS))

    poses = [p for p in log[Poses] if isinstance(p, Poses) and len(p.positions) == n]
    first = _first_informed(log, n)
    tp = np.array([p.t for p in poses])
    if poses:
        P = np.stack([np.asarray(p.positions, dtype=float) for p in poses])  # (T, n, 2)
        informed = first[None, :] <= tp[:, None]
        colors = np.where(informed.reshape(-1, 1), np.array(_INFORMED, dtype=np.uint8),
                          np.array(_UNINFORMED, dtype=np.uint8))
        columns("world/forest/robots", tp, rr.Points2D.columns(
            positions=P.reshape(-1, 2), colors=colors, radii=np.full(P.shape[0] * n, radius, dtype=np.float32),
        ).partition(np.full(len(poses), n)))
        static("world/forest/trajectories", rr.LineStrips2D([P[:, i, :] for i in range(n)], colors=_TRAIL,
                                                     radii=np.float32(radius / 4)))

    # links, drawn between the robots' positions at the link time
    links = [rec for rec in log[Links] if isinstance(rec, Links)]
    if links and poses:
        strips, cols, widths, lengths = [], [], [], []
        tl = np.array([rec.t for rec in links])
        at = np.clip(np.searchsorted(tp, tl, side="right") - 1, 0, len(poses) - 1)
        for rec, k in zip(links, at):
            pairs = np.asarray(rec.pairs, dtype=np.int64).reshape(-1, 2)
            up = np.asarray(rec.in_range, dtype=bool)
            if len(pairs) and pairs.max(initial=-1) >= n:
                up = up & (pairs.max(axis=1) < n)
            clear = up & np.asarray(rec.los, dtype=bool)
            sel = pairs[up]
            pos = P[k]
            strips.append(np.stack([pos[sel[:, 0]], pos[sel[:, 1]]], axis=1))
            rate = np.asarray(rec.rate, dtype=float)[up]
            top = float(np.nanmax(rate)) if rate.size and np.nanmax(rate) > 0 else 1.0
            c = clear[up]
            cols.append(np.where(c[:, None], np.array(_LOS, dtype=np.uint8), np.array(_BLOCKED, dtype=np.uint8)))
            widths.append(np.where(c, radius * (0.1 + 0.4 * np.nan_to_num(rate / top)), radius * 0.08))
            lengths.append(len(sel))
        columns("world/forest/links", tl, rr.LineStrips2D.columns(
            strips=np.concatenate(strips) if strips else np.zeros((0, 2, 2)),
            colors=np.concatenate(cols), radii=np.concatenate(widths).astype(np.float32),
        ).partition(np.array(lengths)))

    targets = [rec for rec in log[Targets] if isinstance(rec, Targets) and len(rec.targets) == n]
    if targets:
        T = np.stack([np.asarray(rec.targets, dtype=float).reshape(-1, 2) for rec in targets])
        columns("world/forest/targets", np.array([rec.t for rec in targets]), rr.Points2D.columns(
            positions=T.reshape(-1, 2), colors=np.tile(np.array(_TARGET, dtype=np.uint8), (T.shape[0] * n, 1)),
            radii=np.full(T.shape[0] * n, radius / 2, dtype=np.float32)).partition(np.full(len(targets), n)))

    # informed count: a step each time a robot becomes informed
    if n:
        finite = np.sort(first[np.isfinite(first)])
        t0 = float(min(finite[0] if finite.size else 0.0, log.start_time or 0.0))
        later = finite[finite > t0]
        times = np.concatenate([[t0], later])
        counts = (np.sum(first <= t0) + np.arange(later.size + 1)).astype(float)
        recording.log("plots/informed/count", rr.SeriesLines(names="informed (exact)", colors=_INFORMED,
                                                            interpolation_mode="StepAfter"), static=True)
        columns("plots/informed/count", times, rr.Scalars.columns(scalars=counts))
    samples = [rec for rec in log[Informed] if isinstance(rec, Informed)]
    if samples:
        recording.log("plots/informed/sampled", rr.SeriesPoints(names="informed (sampled)", colors=(120, 120, 120),
                                                                markers="circle", marker_sizes=2.0), static=True)
        columns("plots/informed/sampled", np.array([s.t for s in samples]),
                rr.Scalars.columns(scalars=np.array([np.sum(s.informed) for s in samples], dtype=float)))

    decisions = [rec for rec in log[DecisionRecord] if isinstance(rec, DecisionRecord)]
    if decisions:
        td = np.array([d.t for d in decisions])
        ahead = td + _decision_horizon(td, run.config if run is not None else {})
        predicted = np.array([len(d.q) - float(np.nansum(d.q)) for d in decisions])
        recording.log("plots/informed/predicted", rr.SeriesLines(names="predicted E[S(t+dt)]",
                                                                 colors=(200, 100, 220)), static=True)
        columns("plots/informed/predicted", ahead, rr.Scalars.columns(scalars=predicted))
        bounded = [(a, d.informed_bounds) for a, d in zip(ahead, decisions) if d.informed_bounds is not None]
        if bounded:
            B = np.array([np.asarray(b, dtype=float).reshape(2) for _, b in bounded])
            recording.log("plots/informed/bounds", rr.SeriesLines(names=["lower bound", "upper bound"],
                                                                  colors=[(90, 90, 90), (90, 90, 90)]), static=True)
            columns("plots/informed/bounds", np.array([a for a, _ in bounded]),
                    rr.Scalars.columns(scalars=B.reshape(-1)).partition(np.full(len(B), 2)))
        if n:
            omega = np.zeros((len(decisions), n))
            for k, d in enumerate(decisions):
                E = np.asarray(d.edges, dtype=np.int64).reshape(-1, 2)
                keep = (E[:, 0] < n) & (E[:, 0] >= 0)
                np.add.at(omega[k], E[keep, 0], np.asarray(d.omega, dtype=float)[keep])
            recording.log("plots/omega", rr.SeriesLines(names=[f"robot {i}" for i in range(n)]), static=True)
            columns("plots/omega", td, rr.Scalars.columns(scalars=omega.reshape(-1)).partition(np.full(len(td), n)))
        codes = dict(STATUS_CODES)
        for d in decisions:
            codes.setdefault(d.status, len(codes))
        recording.log("plots/controller/status", rr.SeriesPoints(
            names="status (0 optimal, 1 relaxed, 2 fallback)", markers="diamond", marker_sizes=3.0), static=True)
        columns("plots/controller/status", td, rr.Scalars.columns(
            scalars=np.array([codes[d.status] for d in decisions], dtype=float)))
        recording.log("plots/controller/slack", rr.SeriesLines(names="slack"), static=True)
        columns("plots/controller/slack", td, rr.Scalars.columns(
            scalars=np.array([d.slack for d in decisions], dtype=float)))
        recording.log("plots/controller/solve_time", rr.SeriesLines(names="solve time, s"), static=True)
        columns("plots/controller/solve_time", td, rr.Scalars.columns(
            scalars=np.array([d.solve_time for d in decisions], dtype=float)))
        odd = [d for d in decisions if d.status != "optimal"]
        if odd:
            columns("log/controller", np.array([d.t for d in odd]), rr.TextLog.columns(
                text=[f"{d.status}: slack {d.slack:.3g}, {d.iterations} iterations"
                      + (f" ({d.message})" if d.message else "") for d in odd],
                level=["ERROR" if d.status == "fallback" else "WARN" for d in odd]))

    summary = log.summary
    if isinstance(summary, Summary):
        recording.set_time(TIMELINE, duration=float(summary.t))
        shown = ", ".join(f"{k}={v}" for k, v in summary.metrics.items())
        recording.log("log/run", rr.TextLog(f"summary at t={summary.t:.3f} s: {shown}", level="INFO"))
        rows["log/run"] = rows.get("log/run", 0) + 1
    return ReplayStats(rows=rows, seconds=time.perf_counter() - start)


def default_blueprint(log: LogContents | None = None) -> Any:
    """The 2D forest view beside the informed-count, omega and controller plots and the log."""
    import rerun.blueprint as rrb

    forest = log.forest if log is not None else None
    bounds = None
    if forest is not None:
        pad = 0.03 * max(forest.width, forest.height)
        # in the view's frame, after the y flip of world/forest
        bounds = rrb.VisualBounds2D(x_range=[-pad, forest.width + pad], y_range=[-forest.height - pad, pad])
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="world", name="forest", visual_bounds=bounds),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="plots/informed", name="informed robots"),
                rrb.TimeSeriesView(origin="plots/omega", name="omega per robot (sum of desired rates in), 1/s",
                                   plot_legend=rrb.PlotLegend(visible=False)),
                rrb.TimeSeriesView(origin="plots/controller", name="controller"),
                rrb.TextLogView(origin="log", name="log"),
                row_shares=[3, 2, 2, 1],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=TIMELINE),
    )


def _stream(log: LogContents, recording_id: str | None) -> Any:
    rr = _rr()
    rid = recording_id or f"{log.path.stem}"
    return rr.RecordingStream("rhcast", recording_id=rid, send_properties=True)


def save_rrd(log: LogContents | str | PathLike[str], out: str | PathLike[str], *,
             robot_radius: float | None = None, recording_id: str | None = None) -> ReplayStats:
    """Write a rerun recording (``.rrd``, with the default blueprint) of a log, headless.

    Args:
        log: a :class:`~rhcast.logs.LogContents` or the path of a log.
        out: the ``.rrd`` file to write (parent folders are created).
        robot_radius: drawn robot radius, m.
        recording_id: rerun recording id (default: the log's file stem).

    Returns:
        What was sent (:class:`ReplayStats`).
    """
    rr = _rr()
    log = _load(log)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = _stream(log, recording_id)
    rec.set_sinks(rr.FileSink(str(out)), default_blueprint=default_blueprint(log))
    try:
        stats = send_log(log, rec, robot_radius=robot_radius)
        rec.flush()
    finally:
        rec.disconnect()
    return stats


def spawn_viewer(log: LogContents | str | PathLike[str], *, port: int = 9876, save: str | PathLike[str] | None = None,
                 robot_radius: float | None = None) -> ReplayStats:
    """Open the desktop rerun viewer on a log (and optionally also write ``save`` as ``.rrd``)."""
    rr = _rr()
    log = _load(log)
    rec = _stream(log, None)
    rr.spawn(port=port, connect=False, hide_welcome_screen=True)
    sinks = [rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy")]
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    rec.set_sinks(*sinks, default_blueprint=default_blueprint(log))
    stats = send_log(log, rec, robot_radius=robot_radius)
    rec.flush()
    return stats


def web_viewer_url(grpc_uri: str, web_port: int, host: str = "127.0.0.1") -> str:
    """URL of the hosted web viewer that connects to the gRPC server at ``grpc_uri``."""
    return f"http://{host}:{web_port}/?url={urllib.parse.quote(grpc_uri, safe=':/')}"


def serve_web(log: LogContents | str | PathLike[str], *, grpc_port: int = 9876, web_port: int = 9090,
              save: str | PathLike[str] | None = None, robot_radius: float | None = None,
              host: str = "127.0.0.1") -> tuple[Any, str, ReplayStats]:
    """Serve a log to the rerun web viewer: a gRPC server holding the data plus the viewer's page.

    The servers live as long as the returned recording stream (keep a reference and keep the
    process running; call its ``disconnect()`` to stop).

    Args:
        log: a :class:`~rhcast.logs.LogContents` or the path of a log.
        grpc_port: port of the gRPC data server.
        web_port: port of the web viewer page.
        save: also write the recording to this ``.rrd``.
        robot_radius: drawn robot radius, m.
        host: interface to bind and to put in the URL.

    Returns:
        ``(recording stream, viewer URL, stats)``.
    """
    rr = _rr()
    log = _load(log)
    rec = _stream(log, None)
    server = rr.GrpcServerSink(bind_ip=host, port=grpc_port)
    sinks: list[Any] = [server]
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    rec.set_sinks(*sinks, default_blueprint=default_blueprint(log))
    stats = send_log(log, rec, robot_radius=robot_radius)
    rec.flush()
    uri = server.uri
    rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
    return rec, web_viewer_url(uri, web_port, host), stats
