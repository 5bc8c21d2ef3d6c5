"""The ``network`` trial kind: one closed-loop broadcast on a random graph (the paper's runs).

A trial with seed ``k`` draws, from ``SeedSequence(root_seed, spawn_key=(stream, k))``, a
graph seed, a source node (uniform over the ``n`` nodes) and a simulator seed, in that order
(:func:`trial_seeds`). It builds the first connected Erdős–Rényi ``G(n, p)`` graph from the
graph seed (:func:`~rhcast.tools.graphs.connected_gnp`; undirected, so both directions of an
edge are decision edges), the policy of ``method`` on it, and runs it from the source on the
exact simulator (:func:`~rhcast.control.run_network`) with the simulator seed until every
node is informed or ``t_max``.

The draws do not depend on ``method`` or the controller settings: trials that differ only
in those are **paired** (same graph, same source, same simulator seed: common random
numbers), and trial ``k`` is the same whatever the other seeds of the sweep.

Methods: ``ctmc`` (receding-horizon controller with the exact predictor), ``rmc`` (moment
closure), ``onehop`` (one-hop bound) and ``open_loop`` (the even split of the budget, held).
Outcomes: the times to inform 20/40/60/80/100 % of the nodes (the first time the informed
count reaches ``ceil(f n / 100)``), the same on the paper's sampled convention
``dt * (ceil(T / dt) + 1)``, the broadcast time, decision statuses, control cost, the
Section 3.2 bound, the informed time of every node and every decision's status, cost and
slack (list columns, for figures), and the solve times (``wall_``).
"""

from __future__ import annotations

import hashlib
import warnings
from types import MappingProxyType
from typing import Any, Mapping, Sequence

import numpy as np

from rhcast.comms.exact import EXACT_MAX_UNINFORMED
from rhcast.control import BUDGETS, CONSTRAINTS, STATUSES
from rhcast.errors import ConfigError
from rhcast.records import RunInfo, Summary
from rhcast.tools.sweep.kinds import Column, Param, TrialKind

__all__ = ["KIND", "METHODS", "FRACTIONS", "trial_seeds", "stage_times", "sampled_times", "build_policy", "run_trial"]

#: Propagation stages, in percent of the nodes.
FRACTIONS = (20, 40, 60, 80, 100)

#: Methods by name: the controller's predictor, or ``None`` for the open-loop even split.
METHODS: Mapping[str, str | None] = MappingProxyType(
    {"ctmc": "exact", "rmc": "rmc", "onehop": "onehop", "open_loop": None})

#: Largest ``n`` of the exact predictor (``2^(n-1)`` states from one informed node).
EXACT_MAX_N = EXACT_MAX_UNINFORMED + 1

PARAMS = (
    Param("n", "int", 15, "nodes", ge=2),
    Param("p", "float", 0.3, "Erdős–Rényi edge probability (graphs conditioned on connected)", gt=0, le=1),
    Param("mu", "float", 2.0, "budget per node (receiver budget: sum of a node's incoming rates)", gt=0),
    Param("dt", "float", 1.0, "sample period of the controller (s)", gt=0),
    Param("r", "float", 0.22, "required decay rate of the constraint (paper eq. 4)", gt=0),
    Param("method", "str", "rmc", "ctmc, rmc, onehop (controller predictors) or open_loop (even split)",
          choices=tuple(METHODS)),
    Param("budget", "str", "receiver", "budget model", choices=tuple(BUDGETS)),
    Param("constraint", "str", "per-node", "per-node (paper eq. 4) or network (summed) constraint",
          choices=tuple(CONSTRAINTS)),
    Param("omega_min", "float", 0.0, "lower bound of every controlled rate", ge=0),
    Param("slack_weight", "float", 1e3, "penalty of the constraint slack when infeasible", gt=0),
    Param("max_iter", "int", 15, "sequential convex programming iterations per decision", ge=1),
    Param("t_max", "float", 200.0, "simulation stop time (s)", gt=0),
    Param("root_seed", "int", 0, "root of the seed tree (rhcast paper --seed)", ge=0),
    Param("stream", "int", 0, "seed stream under the root (the paper's cells use 0 and 1)", ge=0),
    Param("tag", "str", "", "free label for grouping rows (the paper's cell name)"),
)

_STAGES = tuple(Column(f"t{f}", "float", f"time to inform {f} % of the nodes (s; null if never)") for f in FRACTIONS)
_SAMPLED = tuple(Column(f"t{f}_sampled", "float", f"t{f} on the sample grid, dt * (ceil(t{f} / dt) + 1)")
                 for f in FRACTIONS)

