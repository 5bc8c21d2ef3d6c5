"""The radio channel between robots in a Poisson forest.

Model (derivations in ``docs/channel.md``; units metres and seconds):

- **Forest.** Tree centres form a homogeneous Poisson point process of density ``lambda``
  (trees per m^2); every tree is a disc of radius ``rho``. Robots are discs of radius
  ``r_b`` that never overlap a tree.
- **Line of sight.** Robots ``i`` and ``j`` at centre distance ``d`` see each other when no
  tree disc meets the segment between their centres, i.e. no tree centre lies within
  ``rho`` of it (a stadium of area ``2 rho d + pi rho^2``).
- **Link.** Link ``(i, j)`` is up when ``d <= R`` and the line of sight is clear. While
  up, each of the two transmissions ``i -> j`` and ``j -> i`` completes as a Poisson
  process of rate ``beta(d)`` (a :class:`BetaModel`: constant or decaying with distance).
- **Expected rate.** For robots placed in free space (both discs clear of trees) the
  probability of a clear line of sight is :func:`los_probability` (exact closed form, not
  the point-robot formula with ``rho + r_b``), so the time-averaged rate of a link at
  separation ``d`` is :func:`expected_rate` ``= beta(d) * Pr(LOS | d) * 1[d <= R]``,
  non-increasing in ``d``; :func:`separation_for_rate` inverts it (the largest
  separation that still achieves a desired rate). :class:`ChannelModel` bundles the
  parameters.
- **Link layer.** In the co-simulation the trees are static ``pymunk.Circle`` shapes in
  the category :data:`TREE_CATEGORY` (robots in :data:`ROBOT_CATEGORY`).
  :func:`link_state` evaluates every in-range pair with
  ``Space.segment_query_first(p_i, p_j, 0, LOS_FILTER)`` (the reference);
  :class:`LinkLayer` computes the same predicate exactly and much faster for robots that
  move a little per physics step (a pair list and per-pair candidate trees, both exact
  while robots stay within a margin of where they were cached; see its docstring).
  Both return a :class:`LinkState`, which converts to a :class:`rhcast.records.Links`.
- **Transmissions.** Over a physics step of length ``h`` with the rates held,
  :func:`transmit` draws the exact informed times, relays inside the step included, with
  :func:`rhcast.comms.stochastic.first_passage`, and records who informed whom.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from numbers import Real
from typing import Any, ClassVar, Mapping

import numpy as np
import pymunk
from scipy.spatial import cKDTree

from rhcast.comms import _jit
from rhcast.comms._validate import as_rng
from rhcast.comms.stochastic import _first_passage
from rhcast.errors import InputError
from rhcast.records import Links, Transmission

__all__ = [
    "TREE_CATEGORY", "ROBOT_CATEGORY", "TREE_FILTER", "ROBOT_FILTER", "LOS_FILTER",
    "BetaModel", "ConstantBeta", "ExponentialBeta", "InverseSquareBeta", "BETA_MODELS", "make_beta",
    "blocking_area", "los_probability", "certain_los_distance", "expected_rate", "separation_for_rate",
    "ChannelModel", "forest_from_space", "LinkState", "link_state", "LinkLayer", "CacheStats",
    "Transmissions", "transmit",
]

#: pymunk shape-filter category bit of trees (``ShapeFilter(categories=TREE_CATEGORY)``).
TREE_CATEGORY: int = 1 << 0
#: pymunk shape-filter category bit of robots.
ROBOT_CATEGORY: int = 1 << 1
#: Filter to give tree shapes.
TREE_FILTER = pymunk.ShapeFilter(categories=TREE_CATEGORY)
#: Filter to give robot shapes.
ROBOT_FILTER = pymunk.ShapeFilter(categories=ROBOT_CATEGORY)
#: Query filter of the line-of-sight test: sees trees only.
LOS_FILTER = pymunk.ShapeFilter(mask=TREE_CATEGORY)


# --------------------------------------------------------------------------- validation

def _real(name: str, value, *, positive: bool = False) -> float:
    """A finite real ``>= 0`` (``> 0`` with ``positive``), else an InputError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (Real, np.floating, np.integer)):
        raise InputError(f"{name} must be a real number; got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"{name} must be a finite number; got {v!r}")
    if positive and not v > 0:
        raise InputError(f"{name} must be > 0; got {v!r}")
    if not v >= 0:
        raise InputError(f"{name} must be >= 0; got {v!r}")
    return v


def _distances(d, name: str = "d") -> np.ndarray:
    try:
        a = np.asarray(d, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a number or an array of distances >= 0 (m)") from exc
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be finite (m); found NaN or inf")
    if a.size and a.min() < 0:
        raise InputError(f"{name} must be >= 0 (m); got min {a.min():g}")
    return a


def _out(a: np.ndarray):
    """Scalar in, numpy scalar out; array in, array out."""
    return a[()] if a.ndim == 0 else a


# --------------------------------------------------------------------------- beta models

@dataclass(frozen=True)
class BetaModel:
    """Transmission rate ``beta(d)`` (1/s) of an up link at centre distance ``d`` (m).

    Every model is positive and non-increasing in ``d`` (what makes
    :func:`expected_rate` monotone) and vectorised: ``model(d)`` takes a number or an
    array and returns the same shape. Build one by name with :func:`make_beta`.
    """

    name: ClassVar[str] = ""
    beta0: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "beta0", _real(f"{type(self).__name__}.beta0", self.beta0, positive=True))

    def __call__(self, d) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        """``{"model": name, **parameters}``; ``make_beta(**m.to_dict()) == m``."""
        out: dict[str, Any] = {"model": self.name}
        out.update({f.name: getattr(self, f.name) for f in fields(self)})
        return out


@dataclass(frozen=True)
class ConstantBeta(BetaModel):
    """``beta(d) = beta0``: the rate does not depend on distance (within range)."""

    name: ClassVar[str] = "constant"

    def __call__(self, d):
        return _out(np.full(np.shape(d), self.beta0))


@dataclass(frozen=True)
class ExponentialBeta(BetaModel):
    """``beta(d) = beta0 * exp(-d / length)``: the rate falls by ``e`` every ``length`` m."""

    name: ClassVar[str] = "exponential"
    length: float = 10.0

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "length", _real("ExponentialBeta.length", self.length, positive=True))

    def __call__(self, d):
        return _out(self.beta0 * np.exp(-np.asarray(d, dtype=np.float64) / self.length))


@dataclass(frozen=True)
class InverseSquareBeta(BetaModel):
    """``beta(d) = beta0 / (1 + (d / length)^2)``: free-space-like decay.

    Flat near the robot, halved at ``d = length``, ``~ 1/d^2`` beyond (as received power in
    free space).
    """

    name: ClassVar[str] = "inverse-square"
    length: float = 10.0

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "length", _real("InverseSquareBeta.length", self.length, positive=True))

    def __call__(self, d):
        u = np.asarray(d, dtype=np.float64) / self.length
        return _out(self.beta0 / (1.0 + u * u))


#: Beta models by name.
BETA_MODELS: Mapping[str, type[BetaModel]] = {
    c.name: c for c in (ConstantBeta, ExponentialBeta, InverseSquareBeta)
}


