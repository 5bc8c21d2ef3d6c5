"""The paper's experimental protocol: cells, methods, the published numbers, and the specs that run them.

The protocol is written down in two sweep specs shipped with rhcast
(``rhcast/tools/specs/paper-table1.toml`` and ``paper-sweep-r.toml``, copies of which users
can edit and run) and read here; this module turns a spec into :class:`CellSpec` objects
(:func:`cells_of_spec`) and back (:func:`table1_spec`, :func:`sweep_r_spec`).

Two cells (:data:`CELLS`):

- ``"15"``: ``G(15, 0.3)`` conditioned on connected, ``mu = 2``, ``dt = 1``, ``r = 0.22``;
  methods ``ctmc`` (controller with the exact predictor), ``rmc`` (moment-closure predictor)
  and ``open_loop`` (even split held constant).
- ``"100"``: ``G(100, 0.05)`` conditioned on connected, ``mu = 4``, ``dt = 0.1``, ``r = 2.8``;
  methods ``rmc`` and ``open_loop``.

Every controller uses the receiver budget ``sum_{j in N_i} omega_ij = mu`` (the paper's
equations), the per-node constraint (paper eq. 4) and the cost ``sum omega^2``; the open loop
is the receiver even split ``omega_ij = mu / |N_i|``.

**Trials are paired.** Trial ``k`` of a cell is seed ``k`` of a ``network`` sweep trial: its
graph seed, source and simulator seed come from ``SeedSequence(seed, spawn_key=(stream, k))``
(:func:`trial_tasks`), whatever the method, so every method of trial ``k`` runs on the same
graph, from the same source, with the same simulator seed; and trial ``k`` is the same
whatever the trial count.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass
from importlib import resources
from types import MappingProxyType
from typing import Any, Mapping, Sequence

from rhcast.errors import ConfigError
from rhcast.tools.sweep.network import FRACTIONS, sampled_times, stage_times, trial_seeds
from rhcast.tools.sweep.spec import SweepSpec, parse_spec, spec_from_dict

__all__ = [
    "FRACTIONS", "METHODS", "METHOD_LABELS", "CONTROLLER", "CellSpec", "CELLS", "PAPER_TABLE1", "PAPER_GAINS",
    "SEMANTICS", "TIME_CONVENTIONS", "BOOTSTRAP_STREAM", "BOOTSTRAP_RESAMPLES", "TrialTask", "trial_tasks",
    "controller_settings", "packaged_spec", "spec_text", "cells_of_spec", "table1_spec", "sweep_r_spec",
    "stage_times", "sampled_times",
]

#: Methods of the paper by name: the controller's predictor, or ``None`` for the open loop.
METHODS: Mapping[str, str | None] = MappingProxyType({"ctmc": "exact", "rmc": "rmc", "open_loop": None})

#: The paper's row labels.
METHOD_LABELS: Mapping[str, str] = MappingProxyType(
    {"ctmc": "CTMC", "rmc": "RMC", "onehop": "One-hop", "open_loop": "Open-Loop"})

#: Protocol settings of every controlled method (docs/paper.md); everything else is the
#: default of :class:`~rhcast.control.RecedingHorizonController` (recorded by :func:`controller_settings`).
CONTROLLER: Mapping[str, Any] = MappingProxyType({"budget": "receiver", "constraint": "per-node"})

#: Time conventions of Table 1: ``continuous`` (the time the stage was reached) and ``sampled``
#: (the paper's: ``dt * (ceil(T / dt) + 1)``, the sample after the interval it happened in).
TIME_CONVENTIONS = ("continuous", "sampled")

#: Stream index of the bootstrap under ``SeedSequence(seed)`` (cells use 0 .. 6).
BOOTSTRAP_STREAM = 7

#: Paired-bootstrap resamples of the relative gains.
BOOTSTRAP_RESAMPLES = 4000

SEMANTICS = (
    "Receiver budget (the paper's equations): every node i spends sum_{j in N_i} omega_ij = mu over the "
    "rates of its in-neighbours j -> i, 0 <= omega_ij <= mu; controllers solve paper eq. 4 per node "
    "(q_i(t_k + dt) <= (1 - X_i(t_k)) exp(-r dt), with penalised slack when infeasible) at cost "
    "sum omega^2; the open loop is the even split omega_ij = mu / |N_i| held constant. Graphs are "
    "undirected (both directions are edges), Erdos-Renyi conditioned on connected; trials are paired "
    "(same graph, source and simulator seed for every method). Times are seconds, means over trials."
)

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


@dataclass(frozen=True)
class CellSpec:
    """One experimental cell of Table 1.

    Attributes:
        name: key in the outputs (``"15"``, ``"100"``); the ``tag`` of its sweep trials.
        n: nodes.
        p: Erdős–Rényi edge probability (graphs are conditioned on connected).
        mu: receiver budget per node.
        dt: sample period of the controller.
        r: required decay rate of paper eq. 4.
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

    def params(self) -> dict[str, Any]:
        """The cell's ``network`` trial parameters (every one but ``method`` and ``root_seed``)."""
        return {"tag": self.name, "n": self.n, "p": self.p, "mu": self.mu, "dt": self.dt, "r": self.r,
                "t_max": self.t_max, "stream": self.stream}


