"""Typed, frozen, validated configuration of the simulated world, loadable from TOML.

One :class:`WorldConfig` describes a world: the forest (``[forest]``), the robots
(``[robots]``), the radio channel (``[channel]``) and the physics rate. Every model is a
frozen pydantic model that rejects unknown keys; every field is checked at the edge and a
bad value raises :class:`rhcast.ConfigError` with one line per problem::

    invalid WorldConfig:
      robots.count: Input should be greater than or equal to 1 (got 0)
      forest.densty: unknown key (allowed: density, height, radius, width)

Units are metres, seconds and trees per square metre throughout. The models compose: a
scenario configuration can subclass :class:`WorldConfig` (or any :class:`ConfigModel`) and
add its own tables (``[policy]``, ``[mapping]``); loading, errors and the TOML writer come
with the base class. A minimal file::

    physics_hz = 50.0

    [forest]
    width = 50.0
    height = 50.0
    density = 0.2
    radius = {dist = "uniform", low = 0.2, high = 0.4}

    [robots]
    count = 15
    placement = "cluster"
    spread = 5.0

    [channel]
    range = 20.0
    beta = 2.0

See ``docs/world.md`` for the meaning of every field.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, Self

import numpy as np
from pydantic import (BaseModel, ConfigDict, Field, Strict, ValidationError, model_serializer,
                      model_validator)
from scipy.special import ndtr

from rhcast.errors import ConfigError

__all__ = [
    "ConfigModel", "TreeRadius", "ForestConfig", "RobotConfig", "ChannelConfig", "WorldConfig",
    "format_validation_error",
]

# Strict: TOML is typed, so a string or a boolean where a number belongs is a mistake, not
# something to coerce. Integers are accepted for floats.
PositiveFloat = Annotated[float, Strict(), Field(gt=0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Strict(), Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Strict(), Field(allow_inf_nan=False)]
Point = tuple[FiniteFloat, FiniteFloat]

#: Largest expected number of trees accepted (memory and build time stay bounded).
MAX_EXPECTED_TREES = 1_000_000
#: Largest number of robots accepted.
MAX_ROBOTS = 10_000


def _loc(loc: tuple) -> str:
    return ".".join(str(p) for p in loc) if loc else "<root>"


def _model_at(cls: type[BaseModel], loc: tuple) -> type[BaseModel] | None:
    """The model class that owns the key at ``loc`` (for listing the allowed keys)."""
    model: Any = cls
    for part in loc[:-1]:
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            return None
        info = model.model_fields.get(str(part))
        if info is None:
            return None
        model = info.annotation
        # Optional[Model] and Model | None: take the model member of the union.
        for arg in getattr(model, "__args__", ()) or ():
            if isinstance(arg, type) and issubclass(arg, BaseModel):
                model = arg
    return model if isinstance(model, type) and issubclass(model, BaseModel) else None


_FIELD_PREFIX = re.compile(r"^[a-z_][a-z0-9_.]*: ")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def format_validation_error(cls: type[BaseModel], exc: ValidationError) -> str:
    """One readable message for a pydantic ``ValidationError``: ``field.path: problem (got value)``.

    Args:
        cls: the model that was being validated (names the header and resolves the keys
            allowed where an unknown key was found).
        exc: the error pydantic raised.

    Returns:
        A multi-line message, one line per problem.
    """
    lines = [f"invalid {cls.__name__}:"]
    for err in exc.errors(include_url=False):
        loc = tuple(err.get("loc", ()))
        kind = err.get("type", "")
        msg = str(err.get("msg", "")).removeprefix("Value error, ")
        if kind == "extra_forbidden":
            owner = _model_at(cls, loc)
            allowed = ", ".join(sorted(owner.model_fields)) if owner is not None else "?"
            lines.append(f"  {_loc(loc)}: unknown key (allowed: {allowed})")
        elif kind == "missing":
            lines.append(f"  {_loc(loc)}: required field is missing")
        elif kind == "value_error" and isinstance(err.get("input"), Mapping):
            # A cross-field check of the model at ``loc``: each line starts with the field it
            # is about (relative to that model) and quotes the values itself.
            for line in msg.split("\n"):
                line = line.strip()
                if _FIELD_PREFIX.match(line):
                    lines.append(f"  {_loc(loc) + '.' if loc else ''}{line}")
                else:
                    lines.append(f"  {_loc(loc)}: {line}")
        else:
            lines.append(f"  {_loc(loc)}: {msg} (got {_short(err.get('input'))})")
    return "\n".join(lines)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_table(d: Mapping[str, Any], prefix: str, out: list[str]) -> None:
    # Top-level mappings are tables ([forest]); deeper flat ones (a radius law) read better inline.
    tables = {k: v for k, v in d.items()
              if isinstance(v, Mapping) and (not prefix or any(isinstance(x, Mapping) for x in v.values()))}
    for k, v in d.items():
        if k not in tables:
            out.append(f"{k} = {_toml_value(v)}")
    for k, v in tables.items():
        name = f"{prefix}.{k}" if prefix else k
        out.append("")
        out.append(f"[{name}]")
        _toml_table(v, name, out)


def _deep_merge(base: Mapping[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in changes.items():
        # A distribution table (with ``dist``) is a value, not a section: replace it whole.
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) and "dist" not in v:
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


class ConfigModel(BaseModel):
    """Base of every configuration model: frozen, unknown keys rejected, TOML in and out.

    Subclasses inherit :meth:`from_dict`, :meth:`from_toml`, :meth:`to_dict`,
    :meth:`to_toml` and :meth:`updated`; validation errors become one
    :class:`rhcast.ConfigError`.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        """Validate a plain mapping (for example parsed TOML).

        Raises:
            ConfigError: a field is missing, unknown, ill-typed or out of range; the message
                lists every problem as ``field.path: problem (got value)``.
        """
        if not isinstance(data, Mapping):
            raise ConfigError(f"{cls.__name__} must be a table (mapping); got {type(data).__name__}")
        try:
            return cls.model_validate(dict(data))
        except ValidationError as exc:
            raise ConfigError(format_validation_error(cls, exc)) from None

    @classmethod
    def from_toml_str(cls, text: str, *, source: str = "<string>") -> Self:
        """Parse and validate TOML text.

        Raises:
            ConfigError: the text is not TOML, or its content is invalid (see :meth:`from_dict`).
        """
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{source}: not valid TOML: {exc}") from None
        try:
            return cls.from_dict(data)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> Self:
        """Load and validate a TOML file.

        Raises:
            ConfigError: the file cannot be read, is not TOML, or its content is invalid.
        """
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read config file {str(p)!r}: {exc.strerror or exc}") from None
        return cls.from_toml_str(text, source=str(p))

    def to_dict(self) -> dict[str, Any]:
        """JSON- and TOML-ready dict (unset optional fields left out); ``from_dict`` inverts it."""
        return self.model_dump(mode="json", exclude_none=True)

    def to_toml(self) -> str:
        """TOML text of :meth:`to_dict`; ``from_toml_str(c.to_toml()) == c``."""
        out: list[str] = []
        _toml_table(self.to_dict(), "", out)
        return "\n".join(out).lstrip("\n") + "\n"

    def updated(self, changes: Mapping[str, Any]) -> Self:
        """A validated copy with ``changes`` deep-merged in, e.g. ``{"robots": {"count": 100}}``.

        Tables merge key by key; a value that is a distribution table (it has ``dist``)
        replaces the old value whole.

        Raises:
            ConfigError: the changed configuration is invalid.
        """
        return type(self).from_dict(_deep_merge(self.to_dict(), changes))