def make_beta(model: str = "constant", **params) -> BetaModel:
    """Build a beta model by name, e.g. ``make_beta("exponential", beta0=2.0, length=20.0)``.

    Args:
        model: one of :data:`BETA_MODELS` (``"constant"``, ``"exponential"``,
            ``"inverse-square"``).
        **params: the model's fields (``beta0``, and ``length`` for the decaying models).

    Raises:
        InputError: unknown model name (the valid ones are listed), unknown or bad parameter.
    """
    cls = BETA_MODELS.get(model)
    if cls is None:
        raise InputError(f"unknown beta model {model!r}; valid models: {', '.join(BETA_MODELS)}")
    allowed = {f.name for f in fields(cls)}
    extra = sorted(set(params) - allowed)
    if extra:
        raise InputError(f"beta model {model!r} has no parameter(s) {extra}; its parameters: {sorted(allowed)}")
    return cls(**params)


def _as_beta(beta) -> BetaModel:
    if isinstance(beta, BetaModel):
        return beta
    if isinstance(beta, (Real, np.floating, np.integer)) and not isinstance(beta, bool):
        return ConstantBeta(beta0=float(beta))
    raise InputError(f"beta must be a BetaModel (see make_beta) or a rate > 0 (constant); got {beta!r}")


# --------------------------------------------------------------------------- closed forms

def blocking_area(d, *, radius: float, robot_radius: float = 0.0):
    """Area (m^2) where a tree centre would block the line of sight of two free robots.

    The stadium of tree centres within ``radius`` of the segment between the robot
    centres, minus the two discs of radius ``radius + robot_radius`` around the centres
    (conditioning: no tree overlaps a robot). Exact for every ``d >= 0`` (``docs/channel.md``)::

        A(d) = 2 d (rho - y0) - 2 (F(rho) - F(y0))   if y0 < rho, else 0,
        y0 = sqrt(max(0, R'^2 - d^2 / 4)),  R' = rho + r_b,
        F(y) = y sqrt(R'^2 - y^2) + R'^2 asin(y / R').

    For point robots and ``d >= 2 rho`` this is ``2 rho d - pi rho^2``. It is zero (a
    certain line of sight) up to :func:`certain_los_distance`.

    Args:
        d: centre distance(s), m (number or array, finite, ``>= 0``).
        radius: tree radius ``rho`` >= 0, m.
        robot_radius: robot radius ``r_b`` >= 0, m.

    Returns:
        The area, same shape as ``d``.
    """
    rho = _real("radius", radius)
    rb = _real("robot_radius", robot_radius)
    return _out(_area(_distances(d), rho, rb))


def _area(d: np.ndarray, rho: float, rb: float) -> np.ndarray:
    if rho == 0.0:
        return np.zeros_like(d)
    Rp = rho + rb
    R2 = Rp * Rp

    def F(y):
        return y * np.sqrt(np.maximum(R2 - y * y, 0.0)) + R2 * np.arcsin(np.minimum(y / Rp, 1.0))

    y0 = np.sqrt(np.maximum(R2 - 0.25 * d * d, 0.0))
    # y0 >= rho: the two excluded discs cover the whole rectangle (no area, no F(y0) needed)
    y0c = np.minimum(y0, rho)
    A = 2.0 * d * (rho - y0c) - 2.0 * (F(rho) - F(y0c))
    return np.where(y0 < rho, np.maximum(A, 0.0), 0.0)


def certain_los_distance(*, radius: float, robot_radius: float = 0.0) -> float:
    """Largest separation at which free robots always see each other: ``2 sqrt(r_b (2 rho + r_b))``.

    Up to this distance the two tree-free discs of radius ``rho + r_b`` around the robot
    centres cover every point within ``rho`` of the segment. It exceeds the contact
    distance ``2 r_b`` whenever ``rho > 0`` (touching robots always see each other).
    """
    rho = _real("radius", radius)
    rb = _real("robot_radius", robot_radius)
    return 2.0 * math.sqrt(rb * (2.0 * rho + rb))


def los_probability(d, *, density: float, radius: float, robot_radius: float = 0.0):
    """Probability of a clear line of sight between two robots at centre distance ``d``.

    Poisson forest of density ``lambda`` with tree radius ``rho``, conditioned on both
    robot discs (radius ``r_b``) lying in free space: ``exp(-lambda * A(d))`` with ``A``
    the :func:`blocking_area`. Defined for every ``d >= 0``, including robot discs that
    overlap (``d < 2 r_b``, where it is 1); robots in a world never do, so callers that
    want physical separations use ``d >= 2 r_b``. For point robots and ``d >= 2 rho``
    this is ``exp(-lambda (2 rho d - pi rho^2))``.

    Args:
        d: centre distance(s), m (number or array, finite, ``>= 0``).
        density: tree density ``lambda`` >= 0, trees per m^2.
        radius: tree radius ``rho`` >= 0, m.
        robot_radius: robot radius ``r_b`` >= 0, m.

    Returns:
        Probabilities in ``[0, 1]`` (0 only by underflow, for ``lambda * A`` beyond ~745),
        same shape as ``d`` (numpy scalar for a number).

    Raises:
        InputError: a negative, NaN or infinite argument.

    Example:
        >>> import numpy as np
        >>> p = los_probability(10.0, density=0.05, radius=0.5)
        >>> bool(np.isclose(p, np.exp(-0.05 * (2 * 0.5 * 10 - np.pi * 0.25))))
        True
    """
    lam = _real("density", density)
    rho = _real("radius", radius)
    rb = _real("robot_radius", robot_radius)
    return _out(np.exp(-lam * _area(_distances(d), rho, rb)))


def _check_channel(density, radius, robot_radius, R, d_min) -> tuple[float, float, float, float, float]:
    lam = _real("density", density)
    rho = _real("radius", radius)
    rb = _real("robot_radius", robot_radius)
    Rr = _real("R", R, positive=True)
    dm = 2.0 * rb if d_min is None else _real("d_min", d_min)
    if dm > Rr:
        raise InputError(f"d_min must be <= R = {Rr:g} m; got {dm:g} m"
                         + (" (2 * robot_radius by default)" if d_min is None else ""))
    return lam, rho, rb, Rr, dm


def _rate(d: np.ndarray, beta: BetaModel, lam: float, rho: float, rb: float, R: float) -> np.ndarray:
    r = np.asarray(beta(d), dtype=np.float64) * np.exp(-lam * _area(d, rho, rb))
    return np.where(d <= R, r, 0.0)


def expected_rate(d, *, beta, density: float, radius: float, robot_radius: float = 0.0, R: float):
    """Time-averaged rate of a link at separation ``d``: ``beta(d) * Pr(LOS | d) * 1[d <= R]``.

    Non-increasing in ``d`` for every :class:`BetaModel` (a product of non-negative,
    non-increasing factors; ``docs/channel.md``).

    Args:
        d: centre distance(s), m (number or array, finite, ``>= 0``).
        beta: a :class:`BetaModel`, or a number for a constant rate (1/s).
        density: tree density ``lambda`` >= 0, trees per m^2.
        radius: tree radius ``rho`` >= 0, m.
        robot_radius: robot radius ``r_b`` >= 0, m.
        R: communication range > 0, m.

    Returns:
        Rates (1/s), same shape as ``d``.
    """
    b = _as_beta(beta)
    lam, rho, rb, Rr, _ = _check_channel(density, radius, robot_radius, R, 0.0)
    return _out(_rate(_distances(d), b, lam, rho, rb, Rr))


