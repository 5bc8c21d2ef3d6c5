"""The paper's Table 1 and Figures 2-3 with many paired trials (``rhcast paper``, docs/paper.md).

Two cells (:data:`CELLS`):

- ``"15"``: ``G(15, 0.3)`` conditioned on connected, ``mu = 2``, ``dt = 1``, ``r = 0.22``;
  methods ``ctmc`` (controller with the exact predictor), ``rmc`` (moment-closure predictor)
  and ``open_loop`` (even split held constant).
- ``"100"``: ``G(100, 0.05)`` conditioned on connected, ``mu = 4``, ``dt = 0.1``, ``r = 2.8``;
  methods ``rmc`` and ``open_loop``.

Every controller uses the receiver budget ``sum_{j in N_i} omega_ij = mu`` (the paper's
equations), the per-node constraint (paper eq. 5) and the cost ``sum omega^2``; the open loop
is the receiver even split ``omega_ij = mu / |N_i|``.

**Trials are paired.** Trial ``k`` of a cell draws a graph seed, a source node (uniform) and
a simulator seed from child ``k`` of ``SeedSequence(seed).spawn(...)[cell.stream]`` (one child
per trial, so trial ``k`` is the same whatever the trial count), and every method of the
trial runs on that graph, from that source, with that integer simulator seed (common random
numbers). All methods of a trial run in one worker task, so pairing is exact whatever the
number of workers, and results are gathered in trial order: :func:`summarize` of a run
depends only on ``(seed, trials, cells)``, never on ``workers``.

Per trial and method a :class:`MethodRecord` holds the times to inform 20/40/60/80/100 %
of the nodes (the first time the informed count reaches ``ceil(f n)``), the broadcast time,
the decision count, the status of every decision, control cost and solve times.
:func:`summarize` turns the records into the ``table1.json`` document (means, t-based 95 %
intervals, paired-bootstrap gains, the expected-broadcast-time bound, status shares),
:func:`table1_markdown` into ``table1.md``; :mod:`rhcast.tools.paper_plots` draws the figures.
:func:`run_sweep` is the cost-versus-speed sweep over ``r`` on the 15-node cell.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import inspect
import json
import math
import multiprocessing
import os
import signal
import threading
import time
import warnings
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Iterator, Mapping, Sequence

import networkx as nx
import numpy as np
from scipy import stats

from rhcast import __version__
from rhcast.comms.stochastic import informed_counts
from rhcast.control import OpenLoop, RecedingHorizonController, expected_broadcast_time_bound, run_network
from rhcast.control import STATUSES, share_optimal
from rhcast.errors import ConfigError
from rhcast.tools import io
from rhcast.tools.graphs import connected_gnp
from rhcast.tools.io import Journal

__all__ = [
    "FRACTIONS", "METHODS", "METHOD_LABELS", "CellSpec", "CELLS", "PAPER_TABLE1", "PAPER_GAINS", "SEMANTICS",
    "TrialTask", "MethodRecord", "TrialRecord", "PaperConfig", "PaperResult", "SweepConfig", "SweepResult",
    "CONTROLLER", "controller_settings", "trial_tasks", "paper_tasks", "sweep_tasks", "trial_key", "trial_journal",
    "run_trial", "run_tasks", "run_paper", "stage_times",
    "summarize", "timing", "informed_curves", "bar_grid", "table1_markdown", "write_outputs", "load_result",
    "run_sweep", "sweep_summary", "write_sweep",
]

#: Propagation stages of Table 1, in percent of the nodes.
FRACTIONS = (20, 40, 60, 80, 100)

#: Methods by name: the controller's predictor, or ``None`` for the open-loop even split.
METHODS: Mapping[str, str | None] = MappingProxyType({"ctmc": "exact", "rmc": "rmc", "open_loop": None})

#: The paper's row labels.
METHOD_LABELS: Mapping[str, str] = MappingProxyType({"ctmc": "CTMC", "rmc": "RMC", "open_loop": "Open-Loop"})

#: Protocol settings of every controlled method (docs/paper.md); everything else is the
#: default of :class:`~rhcast.control.RecedingHorizonController` (recorded by :func:`controller_settings`).
CONTROLLER: Mapping[str, Any] = MappingProxyType({"budget": "receiver", "constraint": "per-node"})

#: Stream indices under ``SeedSequence(seed)``: one per cell, and one for the bootstrap.
BOOTSTRAP_STREAM = 7

#: Paired-bootstrap resamples of the relative gains.
BOOTSTRAP_RESAMPLES = 4000

#: Thread-count variables set to 1 in worker processes (two workers already fill two cores).
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

SEMANTICS = (
    "Receiver budget (the paper's equations): every node i spends sum_{j in N_i} omega_ij = mu over the "
    "rates of its in-neighbours j -> i, 0 <= omega_ij <= mu; controllers solve paper eq. 5 per node "
    "(q_i(t_k + dt) <= (1 - X_i(t_k)) exp(-r dt), with penalised slack when infeasible) at cost "
    "sum omega^2; the open loop is the even split omega_ij = mu / |N_i| held constant. Graphs are "
    "undirected (both directions are edges), Erdos-Renyi conditioned on connected; trials are paired "
    "(same graph, source and simulator seed for every method). Times are seconds, means over trials."
)


@dataclass(frozen=True)
class CellSpec:
    """One experimental cell of Table 1.

    Attributes:
        name: key in the outputs (``"15"``, ``"100"``).
        n: nodes.
        p: Erdős–Rényi edge probability (graphs are conditioned on connected).
        mu: receiver budget per node.
        dt: sample period of the controller.
        r: required decay rate of paper eq. 5.
        methods: method names (keys of :data:`METHODS`), in table order.
        t_max: simulation stop time (every run is expected to finish well before it).
        interval: bar width of the paper's bar chart (seconds).
        stream: index of the cell's seed stream under ``SeedSequence(seed)``.
    """

    name: str
    n: int
    p: float
    mu: float
    dt: float
    r: float
    methods: tuple[str, ...]
    t_max: float
    interval: float
    stream: int

    def __post_init__(self) -> None:
        if self.n < 2:
            raise ConfigError(f"cell {self.name!r}: n must be >= 2; got {self.n!r}")
        if not 0 < self.p <= 1:
            raise ConfigError(f"cell {self.name!r}: p must be in (0, 1]; got {self.p!r}")
        for attr in ("mu", "dt", "r", "t_max", "interval"):
            v = getattr(self, attr)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"cell {self.name!r}: {attr} must be a finite number > 0; got {v!r}")
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise ConfigError(f"cell {self.name!r}: methods must be a non-empty subset of "
                              f"{', '.join(METHODS)}; got {self.methods!r}")
        if not (0 <= self.stream < BOOTSTRAP_STREAM):
            raise ConfigError(f"cell {self.name!r}: stream must be in 0..{BOOTSTRAP_STREAM - 1}")


#: The paper's two cells (docs/paper.md).
CELLS: Mapping[str, CellSpec] = MappingProxyType({
    "15": CellSpec("15", n=15, p=0.3, mu=2.0, dt=1.0, r=0.22, methods=("ctmc", "rmc", "open_loop"),
                   t_max=200.0, interval=1.0833, stream=0),
    "100": CellSpec("100", n=100, p=0.05, mu=4.0, dt=0.1, r=2.8, methods=("rmc", "open_loop"),
                    t_max=50.0, interval=0.2609, stream=1),
})

#: The paper's Table 1 as printed (mean seconds over its 10 trials; docs/paper.md rounds them).
PAPER_TABLE1: Mapping[str, Mapping[str, tuple[float, ...]]] = MappingProxyType({
    "15": MappingProxyType({"ctmc": (2.0571, 2.4084, 2.7997, 3.7673, 4.5902),
                            "rmc": (2.2174, 2.7436, 3.3202, 4.1394, 5.0324),
                            "open_loop": (2.6085, 3.1619, 3.7573, 5.1964, 6.4092)}),
    "100": MappingProxyType({"rmc": (0.2325, 0.2849, 0.3131, 0.3525, 0.9364),
                             "open_loop": (0.2515, 0.3343, 0.4603, 0.6428, 2.9845)}),
})

#: The paper's headline gains ``(open - ctrl) / ctrl`` at 100 % (its text: 39.6 %, 27.3 %, 218.7 %).
PAPER_GAINS: Mapping[str, Mapping[str, float]] = MappingProxyType({
    "15": MappingProxyType({"ctmc": 0.396, "rmc": 0.273}), "100": MappingProxyType({"rmc": 2.187}),
})


# ---------------------------------------------------------------------- records


@dataclass(frozen=True)
class TrialTask:
    """Everything a worker needs for one trial (picklable).

    Attributes:
        cell: the cell (possibly with a replaced ``r`` or ``methods``, e.g. in the sweep).
        index: trial number within the cell.
        graph_seed: first seed tried by :func:`~rhcast.tools.graphs.connected_gnp`.
        source: initially informed node.
        sim_seed: integer seed of :func:`~rhcast.control.run_network`, shared by the methods.
    """

    cell: CellSpec
    index: int
    graph_seed: int
    source: int
    sim_seed: int


@dataclass(frozen=True)
class MethodRecord:
    """One method's run in one trial.

    Attributes:
        method: key of :data:`METHODS`.
        graph_seed: seed of the connected graph the policy was built on.
        source: initially informed node of the run.
        sim_seed: simulator seed of the run.
        edges_digest: SHA-1 of the policy's own directed edge list (what the method saw).
        n_edges: directed decision edges (twice the undirected edges).
        informed_times: ``(n,)`` informed time of every node (``inf`` if never informed).
        stage_times: ``(5,)`` times to inform :data:`FRACTIONS` percent of the nodes.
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
    """All methods of one trial.

    Attributes:
        cell: cell name.
        index: trial number.
        graph_seed: seed of the connected graph actually used (first connected from the task's seed).
        source: initially informed node.
        sim_seed: simulator seed shared by the methods.
        r: decay rate the controllers used.
        methods: one :class:`MethodRecord` per method, in the cell's order.
        seconds: wall-clock seconds of the whole trial (not reproducible).
        cpu_seconds: CPU seconds of the worker for the trial (less sensitive to a busy machine).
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


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _finite_list(a: np.ndarray) -> list[float | None]:
    return [_finite(float(v)) for v in np.asarray(a, dtype=np.float64).ravel()]


def _array(values: Sequence[float | None], missing: float = math.inf) -> np.ndarray:
    """Floats back from JSON, ``None`` as ``missing`` (``inf`` for times never reached)."""
    return np.array([missing if v is None else v for v in values], dtype=np.float64)


# ---------------------------------------------------------------------- one trial


def stage_times(informed_times: np.ndarray, fractions: Sequence[int] = FRACTIONS) -> np.ndarray:
    """Times at which the informed count first reaches ``ceil(f n / 100)`` for each percent ``f``.

    Args:
        informed_times: ``(n,)`` informed times (0 for the source, ``inf`` if never informed).
        fractions: integer percentages in ``1..100``.

    Returns:
        ``(len(fractions),)`` times (``inf`` for a stage never reached).
    """
    t = np.sort(np.asarray(informed_times, dtype=np.float64))
    n = t.size
    # integer ceil: 0.2 * 15 is 3.0000000000000004 in floating point
    need = [max(1, -(-int(f) * n // 100)) for f in fractions]
    return np.array([t[m - 1] for m in need])


def _edges_digest(policy) -> str:
    b = policy.budget
    edges = np.stack([np.asarray(b.rows, dtype=np.int64), np.asarray(b.cols, dtype=np.int64)])
    return hashlib.sha1(edges.tobytes()).hexdigest()


def _build_policy(method: str, adjacency: np.ndarray, cell: CellSpec):
    predictor = METHODS[method]
    if predictor is None:
        return OpenLoop(adjacency, mu=cell.mu, budget=CONTROLLER["budget"], dt=cell.dt)
    return RecedingHorizonController(adjacency, mu=cell.mu, r=cell.r, dt=cell.dt, predictor=predictor, **CONTROLLER)


def controller_settings() -> dict[str, Any]:
    """Every keyword setting of the controllers: :data:`CONTROLLER` over the controller's defaults
    (``cost: None`` is ``sum omega^2``)."""
    sig = inspect.signature(RecedingHorizonController.__init__)
    out = {k: p.default for k, p in sig.parameters.items()
           if p.kind is p.KEYWORD_ONLY and p.default is not p.empty and k != "predictor"}
    out.update(CONTROLLER)
    if out.get("cost", None) is None:
        out["cost"] = "sum omega^2"
    return {k: v if isinstance(v, (int, float, str, bool, type(None))) else repr(v) for k, v in out.items()}


def run_trial(task: TrialTask) -> TrialRecord:
    """Run every method of ``task.cell`` on the trial's graph, source and simulator seed.

    Args:
        task: the trial (see :func:`trial_tasks`).

    Returns:
        The :class:`TrialRecord`; methods in the cell's order.
    """
    start, cpu = time.perf_counter(), time.process_time()
    cell = task.cell
    G, graph_seed = connected_gnp(cell.n, cell.p, task.graph_seed)
    # undirected graph: adjacency[i, j] = adjacency[j, i] = 1, both directions are decision edges
    adjacency = nx.to_numpy_array(G, nodelist=range(cell.n), dtype=np.float64)
    x0 = np.zeros(cell.n, dtype=np.int8)
    x0[task.source] = 1
    records = {}
    for method in cell.methods:
        policy = _build_policy(method, adjacency, cell)
        with warnings.catch_warnings():
            # cvxpy warns on OPTIMAL_INACCURATE; the controller accepts it and reports the status
            warnings.filterwarnings("ignore", message="Solution may be inaccurate")
            run = run_network(policy, x0, rng=task.sim_seed, t_max=cell.t_max)
        ds = run.decisions
        times = np.asarray(run.informed_times, dtype=np.float64)
        records[method] = MethodRecord(
            method=method, graph_seed=graph_seed, source=int(np.flatnonzero(run.states[0])[0]), sim_seed=task.sim_seed,
            edges_digest=_edges_digest(policy), n_edges=int(policy.budget.n_edges), informed_times=times,
            stage_times=stage_times(times), broadcast_time=float(times.max()), complete=run.status == "complete",
            n_decisions=run.n_decisions, statuses=tuple(d.status for d in ds),
            costs=np.array([d.cost for d in ds], dtype=np.float64),
            slacks=np.array([d.slack for d in ds], dtype=np.float64),
            solve_times=np.array([d.solve_time for d in ds], dtype=np.float64),
            all_optimal=share_optimal(run),
        )
    return TrialRecord(cell=cell.name, index=task.index, graph_seed=graph_seed, source=task.source,
                       sim_seed=task.sim_seed, r=cell.r, methods=records, seconds=time.perf_counter() - start,
                       cpu_seconds=time.process_time() - cpu)


def trial_tasks(cell: CellSpec, trials: int, seed: int) -> list[TrialTask]:
    """The ``trials`` paired trials of ``cell`` for ``seed`` (trial ``k`` does not depend on ``trials``).

    Trial ``k`` uses child ``k`` of ``SeedSequence(seed).spawn(...)[cell.stream].spawn(trials)``
    (built directly as ``SeedSequence(seed, spawn_key=(cell.stream,))``, which is the same
    sequence): a generator on it draws the graph seed, the source (uniform over the nodes)
    and the simulator seed, in that order.
    """
    if trials < 1:
        raise ConfigError(f"trials must be >= 1; got {trials!r}")
    children = np.random.SeedSequence(seed, spawn_key=(cell.stream,)).spawn(trials)
    tasks = []
    for k, child in enumerate(children):
        g = np.random.default_rng(child)
        graph_seed = int(g.integers(0, 2**31 - 2**20))  # room for connected_gnp's seed + 1, + 2, ...
        source = int(g.integers(0, cell.n))
        sim_seed = int(g.integers(0, 2**63 - 1))
        tasks.append(TrialTask(cell=cell, index=k, graph_seed=graph_seed, source=source, sim_seed=sim_seed))
    return tasks


# ---------------------------------------------------------------------- parallel map


@contextlib.contextmanager
def _single_thread_env() -> Iterator[None]:
    """Set :data:`THREAD_ENV` to 1 (unless the user set them) while worker processes start.

    Spawned workers inherit the environment, so their BLAS/OpenMP pools start with one
    thread, before numpy is imported there; the parent's own libraries are already loaded
    and unaffected. The previous values are restored on exit.
    """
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


#: Modules the predictors import lazily; workers import them at start, so a whole run uses one
#: snapshot of the code (and a missing module fails the first trial, not trial 150).
PREDICTOR_MODULES = ("rhcast.comms.sensitivity", "rhcast.comms.closure_sensitivity")


def _init_worker() -> None:
    # Ctrl-C reaches every process of the terminal's process group: the parent alone handles
    # it (it terminates the workers), so workers ignore it instead of printing tracebacks
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for k in THREAD_ENV:
        os.environ.setdefault(k, "1")
    for name in PREDICTOR_MODULES:
        with contextlib.suppress(ImportError):  # reported by the trial that needs it
            importlib.import_module(name)


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Ignore SIGINT in this process for the block (main thread only; elsewhere a no-op).

    Processes spawned inside the block inherit the ignored disposition, and a Python started
    with SIGINT ignored keeps it ignored, so a worker can never raise KeyboardInterrupt, not
    even while it is still importing (before :func:`_init_worker` runs).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and terminate the workers now (running trials are lost).

    ``shutdown(cancel_futures=True)`` alone would wait for the running trials (tens of seconds
    on the 100-node cell); the executor has no public way to terminate its workers before
    Python 3.14, hence ``_processes``.
    """
    with _sigint_ignored():  # a second Ctrl-C must not interrupt the clean-up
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