class TreeRadius(ConfigModel):
    """Distribution of the tree radius ``rho`` (m).

    Written in TOML as a plain number (a fixed radius, ``radius = 0.3``) or an inline table:

    - ``{dist = "fixed", value = 0.3}``: every tree has radius ``value``;
    - ``{dist = "uniform", low = 0.2, high = 0.4}``: i.i.d. uniform on ``[low, high]``;
    - ``{dist = "lognormal", median = 0.3, sigma = 0.4, max = 1.0}``: ``log rho`` normal with
      mean ``log median`` and standard deviation ``sigma``, truncated to ``rho <= max``
      (``max`` optional, >= ``median``; truncation by redrawing, so the law is the
      conditional one).
    """

    dist: Literal["fixed", "uniform", "lognormal"] = "fixed"
    value: PositiveFloat | None = None
    low: PositiveFloat | None = None
    high: PositiveFloat | None = None
    median: PositiveFloat | None = None
    sigma: NonNegativeFloat | None = None
    max: PositiveFloat | None = None

    @model_validator(mode="before")
    @classmethod
    def _number_is_fixed(cls, data: Any) -> Any:
        if isinstance(data, (int, float)) and not isinstance(data, bool):
            return {"dist": "fixed", "value": data}
        return data

    @model_validator(mode="after")
    def _check_params(self) -> Self:
        need = {"fixed": ("value",), "uniform": ("low", "high"), "lognormal": ("median", "sigma")}[self.dist]
        allowed = need + (("max",) if self.dist == "lognormal" else ())
        given = [k for k in ("value", "low", "high", "median", "sigma", "max") if getattr(self, k) is not None]
        missing = [k for k in need if getattr(self, k) is None]
        if missing:
            raise ValueError(f"dist = {self.dist!r} needs {', '.join(need)}; missing {', '.join(missing)}")
        extra = [k for k in given if k not in allowed]
        if extra:
            raise ValueError(f"dist = {self.dist!r} takes only {', '.join(allowed)}; "
                             f"remove {', '.join(extra)}")
        if self.dist == "uniform" and self.high < self.low:
            raise ValueError(f"uniform needs low <= high; got low = {self.low}, high = {self.high}")
        if self.dist == "lognormal" and self.max is not None and self.max < self.median:
            raise ValueError(f"lognormal needs max >= median; got max = {self.max}, median = {self.median}")
        return self

    @model_serializer(mode="wrap")
    def _serialise(self, handler):
        d = handler(self)
        if self.dist == "fixed":
            return self.value
        return {k: v for k, v in d.items() if v is not None}

    @property
    def support(self) -> tuple[float, float]:
        """``(smallest, largest)`` possible radius; the largest is ``inf`` for an untruncated lognormal."""
        if self.dist == "fixed":
            return (self.value, self.value)
        if self.dist == "uniform":
            return (self.low, self.high)
        return (0.0, self.max if self.max is not None else math.inf)

    def moment(self, k: int) -> float:
        """``E[rho^k]`` for ``k = 1, 2`` (the closed forms of the channel need the mean and the second moment)."""
        if self.dist == "fixed":
            return self.value ** k
        if self.dist == "uniform":
            a, b = self.low, self.high
            return (b ** (k + 1) - a ** (k + 1)) / ((k + 1) * (b - a)) if b > a else a ** k
        mu, s = math.log(self.median), self.sigma
        raw = math.exp(k * mu + 0.5 * (k * s) ** 2)
        if self.max is None or s == 0:
            return raw
        z = (math.log(self.max) - mu) / s
        return raw * float(ndtr(z - k * s)) / float(ndtr(z))

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` i.i.d. radii drawn from ``rng`` (float64)."""
        if self.dist == "fixed":
            return np.full(size, float(self.value))
        if self.dist == "uniform":
            return rng.uniform(self.low, self.high, size)
        r = rng.lognormal(math.log(self.median), self.sigma, size)
        if self.max is not None:
            # max >= median: each redraw is accepted with probability >= 1/2.
            bad = np.flatnonzero(r > self.max)
            while bad.size:
                r[bad] = rng.lognormal(math.log(self.median), self.sigma, bad.size)
                bad = bad[r[bad] > self.max]
        return r


class ForestConfig(ConfigModel):
    """The Poisson forest ``[forest]``.

    Attributes:
        width: box width ``W`` (m, x axis); the box is ``[0, W] x [0, H]``.
        height: box height ``H`` (m, y axis).
        density: Poisson intensity ``lambda`` of tree centres (trees/m^2, >= 0; 0 = no trees).
        radius: tree radius ``rho``: a number (fixed) or a distribution, see :class:`TreeRadius`.
    """

    width: PositiveFloat = 50.0
    height: PositiveFloat = 50.0
    density: NonNegativeFloat = 0.2
    radius: TreeRadius = TreeRadius(dist="fixed", value=0.3)

    @model_validator(mode="after")
    def _check_size(self) -> Self:
        m = self.density * self.width * self.height
        if m > MAX_EXPECTED_TREES:
            raise ValueError(f"density: density * width * height = {m:.3g} expected trees exceeds "
                             f"the limit {MAX_EXPECTED_TREES} (got density = {self.density})")
        return self

    @property
    def expected_trees(self) -> float:
        """``lambda * W * H``, the mean number of trees."""
        return self.density * self.width * self.height


class RobotConfig(ConfigModel):
    """The robot team ``[robots]``.

    Attributes:
        count: number of robots ``n`` (>= 1).
        radius: robot disc radius ``r_b`` (m).
        max_speed: speed bound ``v_max`` (m/s).
        max_accel: acceleration bound ``a_max`` (m/s^2).
        placement: start positions: ``"cluster"`` (uniform in the disc of radius ``spread``
            around ``center``), ``"uniform"`` (uniform over the box) or ``"points"``
            (exactly ``points``).
        center: cluster centre ``[x, y]`` (m); default the centre of the box.
        spread: cluster radius (m).
        points: ``[[x, y], ...]``, one per robot, for ``placement = "points"``.
        clearance: smallest gap (m) between a robot and any tree or other robot at the start.
        avoidance_range: gap (m) to a tree surface at which the motion controller starts to
            steer around it (0 disables tree avoidance; pymunk contacts and the projection
            still keep robots out of trees).
        robot_avoidance_range: gap (m) to another robot at which robots steer around each
            other (0 disables).
        control_hz: rate (Hz) of the motion controller (goal, avoidance, braking limits);
            between its updates the velocity tracks the held command at every physics step
            with bounded acceleration. ``physics_hz`` must be a whole multiple of it. Default:
            the fastest rate of at most 10 Hz that divides ``physics_hz`` (10 Hz at 50 Hz).
    """

    count: Annotated[int, Strict(), Field(ge=1, le=MAX_ROBOTS)] = 15
    radius: PositiveFloat = 0.25
    max_speed: PositiveFloat = 1.0
    max_accel: PositiveFloat = 1.0
    placement: Literal["cluster", "uniform", "points"] = "cluster"
    center: Point | None = None
    spread: PositiveFloat = 5.0
    points: tuple[Point, ...] | None = None
    clearance: NonNegativeFloat = 0.05
    avoidance_range: NonNegativeFloat = 1.0
    robot_avoidance_range: NonNegativeFloat = 0.5
    control_hz: PositiveFloat | None = None

    @model_validator(mode="after")
    def _check_points(self) -> Self:
        if self.placement == "points":
            if self.points is None:
                raise ValueError("points: placement = 'points' needs points = [[x, y], ...], one per robot")
            if len(self.points) != self.count:
                raise ValueError(f"points: needs exactly count = {self.count} points; got {len(self.points)}")
        elif self.points is not None:
            raise ValueError(f"points: only used with placement = 'points' (got placement = {self.placement!r})")
        if self.center is not None and self.placement != "cluster":
            raise ValueError(f"center: only used with placement = 'cluster' (got placement = {self.placement!r})")
        return self


class ChannelConfig(ConfigModel):
    """The line-of-sight radio channel ``[channel]``.

    Attributes:
        range: communication range ``R`` (m); a link needs ``d <= R`` and a clear line of sight.
        beta_model: the completion rate ``beta(d)`` while a link is up: ``"constant"``
            (``beta``), ``"exponential"`` (``beta * exp(-d / decay_length)``) or
            ``"inverse-square"`` (``beta / (1 + (d / decay_length)^2)``).
        beta: rate at distance 0 (1/s).
        decay_length: distance scale of the decaying models (m; unused by ``"constant"``).
        planning_range: candidate links are the pairs within this distance (m, >= ``range``;
            default ``range``).
    """

    range: PositiveFloat = 20.0
    beta_model: Literal["constant", "exponential", "inverse-square"] = "constant"
    beta: PositiveFloat = 2.0
    decay_length: PositiveFloat = 10.0
    planning_range: PositiveFloat | None = None

    def make_beta(self):
        """The rate model as a :class:`rhcast.comms.channel.BetaModel`."""
        from rhcast.comms.channel import make_beta

        if self.beta_model == "constant":
            return make_beta("constant", beta0=self.beta)
        return make_beta(self.beta_model, beta0=self.beta, length=self.decay_length)

    @model_validator(mode="after")
    def _check_planning(self) -> Self:
        if self.planning_range is not None and self.planning_range < self.range:
            raise ValueError(f"planning_range: must be >= range = {self.range} (got {self.planning_range})")
        return self


class WorldConfig(ConfigModel):
    """Everything :class:`rhcast.sim.World` is built from.

    Attributes:
        forest: the ``[forest]`` table.
        robots: the ``[robots]`` table.
        channel: the ``[channel]`` table.
        physics_hz: physics rate ``1 / h`` (steps per second).
        substeps: pymunk steps per physics step (contacts resolved at ``substeps / h``).
        source: index of the robot that holds the message at ``t = 0``.
    """

    forest: ForestConfig = ForestConfig()
    robots: RobotConfig = RobotConfig()
    channel: ChannelConfig = ChannelConfig()
    physics_hz: Annotated[float, Strict(), Field(gt=0, le=10_000, allow_inf_nan=False)] = 50.0
    substeps: Annotated[int, Strict(), Field(ge=1, le=64)] = 1
    source: Annotated[int, Strict(), Field(ge=0)] = 0

    @model_validator(mode="after")
    def _check_world(self) -> Self:
        f, r = self.forest, self.robots
        problems = []
        if self.source >= r.count:
            problems.append(f"source: must be a robot index in [0, robots.count = {r.count}) (got {self.source})")
        if 2 * r.radius >= min(f.width, f.height):
            problems.append(f"robots.radius: a robot of diameter {2 * r.radius} does not fit in the "
                            f"{f.width} x {f.height} m box (got radius = {r.radius})")
        step = r.max_speed / self.physics_hz
        if step > 0.5 * r.radius:
            problems.append(
                f"robots.max_speed: a robot moves max_speed / physics_hz = {step:.4g} m per physics step, "
                f"more than robots.radius / 2 = {0.5 * r.radius:.4g} m, so it could tunnel; use "
                f"max_speed <= {0.5 * r.radius * self.physics_hz:.4g} or a larger physics_hz "
                f"(got max_speed = {r.max_speed}, physics_hz = {self.physics_hz})")
        ratio = self.physics_hz / r.control_hz if r.control_hz is not None else 1.0
        if ratio < 1 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
            problems.append(f"robots.control_hz: physics_hz = {self.physics_hz} must be a whole multiple of "
                            f"control_hz (e.g. {self.physics_hz / max(1, round(ratio))}) (got control_hz = "
                            f"{r.control_hz})")
        lo = (r.radius, r.radius)
        hi = (f.width - r.radius, f.height - r.radius)
        if r.center is not None and not all(lo[k] <= r.center[k] <= hi[k] for k in range(2)):
            problems.append(f"robots.center: must lie in [{lo[0]}, {hi[0]}] x [{lo[1]}, {hi[1]}] "
                            f"(got {list(r.center)})")
        if r.points is not None:
            for i, p in enumerate(r.points):
                if not all(lo[k] <= p[k] <= hi[k] for k in range(2)):
                    problems.append(f"robots.points.{i}: must lie in [{lo[0]}, {hi[0]}] x [{lo[1]}, {hi[1]}] "
                                    f"so the robot is inside the box (got {list(p)})")
                    break
        if problems:
            raise ValueError("\n".join(problems))
        return self

    @property
    def h(self) -> float:
        """Physics step ``1 / physics_hz`` (s)."""
        return 1.0 / self.physics_hz

    @property
    def control_hz(self) -> float:
        """The motion controller's rate: ``robots.control_hz``, or by default the fastest
        rate of at most 10 Hz that divides ``physics_hz``."""
        if self.robots.control_hz is not None:
            return self.robots.control_hz
        return self.physics_hz / math.ceil(self.physics_hz / 10.0 - 1e-9)

    def channel_model(self):
        """The channel's closed forms for this world (:class:`rhcast.comms.channel.ChannelModel`:
        expected rate and its inverse, line-of-sight probability).

        Raises:
            ConfigError: the tree radius is a distribution (the closed forms take one radius).
        """
        from rhcast.comms.channel import ChannelModel

        if self.forest.radius.dist != "fixed":
            raise ConfigError(f"forest.radius: the channel's closed forms need a fixed tree radius "
                              f"(got dist = {self.forest.radius.dist!r})")
        return ChannelModel(beta=self.channel.make_beta(), density=self.forest.density,
                            radius=self.forest.radius.value, robot_radius=self.robots.radius,
                            R=self.channel.range)