def separation_for_rate(omega, *, beta, density: float, radius: float, robot_radius: float = 0.0,
                        R: float, d_min: float | None = None, clip: bool = False):
    """Largest separation ``d* in [d_min, R]`` whose :func:`expected_rate` is at least ``omega``.

    Because the expected rate is non-increasing and continuous on ``[d_min, R]``, the
    separations that achieve ``omega`` form the interval ``[d_min, d*]``: robots closer than
    ``d*`` do at least as well. Where the rate is flat (constant ``beta`` below
    :func:`certain_los_distance`) ``d*`` is the right end of the flat part. Solved by
    bisection on the monotone predicate ``rate(d) >= omega`` to full double precision, so
    ``expected_rate(d*) >= omega`` always holds.

    ``omega = 0`` maps to ``R`` (every separation in range achieves it; a link that needs no
    rate does not constrain the robots). So does any ``omega <= expected_rate(R)``.

    Args:
        omega: desired rate(s) (1/s), number or array, ``>= 0``.
        beta: a :class:`BetaModel`, or a number for a constant rate.
        density: tree density ``lambda`` >= 0, trees per m^2.
        radius: tree radius ``rho`` >= 0, m.
        robot_radius: robot radius ``r_b`` >= 0, m.
        R: communication range > 0, m.
        d_min: closest allowed separation, m (default ``2 * robot_radius``, robots in
            contact); ``0 <= d_min <= R``.
        clip: if True, a rate above the maximum ``expected_rate(d_min)`` returns ``d_min``
            instead of raising.

    Returns:
        ``d*`` (m), same shape as ``omega``.

    Raises:
        InputError: ``omega`` negative or NaN, or (without ``clip``) above the maximum rate;
            bad channel parameters.

    Example:
        >>> d = separation_for_rate(0.5, beta=1.0, density=0.05, radius=0.5, R=30.0)
        >>> bool(abs(expected_rate(d, beta=1.0, density=0.05, radius=0.5, R=30.0) - 0.5) < 1e-12)
        True
    """
    b = _as_beta(beta)
    lam, rho, rb, Rr, dm = _check_channel(density, radius, robot_radius, R, d_min)
    try:
        w = np.asarray(omega, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError("omega must be a number or an array of rates >= 0 (1/s)") from exc
    if np.any(np.isnan(w)):
        raise InputError("omega must not be NaN")
    if w.size and w.min() < 0:
        k = int(np.argmin(w.reshape(-1)))
        raise InputError(f"omega must be >= 0 (1/s); got {w.reshape(-1)[k]:g} at index {k}")
    rmax = float(_rate(np.array(dm), b, lam, rho, rb, Rr))
    above = w > rmax
    if above.any() and not clip:
        k = int(np.flatnonzero(above.reshape(-1))[0])
        raise InputError(
            f"omega must be <= the maximum expected rate {rmax:.6g} 1/s (at d_min = {dm:g} m); "
            f"got {w.reshape(-1)[k]:.6g} at index {k} (pass clip=True to get d_min instead)")
    rR = float(_rate(np.array(Rr), b, lam, rho, rb, Rr))
    lo = np.full(w.shape, dm)
    hi = np.full(w.shape, Rr)
    todo = (w > rR) & ~above
    # invariant on todo: rate(lo) >= omega > rate(hi); stops when lo and hi are adjacent floats
    for _ in range(2200):
        if not todo.any():
            break
        mid = 0.5 * (lo + hi)
        todo &= (mid > lo) & (mid < hi)
        ok = _rate(mid, b, lam, rho, rb, Rr) >= w
        lo = np.where(todo & ok, mid, lo)
        hi = np.where(todo & ~ok, mid, hi)
    out = np.where(w <= rR, Rr, lo)
    return _out(np.where(above, dm, out))


@dataclass(frozen=True)
class ChannelModel:
    """The channel's parameters in one place, with the closed forms as methods.

    Attributes:
        beta: rate model (a :class:`BetaModel`; a number is read as a constant rate).
        density: tree density ``lambda`` >= 0, trees per m^2.
        radius: tree radius ``rho`` >= 0, m.
        R: communication range > 0, m.
        robot_radius: robot radius ``r_b`` >= 0, m.
        d_min: closest separation considered by :meth:`separation_for_rate` (default
            ``2 * robot_radius``).

    Example:
        >>> ch = ChannelModel(beta=ExponentialBeta(beta0=2.0, length=40.0), density=0.05,
        ...                   radius=0.5, robot_radius=0.3, R=30.0)
        >>> d = ch.separation_for_rate(0.5)
        >>> bool(ch.d_min <= d <= ch.R and ch.expected_rate(d) >= 0.5)
        True
    """

    beta: BetaModel
    density: float
    radius: float
    R: float
    robot_radius: float = 0.0
    d_min: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "beta", _as_beta(self.beta))
        lam, rho, rb, Rr, dm = _check_channel(self.density, self.radius, self.robot_radius, self.R, self.d_min)
        for k, v in (("density", lam), ("radius", rho), ("robot_radius", rb), ("R", Rr), ("d_min", dm)):
            object.__setattr__(self, k, v)

    @property
    def max_rate(self) -> float:
        """The largest expected rate, at ``d_min``."""
        return float(self.expected_rate(self.d_min))

    def los_probability(self, d):
        """:func:`los_probability` with these parameters."""
        return los_probability(d, density=self.density, radius=self.radius, robot_radius=self.robot_radius)

    def expected_rate(self, d):
        """:func:`expected_rate` with these parameters."""
        return expected_rate(d, beta=self.beta, density=self.density, radius=self.radius,
                             robot_radius=self.robot_radius, R=self.R)

    def separation_for_rate(self, omega, *, clip: bool = False):
        """:func:`separation_for_rate` with these parameters."""
        return separation_for_rate(omega, beta=self.beta, density=self.density, radius=self.radius,
                                   robot_radius=self.robot_radius, R=self.R, d_min=self.d_min, clip=clip)


# --------------------------------------------------------------------------- link layer

@dataclass(frozen=True, eq=False)
class LinkState:
    """Channel state of the candidate robot pairs at one instant.

    The fields are those of :class:`rhcast.records.Links` (without the time); use
    :meth:`to_record`.

    Attributes:
        pairs: ``(L, 2)`` int64 pairs ``i < j`` within the candidate range, sorted by
            ``(i, j)``.
        distance: ``(L,)`` centre distance, m.
        in_range: ``(L,)`` ``distance <= R``.
        los: ``(L,)`` clear line of sight; evaluated for in-range pairs only (``False``
            beyond ``R``, where the link is down whatever the trees).
        rate: ``(L,)`` ``beta(distance)`` where ``in_range & los``, else 0 (1/s, both
            directions).
    """

    pairs: np.ndarray
    distance: np.ndarray
    in_range: np.ndarray
    los: np.ndarray
    rate: np.ndarray

    @property
    def up(self) -> np.ndarray:
        """``(L,)`` links that are up (``in_range & los``)."""
        return self.in_range & self.los

    def to_record(self, t: float) -> Links:
        """This state as a :class:`rhcast.records.Links` record at time ``t``."""
        return Links(t=float(t), pairs=self.pairs, distance=self.distance, in_range=self.in_range,
                     los=self.los, rate=self.rate)


