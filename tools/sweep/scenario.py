"""The ``scenario`` trial kind: one closed-loop forest co-simulation (docs/cosim.md, docs/sweeps.md).

A trial is ``run_cosim(config, seed=seed)`` where ``config`` is the scenario named by the
``scenario`` parameter (a built-in name or the path of a scenario TOML file) with every set
parameter written over it. The parameters are the scenario's configuration fields by their
dotted names (``forest.density``, ``robots.count``, ``channel.range``, ``policy.r``,
``mapping.feedback_gain``, ``run.duration``, ``policy.kind``, ...); all of them default to "not set" (null in the table: the scenario's own value). ``run.seed`` is
not a parameter: the trial's seed is the run's root seed, so trials that differ only in the
policy or the controller settings share the forest, the start and the channel's random
streams (paired by seed). The whole configuration is validated before anything runs, with
the field named; ``forest.radius`` sets a fixed tree radius (a radius distribution, robots'
own points or a centre need a scenario file). Each trial is a pure function of the
configuration and the seed.

Outcomes are flat columns: the times to inform 20/40/60/80/100 % of the team (null if never),
the broadcast time and its lower bound ``t100_bound`` (the simulated duration when someone was
never informed, what ``rhcast compare`` averages), coverage, the pooled realised/desired rate
ratio with its per-link spread and totals, decision status counts, the reliability rows (list
columns, to pool over trials), and the wall-clock figures (``wall_``). A seed whose world
cannot be built (robots that do not fit in its forest) is a successful trial with
``world_error`` set and null outcomes: a property of the configuration and the seed, so it is
not retried on resume.

A scenario given as a file is keyed by its path, not its content: after editing the file,
write to a new table (or compare the ``config_digest`` column, the SHA-1 of the resolved
configuration).
"""

from __future__ import annotations

import types
from typing import Any, Literal, Mapping, Sequence, Union, get_args, get_origin

from rhcast.errors import ConfigError
from rhcast.tools.sweep.kinds import Column, Param, TrialKind

__all__ = ["KIND", "PARAMS", "OUTCOMES", "FIELD_PATHS", "scenario_config", "overrides_to_params", "run_trial"]

#: Configuration fields that are not parameters, and why.
_NOT_PARAMS = {
    "name": "the scenario's name",
    "run.seed": "the trial's seed is the run's root seed",
    "robots.center": "a point: give it in a scenario file",
    "robots.points": "a list of points: give it in a scenario file",
}

#: Stages of the team, in percent.
FRACTIONS = (20, 40, 60, 80, 100)


