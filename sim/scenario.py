"""Scenario configuration: a world plus a policy, a mapping and a run (docs/cosim.md).

A :class:`ScenarioConfig` is a :class:`rhcast.sim.config.WorldConfig` (the ``[forest]``,
``[robots]`` and ``[channel]`` tables and the physics rate) with three more tables:

- ``[policy]`` (:class:`PolicyConfig`): which policy decides the rates and its parameters;
- ``[mapping]`` (:class:`MappingConfig`): how rates become motion (separation targets or
  visit frequencies) and the coverage sensing radius;
- ``[run]`` (:class:`RunConfig`): duration, start, record rate and seed.

Every table is frozen and validated; unknown keys and ill-typed values raise
:class:`rhcast.ConfigError` naming the field. The built-in scenarios live as TOML files in
the package (``rhcast/sim/scenarios/*.toml``); :func:`load_scenario` reads one by name,
with optional overrides, and :func:`scenario_names` lists them.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping, Self

import numpy as np
from pydantic import Field, Strict, model_validator

from rhcast.control.mapping import coverage_anchors
from rhcast.errors import ConfigError
from rhcast.sim.config import ConfigModel, WorldConfig

__all__ = ["PolicyConfig", "MappingConfig", "RunConfig", "ScenarioConfig", "POLICIES", "MAPPINGS",
           "scenario_names", "load_scenario", "EXACT_MAX_ROBOTS"]

_Pos = Annotated[float, Strict(), Field(gt=0, allow_inf_nan=False)]
_NonNeg = Annotated[float, Strict(), Field(ge=0, allow_inf_nan=False)]

#: Policies a scenario can run.
POLICIES = ("rhc", "open-loop", "coverage")
#: Mappings from rates to motion.
MAPPINGS = ("formation", "patrol")
#: Largest team the ``exact`` predictor is allowed on (2^n states per prediction).
EXACT_MAX_ROBOTS = 15


class PolicyConfig(ConfigModel):
    """The ``[policy]`` table: who decides the rates.

    Attributes:
        kind: ``"rhc"`` (receding-horizon controller), ``"open-loop"`` (the even split of
            every budget over the candidate links, clipped to their bounds) or
            ``"coverage"`` (no communication-aware motion: all rates 0, robots hold their
            anchors or homes).
        predictor: the controller's predictor, ``"rmc"``, ``"exact"`` (at most
            :data:`EXACT_MAX_ROBOTS` robots) or ``"onehop"``.
        budget: budget model, ``"link"`` (symmetric, physical), ``"receiver"`` or ``"sender"``.
        constraint: ``"per-node"`` or ``"network"``.
        mu: per-robot budget (1/s).
        r: desired decay rate of the expected number of uninformed robots (1/s).
        dt: sample period (s): a whole number of physics steps.
        omega_min: lower bound on every candidate rate (1/s).
        slack_weight: penalty per unit of constraint violation.
        max_iter: cap on convex solves per step.
        jacobian_hops: sparsity of the linearised constraint of the SCP subproblem (``"auto"``,
            ``"dense"``, or an integer number of hops; 1 is about twice as fast on 100 robots).
    """

    kind: Literal["rhc", "open-loop", "coverage"] = "rhc"
    predictor: Literal["rmc", "exact", "onehop"] = "rmc"
    budget: Literal["link", "receiver", "sender"] = "link"
    constraint: Literal["per-node", "network"] = "per-node"
    mu: _Pos = 1.0
    r: _Pos = 0.1
    dt: _Pos = 1.0
    omega_min: _NonNeg = 0.0
    slack_weight: _Pos = 1000.0
    max_iter: Annotated[int, Strict(), Field(ge=1, le=200)] = 15
    jacobian_hops: Literal["auto", "dense"] | Annotated[int, Strict(), Field(ge=1, le=10)] = "auto"


class MappingConfig(ConfigModel):
    """The ``[mapping]`` table: how rates become motion.

    Attributes:
        kind: ``"formation"`` (separation targets) or ``"patrol"`` (visit frequencies).
        sensing_radius: radius of the coverage disc of every robot (m).
        coverage_resolution: grid cell of the coverage measure (m).
        gap: clearance between robot discs that a separation target keeps (m):
            ``d_min = 2 r_b + gap``.
        w_anchor, w_link: weights of the formation objective.
        omega_floor: pair rates below this carry no separation target (1/s).
        feedback_gain: gain of the realised-rate feedback of the separation targets, per
            second (0: the pure expected-rate mapping).
        replan_hz: rate at which the separation targets are re-solved between samples with
            the feedback's gains (at most the physics rate).
        bound: the per-edge bound of separation targets, ``"endpoint"`` (the rate at the
            closest separation reachable within ``dt``) or ``"average"`` (the rate averaged
            over the interval while the pair closes at full speed).
        tau_c: dwell of a patrol contact (s).
        contact_distance: distance from the host's site at which a visitor dwells (m).
        visit_range: home distance within which two robots are candidate partners (m);
            default 1.6 times the typical spacing of the homes.
        detour: travel-time factor over the straight line (>= 1).
        utilisation: share of a robot's time visits may take, in (0, 1].
        success: ``"hazard"`` (``f = omega / H``) or ``"probability"`` (``f = omega / p``).
        credit_cap: largest visit deficit a pair builds up (>= 1).
    """

    kind: Literal["formation", "patrol"] = "formation"
    sensing_radius: _Pos = 8.0
    coverage_resolution: _Pos = 0.5
    gap: _NonNeg = 0.5
    w_anchor: _Pos = 1.0
    w_link: _Pos = 100.0
    omega_floor: _NonNeg = 0.01
    feedback_gain: _NonNeg = 5.0
    replan_hz: _Pos = 5.0
    bound: Literal["endpoint", "average"] = "average"
    tau_c: _Pos = 3.0
    contact_distance: _Pos = 1.5
    visit_range: _Pos | None = None
    detour: Annotated[float, Strict(), Field(ge=1, allow_inf_nan=False)] = 1.3
    utilisation: Annotated[float, Strict(), Field(gt=0, le=1, allow_inf_nan=False)] = 0.5
    success: Literal["hazard", "probability"] = "hazard"
    credit_cap: Annotated[float, Strict(), Field(ge=1, allow_inf_nan=False)] = 2.0



class RunConfig(ConfigModel):
    """The ``[run]`` table.

    Attributes:
        duration: broadcast time budget (s).
        start: ``"anchors"`` (the team starts deployed at its coverage anchors, the homes of
            ``patrol``, moved out of the trees; ``robots.placement`` is not used) or
            ``"placement"`` (where ``robots.placement`` puts it).
        record_hz: rate of the ``Poses`` and ``Links`` records (Hz, at most the physics rate).
        seed: root seed of the run (forest, placement, channel).
        stop_when_informed: end the run as soon as every robot is informed.
        informed_bounds: compute the moment-closure bounds on ``E[S(t + dt)]`` at every
            decision (cheap, fixed-step RK4).
    """

    duration: _Pos = 300.0
    start: Literal["anchors", "placement"] = "anchors"
    record_hz: _Pos = 10.0
    seed: Annotated[int, Strict(), Field(ge=0)] = 0
    stop_when_informed: Annotated[bool, Strict()] = True
    informed_bounds: Annotated[bool, Strict()] = True


class ScenarioConfig(WorldConfig):
    """A world, a policy, a mapping and a run: everything a co-simulation is built from.

    Attributes:
        name: scenario name (reported in records and results).
        policy: the ``[policy]`` table.
        mapping: the ``[mapping]`` table.
        run: the ``[run]`` table.
    """

    name: Annotated[str, Strict(), Field(min_length=1, max_length=80)] = "custom"
    policy: PolicyConfig = PolicyConfig()
    mapping: MappingConfig = MappingConfig()
    run: RunConfig = RunConfig()

    @model_validator(mode="after")
    def _check_scenario(self) -> Self:
        problems = []
        steps = self.policy.dt * self.physics_hz
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps) or round(steps) < 1:
            problems.append(f"policy.dt: must be a whole number (>= 1) of physics steps of 1 / physics_hz = "
                            f"{1 / self.physics_hz:.6g} s (got dt = {self.policy.dt})")
        if self.policy.predictor == "exact" and self.policy.kind == "rhc" and self.robots.count > EXACT_MAX_ROBOTS:
            problems.append(f"policy.predictor: 'exact' is allowed up to {EXACT_MAX_ROBOTS} robots (2^n states); "
                            f"use 'rmc' (got robots.count = {self.robots.count})")
        if self.mapping.replan_hz > self.physics_hz:
            problems.append(f"mapping.replan_hz: at most physics_hz = {self.physics_hz} (got {self.mapping.replan_hz})")
        if self.run.start == "anchors" and self.robots.placement == "points":
            problems.append("run.start: 'anchors' places the robots itself, so robots.points would be ignored; "
                            "use run.start = 'placement' (got robots.placement = 'points')")
        if self.run.record_hz > self.physics_hz:
            problems.append(f"run.record_hz: at most physics_hz = {self.physics_hz} (got {self.run.record_hz})")
        if self.run.duration < self.policy.dt:
            problems.append(f"run.duration: at least one sample period policy.dt = {self.policy.dt} s "
                            f"(got {self.run.duration})")
        R, rb, m = self.channel.range, self.robots.radius, self.mapping
        if 2 * rb + m.gap >= R:
            problems.append(f"mapping.gap: 2 * robots.radius + gap = {2 * rb + m.gap:.4g} m must be below "
                            f"channel.range = {R} (got gap = {m.gap})")
        if m.kind == "patrol":
            if not (2 * rb < m.contact_distance < R):
                problems.append(f"mapping.contact_distance: must lie in (2 * robots.radius, channel.range) = "
                                f"({2 * rb:.4g}, {R}) m (got {m.contact_distance})")
            if self.robots.count >= 2:
                homes = coverage_anchors(self.robots.count, self.forest.width, self.forest.height)
                d = np.linalg.norm(homes[:, None] - homes[None], axis=-1)
                np.fill_diagonal(d, np.inf)
                if d.min() <= R:
                    problems.append(
                        f"mapping.kind: 'patrol' needs home sites out of each other's range, but "
                        f"{self.robots.count} homes in the {self.forest.width} x {self.forest.height} m box "
                        f"are {d.min():.3g} m apart at the closest, within channel.range = {R}; use a larger "
                        f"box, fewer robots or a shorter range")
        if problems:
            raise ValueError("\n".join(problems))
        return self

    @property
    def steps_per_sample(self) -> int:
        """Physics steps per controller sample, ``dt * physics_hz``."""
        return int(round(self.policy.dt * self.physics_hz))

    def visit_range(self) -> float:
        """The patrol candidate range: ``mapping.visit_range`` or 1.6 x the typical home spacing."""
        if self.mapping.visit_range is not None:
            return float(self.mapping.visit_range)
        return 1.6 * math.sqrt(self.forest.width * self.forest.height / max(self.robots.count, 1))

    def with_overrides(self, *, seed: int | None = None, robots: int | None = None,
                       policy: str | None = None) -> "ScenarioConfig":
        """A validated copy with the command line's usual overrides applied.

        Raises:
            ConfigError: an override makes the scenario invalid (named field).
        """
        changes: dict[str, Any] = {}
        if seed is not None:
            changes["run"] = {"seed": seed}
        if robots is not None:
            changes["robots"] = {"count": robots}
        if policy is not None:
            if policy not in POLICIES:
                raise ConfigError(f"policy must be one of {', '.join(POLICIES)}; got {policy!r}")
            changes["policy"] = {"kind": policy}
        return self.updated(changes) if changes else self


def _scenario_dir():
    return resources.files("rhcast.sim").joinpath("scenarios")


def scenario_names() -> tuple[str, ...]:
    """Names of the built-in scenarios (the TOML files shipped in ``rhcast/sim/scenarios``)."""
    return tuple(sorted(p.name[:-5] for p in _scenario_dir().iterdir() if p.name.endswith(".toml")))


def load_scenario(name: str | Path, *, overrides: Mapping[str, Any] | None = None) -> ScenarioConfig:
    """A built-in scenario by name, or a scenario TOML file by path, with optional overrides.

    Args:
        name: a built-in name (:func:`scenario_names`) or the path of a ``.toml`` file.
        overrides: nested changes deep-merged into the file's content before validation,
            e.g. ``{"robots": {"count": 30}}``.

    Raises:
        ConfigError: unknown scenario (the valid names are listed), unreadable file, or an
            invalid configuration (named field).
    """
    p = Path(name)
    if p.suffix == ".toml" or p.exists():
        cfg = ScenarioConfig.from_toml(p)
    else:
        names = scenario_names()
        if str(name) not in names:
            raise ConfigError(f"unknown scenario {str(name)!r}; valid scenarios: {', '.join(names)} "
                              f"(or the path of a .toml file)")
        text = _scenario_dir().joinpath(f"{name}.toml").read_text(encoding="utf-8")
        cfg = ScenarioConfig.from_toml_str(text, source=f"scenario {name!r}")
    return cfg.updated(dict(overrides)) if overrides else cfg
