"""Running the paper's trials: Table 1 and the cost-versus-speed sweep as ``network`` sweeps.

:func:`run_paper` and :func:`run_sweep` build the sweep spec of a configuration
(:mod:`rhcast.tools.paper_protocol`), run it with :func:`rhcast.tools.sweep.run_sweep` (any
backend; with a table, resumable), and regroup the rows, one per (cell, method, trial), into
paired :class:`TrialRecord` objects, one per (cell, trial) with every method inside. The
records depend only on the configuration and the seeds, never on the backend or the worker
count (every trial is a pure function of its parameters and seed).

:func:`load_result` reads a finished run back from its output folder.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from rhcast.control import STATUSES
from rhcast.errors import ConfigError
from rhcast.tools.paper_protocol import (CELLS, CellSpec, _sweep_r_defaults, cells_of_spec, packaged_spec,
                                         sweep_r_spec, table1_spec)
from rhcast.tools.sweep import LocalPool, SweepSpec
from rhcast.tools.sweep import run_sweep as _run_spec
from rhcast.tools.sweep.backends import Backend
from rhcast.tools.sweep.network import stage_times

__all__ = ["MethodRecord", "TrialRecord", "PaperConfig", "PaperResult", "SweepConfig", "SweepResult",
           "method_record", "trial_records", "paper_spec", "r_sweep_spec", "run_paper", "run_sweep", "load_result"]

Tick = Callable[[str], None]


def _noop(_: str) -> None:
    return None


# ---------------------------------------------------------------------- records


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _finite_list(a: np.ndarray) -> list[float | None]:
    return [_finite(float(v)) for v in np.asarray(a, dtype=np.float64).ravel()]


def _array(values: Sequence[float | None], missing: float = math.inf) -> np.ndarray:
    """Floats back from JSON or a table, ``None`` as ``missing`` (``inf`` for times never reached)."""
    return np.array([missing if v is None else v for v in values], dtype=np.float64)


@dataclass(frozen=True)
class MethodRecord:
    """One method's run in one trial (one row of the sweep table).

    Attributes:
        method: method name.
        graph_seed: seed of the connected graph the policy was built on.
        source: initially informed node of the run.
        sim_seed: simulator seed of the run.
        edges_digest: SHA-1 of the policy's own directed edge list (what the method saw).
        n_edges: directed decision edges (twice the undirected edges).
        informed_times: ``(n,)`` informed time of every node (``inf`` if never informed).
        stage_times: ``(5,)`` times to inform 20/40/60/80/100 percent of the nodes.
        broadcast_time: time the last node was informed.
        complete: every node informed before ``t_max``.
        n_decisions: controller calls.
        statuses: status of every decision, in order.
        costs: control cost of every decision.
        slacks: constraint violation of every decision.
        solve_times: wall-clock seconds of every decision (not reproducible).
        all_optimal: every decision ``optimal`` (the Section 3.2 bound applies).
    """

    method: str
    graph_seed: int
    source: int
    sim_seed: int
    edges_digest: str
    n_edges: int
    informed_times: np.ndarray = field(repr=False)
    stage_times: np.ndarray
    broadcast_time: float
    complete: bool
    n_decisions: int
    statuses: tuple[str, ...] = field(repr=False)
    costs: np.ndarray = field(repr=False)
    slacks: np.ndarray = field(repr=False)
    solve_times: np.ndarray = field(repr=False)
    all_optimal: bool

    @property
    def mean_cost(self) -> float:
        """Mean control cost per decision."""
        return float(self.costs.mean()) if self.costs.size else 0.0

    @property
    def median_solve_time(self) -> float:
        """Median seconds per decision."""
        return float(np.median(self.solve_times)) if self.solve_times.size else 0.0

    def status_share(self) -> dict[str, float]:
        """Share of the decisions with each status of :data:`~rhcast.control.STATUSES`."""
        k = max(len(self.statuses), 1)
        return {s: self.statuses.count(s) / k for s in STATUSES}

    def to_json(self) -> dict[str, Any]:
        """Plain JSON types (``inf`` as ``None``)."""
        return {
            "method": self.method, "graph_seed": self.graph_seed, "source": self.source,
            "sim_seed": self.sim_seed, "edges_digest": self.edges_digest, "n_edges": self.n_edges,
            "informed_times": _finite_list(self.informed_times), "stage_times": _finite_list(self.stage_times),
            "broadcast_time": _finite(self.broadcast_time), "complete": self.complete,
            "n_decisions": self.n_decisions, "statuses": list(self.statuses), "costs": self.costs.tolist(),
            "slacks": self.slacks.tolist(), "solve_times": self.solve_times.tolist(),
            "all_optimal": self.all_optimal,
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "MethodRecord":
        """Inverse of :meth:`to_json` (``None`` times back to ``inf``); exact for every number."""
        return cls(
            method=d["method"], graph_seed=int(d["graph_seed"]), source=int(d["source"]),
            sim_seed=int(d["sim_seed"]), edges_digest=d["edges_digest"], n_edges=int(d["n_edges"]),
            informed_times=_array(d["informed_times"]), stage_times=_array(d["stage_times"]),
            broadcast_time=math.inf if d["broadcast_time"] is None else float(d["broadcast_time"]),
            complete=bool(d["complete"]), n_decisions=int(d["n_decisions"]), statuses=tuple(d["statuses"]),
            costs=_array(d["costs"], missing=math.nan), slacks=_array(d["slacks"], missing=math.nan),
            solve_times=_array(d["solve_times"], missing=math.nan), all_optimal=bool(d["all_optimal"]),
        )


@dataclass(frozen=True)
class TrialRecord:
    """All methods of one paired trial.

    Attributes:
        cell: cell name.
        index: trial number (the sweep seed).
        graph_seed: seed of the connected graph actually used (first connected from the drawn seed).
        source: initially informed node.
        sim_seed: simulator seed shared by the methods.
        r: decay rate the controllers used.
        methods: one :class:`MethodRecord` per method, in the cell's order.
        seconds: wall-clock seconds of the trial's runs, summed over methods (not reproducible).
        cpu_seconds: CPU seconds of the workers for them (less sensitive to a busy machine).
    """

    cell: str
    index: int
    graph_seed: int
    source: int
    sim_seed: int
    r: float
    methods: dict[str, MethodRecord]
    seconds: float
    cpu_seconds: float

    def to_json(self) -> dict[str, Any]:
        """Plain JSON types."""
        return {"cell": self.cell, "index": self.index, "graph_seed": self.graph_seed, "source": self.source,
                "sim_seed": self.sim_seed, "r": self.r, "seconds": self.seconds, "cpu_seconds": self.cpu_seconds,
                "methods": {m: rec.to_json() for m, rec in self.methods.items()}}

    @classmethod
    def from_json(cls, t: Mapping[str, Any]) -> "TrialRecord":
        """Inverse of :meth:`to_json`."""
        cpu = t.get("cpu_seconds")
        return cls(cell=t["cell"], index=int(t["index"]), graph_seed=int(t["graph_seed"]), source=int(t["source"]),
                   sim_seed=int(t["sim_seed"]), r=float(t["r"]),
                   methods={m: MethodRecord.from_json(d) for m, d in t["methods"].items()},
                   seconds=float(t["seconds"]), cpu_seconds=math.nan if cpu is None else float(cpu))


def method_record(row: Mapping[str, Any]) -> MethodRecord:
    """The :class:`MethodRecord` of one successful ``network`` table row.

    Raises:
        ConfigError: the row is a failed trial.
    """
    if row.get("status") != "ok":
        raise ConfigError(f"trial seed {row.get('seed')} ({row.get('tag')}, {row.get('method')}) failed: "
                          f"{row.get('error')}")
    times = _array(row["informed_times"])
    return MethodRecord(
        method=row["method"], graph_seed=int(row["graph_seed"]), source=int(row["source"]),
        sim_seed=int(row["sim_seed"]), edges_digest=row["edges_digest"], n_edges=int(row["n_edges"]),
        informed_times=times, stage_times=stage_times(times), broadcast_time=float(times.max()),
        complete=bool(row["complete"]), n_decisions=int(row["n_decisions"]), statuses=tuple(row["statuses"]),
        costs=_array(row["costs"], missing=math.nan), slacks=_array(row["slacks"], missing=math.nan),
        solve_times=_array(row["wall_solve_times"], missing=math.nan), all_optimal=bool(row["all_optimal"]))


def trial_records(rows: Sequence[Mapping[str, Any]], methods: Sequence[str], *, cell: str,
                  group: Callable[[Mapping[str, Any]], Any] = lambda r: r["seed"]) -> list[TrialRecord]:
    """Regroup rows into paired trials: one :class:`TrialRecord` per ``group`` value (default the
    seed) holding ``methods`` (in that order), trials in the rows' order of first appearance.

    Raises:
        ConfigError: a trial lacks a method, or a row failed.
    """
    groups: dict[Any, dict[str, Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(group(r), {})[r["method"]] = r
    out = []
    for by_m in groups.values():
        missing = [m for m in methods if m not in by_m]
        if missing:
            any_row = next(iter(by_m.values()))
            raise ConfigError(f"cell {cell!r}, trial {any_row['seed']}: no row for {', '.join(missing)}")
        recs = {m: method_record(by_m[m]) for m in methods}
        first = by_m[methods[0]]
        seconds = [by_m[m].get("wall_seconds") for m in methods]
        cpu = [by_m[m].get("wall_cpu_seconds") for m in methods]
        out.append(TrialRecord(
            cell=cell, index=int(first["seed"]), graph_seed=recs[methods[0]].graph_seed, source=int(first["source"]),
            sim_seed=int(first["sim_seed"]), r=float(first["r"]), methods=recs,
            seconds=float(sum(s for s in seconds if s is not None)),
            cpu_seconds=math.nan if any(c is None for c in cpu) else float(sum(cpu))))
    return out


def _backend(workers: int, backend: Backend | None) -> Backend:
    if backend is not None:
        return backend
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ConfigError(f"workers must be an integer >= 1; got {workers!r}")
    return LocalPool(int(workers))


def _by_tag(tick: Tick):
    return lambda e: tick(e.trial.params["tag"])


def _check_ok(rows: Sequence[Mapping[str, Any]], table: Path | None) -> None:
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        where = f"; they are recorded in {table}, and a re-run retries them" if table else ""
        first = failed[0]
        raise ConfigError(f"{len(failed)} of {len(rows)} paper trials failed{where}; first: seed {first['seed']} "
                          f"({first['tag']}, {first['method']}): {first['error']}")


# ---------------------------------------------------------------------- Table 1


def _default_trials() -> int:
    return len(packaged_spec("paper-table1").seeds)


@dataclass(frozen=True)
class PaperConfig:
    """What :func:`run_paper` runs.

    Attributes:
        trials: paired trials per cell (>= 1; default: the shipped spec's 200).
        seed: root seed (>= 0).
        cells: cells to run (default both of :data:`~rhcast.tools.paper_protocol.CELLS`); a
            cell may be replaced, e.g. a reduced ``"100"`` cell in tests
            (``dataclasses.replace(CELLS["100"], n=30)``).
        spec: the spec whose fixed parameters (controller settings) to use, e.g. a user's copy
            of ``paper-table1.toml``; ``None``: the protocol's.
    """

    trials: int = field(default_factory=_default_trials)
    seed: int = 0
    cells: tuple[CellSpec, ...] = (CELLS["15"], CELLS["100"])
    spec: SweepSpec | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.trials, (int, np.integer)) or self.trials < 1:
            raise ConfigError(f"trials must be an integer >= 1; got {self.trials!r}")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError(f"seed must be an integer >= 0; got {self.seed!r}")
        names = [c.name for c in self.cells]
        if not names or len(set(names)) != len(names):
            raise ConfigError(f"cells must be non-empty with distinct names; got {names!r}")

    @classmethod
    def from_spec(cls, spec: SweepSpec, *, trials: int | None = None, seed: int | None = None,
                  cells: Sequence[str] | None = None) -> "PaperConfig":
        """The configuration of a Table 1 spec (a shipped or user's ``paper-table1.toml``).

        Args:
            spec: the spec (one ``[[grid]]`` per cell).
            trials: trials per cell (default: the number of the spec's seeds, which must then
                be ``0 .. N-1``).
            seed: root seed (default: the spec's ``root_seed``).
            cells: names of the cells to keep (default: all).

        Raises:
            ConfigError: not a paper spec, an unknown cell, or seeds that are not ``0 .. N-1``.
        """
        all_cells = {c.name: c for c in cells_of_spec(spec)}
        names = list(cells) if cells is not None else list(all_cells)
        unknown = [c for c in names if c not in all_cells]
        if unknown:
            raise ConfigError(f"{spec.source}: no cell {unknown[0]!r}; cells: {', '.join(all_cells)}")
        if trials is None:
            if list(spec.seeds) != list(range(len(spec.seeds))):
                raise ConfigError(f"{spec.source}: sweep.seeds of a paper spec must be {{ start = 0, stop = N }}")
            trials = len(spec.seeds)
        root = spec.parameters.get("root_seed", 0) if seed is None else seed
        return cls(trials=int(trials), seed=int(root), cells=tuple(all_cells[c] for c in names), spec=spec)


@dataclass(frozen=True)
class PaperResult:
    """Records of a :func:`run_paper` call.

    Attributes:
        config: what was run.
        trials: per cell name, the :class:`TrialRecord` of every trial in trial order.
        wall_seconds: wall-clock seconds of the run (not reproducible).
        workers: processes used (0 when unknown, e.g. read back by :func:`load_result`).
        ran: trials (rows) run by this call; the others were read from the table.
        table: the sweep table, or ``None``.
    """

    config: PaperConfig
    trials: dict[str, list[TrialRecord]]
    wall_seconds: float
    workers: int
    ran: int = 0
    table: Path | None = None


def paper_spec(config: PaperConfig) -> SweepSpec:
    """The ``network`` sweep spec of ``config`` (:func:`~rhcast.tools.paper_protocol.table1_spec`)."""
    return table1_spec(config.cells, config.trials, config.seed, base=config.spec)


def run_paper(config: PaperConfig | None = None, *, workers: int = 2, tick: Tick = _noop,
              table: Path | str | None = None, backend: Backend | None = None,
              log_dir: Path | str | None = None) -> PaperResult:
    """Run every trial of every cell of ``config``.

    Args:
        config: trials, seed and cells (default :class:`PaperConfig()`: 200 trials, both cells).
        workers: local processes (>= 1) when no ``backend`` is given; the records do not depend on it.
        tick: called with the cell name after every finished (or resumed) run of one method.
        table: the sweep table (``.parquet`` or ``.csv``): trials found there are read back, the
            others run and appended as they finish, so an interrupted run resumes; the records
            are the same as without a table.
        backend: a :class:`~rhcast.tools.sweep.LocalPool` or
            :class:`~rhcast.tools.sweep.DaskBackend` (default: a local pool of ``workers``).
        log_dir: write one MCAP log per trial run, ``LOG_DIR/<trial_key>.mcap`` (the sweep's
            ``--log-dir``); trials read back from ``table`` are not re-run and get no log.

    Raises:
        ConfigError: bad ``workers``, or a trial failed (its error is recorded in the table,
            and a re-run retries it).

    Example:
        >>> res = run_paper(PaperConfig(trials=2, cells=(CELLS["15"],)), workers=1)  # doctest: +SKIP
    """
    config = config or PaperConfig()
    be = _backend(workers, backend)
    start = time.perf_counter()
    spec = paper_spec(config)
    res = _run_spec(spec, table=table, backend=be, tick=_by_tag(tick), log_dir=log_dir)
    _check_ok(res.rows, res.table)
    by_cell = {c.name: trial_records([r for r in res.rows if r["tag"] == c.name], c.methods, cell=c.name)
               for c in config.cells}
    return PaperResult(config=config, trials=by_cell, wall_seconds=time.perf_counter() - start,
                       workers=res.workers, ran=res.ran, table=res.table)


# ---------------------------------------------------------------------- cost versus speed


def _sweep_defaults() -> tuple[CellSpec, tuple[float, ...], tuple[str, ...], int]:
    return _sweep_r_defaults(packaged_spec("paper-sweep-r"))


@dataclass(frozen=True)
class SweepConfig:
    """The cost-versus-speed sweep over ``r`` on the 15-node cell (defaults: ``paper-sweep-r.toml``).

    Attributes:
        trials: paired trials per ``r`` (the first ``trials`` trials of Table 1's cell).
        seed: root seed (same streams as :func:`run_paper`).
        r_values: decay rates swept.
        methods: controlled methods swept (the open loop is one extra point, independent of r).
        cell: the cell (default ``CELLS["15"]``).
        spec: the spec whose fixed parameters to use (a user's copy), or ``None``.
    """

    trials: int = field(default_factory=lambda: _sweep_defaults()[3])
    seed: int = 0
    r_values: tuple[float, ...] = field(default_factory=lambda: _sweep_defaults()[1])
    methods: tuple[str, ...] = field(default_factory=lambda: _sweep_defaults()[2])
    cell: CellSpec = field(default_factory=lambda: _sweep_defaults()[0])
    spec: SweepSpec | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        from rhcast.tools.paper_protocol import METHODS

        if not isinstance(self.trials, (int, np.integer)) or self.trials < 1:
            raise ConfigError(f"trials must be an integer >= 1; got {self.trials!r}")
        if not self.r_values or not all(math.isfinite(r) and r > 0 for r in self.r_values):
            raise ConfigError(f"r_values must be non-empty, each a finite number > 0; got {self.r_values!r}")
        if not self.methods or any(METHODS.get(m, None) is None for m in self.methods):
            raise ConfigError(f"methods must be controlled methods (ctmc, rmc); got {self.methods!r}")

    @classmethod
    def from_spec(cls, spec: SweepSpec, *, trials: int | None = None, seed: int | None = None) -> "SweepConfig":
        """The configuration of a cost-versus-speed spec (a shipped or user's ``paper-sweep-r.toml``)."""
        cell, r_values, methods, n = _sweep_r_defaults(spec)
        root = spec.parameters.get("root_seed", 0) if seed is None else seed
        return cls(trials=int(trials or n), seed=int(root), r_values=r_values, methods=methods, cell=cell, spec=spec)


@dataclass(frozen=True)
class SweepResult:
    """Records of :func:`run_sweep`.

    Attributes:
        config: what was run.
        by_r: per ``r`` (in ``config.r_values`` order), the controlled trials.
        open_loop: the open-loop trials (same graphs, sources and seeds).
        wall_seconds: wall-clock seconds (not reproducible).
        ran: rows run by this call.
        table: the sweep table, or ``None``.
    """

    config: SweepConfig
    by_r: list[list[TrialRecord]]
    open_loop: list[TrialRecord]
    wall_seconds: float
    ran: int = 0
    table: Path | None = None


def r_sweep_spec(config: SweepConfig) -> SweepSpec:
    """The ``network`` sweep spec of ``config`` (:func:`~rhcast.tools.paper_protocol.sweep_r_spec`)."""
    return sweep_r_spec(config.cell, config.r_values, config.methods, config.trials, config.seed, base=config.spec)


def run_sweep(config: SweepConfig | None = None, *, workers: int = 2, tick: Tick = _noop,
              table: Path | str | None = None, backend: Backend | None = None,
              log_dir: Path | str | None = None) -> SweepResult:
    """Run the controlled methods at every ``r`` and the open loop once, on the same paired trials.

    ``tick`` gets ``"sweep"`` per finished run; ``table``, ``backend`` and ``log_dir`` as in
    :func:`run_paper`.
    """
    config = config or SweepConfig()
    be = _backend(workers, backend)
    start = time.perf_counter()
    res = _run_spec(r_sweep_spec(config), table=table, backend=be, tick=_by_tag(tick), log_dir=log_dir)
    _check_ok(res.rows, res.table)
    ctrl = [r for r in res.rows if r["method"] != "open_loop"]
    by_r = [trial_records([r for r in ctrl if r["r"] == rv], config.methods, cell="sweep") for rv in config.r_values]
    open_loop = trial_records([r for r in res.rows if r["method"] == "open_loop"], ("open_loop",), cell="sweep")
    return SweepResult(config=config, by_r=by_r, open_loop=open_loop, wall_seconds=time.perf_counter() - start,
                       ran=res.ran, table=res.table)


# ---------------------------------------------------------------------- reading a run back


def load_result(out: Path) -> PaperResult:
    """Read a run back from ``OUT/table1.json`` (its config) and ``OUT/trials.json`` (the records),
    e.g. to re-summarise or re-plot without recomputing.

    Raises:
        ConfigError: a file is missing or does not hold a ``rhcast paper`` run.
    """
    out = Path(out)
    try:
        doc = json.loads((out / "table1.json").read_text())
        raw = json.loads((out / "trials.json").read_text())
        cfg = doc["config"]
        cells = tuple(CellSpec(**{**c, "methods": tuple(c["methods"])}) for c in cfg["cells"])
        config = PaperConfig(trials=int(cfg["trials"]), seed=int(cfg["seed"]), cells=cells)
        trials = {c.name: [TrialRecord.from_json(t) for t in raw[c.name]] for c in cells}
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{out} does not hold a readable rhcast paper run (table1.json + trials.json): "
                          f"{exc!r}") from exc
    wall, workers = math.nan, 0
    with contextlib.suppress(OSError, KeyError, TypeError, ValueError):
        times = json.loads((out / "timing.json").read_text())
        wall, workers = float(times["wall_seconds"]), int(times["workers"])
    return PaperResult(config=config, trials=trials, wall_seconds=wall, workers=workers)