Tick = Callable[[str], None]


def _noop(_: str) -> None:
    return None


def trial_key(task: TrialTask) -> str:
    """Journal key of a trial: digest of everything that determines its record (cell, seeds, source)."""
    return io.digest(asdict(task))


def _code_digest() -> str:
    """SHA-1 of the source files a trial's result depends on (models, controller, this module)."""
    files: list[Path] = []
    for name in ("rhcast.comms", "rhcast.control"):
        files += sorted(Path(importlib.import_module(name).__file__).parent.glob("*.py"))
    files += [Path(__file__), Path(importlib.import_module("rhcast.tools.graphs").__file__)]
    h = hashlib.sha1()
    for f in files:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def trial_journal(path: Path) -> Journal:
    """The journal of finished trials at ``path`` (``OUT/trials.partial.jsonl`` for ``rhcast paper``).

    Its header pins what a trial's result depends on besides its task: the rhcast version, a
    digest of the model and controller source, the controller settings and the numerical
    libraries' versions; a journal written under another header is started afresh by
    :meth:`~rhcast.tools.io.Journal.open`. Pass it to :func:`run_paper` or :func:`run_sweep`.
    """
    import cvxpy
    import scipy

    header = {"kind": "rhcast paper trials", "rhcast": __version__, "code": _code_digest(),
              "controller": controller_settings(),
              "libraries": {"numpy": np.__version__, "scipy": scipy.__version__, "cvxpy": cvxpy.__version__}}
    return Journal(path, header)