OUTCOMES = (
    Column("graph_seed", "int", "seed of the connected graph used (first connected from the drawn seed)"),
    Column("source", "int", "initially informed node"),
    Column("sim_seed", "int", "simulator seed (shared by paired trials)"),
    Column("n_edges", "int", "directed decision edges (twice the undirected edges)"),
    Column("edges_digest", "str", "SHA-1 of the policy's directed edge list"),
    *_STAGES,
    *_SAMPLED,
    Column("broadcast_time", "float", "time the last node was informed (s; null if not complete)"),
    Column("complete", "bool", "every node informed before t_max"),
    Column("n_decisions", "int", "controller calls"),
    *(Column(f"share_{s}", "float", f"share of the decisions with status {s}") for s in STATUSES),
    Column("first_status", "str", "status of the first decision"),
    Column("all_optimal", "bool", "every decision optimal (the Section 3.2 bound applies)"),
    Column("mean_cost", "float", "mean control cost sum omega^2 per decision"),
    Column("mean_slack", "float", "mean constraint violation per decision"),
    Column("tb_bound", "float", "Section 3.2 bound on E[t_b] for controllers (null for open_loop)"),
    Column("informed_times", "list[float]", "informed time of every node (s; null if never)"),
    Column("statuses", "list[str]", "status of every decision"),
    Column("costs", "list[float]", "control cost of every decision"),
    Column("slacks", "list[float]", "constraint violation of every decision"),
    Column("wall_solve_median", "float", "median wall-clock seconds per decision"),
    Column("wall_solve_times", "list[float]", "wall-clock seconds of every decision"),
)


def trial_seeds(n: int, seed: int, *, root_seed: int = 0, stream: int = 0) -> tuple[int, int, int]:
    """``(graph_seed, source, sim_seed)`` of trial ``seed``: drawn in that order by a generator
    on ``SeedSequence(root_seed, spawn_key=(stream, seed))``.

    That sequence is child ``seed`` of ``SeedSequence(root_seed).spawn(...)[stream].spawn(...)``,
    so trial ``seed`` does not depend on how many trials there are.
    """
    g = np.random.default_rng(np.random.SeedSequence(root_seed, spawn_key=(stream, seed)))
    graph_seed = int(g.integers(0, 2**31 - 2**20))  # room for connected_gnp's seed + 1, + 2, ...
    source = int(g.integers(0, n))
    sim_seed = int(g.integers(0, 2**63 - 1))
    return graph_seed, source, sim_seed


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


def sampled_times(times: np.ndarray, dt: float) -> np.ndarray:
    """Times on the paper's sample grid: ``dt * (ceil(T / dt) + 1)`` (``inf`` stays ``inf``).

    ``dt * ceil(T / dt)`` is the first sample at or after ``T``, the end of the interval
    ``((k - 1) dt, k dt]`` in which the event happened, where the controller first sees it;
    the paper reports it one sample later, counting "after the end of each" interval with the
    intervals numbered from 1 (docs/paper.md).
    """
    t = np.asarray(times, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(t), dt * (np.ceil(t / dt) + 1.0), t)


def _check(params: Mapping[str, Any]) -> None:
    if params["method"] == "ctmc" and params["n"] > EXACT_MAX_N:
        raise ConfigError(f"method 'ctmc' (exact predictor) needs n <= {EXACT_MAX_N} (2^(n-1) states); "
                          f"got n = {params['n']}; use rmc or onehop for larger networks")
    if params["omega_min"] > params["mu"]:
        raise ConfigError(f"omega_min must be <= mu; got omega_min = {params['omega_min']}, mu = {params['mu']}")


def build_policy(params: Mapping[str, Any], adjacency: np.ndarray):
    """The policy of ``params["method"]`` on ``adjacency`` (the open loop, or a controller)."""
    from rhcast.control import OpenLoop, RecedingHorizonController

    predictor = METHODS[params["method"]]
    if predictor is None:
        return OpenLoop(adjacency, mu=params["mu"], budget=params["budget"], dt=params["dt"])
    return RecedingHorizonController(
        adjacency, mu=params["mu"], r=params["r"], dt=params["dt"], predictor=predictor, budget=params["budget"],
        constraint=params["constraint"], omega_min=params["omega_min"], slack_weight=params["slack_weight"],
        max_iter=params["max_iter"])


def _edges_digest(policy) -> str:
    b = policy.budget
    edges = np.stack([np.asarray(b.rows, dtype=np.int64), np.asarray(b.cols, dtype=np.int64)])
    return hashlib.sha1(edges.tobytes()).hexdigest()