# ---------------------------------------------------------------------- specs


def spec_text(name: str) -> str:
    """The TOML text of the shipped spec ``name`` (``"paper-table1"``, ``"paper-sweep-r"``, ``"calibration"``).

    Raises:
        ConfigError: no such spec.
    """
    try:
        return resources.files("rhcast.tools").joinpath("specs", f"{name}.toml").read_text(encoding="utf-8")
    except (FileNotFoundError, OSError):
        raise ConfigError(f"no shipped spec {name!r}") from None


def packaged_spec(name: str) -> SweepSpec:
    """The shipped spec ``name``, validated (:func:`spec_text`)."""
    return parse_spec(spec_text(name), source=f"specs/{name}.toml", name=name)


_CELL_KEYS = ("tag", "n", "p", "mu", "dt", "r", "t_max", "stream")


def cells_of_spec(spec: SweepSpec) -> tuple[CellSpec, ...]:
    """The cells of a Table 1 spec: one per ``[[grid]]``, named by its ``tag``, with its methods.

    The bar width of a cell is ``report.cells.TAG.interval`` (default: the cell's ``dt``).

    Raises:
        ConfigError: the spec is not a ``network`` spec of cells (each grid one value per
            parameter but ``method``; distinct tags; paper methods only).
    """
    if spec.trial_kind.name != "network":
        raise ConfigError(f"{spec.source}: a paper spec has kind = \"network\"; got {spec.kind!r}")
    report_cells = spec.report.get("cells", {})
    if not isinstance(report_cells, Mapping):
        raise ConfigError(f"{spec.source}: report.cells must be a table of tables; got {report_cells!r}")
    cells = []
    for origin, params in _block_params(spec):
        tag = params["tag"]
        if not tag:
            raise ConfigError(f"{spec.source}: {origin}: a paper cell needs a tag (its name in the outputs)")
        interval = report_cells.get(tag, {}).get("interval", params["dt"])
        if not isinstance(interval, (int, float)) or isinstance(interval, bool):
            raise ConfigError(f"{spec.source}: report.cells.{tag}.interval: must be a number > 0; got {interval!r}")
        try:
            cells.append(CellSpec(name=tag, n=params["n"], p=params["p"], mu=params["mu"], dt=params["dt"],
                                  r=params["r"], methods=tuple(params["method"]), t_max=params["t_max"],
                                  interval=float(interval), stream=params["stream"]))
        except ConfigError as exc:
            raise ConfigError(f"{spec.source}: {origin}: {exc}") from None
    names = [c.name for c in cells]
    if len(set(names)) != len(names):
        raise ConfigError(f"{spec.source}: cell tags must be distinct; got {names}")
    return tuple(cells)


def _block_params(spec: SweepSpec) -> list[tuple[str, dict[str, Any]]]:
    """Per grid block: its parameters (one value each) with ``method`` as the list of its methods."""
    base = {**spec.trial_kind.defaults(), **spec.parameters}
    out = []
    for block in spec.blocks:
        if not block.origin.startswith("grid"):
            raise ConfigError(f"{spec.source}: {block.origin}: a paper spec has one [[grid]] per cell, no points")
        axes = dict(block.axes)
        multi = [a for a, v in axes.items() if a != "method" and len(v) > 1]
        if multi:
            raise ConfigError(f"{spec.source}: {block.origin}: a paper cell has one value per parameter but "
                              f"method; {', '.join(multi)} has several")
        params = {**base, **{a: v[0] for a, v in axes.items() if a != "method"}}
        params["method"] = list(axes.get("method", (base["method"],)))
        extra = {k for k, v in params.items() if k not in (*_CELL_KEYS, "method", "root_seed")
                 and v != base[k]}
        if extra:
            raise ConfigError(f"{spec.source}: {block.origin}: {', '.join(sorted(extra))} cannot vary by cell "
                              "in a paper spec (set them in [parameters])")
        out.append((block.origin, params))
    if not out:
        raise ConfigError(f"{spec.source}: a paper spec needs at least one [[grid]] (one per cell)")
    return out


def _fixed(spec: SweepSpec | None) -> dict[str, Any]:
    """The parameters fixed for every cell: ``spec``'s ``[parameters]`` without the cell keys
    and the root seed, or the protocol's :data:`CONTROLLER` settings without a spec."""
    if spec is None:
        return dict(CONTROLLER)
    return {k: v for k, v in spec.parameters.items() if k not in (*_CELL_KEYS, "method", "root_seed")}