def run_tasks(tasks: Sequence[TrialTask], *, workers: int = 2, tick: Tick = _noop,
              journal: Journal | None = None) -> list[TrialRecord]:
    """Run :func:`run_trial` on every task in ``workers`` spawned processes.

    Larger cells are submitted first (better load balance); the result is in task order, so
    it does not depend on ``workers``. A fresh process pool is used even for ``workers = 1``,
    so every trial runs in the same environment (one BLAS thread) whatever the worker count.
    Workers are *spawned* (no fork of a threaded parent), so a script that calls this must
    keep its top level under ``if __name__ == "__main__":``, as multiprocessing requires.

    With a ``journal`` (opened), trials found in it are read back instead of run, and every
    trial is added to it as soon as it finishes. On Ctrl-C (``KeyboardInterrupt``) or a failed
    trial the workers are terminated at once and the exception propagates; the journal then
    holds every trial that finished, and a call with the same journal resumes from there.

    Args:
        tasks: trials to run.
        workers: processes (>= 1).
        tick: called with the cell name after every finished (or resumed) trial.
        journal: finished trials, read and appended (:func:`trial_journal`), or ``None``.

    Raises:
        ConfigError: ``workers < 1``.
    """
    if not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ConfigError(f"workers must be an integer >= 1; got {workers!r}")
    results: list[TrialRecord | None] = [None] * len(tasks)
    keys = [trial_key(t) for t in tasks] if journal is not None else []
    if journal is not None:
        for i, key in enumerate(keys):
            if key in journal:
                results[i] = TrialRecord.from_json(journal[key])
                tick(tasks[i].cell.name)
    todo = sorted((i for i in range(len(tasks)) if results[i] is None),
                  key=lambda i: (-tasks[i].cell.n * len(tasks[i].cell.methods), i))
    if not todo:
        return results  # type: ignore[return-value]
    ctx = multiprocessing.get_context("spawn")
    # workers are spawned inside submit(): start them with one BLAS thread and SIGINT ignored
    # (a Ctrl-C during these few milliseconds of spawning is ignored too)
    with _single_thread_env(), _sigint_ignored():
        pool = ProcessPoolExecutor(max_workers=min(int(workers), len(todo)), mp_context=ctx,
                                   initializer=_init_worker)
        futures = {pool.submit(run_trial, tasks[i]): i for i in todo}
    try:
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            failed: BaseException | None = None
            for fut in sorted(done, key=futures.__getitem__):
                i = futures[fut]
                try:
                    rec = fut.result()
                except Exception as exc:  # keep the other finished trials of this batch
                    failed = failed or exc
                    continue
                results[i] = rec
                if journal is not None:
                    journal.add(keys[i], rec.to_json())
                tick(tasks[i].cell.name)
            if failed is not None:
                raise failed  # a worker's exception, re-raised here
    except BaseException:
        _stop_pool(pool)
        raise
    pool.shutdown(wait=True)
    return results  # type: ignore[return-value]