def run_trial(params: Mapping[str, Any], seed: int, *, observers: Sequence[Any] = ()) -> dict[str, Any]:
    """Run one network trial (see the module docstring); the outcomes by column name.

    Args:
        params: every parameter of :data:`KIND`.
        seed: the trial's seed (>= 0).
        observers: record observers: a :class:`~rhcast.records.RunInfo` first (the parameters
            and the seed), then what :func:`~rhcast.control.run_network` emits (the informed
            state and every decision), and a :class:`~rhcast.records.Summary` of the scalar
            outcomes last.

    Raises:
        ConfigError: no connected graph for ``(n, p)``.
    """
    import networkx as nx

    from rhcast.control import expected_broadcast_time_bound, run_network, share_optimal
    from rhcast.tools.graphs import connected_gnp

    n = params["n"]
    graph_seed0, source, sim_seed = trial_seeds(n, seed, root_seed=params["root_seed"], stream=params["stream"])
    G, graph_seed = connected_gnp(n, params["p"], graph_seed0)
    adjacency = nx.to_numpy_array(G, nodelist=range(n), dtype=np.float64)
    x0 = np.zeros(n, dtype=np.int8)
    x0[source] = 1
    policy = build_policy(params, adjacency)
    observers = tuple(observers)
    if observers:  # a log is self-describing: what was run first (enough to re-run it), the outcome last
        info = RunInfo(kind="network", scenario=params["tag"] or "network", seed=int(seed),
                       config={"kind": "network", "params": dict(params), "seed": int(seed)}, n=n,
                       policy=params["method"])
        for obs in observers:
            obs(info)
    with warnings.catch_warnings():
        # cvxpy warns on OPTIMAL_INACCURATE; the controller accepts it and reports the status
        warnings.filterwarnings("ignore", message="Solution may be inaccurate")
        run = run_network(policy, x0, rng=sim_seed, t_max=params["t_max"], observers=observers)
    ds = run.decisions
    times = np.asarray(run.informed_times, dtype=np.float64)
    st = stage_times(times)
    sampled = sampled_times(st, params["dt"])
    statuses = [d.status for d in ds]
    costs = np.array([d.cost for d in ds], dtype=np.float64)
    slacks = np.array([d.slack for d in ds], dtype=np.float64)
    solve = np.array([d.solve_time for d in ds], dtype=np.float64)
    k = max(len(statuses), 1)
    controlled = METHODS[params["method"]] is not None
    out: dict[str, Any] = {
        "graph_seed": graph_seed, "source": int(np.flatnonzero(run.states[0])[0]), "sim_seed": sim_seed,
        "n_edges": int(policy.budget.n_edges), "edges_digest": _edges_digest(policy),
        **{f"t{f}": float(v) for f, v in zip(FRACTIONS, st)},
        **{f"t{f}_sampled": float(v) for f, v in zip(FRACTIONS, sampled)},
        "broadcast_time": float(times.max()), "complete": run.status == "complete",
        "n_decisions": int(run.n_decisions),
        **{f"share_{s}": statuses.count(s) / k for s in STATUSES},
        "first_status": statuses[0] if statuses else None, "all_optimal": bool(share_optimal(run)),
        "mean_cost": float(costs.mean()) if costs.size else 0.0,
        "mean_slack": float(slacks.mean()) if slacks.size else 0.0,
        "tb_bound": (float(expected_broadcast_time_bound(n - 1, params["r"], params["dt"])) if controlled else None),
        "informed_times": times.tolist(), "statuses": statuses, "costs": costs.tolist(), "slacks": slacks.tolist(),
        "wall_solve_median": float(np.median(solve)) if solve.size else 0.0, "wall_solve_times": solve.tolist(),
    }
    if observers:
        t_end = min(params["dt"] * run.n_decisions, params["t_max"])
        summary = Summary(t=float(t_end), metrics={k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                                                  for k, v in out.items()
                                                  if not isinstance(v, list) and not k.startswith("wall_")})
        for obs in observers:
            obs(summary)
    return out


KIND = TrialKind(
    name="network", version=1, params=PARAMS, outcomes=OUTCOMES, run=run_trial, check=_check,
    code=("rhcast.comms", "rhcast.control", "rhcast.tools.graphs"),
    libraries=("numpy", "scipy", "networkx", "cvxpy", "clarabel", "osqp"), logs=lambda: None,
    help="One closed-loop broadcast on a connected Erdős–Rényi graph with the exact simulator: the "
         "paper's network runs (rhcast paper is a sweep of these).",
    seed_help="the graph, the source and the simulator seed (paired across methods and controller settings)",
    summary=("t100", "mean_cost", "share_relaxed"),
)