def table1_spec(cells: Sequence[CellSpec], trials: int, seed: int, *, base: SweepSpec | None = None) -> SweepSpec:
    """The ``network`` sweep of Table 1 for ``cells``: one grid per cell over its methods, seeds
    ``0 .. trials - 1``, root seed ``seed``.

    Args:
        cells: the cells.
        trials: paired trials per cell.
        seed: root seed.
        base: the spec whose fixed parameters (controller settings) to keep (default: the protocol's).
    """
    d = {"sweep": {"name": base.name if base is not None else "paper-table1", "kind": "network",
                   "seeds": {"start": 0, "stop": int(trials)}},
         "parameters": {**_fixed(base), "root_seed": int(seed)},
         "grid": [{**c.params(), "method": list(c.methods)} for c in cells],
         "report": {"cells": {c.name: {"interval": c.interval} for c in cells}}}
    return spec_from_dict(d, source=base.source if base is not None else "<paper>")


def sweep_r_spec(cell: CellSpec, r_values: Sequence[float], methods: Sequence[str], trials: int, seed: int, *,
                 base: SweepSpec | None = None) -> SweepSpec:
    """The cost-versus-speed sweep: ``methods`` at every ``r`` and the open loop once, on
    ``cell``'s paired trials (tag ``"sweep"``)."""
    cell_params = {**cell.params(), "tag": "sweep"}
    r0 = cell_params.pop("r")
    d = {"sweep": {"name": base.name if base is not None else "paper-sweep-r", "kind": "network",
                   "seeds": {"start": 0, "stop": int(trials)}},
         "parameters": {**_fixed(base), **cell_params, "root_seed": int(seed)},
         "grid": [{"r": [float(r) for r in r_values], "method": list(methods)},
                  {"r": float(r0), "method": "open_loop"}]}
    return spec_from_dict(d, source=base.source if base is not None else "<paper>")


def _sweep_r_defaults(spec: SweepSpec) -> tuple[CellSpec, tuple[float, ...], tuple[str, ...], int]:
    """``(cell, r_values, methods, trials)`` of a cost-versus-speed spec (:func:`sweep_r_spec`'s inverse)."""
    blocks = [dict(b.axes) for b in spec.blocks]
    if len(blocks) != 2 or set(blocks[1].get("method", ())) != {"open_loop"}:
        raise ConfigError(f"{spec.source}: a cost-versus-speed spec has two grids: the controllers over r, "
                          "then the open loop")
    p = {**spec.trial_kind.defaults(), **spec.parameters, "r": blocks[1]["r"][0]}
    cell = CellSpec(name="15", n=p["n"], p=p["p"], mu=p["mu"], dt=p["dt"], r=p["r"],
                    methods=tuple(blocks[0]["method"]) + ("open_loop",), t_max=p["t_max"],
                    interval=CELLS["15"].interval, stream=p["stream"])
    return cell, tuple(blocks[0]["r"]), tuple(blocks[0]["method"]), len(spec.seeds)


#: The paper's two cells (docs/paper.md), read from the shipped ``paper-table1.toml``.
CELLS: Mapping[str, CellSpec] = MappingProxyType({c.name: c for c in cells_of_spec(packaged_spec("paper-table1"))})


# ---------------------------------------------------------------------- paired trials


@dataclass(frozen=True)
class TrialTask:
    """The draws of one paired trial of a cell (what every method of trial ``index`` shares).

    Attributes:
        cell: the cell.
        index: trial number within the cell (the sweep seed).
        graph_seed: first seed tried by :func:`~rhcast.tools.graphs.connected_gnp`.
        source: initially informed node.
        sim_seed: integer seed of :func:`~rhcast.control.run_network`, shared by the methods.
    """

    cell: CellSpec
    index: int
    graph_seed: int
    source: int
    sim_seed: int


def trial_tasks(cell: CellSpec, trials: int, seed: int) -> list[TrialTask]:
    """The ``trials`` paired trials of ``cell`` for root ``seed`` (trial ``k`` does not depend on ``trials``).

    Trial ``k`` uses ``SeedSequence(seed, spawn_key=(cell.stream, k))`` (child ``k`` of
    ``SeedSequence(seed).spawn(...)[cell.stream].spawn(trials)``): a generator on it draws the
    graph seed, the source (uniform over the nodes) and the simulator seed, in that order
    (:func:`rhcast.tools.sweep.network.trial_seeds`).
    """
    if trials < 1:
        raise ConfigError(f"trials must be >= 1; got {trials!r}")
    return [TrialTask(cell, k, *trial_seeds(cell.n, k, root_seed=seed, stream=cell.stream)) for k in range(trials)]


def controller_settings() -> dict[str, Any]:
    """Every keyword setting of the controllers: :data:`CONTROLLER` over the controller's defaults
    (``cost: None`` is ``sum omega^2``)."""
    from rhcast.control import RecedingHorizonController

    sig = inspect.signature(RecedingHorizonController.__init__)
    out = {k: p.default for k, p in sig.parameters.items()
           if p.kind is p.KEYWORD_ONLY and p.default is not p.empty and k != "predictor"}
    out.update(CONTROLLER)
    if out.get("cost", None) is None:
        out["cost"] = "sum omega^2"
    return {k: v if isinstance(v, (int, float, str, bool, type(None))) else repr(v) for k, v in out.items()}