# ---------------------------------------------------------------------- the whole run


@dataclass(frozen=True)
class PaperConfig:
    """What :func:`run_paper` runs.

    Attributes:
        trials: paired trials per cell (>= 1).
        seed: root seed (>= 0).
        cells: cells to run (default both of :data:`CELLS`); a cell may be replaced, e.g. a
            reduced ``"100"`` cell in tests (``dataclasses.replace(CELLS["100"], n=30)``).
    """

    trials: int = 200
    seed: int = 0
    cells: tuple[CellSpec, ...] = (CELLS["15"], CELLS["100"])

    def __post_init__(self) -> None:
        if not isinstance(self.trials, (int, np.integer)) or self.trials < 1:
            raise ConfigError(f"trials must be an integer >= 1; got {self.trials!r}")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError(f"seed must be an integer >= 0; got {self.seed!r}")
        names = [c.name for c in self.cells]
        if not names or len(set(names)) != len(names):
            raise ConfigError(f"cells must be non-empty with distinct names; got {names!r}")


@dataclass(frozen=True)
class PaperResult:
    """Records of a :func:`run_paper` call.

    Attributes:
        config: what was run.
        trials: per cell name, the :class:`TrialRecord` of every trial in trial order.
        wall_seconds: wall-clock seconds of the run (not reproducible).
        workers: processes used (0 when unknown, e.g. read back by :func:`load_result`).
    """

    config: PaperConfig
    trials: dict[str, list[TrialRecord]]
    wall_seconds: float
    workers: int