def _bounds(metadata: Sequence[Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    for m in metadata:
        for attr in ("ge", "gt", "le"):
            v = getattr(m, attr, None)
            if v is not None and type(m).__name__.lower() == attr:
                out[attr] = float(v)
    return out


def _param(name: str, annotation: Any, metadata: Sequence[Any], help_: str) -> Param | None:
    """The sweep parameter of one configuration field (``None``: not a scalar)."""
    meta = list(metadata)
    if get_origin(annotation) in (Union, types.UnionType):
        args = [a for a in get_args(annotation) if a is not type(None)]
        if len(args) != 1:  # a literal or a number (policy.jacobian_hops): written as a string
            return Param(name, "str", None, help_ + " (a number written as a string, e.g. '1')")
        annotation = args[0]
    if hasattr(annotation, "__metadata__"):  # Annotated[...]
        for m in annotation.__metadata__:
            meta.extend(getattr(m, "metadata", [m]))
        annotation = annotation.__origin__
    if get_origin(annotation) is Literal:
        return Param(name, "str", None, help_, choices=tuple(str(a) for a in get_args(annotation)))
    for py, t in ((bool, "bool"), (int, "int"), (float, "float")):
        if annotation is py:
            return Param(name, t, None, help_, **(_bounds(meta) if t != "bool" else {}))
    return None


def _fields() -> tuple[tuple[Param, tuple[str, ...]], ...]:
    """Every scalar field of :class:`~rhcast.sim.scenario.ScenarioConfig` as a parameter, with its path."""
    from pydantic import BaseModel

    from rhcast.sim.config import TreeRadius
    from rhcast.sim.scenario import ScenarioConfig

    out: list[tuple[Param, tuple[str, ...]]] = []

    def walk(model: type, path: tuple[str, ...]) -> None:
        for fname, f in model.model_fields.items():
            p = path + (fname,)
            dotted = ".".join(p)
            if dotted in _NOT_PARAMS:
                continue
            help_ = " ".join((f.description or "").split()) or f"{dotted} of the scenario"
            a = f.annotation
            if a is TreeRadius:
                out.append((Param(dotted, "float", None, "fixed tree radius (m)", gt=0), p))
            elif isinstance(a, type) and issubclass(a, BaseModel):
                walk(a, p)
            elif dotted == "policy.kind":
                out.append((Param(dotted, "str", None, "policy: rhc, open-loop or coverage",
                                  choices=tuple(str(x) for x in get_args(a))), p))
            else:
                par = _param(dotted, a, f.metadata, help_)
                if par is not None:
                    out.append((par, p))

    walk(ScenarioConfig, ())
    return tuple(out)


def _scenario_param() -> Param:
    return Param("scenario", "str", "forest-formation",
                 "built-in scenario (forest-formation, forest-patrol, forest-large) or a scenario .toml path")


_FIELDS = _fields()

#: Parameter name -> path of the configuration field it sets.
FIELD_PATHS: Mapping[str, tuple[str, ...]] = types.MappingProxyType({p.name: path for p, path in _FIELDS})

PARAMS = (_scenario_param(), Param("tag", "str", "", "free label for grouping rows"), *(p for p, _ in _FIELDS))

OUTCOMES = (
    Column("world_error", "str", "why this seed's world could not be built (null: it was; then no outcomes)"),
    Column("config_digest", "str", "SHA-1 of the resolved scenario configuration"),
    Column("n_robots", "int", "robots"),
    *(Column(f"t{f}", "float", f"time to inform {f} % of the team (s; null if never)") for f in FRACTIONS),
    Column("broadcast_time", "float", "time the last robot was informed (s; null if not complete)"),
    Column("t100_bound", "float", "broadcast time, or the simulated duration when not complete (a lower bound)"),
    Column("complete", "bool", "every robot informed within run.duration"),
    Column("t_end", "float", "simulated seconds"),
    Column("coverage", "float", "time average of the covered share of the box"),
    Column("n_transmissions", "int", "transmissions that informed a robot"),
    Column("rate_ratio", "float", "pooled realised / desired rate ratio (null if nothing was desired)"),
    Column("rate_p10", "float", "10th percentile of the per-link ratio"),
    Column("rate_median", "float", "median per-link ratio"),
    Column("rate_p90", "float", "90th percentile of the per-link ratio"),
    Column("rate_links", "int", "links with a desired rate"),
    Column("rate_desired", "float", "integral of the desired rates over every link"),
    Column("rate_realised", "float", "integral of the realised hazard over the same links and intervals"),
    Column("n_decisions", "int", "policy decisions"),
    Column("status_optimal", "int", "decisions solved to optimality"),
    Column("status_relaxed", "int", "decisions with the constraint relaxed (slack > 0)"),
    Column("status_fallback", "int", "decisions that fell back (failed solve)"),
    Column("rel_lo", "list[float]", "reliability bins: lower edges of predicted Pr(still uninformed)"),
    Column("rel_hi", "list[float]", "reliability bins: upper edges"),
    Column("rel_count", "list[float]", "reliability bins: cases"),
    Column("rel_predicted", "list[float]", "reliability bins: mean prediction"),
    Column("rel_observed", "list[float]", "reliability bins: observed share still uninformed"),
    Column("informed_times", "list[float]", "informed time of every robot (s; null if never)"),
    Column("wall_broadcast_seconds", "float", "wall-clock seconds of the broadcast phase"),
    Column("wall_realtime_factor", "float", "simulated seconds per wall-clock second"),
)


def _one_line(exc: ConfigError) -> str:
    text = "; ".join(part.strip() for part in str(exc).splitlines() if part.strip())
    return text.replace(":;", ":")


def _value(name: str, value: Any) -> Any:
    if name == "policy.jacobian_hops" and isinstance(value, str) and value.isdigit():
        return int(value)
    return value


def scenario_config(params: Mapping[str, Any]):
    """The :class:`~rhcast.sim.scenario.ScenarioConfig` of a trial: the scenario with every set
    parameter (not ``None``) written over it.

    Raises:
        ConfigError: unknown scenario, unreadable file, or an invalid field (named, one line).
    """
    from rhcast.sim.scenario import load_scenario

    changes: dict[str, Any] = {}
    for name, path in FIELD_PATHS.items():
        v = params.get(name)
        if v is None:
            continue
        node = changes
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = _value(name, v)
    try:
        return load_scenario(params["scenario"], overrides=changes or None)
    except ConfigError as exc:
        raise ConfigError(_one_line(exc)) from None


def overrides_to_params(overrides: Mapping[str, Any], *, where: str = "config") -> dict[str, Any]:
    """Nested configuration changes (a partial scenario TOML, ``{"robots": {"count": 6}}``) as
    scenario parameters (``{"robots.count": 6}``).

    Raises:
        ConfigError: a field that is not a parameter (named, with the reason).
    """
    by_path = {path: name for name, path in FIELD_PATHS.items()}
    out: dict[str, Any] = {}

    def walk(d: Mapping[str, Any], path: tuple[str, ...]) -> None:
        for k, v in d.items():
            p = path + (k,)
            if p in by_path:
                out[by_path[p]] = v
            elif isinstance(v, Mapping) and p != ("forest", "radius"):
                walk(v, p)
            else:
                dotted = ".".join(p)
                why = _NOT_PARAMS.get(dotted, "not a scalar field of a scenario (a distribution, a list) or unknown")
                raise ConfigError(f"{where}: {dotted}: cannot be set per trial ({why}); put it in a scenario "
                                  f"file and give its path as the scenario")

    walk(overrides, ())
    return out


def _check(params: Mapping[str, Any]) -> None:
    scenario_config(params)


def run_trial(params: Mapping[str, Any], seed: int, *, observers: Sequence[Any] = ()) -> dict[str, Any]:
    """Run one scenario trial (see the module docstring); the outcomes by column name.

    Args:
        params: every parameter of :data:`KIND`.
        seed: the run's root seed (>= 0).
        observers: record observers, passed to the co-simulation (an MCAP logger with
            ``--log-dir``): every record of the run, :class:`~rhcast.records.RunInfo` first.

    Raises:
        ConfigError: the configuration is invalid (caught by the spec's check before a sweep).
    """
    import numpy as np

    from rhcast.sim.cosim import run_cosim
    from rhcast.tools import io

    cfg = scenario_config(params)
    digest = io.digest(cfg.to_dict())
    try:
        res = run_cosim(cfg, seed=int(seed), observers=tuple(observers))
    except ConfigError as exc:  # this seed's world cannot be built (e.g. the robots do not fit)
        return {"world_error": _one_line(exc), "config_digest": digest, "n_robots": cfg.robots.count}
    rr = res.rate
    rel = res.reliability.rows()
    counts = dict(res.status_counts)
    unknown = sorted(set(counts) - {"optimal", "relaxed", "fallback"})
    if unknown:
        raise ConfigError(f"the policy reported statuses with no column: {unknown}")
    return {
        "config_digest": digest, "n_robots": int(res.n),
        **{f"t{f}": v for f, v in zip(FRACTIONS, res.t_inform)},
        "broadcast_time": res.broadcast_time if res.complete else None,
        "t100_bound": res.broadcast_time if res.complete else float(res.t_end),
        "complete": bool(res.complete), "t_end": float(res.t_end), "coverage": float(res.coverage),
        "n_transmissions": int(res.n_transmissions),
        "rate_ratio": rr.pooled, "rate_p10": rr.p10, "rate_median": rr.median, "rate_p90": rr.p90,
        "rate_links": int(rr.n_links), "rate_desired": float(rr.desired), "rate_realised": float(rr.realised),
        "n_decisions": int(sum(counts.values())),
        **{f"status_{s}": int(counts.get(s, 0)) for s in ("optimal", "relaxed", "fallback")},
        "rel_lo": [r["bin"][0] for r in rel], "rel_hi": [r["bin"][1] for r in rel],
        "rel_count": [r["count"] for r in rel], "rel_predicted": [r["predicted"] for r in rel],
        "rel_observed": [r["observed"] for r in rel],
        "informed_times": np.asarray(res.informed_times, dtype=np.float64),
        "wall_broadcast_seconds": float(res.wall_time), "wall_realtime_factor": res.realtime_factor,
    }


def _log_options(params: Mapping[str, Any]) -> dict[str, Any]:
    return {"robot_radius": scenario_config(params).robots.radius}  # the robots' size in the Foxglove scene


KIND = TrialKind(
    name="scenario", version=1, params=PARAMS, outcomes=OUTCOMES, run=run_trial, check=_check,
    code=("rhcast.comms", "rhcast.control", "rhcast.sim", "rhcast.sim:scenarios/*.toml"),
    libraries=("numpy", "scipy", "pymunk", "cvxpy", "clarabel", "osqp", "pydantic"), logs=lambda: None,
    log_options=_log_options,
    help="One closed-loop co-simulation of a forest scenario (rhcast run), with any of its configuration "
         "fields swept by dotted name; rhcast compare is a sweep of these.",
    seed_help="the run's root seed: the forest, the start and the channel (paired across policies and settings)",
    summary=("t100_bound", "coverage", "rate_ratio"),
)
