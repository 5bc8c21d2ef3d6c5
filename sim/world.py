"""The simulated world: a Poisson forest, a robot team and a radio channel, stepped at ``h``.

A Gymnasium-style contract (see ``docs/world.md``)::

    world = World(WorldConfig.from_toml("scenario.toml"))
    info = world.reset(seed=7)          # builds forest, robots, streams from config + seed
    world.set_targets(points)           # (n, 2) motion targets, any time
    while info.t < 60.0:
        info = world.step()             # one physics step of h = 1 / physics_hz seconds

Randomness: ``reset(seed=s)`` makes ``np.random.SeedSequence(s)`` and derives one child
per concern, in the fixed order of :data:`STREAMS` (``SeedSequence(s, spawn_key=(k,))``
for concern ``k``), so changing the number of robots does not change the forest, and
adding a concern at the end never changes the others. Nothing but :meth:`World.reset`
reseeds.
"""

from __future__ import annotations

from dataclasses import dataclass
from time import perf_counter
from typing import Any

import numpy as np
import pymunk

from rhcast import records
from rhcast.comms import _jit
from rhcast.comms.channel import LinkLayer, LinkState, _transmit
from rhcast.errors import InputError, RhcastError
from rhcast.sim.config import WorldConfig
from rhcast.sim.forest import Forest, generate_forest
from rhcast.sim.placement import place_robots
from rhcast.sim.robots import RobotTeam

__all__ = ["STREAMS", "StepInfo", "World", "ResetNeeded"]

#: Cache margin (m) of the link layer: robots move a few cm per step, trees are ~0.5 m.
LINK_CACHE_MARGIN = 1.0

#: The random streams of a world, in spawn order (index = spawn key).
STREAMS: tuple[str, ...] = ("forest", "placement", "channel", "policy", "mapping")


class ResetNeeded(RhcastError, RuntimeError):
    """The world was used before :meth:`World.reset`."""