def paper_tasks(config: PaperConfig) -> list[TrialTask]:
    """Every trial of :func:`run_paper` for ``config``, cell by cell, in trial order."""
    return [t for cell in config.cells for t in trial_tasks(cell, config.trials, config.seed)]


def run_paper(config: PaperConfig | None = None, *, workers: int = 2, tick: Tick = _noop,
              journal: Journal | None = None) -> PaperResult:
    """Run every trial of every cell of ``config``.

    Args:
        config: trials, seed and cells (default :class:`PaperConfig()`: 200 trials, both cells).
        workers: processes (>= 1); the records do not depend on it.
        tick: called with the cell name after every finished (or resumed) trial.
        journal: an opened :func:`trial_journal`: its trials are reused and every finished
            trial is added as it completes, so an interrupted run resumes (see :func:`run_tasks`).
            The records, hence :func:`summarize`, are the same as without a journal.

    Example:
        >>> res = run_paper(PaperConfig(trials=2, cells=(CELLS["15"],)), workers=1)  # doctest: +SKIP
        >>> summarize(res)["15"]["open_loop"]  # doctest: +SKIP
    """
    config = config or PaperConfig()
    start = time.perf_counter()
    records = run_tasks(paper_tasks(config), workers=workers, tick=tick, journal=journal)
    by_cell: dict[str, list[TrialRecord]] = {c.name: [] for c in config.cells}
    for rec in records:
        by_cell[rec.cell].append(rec)
    return PaperResult(config=config, trials=by_cell, wall_seconds=time.perf_counter() - start, workers=workers)


# ---------------------------------------------------------------------- statistics


def _mean_ci(x: np.ndarray) -> tuple[float, float]:
    """Mean and half-width of the t-based 95 % interval (NaN half-width for one sample)."""
    x = np.asarray(x, dtype=np.float64)
    m = float(x.mean())
    if x.size < 2 or not np.all(np.isfinite(x)):
        return m, math.nan
    return m, float(stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))


def _gain(open_t: np.ndarray, ctrl_t: np.ndarray, rng: np.random.Generator) -> dict[str, Any]:
    """Relative gain ``(mean open - mean ctrl) / mean ctrl`` with a paired-bootstrap 95 % interval."""
    g = float((open_t.mean() - ctrl_t.mean()) / ctrl_t.mean())
    diff = open_t - ctrl_t
    d_mean, d_half = _mean_ci(diff)
    out: dict[str, Any] = {"gain": g, "ci95": [None, None], "mean_diff": d_mean, "mean_diff_ci95": _finite(d_half)}
    if open_t.size >= 2 and np.all(np.isfinite(diff)):
        idx = rng.integers(0, open_t.size, size=(BOOTSTRAP_RESAMPLES, open_t.size))
        o, c = open_t[idx].mean(axis=1), ctrl_t[idx].mean(axis=1)
        boot = (o - c) / c
        out["ci95"] = [float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))]
    return out


def informed_curves(records: Sequence[TrialRecord], method: str, t: np.ndarray) -> dict[str, np.ndarray]:
    """Informed count on the grid ``t`` over trials: ``mean``, ``min``, ``max`` (each ``(len(t),)``)."""
    times = np.array([r.methods[method].informed_times for r in records])
    counts = informed_counts(times, np.asarray(t, dtype=np.float64))
    return {"mean": counts.mean(axis=0), "min": counts.min(axis=0), "max": counts.max(axis=0)}


def bar_grid(cell: CellSpec, records: Sequence[TrialRecord], *, quantile: float = 0.9,
             max_bars: int = 30) -> np.ndarray:
    """Ends of the bar-chart intervals ``k * cell.interval``, far enough to show every method finish.

    The last bar is the first interval end at or after the largest per-method ``quantile`` of
    the broadcast times (at least 4 bars, at most ``max_bars``).
    """
    tb = max(float(np.quantile([r.methods[m].broadcast_time for r in records], quantile)) for m in cell.methods)
    k = int(np.clip(math.ceil(tb / cell.interval) if math.isfinite(tb) else max_bars, 4, max_bars))
    return cell.interval * np.arange(1, k + 1)