def _positions(positions) -> np.ndarray:
    try:
        P = np.asarray(positions, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError("positions must be an (n, 2) array of robot centres (m)") from exc
    if P.ndim != 2 or P.shape[1] != 2:
        raise InputError(f"positions must be an (n, 2) array of robot centres (m); got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise InputError("positions must be finite; found NaN or inf")
    return P


def _ranges(R, planning_range) -> tuple[float, float]:
    Rr = _real("R", R, positive=True)
    pr = Rr if planning_range is None else _real("planning_range", planning_range, positive=True)
    if pr < Rr:
        raise InputError(f"planning_range must be >= R = {Rr:g} m; got {pr:g} m")
    return Rr, pr


def _candidate_pairs(P: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``i < j`` with ``|p_i - p_j| <= r``, sorted, and their distances."""
    n = P.shape[0]
    if n < 2:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    # the kd-tree's own rounding must not drop a pair at exactly r: cull a hair wider, then
    # decide with the one distance computation reported to callers
    kd = cKDTree(P, balanced_tree=False, compact_nodes=False)  # cheaper to build for a few hundred points
    pr = kd.query_pairs(r * (1 + 1e-9) + 1e-12, output_type="ndarray").astype(np.int64)
    if pr.size == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    pr = pr[np.argsort(pr[:, 0] * n + pr[:, 1])]
    X, Y = P[:, 0], P[:, 1]
    d = np.hypot(X[pr[:, 1]] - X[pr[:, 0]], Y[pr[:, 1]] - Y[pr[:, 0]])
    keep = d <= r
    return pr[keep], d[keep]


def _finish(pairs, d, in_range, los, beta: BetaModel) -> LinkState:
    up = in_range & los
    rate = np.zeros(d.shape)
    if up.any():
        rate[up] = beta(d[up])
    return LinkState(pairs=pairs, distance=d, in_range=in_range, los=los, rate=rate)


def forest_from_space(space: pymunk.Space) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``(m, 2)`` and radii ``(m,)`` of the tree shapes of a pymunk space.

    Trees are the shapes whose filter has the :data:`TREE_CATEGORY` bit; they must be
    ``pymunk.Circle`` shapes on static bodies (the world's forest).

    Raises:
        InputError: a tree shape that is not a circle or not static.
    """
    centres, radii = [], []
    for s in space.shapes:
        if not s.filter.categories & TREE_CATEGORY:
            continue
        if not isinstance(s, pymunk.Circle):
            raise InputError(f"tree shapes must be pymunk.Circle; found {type(s).__name__} "
                             "(use link_state, which queries the space, for other shapes)")
        if s.body.body_type != pymunk.Body.STATIC:
            raise InputError("tree shapes must be on static bodies (the forest does not move)")
        c = s.body.local_to_world(s.offset)
        centres.append((c.x, c.y))
        radii.append(s.radius)
    return np.array(centres, dtype=np.float64).reshape(-1, 2), np.array(radii, dtype=np.float64)


def link_state(space: pymunk.Space, positions, *, R: float, beta,
               planning_range: float | None = None) -> LinkState:
    """Link state of robots in a pymunk space, one line-of-sight query per in-range pair.

    The reference implementation: pairs within ``planning_range`` are culled with a
    kd-tree, and each pair within ``R`` is tested with
    ``space.segment_query_first(p_i, p_j, 0, LOS_FILTER)`` (any tree shape, of any
    geometry, touching the segment between the centres blocks it). :class:`LinkLayer` gives
    the same answer faster for circular static trees.

    Args:
        space: a pymunk space whose trees carry :data:`TREE_CATEGORY`.
        positions: ``(n, 2)`` robot centres, m.
        R: communication range > 0, m.
        beta: a :class:`BetaModel`, or a number for a constant rate.
        planning_range: report pairs up to this distance (>= ``R``; default ``R``).

    Returns:
        A :class:`LinkState`.
    """
    b = _as_beta(beta)
    Rr, pr = _ranges(R, planning_range)
    P = _positions(positions)
    pairs, d = _candidate_pairs(P, pr)
    in_range = d <= Rr
    los = np.zeros(d.shape, dtype=bool)
    q = space.segment_query_first
    Pl = P.tolist()
    for k in np.flatnonzero(in_range).tolist():
        i, j = pairs[k]
        los[k] = q(Pl[i], Pl[j], 0.0, LOS_FILTER) is None
    return _finish(pairs, d, in_range, los, b)


def _segment_point_dist2(ax, ay, bx, by, cx, cy) -> np.ndarray:
    """Squared distance from points ``(cx, cy)`` to the closed segments ``[a, b]`` (1-D columns)."""
    abx, aby = bx - ax, by - ay
    acx, acy = cx - ax, cy - ay
    L2 = abx * abx + aby * aby
    t = (acx * abx + acy * aby) / np.where(L2 > 0, L2, 1.0)
    t = np.minimum(np.maximum(t, 0.0), 1.0)
    ex, ey = acx - t * abx, acy - t * aby
    return ex * ex + ey * ey


@dataclass(frozen=True)
class CacheStats:
    """Counters of a :class:`LinkLayer` since its construction or last :meth:`LinkLayer.reset`.

    Attributes:
        updates: calls of :meth:`LinkLayer.update`.
        rebuilds: rebuilds of the pair list (kd-tree over the robots).
        los_pairs: in-range pairs whose line of sight was decided, summed over updates.
        refreshes: pairs whose candidate trees were gathered anew, summed over updates.
        candidates: (pair, tree) distance tests, summed over updates (every listed pair's
            candidates are tested; only in-range pairs' results count).
    """

    updates: int
    rebuilds: int
    los_pairs: int
    refreshes: int
    candidates: int


class LinkLayer:
    """Exact link state for robots in a fixed forest of circular trees, cached across steps.

    Computes the same predicate as :func:`link_state` (a tree blocks the pair when its disc
    meets the closed segment between the robot centres, ``dist(c_k, [p_i, p_j]) <= rho_k``)
    without a space query per pair and step, using two caches that are exact as long as
    robots move less than ``margin`` between refreshes:

    - *Pair list* (a Verlet list): the pairs within ``planning_range + 2 margin`` when the
      list was built. While no robot has moved ``margin`` from where it was then, no pair
      outside the list can come within ``planning_range``, so only listed pairs are
      measured; the list is rebuilt (kd-tree) when some robot has.
    - *Candidate trees* per in-range pair: the trees within ``rho_k + margin`` of the
      segment at the pair's anchor (its centres when they were gathered). Moving the
      endpoints by ``delta_i``, ``delta_j`` moves every point of the segment by at most
      ``max(|delta_i|, |delta_j|)``, so while both robots stay within ``margin`` of their
      anchors no other tree can reach the segment: the line of sight is decided exactly,
      at every update, from the candidates alone (a few per pair). A pair is re-gathered
      (kd-tree over the tree centres) when it comes into range without candidates or a
      robot has drifted ``margin`` from its anchor; pairs that have drifted half the margin
      are re-gathered with it (one batched query rather than a small one at most updates).

    Larger margins mean rarer refreshes but more pairs and candidates to test; 1 m suits
    robots moving a few cm per physics step among trees of about 0.5 m. The trees are
    read once, at construction: build a new layer if the forest changes.

    Args:
        centers: ``(m, 2)`` tree centres, m.
        radii: ``(m,)`` tree radii (or one number for all), m, >= 0.
        R: communication range > 0, m.
        beta: a :class:`BetaModel`, or a number for a constant rate.
        planning_range: report pairs up to this distance (>= ``R``; default ``R``).
        margin: cache margin >= 0, m (0 recomputes everything at every update).

    Example:
        >>> import pymunk
        >>> space = pymunk.Space()
        >>> tree = pymunk.Circle(space.static_body, 0.5, offset=(5.0, 0.0))
        >>> tree.filter = TREE_FILTER
        >>> space.add(tree)
        >>> layer = LinkLayer.from_space(space, R=20.0, beta=ConstantBeta(beta0=1.0))
        >>> state = layer.update([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
        >>> state.pairs.tolist(), state.los.tolist()
        ([[0, 1], [0, 2], [1, 2]], [False, True, True])
    """

    def __init__(self, centers, radii, *, R: float, beta, planning_range: float | None = None,
                 margin: float = 1.0) -> None:
        self.beta = _as_beta(beta)
        self.R, self.planning_range = _ranges(R, planning_range)
        self.margin = _real("margin", margin)
        try:
            C = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
            r = np.broadcast_to(np.asarray(radii, dtype=np.float64), (C.shape[0],)).copy()
        except (TypeError, ValueError) as exc:
            raise InputError("centers must be (m, 2) and radii (m,) or one number") from exc
        if not (np.all(np.isfinite(C)) and np.all(np.isfinite(r))):
            raise InputError("tree centers and radii must be finite")
        if r.size and r.min() < 0:
            raise InputError(f"tree radii must be >= 0; got min {r.min():g}")
        self.centers, self.radii = C, r
        self._cx, self._cy, self._r2 = C[:, 0].copy(), C[:, 1].copy(), r * r
        self._kd = cKDTree(C) if C.shape[0] else None
        self._rmax = float(r.max()) if r.size else 0.0
        # gathering a hair wider than the validity tests keeps rounding on the safe side
        self._pad = 1e-6
        self._grid = _tree_grid(C, self._rmax + self.margin + self._pad)
        self._par_of: tuple = (None,)  # the (beta, margin, R, planning range) that _par describes
        self.reset()

    @classmethod
    def from_space(cls, space: pymunk.Space, *, R: float, beta, planning_range: float | None = None,
                   margin: float = 1.0) -> "LinkLayer":
        """A layer over the tree shapes of ``space`` (see :func:`forest_from_space`)."""
        c, r = forest_from_space(space)
        return cls(c, r, R=R, beta=beta, planning_range=planning_range, margin=margin)

    def reset(self) -> None:
        """Forget both caches and the counters (the next update rebuilds everything)."""
        self._clear()
        # updates, rebuilds, LOS pairs, refreshes, candidates (the CacheStats), then the last
        # update's LOS pairs and candidates (what an update on unmoved robots adds again);
        # an int64 array, so that the compiled update counts in place
        self._stats = np.zeros(7, dtype=np.int64)

    def _clear(self) -> None:
        empty = np.zeros(0, dtype=np.int64)
        self._n = -1
        self._ref: np.ndarray | None = None  # robot positions when the pair list was built
        self._vi, self._vj, self._codes = empty, empty, empty  # pair list, sorted by (i, j)
        self._anc = np.zeros((0, 4))  # per listed pair: anchor (xi, yi, xj, yj) of its candidates
        self._has = np.zeros(0, dtype=bool)  # per listed pair: candidates gathered
        # per listed pair: the compiled update's work arrays (refresh needs, reported pairs)
        self._work = (np.zeros(0, dtype=bool), np.zeros((0, 2), dtype=np.int64))
        self._cand_row, self._cand_tree = empty, empty  # candidate (listed pair, tree)
        self._set_cand_trees()
        self._last: tuple | None = None  # (positions, state, packed rows or None) of the last update
        self._pack: tuple | None = None  # the pair list and candidates packed for link_step

    def _set_cand_trees(self) -> None:
        """Centre and squared radius of every candidate's tree, aligned with the candidates."""
        t = self._cand_tree
        self._cand_cx, self._cand_cy, self._cand_r2 = self._cx[t], self._cy[t], self._r2[t]
        self._pack = None

    @property
    def stats(self) -> CacheStats:
        """Counters since construction or the last :meth:`reset`."""
        return CacheStats(*(int(v) for v in self._stats[:5]))

    def _rebuild(self, P: np.ndarray) -> None:
        """New pair list at ``P``; the candidate caches of pairs that stay listed are kept."""
        kern = _jit.kernel("rebuild_pairs")
        if kern is not None:  # the same pairs and caches, compiled (a grid of the robots)
            (self._vi, self._vj, self._codes, self._has, self._anc, self._cand_row, self._cand_tree,
             self._cand_cx, self._cand_cy, self._cand_r2) = kern(
                P, self.planning_range + 2.0 * self.margin + self._pad, self._codes, self._has, self._anc,
                self._cand_row, self._cand_tree, self._cx, self._cy, self._r2)
            V = self._vi.size
            self._work = (np.zeros(V, dtype=bool), np.zeros((V, 2), dtype=np.int64))
            self._ref = P.copy()
            self._stats[1] += 1
            self._pack = None
            return
        n = P.shape[0]
        pairs, _ = _candidate_pairs(P, self.planning_range + 2.0 * self.margin + self._pad)
        codes = pairs[:, 0] * n + pairs[:, 1]
        K, V = self._codes.size, codes.size
        if K and V:
            pos = np.minimum(np.searchsorted(self._codes, codes), K - 1)
            found = np.flatnonzero(self._codes[pos] == codes)
        else:
            pos, found = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        has = np.zeros(V, dtype=bool)
        anc = np.zeros((V, 4))
        has[found] = self._has[pos[found]]
        anc[found] = self._anc[pos[found]]
        old_to_new = np.full(K, -1, dtype=np.int64)
        old_to_new[pos[found]] = found
        carried = old_to_new[self._cand_row]
        kept = carried >= 0
        self._cand_row, self._cand_tree = carried[kept], self._cand_tree[kept]
        self._set_cand_trees()
        vi, vj = np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1])
        self._vi, self._vj, self._codes, self._has, self._anc = vi, vj, codes, has, anc
        self._work = (np.zeros(V, dtype=bool), np.zeros((V, 2), dtype=np.int64))  # the compiled update's
        self._ref = P.copy()
        self._stats[1] += 1

    def _gather(self, ax, ay, bx, by) -> tuple[np.ndarray, np.ndarray]:
        """(row, tree) of the trees within ``radius + margin`` of each segment ``row``."""
        if self._kd is None or ax.size == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        mid = np.column_stack([0.5 * (ax + bx), 0.5 * (ay + by)])
        reach = self.margin + self._pad
        r = (0.5 * np.hypot(bx - ax, by - ay) + self._rmax + reach) * (1 + 1e-9)
        hits = self._kd.query_ball_point(mid, r, return_sorted=True)  # candidates in tree order
        counts = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
        if counts.sum() == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        tree = np.concatenate([np.asarray(h, dtype=np.int64) for h in hits if h])
        row = np.repeat(np.arange(ax.size), counts)
        dist2 = _segment_point_dist2(ax[row], ay[row], bx[row], by[row], self._cx[tree], self._cy[tree])
        keep = dist2 <= (self.radii[tree] + reach) ** 2
        return row[keep], tree[keep]

    def update(self, positions, *, check: bool = True) -> LinkState:
        """Link state at robot ``positions`` (``(n, 2)``, m); updates the caches.

        A state equal to the last update's (same pairs, distances, range and line-of-sight
        flags: nobody moved, or only robots without listed pairs) is the last state, the
        same object, and a state on the same pairs as the last one shares its ``pairs``
        array; the arrays of every state are read-only.

        Args:
            positions: ``(n, 2)`` robot centres, m.
            check: validate ``positions``; ``False`` skips it for callers that pass a finite,
                C-contiguous ``(n, 2)`` float64 array they own (the world, at every physics
                step).

        Returns:
            A :class:`LinkState`, identical to ``link_state(space, positions, ...)`` on the
            space the trees came from.
        """
        # a checked array is copied into one fresh C-contiguous writable array: the compiled
        # update then sees one array type whatever the caller passed (read-only views too)
        return self._update(np.array(_positions(positions), order="C") if check else positions)

    def _update(self, P: np.ndarray, K: dict | None | bool = False) -> LinkState:
        """:meth:`update` on validated ``(n, 2)`` float64 positions; ``K``: the compiled kernels
        when the caller has them at hand (:func:`rhcast.comms._jit.kernels`, ``None`` for the
        numpy path; the world, at every physics step), ``False`` to look them up."""
        n = P.shape[0]
        if n != self._n:  # robots are indexed anew: the caches start over
            self._clear()
            self._n = n
        if K is False:
            K = _jit.kernels()
        if K is not None:
            return self._update_compiled(P, K)
        m2 = self.margin * self.margin
        last = self._last
        if last is not None and np.array_equal(P, last[0]):
            # nobody moved: the same state (bit for bit) and the same counts as computing it
            st = self._stats
            st[0] += 1
            st[2] += st[5]
            st[4] += st[6]
            return last[1]
        if self._ref is None or np.max(np.sum((P - self._ref) ** 2, axis=1), initial=0.0) >= m2:
            self._rebuild(P)
        X, Y = P[:, 0], P[:, 1]
        vi, vj = self._vi, self._vj
        ax, ay, bx, by = X[vi], Y[vi], X[vj], Y[vj]
        d = np.hypot(bx - ax, by - ay)  # the same expression as _candidate_pairs: same bits
        in_range = d <= self.R
        anc = self._anc
        drift2 = np.maximum((ax - anc[:, 0]) ** 2 + (ay - anc[:, 1]) ** 2,
                            (bx - anc[:, 2]) ** 2 + (by - anc[:, 3]) ** 2)
        need = in_range & (~self._has | (drift2 >= m2))
        if need.any():  # batch: one kd query now instead of a small one at almost every update
            need |= in_range & (drift2 >= 0.25 * m2)
        fresh = np.flatnonzero(need)
        if fresh.size:
            keep = ~need[self._cand_row]
            rows_new, trees_new = self._gather(ax[fresh], ay[fresh], bx[fresh], by[fresh])
            self._cand_row = np.concatenate([self._cand_row[keep], fresh[rows_new]])
            self._cand_tree = np.concatenate([self._cand_tree[keep], trees_new])
            self._set_cand_trees()
            anc[fresh] = np.column_stack([ax[fresh], ay[fresh], bx[fresh], by[fresh]])
            self._has[fresh] = True
        # every candidate is tested (also those of pairs now out of range, whose line of sight
        # is masked below): cheaper than selecting the in-range ones at every update
        row = self._cand_row
        dist2 = _segment_point_dist2(ax[row], ay[row], bx[row], by[row], self._cand_cx, self._cand_cy)
        blocked = np.zeros(d.size, dtype=bool)
        blocked[row[dist2 <= self._cand_r2]] = True
        out = np.flatnonzero(d <= self.planning_range)
        st = self._stats
        n_in = int(np.count_nonzero(in_range))
        st[0] += 1
        st[2] += n_in
        st[3] += int(fresh.size)
        st[4] += int(row.size)
        st[5], st[6] = n_in, int(row.size)
        return self._state(P, d, in_range, blocked, out)

    def _state(self, P, d, in_range, blocked, out) -> LinkState:
        """The reported state of the pairs ``out`` (and the cache of the last update)."""
        vi, vj = self._vi, self._vj
        pairs = np.column_stack([vi[out], vj[out]])
        d_out, ir_out = d[out], in_range[out]
        los = (in_range & ~blocked)[out]
        prev = self._last[1] if self._last is not None else None
        if prev is not None and np.array_equal(prev.pairs, pairs):
            if (np.array_equal(prev.distance, d_out) and np.array_equal(prev.in_range, ir_out)
                    and np.array_equal(prev.los, los)):
                # the same state: the same object, so callers can cache by it
                self._last = (P.copy(), prev, None)
                return prev
            pairs = prev.pairs  # the same pairs: the same (read-only) array, so callers can cache by it
        else:
            pairs.setflags(write=False)
        state = _finish(pairs, d_out, ir_out, los, self.beta)
        for a in (state.distance, state.in_range, state.los, state.rate):
            a.setflags(write=False)  # the state may be handed out again (nobody moved)
        self._last = (P.copy(), state, None)
        return state

    def _link_par(self) -> np.ndarray:
        """The constants of :func:`~rhcast.comms._jit_kernels.link_step`: ``(m2, R,
        planning_range, beta_code, beta0, beta_len)``, with the code of a beta model whose
        arithmetic the kernel repeats (0 constant, 1 inverse-square), else -1 (the caller
        evaluates the model). Built once per beta model, margin, range and planning range."""
        b = self.beta
        key = self._par_of
        if key[0] is b and key[1:] == (self.margin, self.R, self.planning_range):
            return self._par
        if type(b) is ConstantBeta:
            code, beta0, length = 0, b.beta0, 1.0
        elif type(b) is InverseSquareBeta:
            code, beta0, length = 1, b.beta0, b.length
        else:
            code, beta0, length = -1, 0.0, 1.0
        self._par = np.array([self.margin * self.margin, self.R, self.planning_range, code, beta0, length])
        self._par_of = (b, self.margin, self.R, self.planning_range)
        return self._par

    def _packed(self) -> tuple[np.ndarray, np.ndarray]:
        """The pair list ``(2, V)`` (``vi``, ``vj``) and the candidates ``(3, C)`` (``cand_cx``,
        ``cand_cy``, ``cand_r2``) as :func:`~rhcast.comms._jit_kernels.link_step` takes them;
        rebuilt after a rebuild or refresh only."""
        self._pack = (np.stack([self._vi, self._vj]), np.stack([self._cand_cx, self._cand_cy, self._cand_r2]))
        return self._pack

    def _update_compiled(self, P: np.ndarray, K: dict) -> LinkState:
        """:meth:`_update` in one compiled call per update (:mod:`rhcast.comms._jit_kernels`,
        ``link_step``, which runs ``link_update``): the same tests and arithmetic in the same
        order, so the same state bit for bit; the rare rebuild and refresh run in between and
        call it again. The new state's arrays are rows of two read-only arrays the kernel
        returns (distance, rate; in_range, los), so they cannot be made writable."""
        last = self._last
        if last is not None:
            last_p, prev, packed = last
            if packed is None:  # the last state came from the numpy path
                packed = _pack_state(prev)
        else:
            last_p, prev, packed = np.empty_like(P), _NO_STATE, _NO_PACKED
        stage = 0
        if self._ref is None:
            self._rebuild(P)
            stage = 1
        par = self._link_par()
        pack = self._pack or self._packed()
        kern = K["link_step"]
        while True:
            work = self._work
            code, fl, bl = kern(P, last_p, last is not None, self._ref, stage, par, pack[0], self._anc, self._has,
                                self._cand_row, pack[1], work[0], work[1], prev.pairs, packed[0], packed[1],
                                self._stats)
            if code == 1:
                self._rebuild(P)
                stage = 1
            elif code == 2:
                self._stats[3] += self._refresh_compiled(P, work[0])
                stage = 2
            elif code == 6:  # nobody moved: the same state (the kernel counted the update)
                return prev
            else:
                break
            pack = self._pack or self._packed()
        if code == 5:
            state = prev
        else:
            if code == 4:
                pairs = prev.pairs
            else:
                pairs = work[1][:fl.shape[1]].copy()
                pairs.setflags(write=False)
            if par[3] < 0:
                up = bl[0] & bl[1]
                if up.any():
                    fl[1][up] = self.beta(fl[0][up])
            fl.setflags(write=False)
            bl.setflags(write=False)
            packed = (fl, bl)
            # LinkState(pairs, ...) for half the cost (a frozen dataclass without checks: its
            # __init__ sets these fields and nothing else)
            state = object.__new__(LinkState)
            state.__dict__.update(pairs=pairs, distance=fl[0], in_range=bl[0], los=bl[1], rate=fl[1])
        self._last = (last_p, state, packed)
        return state

    def _refresh_compiled(self, P: np.ndarray, need: np.ndarray) -> int:
        """The refresh of ``_update`` for the pairs ``need``, compiled (``gather_refresh``: a
        grid of the trees for the kd-tree, the same candidates in the same order)."""
        cell_ptr, cell_tree, x0, y0, cell, nx, ny = self._grid
        (self._cand_row, self._cand_tree, self._cand_cx, self._cand_cy, self._cand_r2,
         n_fresh) = _jit.kernel("gather_refresh")(
            P, self._vi, self._vj, need, self._anc, self._has, self._cand_row, self._cand_tree, cell_ptr,
            cell_tree, x0, y0, cell, nx, ny, self._cx, self._cy, self.radii, self._r2, self.margin + self._pad,
            self._rmax)
        self._pack = None
        return int(n_fresh)


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


#: The "previous state" of a layer's first update (read-only, as every handed-out state).
_NO_STATE = LinkState(pairs=_read_only(np.zeros((0, 2), dtype=np.int64)), distance=_read_only(np.zeros(0)),
                      in_range=_read_only(np.zeros(0, dtype=bool)), los=_read_only(np.zeros(0, dtype=bool)),
                      rate=_read_only(np.zeros(0)))


def _pack_state(state: LinkState) -> tuple[np.ndarray, np.ndarray]:
    """A state's rows as ``link_step`` takes them: distance, rate; in_range, los (read-only)."""
    return (_read_only(np.stack([state.distance, state.rate])), _read_only(np.stack([state.in_range, state.los])))


_NO_PACKED = _pack_state(_NO_STATE)


def _tree_grid(C: np.ndarray, reach: float) -> tuple:
    """A uniform grid of the tree centres ``C`` for the compiled refresh: ``(cell_ptr,
    cell_tree, x0, y0, cell, nx, ny)``, trees sorted by cell ``iy * nx + ix``.

    About one tree per cell (and cells no smaller than ``reach``, the distance a candidate
    may lie from a segment): a refresh visits the cells of a segment's box.
    """
    m = C.shape[0]
    if m == 0:
        return np.zeros(2, dtype=np.int64), np.zeros(0, dtype=np.int64), 0.0, 0.0, 1.0, 1, 1
    lo, hi = C.min(axis=0), C.max(axis=0)
    span = np.maximum(hi - lo, 1e-9)
    cell = float(max(math.sqrt(float(span[0] * span[1]) / m), reach, 1e-6, float(span.max()) / 4096.0))
    nx, ny = int(span[0] // cell) + 1, int(span[1] // cell) + 1
    x0, y0 = float(lo[0]), float(lo[1])
    # the kernel's _cell_index on the same numbers: clip(floor((v - v0) / cell), 0, m - 1)
    ix = np.clip(np.floor((C[:, 0] - x0) / cell), 0, nx - 1).astype(np.int64)
    iy = np.clip(np.floor((C[:, 1] - y0) / cell), 0, ny - 1).astype(np.int64)
    key = iy * nx + ix
    cell_tree = np.argsort(key, kind="stable").astype(np.int64)
    cell_ptr = np.zeros(nx * ny + 1, dtype=np.int64)
    np.cumsum(np.bincount(key, minlength=nx * ny), out=cell_ptr[1:])
    return cell_ptr, cell_tree, x0, y0, cell, nx, ny


# --------------------------------------------------------------------------- transmissions

@dataclass(frozen=True, eq=False)
class Transmissions:
    """The transmissions that informed new nodes during one step, in time order.

    Attributes:
        time: ``(k,)`` informed times measured from the start of the step, in ``[0, h)``,
            ascending.
        receiver: ``(k,)`` newly informed nodes.
        sender: ``(k,)`` the node whose transmission informed each receiver (informed at
            the start of the step or earlier in it, over an up link).
    """

    time: np.ndarray
    receiver: np.ndarray
    sender: np.ndarray

    def __len__(self) -> int:
        return int(self.receiver.size)

    def records(self, t0: float) -> list[Transmission]:
        """The transmissions as :class:`rhcast.records.Transmission` records, step started at ``t0``."""
        return [Transmission(t=float(t0) + float(t), receiver=int(i), sender=int(j))
                for t, i, j in zip(self.time, self.receiver, self.sender)]


def _no_transmissions() -> Transmissions:
    return Transmissions(time=np.zeros(0), receiver=np.zeros(0, dtype=np.int64), sender=np.zeros(0, dtype=np.int64))


#: What :func:`_transmit` returns for a step with a live frontier link on which nothing fired
#: (read-only, shared: the world's common case needs no new object).
_QUIET = Transmissions(time=_read_only(np.zeros(0)), receiver=_read_only(np.zeros(0, dtype=np.int64)),
                       sender=_read_only(np.zeros(0, dtype=np.int64)))


def transmit(informed, pairs, rate, h: float, *, rng) -> Transmissions:
    """Draw the transmissions of one step of length ``h`` with the link rates held.

    Each pair ``(i, j)`` with ``rate > 0`` carries both ``i -> j`` and ``j -> i`` at that
    rate. By memorylessness every step can start with fresh exponential clocks, so the
    informed times inside the step are exact first-passage times from the informed nodes
    (:func:`rhcast.comms.stochastic.first_passage`, limited to ``h``), relays inside the
    step included. The sender of each newly informed node is its predecessor on the
    shortest path: the node whose transmission arrived first.

    Random draws (reproducibility): none when no up pair joins an informed and an
    uninformed node (nothing can happen, and the step is free); otherwise one standard
    exponential per directed edge into an uninformed node, in the order of (sender,
    receiver). So the draws are a function of the state alone, and the result does not
    depend on the order of ``pairs``. Pairs with rate 0 are ignored.

    Args:
        informed: ``(n,)`` boolean (or 0/1) state at the start of the step.
        pairs: ``(L, 2)`` node pairs, unordered; among those with ``rate > 0`` no self-pairs
            and no pair twice (in either order).
        rate: ``(L,)`` rates >= 0 (1/s), e.g. :attr:`LinkState.rate`.
        h: step length > 0, s.
        rng: numpy Generator, int seed or SeedSequence (keyword-only).

    Returns:
        The :class:`Transmissions` of the step.

    Raises:
        InputError: bad shapes, indices, rates or ``h``.

    Example:
        >>> tx = transmit([True, False, False], [[0, 1], [1, 2]], [50.0, 50.0], 1.0, rng=0)
        >>> tx.receiver.tolist(), tx.sender.tolist()
        ([1, 2], [0, 1])
    """
    x = np.asarray(informed)
    if x.ndim != 1 or (x.dtype != bool and not (np.issubdtype(x.dtype, np.number) and np.all((x == 0) | (x == 1)))):
        raise InputError(f"informed must be a 1-D boolean or 0/1 vector; got shape {x.shape}, dtype {x.dtype}")
    x = x.astype(bool, copy=False)
    n = x.size
    pa = np.asarray(pairs)
    if pa.size == 0:
        pa = pa.reshape(0, 2).astype(np.int64)
    if pa.ndim != 2 or pa.shape[1] != 2:
        raise InputError(f"pairs must be an (L, 2) array of node indices; got shape {pa.shape}")
    if pa.dtype == bool or not np.issubdtype(pa.dtype, np.integer):
        raise InputError(f"pairs must hold integer node indices; got dtype {pa.dtype}")
    if pa.size and (pa.min() < 0 or pa.max() >= n):
        raise InputError(f"pairs must hold node indices in [0, n) with n = {n}; "
                         f"got values in [{pa.min()}, {pa.max()}]")
    try:
        r = np.asarray(rate, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError("rate must be an (L,) array of rates >= 0") from exc
    if r.shape != (pa.shape[0],):
        raise InputError(f"rate must have one entry per pair, shape ({pa.shape[0]},); got {r.shape}")
    if r.size and not (np.all(np.isfinite(r)) and r.min() >= 0):
        raise InputError("rate must hold finite rates >= 0 (1/s)")
    hh = _real("h", h, positive=True)
    gen = as_rng(rng)
    up = r > 0
    i, j = pa[up, 0].astype(np.int64), pa[up, 1].astype(np.int64)
    if np.any(i == j):
        raise InputError("pairs must not pair a node with itself")
    key = np.sort(np.minimum(i, j) * n + np.maximum(i, j))
    if np.any(key[1:] == key[:-1]):
        raise InputError("pairs must not repeat a pair (in either order)")
    tx = _transmit(x, pa.astype(np.int64, copy=False), r, hh, gen)
    return _no_transmissions() if tx is None or tx is _QUIET else tx


def _transmit(x: np.ndarray, pairs: np.ndarray, rate: np.ndarray, h: float,
              gen: np.random.Generator, K: dict | None | bool = False) -> Transmissions | None:
    """:func:`transmit` on checked input: ``x`` boolean, ``pairs`` ``(L, 2)`` int64 of valid
    distinct pairs, ``rate`` ``(L,)`` finite >= 0, ``h > 0``, ``gen`` a Generator.

    Returns ``None`` when no up link joins an informed and an uninformed node (nothing is
    drawn: the world skips the next steps on the same link state), and :data:`_QUIET` (read
    only, shared) when some does but nothing fires within ``h``. ``K``: the compiled kernels
    (:func:`rhcast.comms._jit.kernels`, ``None`` for the numpy path) when the caller has
    them at hand; ``False`` looks them up.
    """
    n = x.size
    if K is False:
        K = _jit.kernels()
    if K is not None:  # the same edges, draws and quick test, compiled
        E = K["frontier_size"](x, pairs, rate)
        if E < 0:
            return None
        e = gen.standard_exponential(E)  # the draws of _first_passage on these edges
        if not K["frontier_fires"](x, pairs, rate, e, h):
            return _QUIET  # its quick test: no edge out of an informed node fires within h
        frontier, snd_s, rcv_s, w_s, indptr = K["transmit_edges"](x, pairs, rate)
        fp = _first_passage(indptr, rcv_s, w_s, n, np.flatnonzero(x), gen, h, senders=snd_s, draws=e)
        new = np.flatnonzero(~x & (fp.times < h))
        new = new[np.argsort(fp.times[new], kind="stable")]
        return Transmissions(time=fp.times[new], receiver=new.astype(np.int64), sender=fp.predecessors[new])
    up = rate > 0
    i, j, r = pairs[up, 0], pairs[up, 1], rate[up]
    xi, xj = x[i], x[j]
    if not np.any(xi != xj):
        return None
    # only edges into uninformed nodes can change anything: the others are not drawn
    to_i, to_j = ~xi, ~xj
    snd = np.concatenate([j[to_i], i[to_j]])
    rcv = np.concatenate([i[to_i], j[to_j]])
    w = np.concatenate([r[to_i], r[to_j]])
    order = np.argsort(snd * n + rcv)
    indptr = np.zeros(n + 1, dtype=np.int32)  # int32 indices: scipy takes them without a copy
    np.cumsum(np.bincount(snd, minlength=n), out=indptr[1:])
    # first_passage on the CSR arrays of WT (WT[j, i] = rate j -> i), already checked here
    fp = _first_passage(indptr, rcv[order].astype(np.int32), w[order], n, np.flatnonzero(x), gen, h,
                        senders=snd[order], quick_none=True)
    if fp is None:
        return _QUIET
    new = np.flatnonzero(~x & (fp.times < h))
    new = new[np.argsort(fp.times[new], kind="stable")]
    return Transmissions(time=fp.times[new], receiver=new.astype(np.int64), sender=fp.predecessors[new])