def _frozen(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class StepInfo:
    """What a :meth:`World.reset` or :meth:`World.step` produced (arrays are read-only copies).

    Attributes:
        t: simulated time at the end of the step (s; 0 after reset).
        step: number of physics steps taken since reset.
        positions: ``(n, 2)`` robot centres (m).
        velocities: ``(n, 2)`` robot velocities (m/s) at the end of the step.
        contacts: ``(n,)`` robots whose position was corrected this step (pushed out of a
            tree or back into the box: a contact).
        informed: ``(n,)`` who holds the message at ``t``.
        link_state: channel state of the candidate pairs at ``t`` (the positions above);
            these rates are held during the next step.
        transmissions: the transmissions of this step (over ``[t - h, t)``, with the links
            of ``t - h``), in time order.
    """

    t: float
    step: int
    positions: np.ndarray
    velocities: np.ndarray
    contacts: np.ndarray
    informed: np.ndarray
    link_state: LinkState
    transmissions: tuple[records.Transmission, ...] = ()

    @property
    def links(self) -> records.Links:
        """:attr:`link_state` as a :class:`rhcast.records.Links` record at :attr:`t` (built on
        demand: most steps are never recorded)."""
        return self.link_state.to_record(self.t)


def _seed_sequence(seed: Any) -> np.random.SeedSequence:
    if seed is None:
        return np.random.SeedSequence()
    if isinstance(seed, np.random.SeedSequence):
        return seed
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0:
        return np.random.SeedSequence(int(seed))
    raise InputError(f"seed must be a non-negative int, a numpy SeedSequence or None; got {seed!r}")


class World:
    """A forest, a robot team and the radio channel, behind reset/step.

    One :meth:`step` of ``h``: the transmissions over ``[t, t + h)`` are drawn exactly (relays
    within the step included) with the link rates of ``t`` held, from the ``"channel"``
    stream; then the robots move (controller, pymunk, contacts); then the link state at the
    new positions is computed (it holds during the next step).

    Args:
        config: the world's configuration (validated; see :class:`WorldConfig`).

    Raises:
        InputError: ``config`` is not a :class:`WorldConfig`.
    """

    def __init__(self, config: WorldConfig) -> None:
        if not isinstance(config, WorldConfig):
            raise InputError(f"config must be a WorldConfig; got {type(config).__name__}")
        self._config = config
        self._ss: np.random.SeedSequence | None = None
        self._team: RobotTeam | None = None

    # --- the contract ------------------------------------------------------------------
    def reset(self, *, seed: int | np.random.SeedSequence | None = None) -> StepInfo:
        """Build everything from the configuration and ``seed``.

        Args:
            seed: a non-negative int, a SeedSequence, or ``None`` for fresh OS entropy
                (then :attr:`seed` tells the entropy to reproduce the run).

        Returns:
            The state at ``t = 0``.

        Raises:
            ConfigError: the robots cannot be placed in this forest.
        """
        cfg = self._config
        self._ss = _seed_sequence(seed)
        forest = generate_forest(cfg.forest, rng=self.seed_sequence("forest"))
        positions = place_robots(forest, cfg.robots, rng=self.seed_sequence("placement"))
        space = pymunk.Space()
        space.iterations = 10
        forest.add_to_space(space)
        self._forest = forest
        self._space = space
        self._team = RobotTeam(space, forest, cfg.robots, positions, h=cfg.h, substeps=cfg.substeps,
                               control_hz=cfg.control_hz)
        ch = cfg.channel
        self._links = LinkLayer(forest.centers, forest.radii, R=ch.range, beta=ch.make_beta(),
                                planning_range=ch.planning_range, margin=LINK_CACHE_MARGIN)
        self._channel_rng = np.random.default_rng(self.seed_sequence("channel"))
        n = cfg.robots.count
        self._informed = np.zeros(n, dtype=bool)
        self._informed[cfg.source] = True
        self._informed_time = np.full(n, np.inf)
        self._informed_time[cfg.source] = 0.0
        self._step = 0
        self._t = 0.0
        self._h = cfg.h
        self._quiet: LinkState | None = None  # a state on which no transmission can happen
        # read-only copies of the team's positions, velocities and contacts: (its array, the copy)
        self._views: list[tuple[Any, np.ndarray]] = [(None, None)] * 3
        self._informed_view: np.ndarray | None = None
        self._state = self._links.update(self._team._p)
        self._link_seconds = 0.0
        return self._info(np.zeros(n, dtype=bool), ())

    def step(self) -> StepInfo:
        """Advance one physics step of ``h = 1 / physics_hz`` seconds.

        Returns:
            The state at the end of the step and what happened during it.

        Raises:
            ResetNeeded: before the first :meth:`reset`.
        """
        team = self._team
        if team is None:
            self._require()
        t0, h = self._t, self._h
        # Transmissions over [t0, t0 + h) with the links of t0 held (rates fixed on the step).
        # transmit() draws nothing when no up link joins an informed and an uninformed robot,
        # so skipping it then changes no draw.
        # The check is skipped when it already found nothing on this same link state (the link
        # layer returns the same object while nothing changed) and nobody was informed since.
        records_ = ()
        st = self._state
        K = _jit.kernels()  # once per step (the switch may change between steps)
        if st is not self._quiet:
            x = self._informed
            tx = _transmit(x, st.pairs, st.rate, h, self._channel_rng, K)  # the link layer's checked pairs
            if tx is None:  # no live frontier link: nothing to draw until the state or x changes
                self._quiet = st
            elif tx.receiver.size:
                x[tx.receiver] = True
                self._informed_time[tx.receiver] = t0 + tx.time
                records_ = tuple(tx.records(t0))
                self._informed_view = None
        contacts = team._step(K)
        self._step += 1
        # t = k h exactly (no accumulated rounding), so samples at multiples of dt line up.
        self._t = self._step * h
        t_l = perf_counter()
        self._state = self._links._update(team._p, K)
        self._link_seconds += perf_counter() - t_l
        return self._info(contacts, records_)

    def set_targets(self, points) -> None:
        """Set the motion target of every robot (see :meth:`RobotTeam.set_targets`).

        Args:
            points: ``(n, 2)`` target points (m).

        Raises:
            InputError: wrong shape or non-finite values.
            ResetNeeded: before the first :meth:`reset`.
        """
        self._require().set_targets(points)

    # --- state -------------------------------------------------------------------------
    @property
    def config(self) -> WorldConfig:
        """The configuration."""
        return self._config

    @property
    def h(self) -> float:
        """Physics step (s)."""
        return self._config.h

    @property
    def n(self) -> int:
        """Number of robots."""
        return self._config.robots.count

    @property
    def t(self) -> float:
        """Simulated time (s)."""
        self._require()
        return self._t

    @property
    def step_count(self) -> int:
        """Physics steps since reset."""
        self._require()
        return self._step

    @property
    def positions(self) -> np.ndarray:
        """``(n, 2)`` robot centres (m), a copy."""
        return self._require().positions

    @property
    def velocities(self) -> np.ndarray:
        """``(n, 2)`` robot velocities (m/s), a copy."""
        return self._require().velocities

    @property
    def targets(self) -> np.ndarray:
        """``(n, 2)`` motion targets (m, after blocked ones were moved), a copy."""
        return self._require().targets

    @property
    def forest(self) -> Forest:
        """The trees."""
        self._require()
        return self._forest

    @property
    def space(self) -> pymunk.Space:
        """The pymunk space (trees on its static body, robots as dynamic circles)."""
        self._require()
        return self._space

    @property
    def team(self) -> RobotTeam:
        """The robots and their motion controller (counters: contacts, paths planned)."""
        return self._require()

    @property
    def informed(self) -> np.ndarray:
        """``(n,)`` who holds the message, a copy."""
        self._require()
        return self._informed.copy()

    @property
    def informed_times(self) -> np.ndarray:
        """``(n,)`` when each robot was informed (s; ``inf`` if not yet), a copy."""
        self._require()
        return self._informed_time.copy()

    @property
    def link_state(self) -> LinkState:
        """The channel state at :attr:`t` (candidate pairs, distances, LOS, rates)."""
        self._require()
        return self._state

    @property
    def links(self) -> LinkLayer:
        """The link layer (its cache counters tell how often it refreshed)."""
        self._require()
        return self._links

    @property
    def link_seconds(self) -> float:
        """Wall-clock seconds the steps since reset spent in the link layer (part of what
        :meth:`step` costs; the co-simulation reports it apart, as line of sight)."""
        self._require()
        return self._link_seconds

    @property
    def source(self) -> int:
        """The robot that holds the message at ``t = 0``."""
        return self._config.source

    @property
    def seed(self) -> int | np.random.SeedSequence:
        """The seed of the last reset: the int entropy (pass it to :meth:`reset` to
        reproduce a run seeded with ``None``), or the SeedSequence given."""
        ss = self._require_ss()
        return int(ss.entropy) if not ss.spawn_key else ss

    def seed_sequence(self, stream: str) -> np.random.SeedSequence:
        """The SeedSequence of one concern (``"forest"``, ``"placement"``, ``"channel"``,
        ``"policy"``, ``"mapping"``); the same for the same seed, whatever else changes.

        Raises:
            InputError: unknown stream name (the valid ones are listed).
            ResetNeeded: before the first :meth:`reset`.
        """
        if stream not in STREAMS:
            raise InputError(f"unknown stream {stream!r}; valid streams: {', '.join(STREAMS)}")
        ss = self._require_ss()
        return np.random.SeedSequence(ss.entropy, spawn_key=tuple(ss.spawn_key) + (STREAMS.index(stream),))

    def forest_record(self) -> records.Forest:
        """The forest as a :class:`rhcast.records.Forest`."""
        return self.forest.to_record()

    def poses_record(self) -> records.Poses:
        """The current poses as a :class:`rhcast.records.Poses`."""
        team = self._require()
        return records.Poses(t=self._t, positions=team.positions, velocities=team.velocities)

    # --- internals ---------------------------------------------------------------------
    def _require(self) -> RobotTeam:
        if self._team is None:
            raise ResetNeeded("call World.reset(seed=...) before using the world")
        return self._team

    def _require_ss(self) -> np.random.SeedSequence:
        if self._ss is None:
            raise ResetNeeded("call World.reset(seed=...) before using the world")
        return self._ss

    def _view(self, key: int, a: np.ndarray) -> np.ndarray:
        """A read-only copy of the team's array ``a``, reused while the team keeps the same
        array object (it replaces, never mutates, its state arrays); ``key`` 0 positions, 1
        velocities, 2 contacts."""
        last = self._views[key]
        if last[0] is a:
            return last[1]
        v = _frozen(a)
        self._views[key] = (a, v)
        return v

    def _info(self, contacts: np.ndarray, transmissions: tuple[records.Transmission, ...]) -> StepInfo:
        team = self._team
        if self._informed_view is None:
            self._informed_view = _frozen(self._informed)
        # _view(0, team._p), _view(1, team._v), _view(2, contacts), inline (every physics step)
        views = self._views
        p, v = team._p, team._v
        last = views[0]
        pv = last[1] if last[0] is p else self._view(0, p)
        last = views[1]
        vv = last[1] if last[0] is v else self._view(1, v)
        last = views[2]
        cv = last[1] if last[0] is contacts else self._view(2, contacts)
        # StepInfo(...) for half the cost: the fields set directly, as the frozen dataclass's
        # __init__ would (it has no checks and no __post_init__)
        info = object.__new__(StepInfo)
        info.__dict__.update(t=self._t, step=self._step, positions=pv, velocities=vv, contacts=cv,
                             informed=self._informed_view, link_state=self._state, transmissions=transmissions)
        return info