def summarize(result: PaperResult) -> dict[str, Any]:
    """The ``table1.json`` document of a run (reproducible: no wall-clock numbers).

    Top level: one key per cell, ``{method: [t20, t40, t60, t80, t100]}`` (mean seconds),
    plus ``ci95`` (same shape, t-based half-widths), ``n_trials``, ``gains`` (relative gain at
    each stage with paired-bootstrap 95 % intervals; ``"100"`` is the headline), ``bound``,
    ``status_share`` (pooled over decisions), ``decisions``, ``control_cost``, ``incomplete``,
    ``relaxed`` (where the non-optimal steps are: first step, runs, mean slack), ``figures``
    (bar-chart data), ``paper``, ``semantics``, ``config``.
    """
    cfg = result.config
    doc: dict[str, Any] = {}
    ci: dict[str, Any] = {}
    gains: dict[str, Any] = {}
    bound: dict[str, Any] = {}
    share: dict[str, Any] = {}
    decisions: dict[str, Any] = {}
    cost: dict[str, Any] = {}
    incomplete: dict[str, Any] = {}
    relaxed: dict[str, Any] = {}
    figures: dict[str, Any] = {}
    for cell in cfg.cells:
        recs = result.trials[cell.name]
        doc[cell.name], ci[cell.name] = {}, {}
        share[cell.name], decisions[cell.name], cost[cell.name], incomplete[cell.name] = {}, {}, {}, {}
        st = {m: np.array([r.methods[m].stage_times for r in recs]) for m in cell.methods}
        for m in cell.methods:
            pairs = [_mean_ci(st[m][:, j]) for j in range(len(FRACTIONS))]
            doc[cell.name][m] = [_finite(p[0]) for p in pairs]
            ci[cell.name][m] = [_finite(p[1]) for p in pairs]
            statuses = [s for r in recs for s in r.methods[m].statuses]
            share[cell.name][m] = {s: statuses.count(s) / max(len(statuses), 1) for s in STATUSES}
            decisions[cell.name][m] = float(np.mean([r.methods[m].n_decisions for r in recs]))
            cost_m, cost_h = _mean_ci(np.array([r.methods[m].mean_cost for r in recs]))
            cost[cell.name][m] = {"mean": cost_m, "ci95": _finite(cost_h)}
            incomplete[cell.name][m] = sum(not r.methods[m].complete for r in recs)
            if METHODS[m] is not None:
                slacks = np.concatenate([r.methods[m].slacks[np.array(r.methods[m].statuses) != "optimal"]
                                         for r in recs])
                relaxed.setdefault(cell.name, {})[m] = {
                    "first_step_share": float(np.mean([r.methods[m].statuses[0] != "optimal" for r in recs])),
                    "runs_with_relaxed_share": float(np.mean([not r.methods[m].all_optimal for r in recs])),
                    "mean_slack_when_relaxed": _finite(float(slacks.mean())) if slacks.size else None,
                }
        if "open_loop" in cell.methods:
            gains[cell.name] = {}
            for m in cell.methods:
                if m == "open_loop":
                    continue
                rng = np.random.default_rng(np.random.SeedSequence(
                    cfg.seed, spawn_key=(BOOTSTRAP_STREAM, cell.stream, list(METHODS).index(m))))
                gains[cell.name][m] = {
                    f"{f}%": _gain(st["open_loop"][:, j], st[m][:, j], rng) for j, f in enumerate(FRACTIONS)
                }
        b = expected_broadcast_time_bound(cell.n - 1, cell.r, cell.dt)
        bound[cell.name] = {"bound": b, "N0": cell.n - 1}
        for m in cell.methods:
            if METHODS[m] is None:
                continue
            tb = np.array([r.methods[m].broadcast_time for r in recs])
            opt = np.array([r.methods[m].all_optimal for r in recs])
            mean_tb, half = _mean_ci(tb)
            bound[cell.name][m] = {
                "mean_broadcast": _finite(mean_tb), "ci95": _finite(half), "share_all_optimal": float(opt.mean()),
                "mean_broadcast_all_optimal": _finite(float(tb[opt].mean())) if opt.any() else None,
            }
        t_bar = bar_grid(cell, recs)
        figures[cell.name] = {"interval": cell.interval, "t": t_bar.tolist()}
        for m in cell.methods:
            curves = informed_curves(recs, m, t_bar)
            figures[cell.name][m] = {k: v.tolist() for k, v in curves.items()}
    doc.update({
        "ci95": ci,
        "n_trials": {c.name: len(result.trials[c.name]) for c in cfg.cells},
        "units": "seconds; columns are the times to inform 20/40/60/80/100 % of the nodes",
        "gains": gains,
        "bound": bound,
        "status_share": share,
        "decisions": decisions,
        "control_cost": cost,
        "incomplete": incomplete,
        "relaxed": relaxed,
        "figures": figures,
        "paper": {"table1": {c.name: {m: list(v) for m, v in PAPER_TABLE1.get(c.name, {}).items()}
                             for c in cfg.cells},
                  "gains": {c.name: dict(PAPER_GAINS.get(c.name, {})) for c in cfg.cells}, "trials": 10},
        "semantics": SEMANTICS,
        "config": {"trials": cfg.trials, "seed": cfg.seed, "cells": [asdict(c) for c in cfg.cells],
                   "controller": controller_settings(), "predictors": dict(METHODS),
                   "bootstrap_resamples": BOOTSTRAP_RESAMPLES},
        "rhcast_version": __version__,
    })
    return doc


def timing(result: PaperResult) -> dict[str, Any]:
    """Wall-clock numbers of a run (``timing.json``; not reproducible, kept out of ``table1.json``)."""
    cpu = float(sum(r.cpu_seconds for recs in result.trials.values() for r in recs))
    out: dict[str, Any] = {"wall_seconds": _finite(result.wall_seconds), "workers": result.workers,
                           "solve_time_median": {}, "trial_seconds_mean": {}, "trial_cpu_seconds_mean": {},
                           "cpu_seconds_total": _finite(cpu)}
    for cell in result.config.cells:
        recs = result.trials[cell.name]
        out["trial_seconds_mean"][cell.name] = float(np.mean([r.seconds for r in recs]))
        out["trial_cpu_seconds_mean"][cell.name] = _finite(float(np.mean([r.cpu_seconds for r in recs])))
        out["solve_time_median"][cell.name] = {
            m: float(np.median(np.concatenate([r.methods[m].solve_times for r in recs]) if recs else [0.0]))
            for m in cell.methods
        }
    return out


# ---------------------------------------------------------------------- markdown


def _num(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _pm(m: float | None, h: float | None, digits: int = 2) -> str:
    return _num(m, digits) if h is None else f"{_num(m, digits)} ± {_num(h, digits)}"


def _pct(x: float | None) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.1f} %"


def table1_markdown(doc: Mapping[str, Any], times: Mapping[str, Any] | None = None) -> str:
    """``table1.md``: the paper's Table 1 layout with ours beside the paper's numbers, then the
    gains, the bound, status shares and solve times.

    Args:
        doc: :func:`summarize` output.
        times: :func:`timing` output (adds the median solve time and wall time), optional.
    """
    cells = [c["name"] for c in doc["config"]["cells"]]
    methods = {c["name"]: c["methods"] for c in doc["config"]["cells"]}
    n_nodes = {c["name"]: c["n"] for c in doc["config"]["cells"]}
    lines = ["# Table 1: average completion time at each propagation stage (s)", "",
             "Ours: mean ± 95 % CI half-width (t-distribution) over paired trials; "
             "the paper's value (10 trials) in brackets.", "",
             "| Topology | Model | " + " | ".join(f"{f}%" for f in FRACTIONS) + " |",
             "|---|---|" + "---|" * len(FRACTIONS)]
    for c in cells:
        for m in methods[c]:
            paper = doc["paper"]["table1"].get(c, {}).get(m)
            cols = []
            for j in range(len(FRACTIONS)):
                cell = _pm(doc[c][m][j], doc["ci95"][c][m][j])
                cols.append(cell + (f" [{paper[j]:.2f}]" if paper else ""))
            lines.append(f"| {n_nodes[c]} nodes ({doc['n_trials'][c]} trials) | {METHOD_LABELS[m]} | "
                         + " | ".join(cols) + " |")
    lines += ["", "## Relative gain over open loop at 100 %: (open - ctrl) / ctrl", "",
              "Ratio of mean broadcast times; 95 % CI from a paired bootstrap over trials; "
              "mean paired difference open - ctrl with its t-based CI.", "",
              "| Topology | Model | ours | 95 % CI | open - ctrl (s) | paper |", "|---|---|---|---|---|---|"]
    for c in cells:
        for m, g in doc["gains"].get(c, {}).items():
            h = g["100%"]
            lo, hi = h["ci95"]
            paper = doc["paper"]["gains"].get(c, {}).get(m)
            lines.append(f"| {n_nodes[c]} nodes | {METHOD_LABELS[m]} | {_pct(h['gain'])} | "
                         f"[{_pct(lo)}, {_pct(hi)}] | {_pm(h['mean_diff'], h['mean_diff_ci95'], 3)} | "
                         f"{_pct(paper)} |")
    lines += ["", "## Expected broadcast time bound (paper Sec. 3.2) vs measured", "",
              "The bound holds when every step meets its constraint (status optimal); runs with "
              "relaxed or fallback steps are not covered by it.", "",
              "| Topology | Model | bound E[t_b] (s) | measured mean t_b (s) | runs all-optimal | "
              "mean t_b of all-optimal runs (s) |", "|---|---|---|---|---|---|"]
    for c in cells:
        b = doc["bound"][c]
        for m in methods[c]:
            if m not in b:
                continue
            bm = b[m]
            lines.append(f"| {n_nodes[c]} nodes | {METHOD_LABELS[m]} | {_num(b['bound'], 3)} | "
                         f"{_pm(bm['mean_broadcast'], bm['ci95'], 3)} | {_pct(bm['share_all_optimal'])} | "
                         f"{_num(bm['mean_broadcast_all_optimal'], 3)} |")
    solve = (times or {}).get("solve_time_median", {})
    lines += ["", "## Decisions: status shares (pooled over steps), cost and solve time", "",
              "| Topology | Model | decisions / run | optimal | relaxed | fallback | first step not optimal | "
              "mean cost / step | median solve s / step | runs not complete |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for c in cells:
        for m in methods[c]:
            s = doc["status_share"][c][m]
            cst = doc["control_cost"][c][m]
            sv = solve.get(c, {}).get(m)
            first = doc["relaxed"].get(c, {}).get(m, {}).get("first_step_share")
            lines.append(f"| {n_nodes[c]} nodes | {METHOD_LABELS[m]} | {_num(doc['decisions'][c][m], 1)} | "
                         f"{_pct(s['optimal'])} | {_pct(s['relaxed'])} | {_pct(s['fallback'])} | {_pct(first)} | "
                         f"{_pm(cst['mean'], cst['ci95'], 3)} | {'-' if sv is None else f'{sv:.3g}'} | "
                         f"{doc['incomplete'][c][m]} |")
    lines += ["", "## Semantics", "", doc["semantics"], "",
              "The paper's absolute times cannot be reproduced from its text (its prose reads like a "
              "sender budget, its equations say receiver); compare the relative gains.", ""]
    if times and times.get("wall_seconds") is not None:
        lines += [f"Wall time {times['wall_seconds']:.0f} s with {times['workers']} worker(s).", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------- outputs


def write_outputs(result: PaperResult, out: Path, *, figures: bool = True) -> dict[str, Path]:
    """Write ``table1.json``, ``table1.md``, ``timing.json``, ``trials.json`` and the figures.

    Figures: ``fig2a_15_bar.png``, ``fig2b_15_diff.png`` (cell ``"15"``), ``fig3a_100_bar.png``,
    ``fig3b_100_diff.png`` (cell ``"100"``), for the cells that were run.

    Returns:
        Output name -> path.
    """
    out = Path(out)
    doc = summarize(result)
    times = timing(result)
    paths = {
        "table1.json": io.write_json(doc, out / "table1.json"),
        "timing.json": io.write_json(times, out / "timing.json"),
        "trials.json": io.write_json({c: [r.to_json() for r in recs] for c, recs in result.trials.items()},
                                     out / "trials.json"),
    }
    paths["table1.md"] = io.write_text(table1_markdown(doc, times), out / "table1.md")
    if figures:
        from rhcast.tools.paper_plots import plot_bars, plot_diff  # matplotlib only when drawing

        names = {"15": ("fig2a_15_bar.png", "fig2b_15_diff.png"), "100": ("fig3a_100_bar.png", "fig3b_100_diff.png")}
        for cell in result.config.cells:
            bar, diff = names.get(cell.name, (f"fig_{cell.name}_bar.png", f"fig_{cell.name}_diff.png"))
            recs = result.trials[cell.name]
            paths[bar] = plot_bars(cell, recs, out / bar)
            paths[diff] = plot_diff(cell, recs, out / diff)
    return paths


def load_result(out: Path) -> PaperResult:
    """Read a run back from ``OUT/table1.json`` (its config) and ``OUT/trials.json`` (the records),
    e.g. to re-summarise or re-plot without recomputing (:func:`write_outputs`).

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


# ---------------------------------------------------------------------- cost-versus-speed sweep


@dataclass(frozen=True)
class SweepConfig:
    """The cost-versus-speed sweep over ``r`` on the 15-node cell.

    Attributes:
        trials: paired trials per ``r`` (the first ``trials`` trials of Table 1's cell).
        seed: root seed (same streams as :func:`run_paper`).
        r_values: decay rates swept.
        methods: controlled methods swept (the open loop is one extra point, independent of r).
        cell: the cell (default ``CELLS["15"]``).
    """

    trials: int = 30
    seed: int = 0
    r_values: tuple[float, ...] = (0.1, 0.22, 0.4, 0.7, 1.0)
    methods: tuple[str, ...] = ("ctmc", "rmc")
    cell: CellSpec = CELLS["15"]

    def __post_init__(self) -> None:
        if not isinstance(self.trials, (int, np.integer)) or self.trials < 1:
            raise ConfigError(f"trials must be an integer >= 1; got {self.trials!r}")
        if not self.r_values or not all(math.isfinite(r) and r > 0 for r in self.r_values):
            raise ConfigError(f"r_values must be non-empty, each a finite number > 0; got {self.r_values!r}")
        if not self.methods or any(METHODS.get(m, None) is None for m in self.methods):
            raise ConfigError(f"methods must be controlled methods (ctmc, rmc); got {self.methods!r}")


@dataclass(frozen=True)
class SweepResult:
    """Records of :func:`run_sweep`.

    Attributes:
        config: what was run.
        by_r: per ``r`` (in ``config.r_values`` order), the controlled trials.
        open_loop: the open-loop trials (same graphs, sources and seeds).
        wall_seconds: wall-clock seconds (not reproducible).
    """

    config: SweepConfig
    by_r: list[list[TrialRecord]]
    open_loop: list[TrialRecord]
    wall_seconds: float


def sweep_tasks(config: SweepConfig) -> list[TrialTask]:
    """Every task of :func:`run_sweep`: the trials at each ``r`` in order, then the open loop."""
    base = trial_tasks(config.cell, config.trials, config.seed)
    tasks = [replace(t, cell=replace(config.cell, name="sweep", r=r, methods=config.methods))
             for r in config.r_values for t in base]
    return tasks + [replace(t, cell=replace(config.cell, name="sweep", methods=("open_loop",))) for t in base]


def run_sweep(config: SweepConfig | None = None, *, workers: int = 2, tick: Tick = _noop,
              journal: Journal | None = None) -> SweepResult:
    """Run the controlled methods at every ``r`` and the open loop once, on the same paired trials.

    Tasks are one trial at one ``r`` (all controlled methods inside); ``tick`` gets ``"sweep"``;
    ``journal`` as in :func:`run_paper`.
    """
    config = config or SweepConfig()
    start = time.perf_counter()
    recs = run_tasks(sweep_tasks(config), workers=workers, tick=tick, journal=journal)
    k = config.trials
    by_r = [recs[i * k:(i + 1) * k] for i in range(len(config.r_values))]
    return SweepResult(config=config, by_r=by_r, open_loop=recs[-k:], wall_seconds=time.perf_counter() - start)


def _point(recs: Sequence[TrialRecord], m: str, base: Sequence[TrialRecord] | None = None) -> dict[str, Any]:
    tb, tb_h = _mean_ci(np.array([r.methods[m].broadcast_time for r in recs]))
    cost = np.array([r.methods[m].mean_cost for r in recs])
    c, c_h = _mean_ci(cost)
    statuses = [s for r in recs for s in r.methods[m].statuses]
    out = {"mean_broadcast": _finite(tb), "broadcast_ci95": _finite(tb_h), "mean_cost": _finite(c),
           "cost_ci95": _finite(c_h), "relaxed_share": statuses.count("relaxed") / max(len(statuses), 1),
           "share_all_optimal": float(np.mean([r.methods[m].all_optimal for r in recs]))}
    if base is not None:  # paired against the open loop on the same graphs
        ex, ex_h = _mean_ci(cost - np.array([r.methods["open_loop"].mean_cost for r in base]))
        out["cost_excess"], out["cost_excess_ci95"] = _finite(ex), _finite(ex_h)
    return out


def sweep_summary(result: SweepResult) -> dict[str, Any]:
    """``cost_speed.json``: per method, per ``r``, mean broadcast time and mean cost per decision (with
    t-based 95 % half-widths; ``cost_excess``: mean paired excess over the open-loop cost of the same
    graph), and the open-loop point."""
    cfg = result.config
    return {
        "r": list(cfg.r_values),
        "n_trials": cfg.trials,
        "methods": {m: [_point(recs, m, result.open_loop) for recs in result.by_r] for m in cfg.methods},
        "open_loop": _point(result.open_loop, "open_loop"),
        "bound": [expected_broadcast_time_bound(cfg.cell.n - 1, r, cfg.cell.dt) for r in cfg.r_values],
        "semantics": SEMANTICS + " x: mean control cost sum omega^2 per decision; y: mean broadcast time.",
        "config": {"trials": cfg.trials, "seed": cfg.seed, "cell": asdict(cfg.cell),
                   "controller": controller_settings(), "r_values": list(cfg.r_values),
                   "methods": list(cfg.methods)},
        "rhcast_version": __version__,
    }


def write_sweep(result: SweepResult, out: Path) -> dict[str, Path]:
    """Write ``cost_speed.json`` and ``cost_speed.png`` into ``out``."""
    from rhcast.tools.paper_plots import plot_cost_speed

    out = Path(out)
    doc = sweep_summary(result)
    return {"cost_speed.json": io.write_json(doc, out / "cost_speed.json"),
            "cost_speed.png": plot_cost_speed(doc, out / "cost_speed.png")}
