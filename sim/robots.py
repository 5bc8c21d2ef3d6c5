"""Robots in the forest: pymunk discs driven by a bounded-speed, bounded-acceleration controller.

Robots are dynamic pymunk circles of radius ``r_b`` that do not rotate. The controller
runs at ``control_hz`` (every ``T = physics_hz / control_hz`` physics steps of length
``h``), vectorised over robots with numpy (the reference; compiled twins in
``rhcast.comms._jit_kernels`` run the same operations, bit for bit). It

1. computes a goal velocity toward the robot's goal (its target, or the next waypoint of a
   planned path) with the arrival profile
   ``s(d) = min(v_max, sqrt((a T / 2)^2 + 2 a d) - a T / 2, d / T)``, ``a = a_max``: the
   fastest speed, held for ``T``, from which the robot can still stop within the distance
   to go ``d``;
2. bends it around trees within ``avoidance_range``: the approaching normal component is
   removed and the same amount added along the tangent, weighted by
   ``w = (1 - gap / avoidance_range)^2``; every tree of a cluster (trees a robot cannot
   pass between) is passed on the same side, and the robot remembers that side;
3. does the same around robots within ``robot_avoidance_range`` (everyone turns the same
   way, so two robots meeting head on pass each other);
4. limits the approach speed to a tree or box edge to ``sqrt(a_max * gap)`` (so it can
   still brake), and the speed to that of the goal velocity.

Every physics step the velocity moves toward the held command by at most ``a_max h`` (so
``|v| <= v_max`` and ``|v_k - v_{k-1}| <= a_max h`` hold), pymunk steps (robot-robot
contacts), and any robot that overlaps a tree or left the box is moved to the nearest free
point (a counted, perfectly inelastic contact).

A robot that gains no progress for a while plans a path on a grid (see
:mod:`rhcast.sim.planner`) and follows its waypoints. ``docs/world.md`` gives the
equations, the gains and why, and the guarantees.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pymunk
from scipy.spatial import cKDTree

from rhcast.comms import _jit
from rhcast.errors import InputError
from rhcast.sim.config import RobotConfig
from rhcast.sim.forest import ROBOT_CATEGORY, TREE_CATEGORY, Forest, NeighbourGrid
from rhcast.sim.planner import GridPlanner

try:  # the batch API (pymunk >= 7) moves all robot states in one call
    import pymunk.batch as _batch

    _HAS_BATCH = hasattr(_batch, "set_space_bodies") and hasattr(_batch, "get_space_bodies")
except ImportError:  # pragma: no cover - older pymunk
    _HAS_BATCH = False

# What pymunk.batch's get/set_space_bodies and Space.step do, without their per-call set-up
# (a new C struct per call, the Python-side queues of a step): the per-step transfer is then
# three C calls. Used only where pymunk (7.x) has these internals, and a step only while the
# space's Python-side queues are empty (see RobotTeam._fast_pymunk); else the public calls.
try:
    _ffi, _lib = _batch.ffi, _batch.lib
    _GET_FN = _ffi.addressof(_lib, "pmSpaceBodyGetIteratorFuncBatched")
    _SET_FN = _ffi.addressof(_lib, "pmSpaceBodySetIteratorFuncBatched")
    # only the major version whose Space.step these calls were checked against
    _FAST_PYMUNK = _HAS_BATCH and pymunk.version.split(".")[0] == "7" and all(
        hasattr(pymunk.Space(), a) for a in ("_space", "_bodies_to_check", "_add_later", "_remove_later",
                                             "_post_step_callbacks", "_removed_shapes", "_locked", "threaded"))
except Exception:  # noqa: BLE001 - another pymunk: the public calls  # pragma: no cover
    _FAST_PYMUNK = False

__all__ = ["RobotTeam", "arrival_time"]

#: Distance (m) a projected robot is put beyond the touching distance, so that the
#: non-overlap check holds despite rounding.
PROJECTION_MARGIN = 1e-7
#: Progress (m) on the distance to go that resets the no-progress clock (or half the
#: distance still to go, when that is less).
PROGRESS_STEP = 0.5
#: A robot this close (m) to its goal has arrived: the watchdog leaves it alone.
ARRIVED = 0.01
#: Seconds without progress before a robot first reacts (plans a path, or turns back);
#: the patience doubles with every further stall in a row, up to 8 times.
NO_PROGRESS_TIME = 4.0
#: Extra gap (m) beyond the robot diameter that two trees need for a robot to pass between.
PASS_MARGIN = 0.05
#: Within this distance (m) of its goal a robot that has not stalled ignores its cluster
#: commitment and slides toward the goal around each tree.
LOCAL_RANGE = 2.0
#: A path follower aims at the first waypoint at least this far (m) ahead.
PATH_LOOKAHEAD = 1.0
#: Cell (m) of the coarse planning grid (built when a robot first gets stuck).
PLAN_CELL = 0.25
#: Cell (m) of the fine planning grid (built when the coarse one finds no path).
FINE_PLAN_CELL = 0.1
#: Seconds between recorded positions (the track a wedged robot retraces).
HISTORY_EVERY = 0.5
#: Number of recorded positions kept.
HISTORY_LENGTH = 20
#: pymunk's allowed overlap (m); small, since the projection handles the rest.
COLLISION_SLOP = 1e-4
#: Below this many robots the robot-robot neighbours are found by brute force.
BRUTE_FORCE_ROBOTS = 32
#: Two robots closer than ``2 r_b +`` this (m) are "near": a resting team with a near pair
#: is stepped in full (pymunk may hold a contact between them).
REST_CLEARANCE = 0.1
#: Take the resting-team shortcut of :meth:`RobotTeam.step` (``False`` steps every robot in
#: full; the results are the same bit for bit, which the tests check).
REST_SHORTCUT = True


def arrival_time(distance: float, max_speed: float, max_accel: float) -> float:
    """Minimum time to travel ``distance`` from rest to rest with bounded speed and acceleration.

    Bang-coast-bang: ``2 sqrt(D / a)`` when ``D <= v^2 / a`` (the robot never reaches
    ``v``), else ``D / v + v / a``.
    """
    if distance <= max_speed ** 2 / max_accel:
        return 2.0 * math.sqrt(distance / max_accel)
    return distance / max_speed + max_speed / max_accel


def _scale_to(v: np.ndarray, cap: np.ndarray) -> None:
    """Scale the rows of ``v`` in place so that ``|v_i| <= cap_i``."""
    s = np.hypot(v[:, 0], v[:, 1])
    over = s > cap
    if over.any():
        v[over] *= (cap[over] / s[over])[:, None]


class RobotTeam:
    """The robots of one world: pymunk bodies, targets and the motion controller.

    Built by :class:`rhcast.sim.World`; usable on its own with any pymunk space that
    holds the forest's trees.

    Args:
        space: the pymunk space (the robots are added to it).
        forest: the trees in ``space`` (for avoidance and the overlap projection).
        config: the robot parameters.
        positions: ``(n, 2)`` start positions, clear of trees (see
            :func:`rhcast.sim.placement.place_robots`).
        h: physics step (s).
        substeps: pymunk steps per physics step.
        control_hz: rate of the controller (default ``config.control_hz``, or the fastest
            rate of at most 10 Hz that divides ``1 / h``); ``1 / h`` must be a whole
            multiple of it.

    Attributes:
        n: number of robots.
        radius: robot radius ``r_b`` (m).
        bodies: the pymunk bodies, in robot order.
        corrections_total: robot positions corrected after pymunk steps so far (out of a
            tree or back into the box).
        reverts_total: corrections that could not project clear and put the robot back
            at its start-of-step position.
        bumps_total: robot-robot contacts that changed a robot's velocity so far.
        replans_total: grid paths planned so far.
        rest_steps_total: steps taken on the resting-team shortcut so far (see :meth:`step`).
    """

    def __init__(self, space: pymunk.Space, forest: Forest, config: RobotConfig, positions, *,
                 h: float, substeps: int = 1, control_hz: float | None = None) -> None:
        n = config.count
        p = np.array(positions, dtype=np.float64)
        if p.shape != (n, 2) or not np.all(np.isfinite(p)):
            raise InputError(f"positions must be a finite ({n}, 2) array; got shape {p.shape}")
        self.space = space
        self.forest = forest
        self.config = config
        self.n = n
        self.h = float(h)
        if control_hz is None:
            control_hz = config.control_hz
        if control_hz is None:
            control_hz = (1.0 / self.h) / math.ceil((1.0 / self.h) / 10.0 - 1e-9)
        ratio = 1.0 / (self.h * control_hz)
        if not (ratio >= 1 - 1e-9 and abs(ratio - round(ratio)) < 1e-6):
            raise InputError(f"control_hz must divide the physics rate 1 / h = {1 / self.h:g} Hz; got {control_hz}")
        self.substeps = int(substeps)
        self.radius = float(config.radius)
        self._vmax, self._amax = float(config.max_speed), float(config.max_accel)
        self._A = float(config.avoidance_range)
        self._Ar = float(config.robot_avoidance_range)
        self._p = p
        self._v = np.zeros_like(p)
        self._targets = p.copy()
        self._lo = np.array([self.radius, self.radius])
        self._hi = np.array([forest.width - self.radius, forest.height - self.radius])
        self.corrections_total = 0
        self.reverts_total = 0
        self.bumps_total = 0
        self.replans_total = 0
        # Cluster side memory: the cluster a robot committed to and the side (+1 = turn right).
        self._commit_label = np.full(n, -1, dtype=np.int64)
        self._commit_side = np.ones(n)
        # Progress watchdog.
        self._best = np.full(n, np.inf)
        self._stuck_for = np.zeros(n)
        self._stalls = np.zeros(n, dtype=np.int64)
        # Planned paths: robot -> (waypoints (k, 2), path length after each waypoint, next index).
        self._paths: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}
        self._planner: GridPlanner | None = None
        self._fine_planner: GridPlanner | None = None
        self._steps = 0
        self._hist_every = max(1, round(HISTORY_EVERY / self.h))
        self._hist = np.zeros((HISTORY_LENGTH, n, 2))
        self._hist_count = 0

        space.collision_slop = COLLISION_SLOP
        # pymunk resolves robot-robot contacts; robot-tree contacts are the exact projection
        # of settle(), since pymunk's own (soft, delayed) correction would push a robot a
        # second time for an overlap that the projection already removed.
        flt = pymunk.ShapeFilter(categories=ROBOT_CATEGORY, mask=pymunk.ShapeFilter.ALL_MASKS() ^ TREE_CATEGORY)
        self.bodies: list[pymunk.Body] = []
        for x, y in p.tolist():
            b = pymunk.Body(1.0, math.inf)
            b.position = (x, y)
            s = pymunk.Circle(b, self.radius)
            s.filter = flt
            s.friction = 0.0
            s.elasticity = 0.0
            space.add(b, s)
            self.bodies.append(b)

        self._trees = forest.n_trees > 0
        self.grid = NeighbourGrid(forest, self.radius + forest.max_radius + max(self._A, 0.5) + 1e-9)
        self._cx, self._cy = self.grid.centers[:, 0].copy(), self.grid.centers[:, 1].copy()
        self._rr = self.grid.radii + self.radius  # touching distance per tree
        labels = forest.clusters(self.radius, PASS_MARGIN)
        self._n_labels = int(labels.max()) + 2 if labels.size else 1
        self._labels = np.append(labels, self._n_labels - 1)  # the sentinel is its own cluster
        self._pairs = np.triu_indices(n, 1) if n <= BRUTE_FORCE_ROBOTS else None
        self._A_reach = self.grid.reach - self.radius - forest.max_radius  # gap covered by the grid
        self._every = int(round(1.0 / (self.h * control_hz)))
        self._T = self._every * self.h
        self._dv_max = np.full(n, self._amax * self.h)
        self._vd = np.zeros_like(p)
        self._budget = np.zeros(n)  # forces a full check after the first step
        self._goal = self._targets
        self._beyond = np.zeros(n)
        # Resting team (see _rest_step): full steps in a row after which nothing had moved,
        # and whether the resting robots are pairwise apart (None: not yet checked).
        self._rest = 0
        self._rest_apart: bool | None = None
        self._rest_need = max(self._every, int(space.collision_persistence)) + 1
        self.rest_steps_total = 0
        self._no_contacts = np.zeros(n, bool)
        self._no_contacts.setflags(write=False)
        # The compiled controller (comms/_jit_kernels.py, motion_control): its constants in one
        # array, and its work arrays (goal velocity, distance to go, speed cap of a control step).
        self._par = np.array([self._vmax, self._amax, self._T, self._A, self._Ar, self.radius, self._A_reach,
                              self._lo[0], self._lo[1], self._hi[0], self._hi[1], PROGRESS_STEP,
                              NO_PROGRESS_TIME, ARRIVED, LOCAL_RANGE])
        self._work = (np.zeros((n, 2)), np.zeros(n), np.zeros(n))
        self._no_path = np.zeros(n, bool)
        self._no_pairs = np.zeros((0, 2), dtype=np.int64)
        self._setup_batch()

    # --- pymunk state transfer -------------------------------------------------------
    def _setup_batch(self) -> None:
        self._batch = _HAS_BATCH
        if not self._batch:  # pragma: no cover - pymunk without the batch API
            return
        ids = _batch.Buffer()
        _batch.get_space_bodies(self.space, _batch.BodyFields.BODY_ID, ids)
        native = np.frombuffer(ids.int_buf(), dtype=np.uintp).copy()
        where = {int(v): k for k, v in enumerate(native)}
        # Row of robot i in pymunk's native body order (static bodies have rows too).
        self._rows = np.array([where[b.id] for b in self.bodies], dtype=np.int64)
        self._vel_rec = np.zeros((native.size, 2))
        self._vel_buf = _batch.Buffer()
        self._vel_buf.set_float_buf(self._vel_rec.reshape(-1))
        self._pos_buf = _batch.Buffer()
        self._f_vel = _batch.BodyFields.VELOCITY
        self._f_pos_vel = _batch.BodyFields.POSITION | _batch.BodyFields.VELOCITY
        self._fast = _FAST_PYMUNK
        if self._fast:
            # the C structs the batch calls would make at every call, made once
            self._set_data = _ffi.new("pmBatchedData *")
            self._set_data.fields = self._f_vel.value
            self._set_data.floatArray = self._vel_buf._float_arr
            self._set_data.intArray = self._vel_buf._int_arr
            self._get_data = _ffi.new("pmBatchedData *")
            self._get_data.fields = self._f_pos_vel.value
            self._get_data.floatArray = self._pos_buf._float_arr
            self._get_data.intArray = self._pos_buf._int_arr
            self._vel_num = self._vel_rec.size
            self._pos_view: tuple | None = None  # (pymunk's array size, a numpy view of its records)
        # constants of the compiled settle (settle_step), packed
        g = self.grid
        self._settle_par = np.array([self._vmax, self._A_reach, PROJECTION_MARGIN, float(self._trees), g._inv,
                                     g._nx, g._ny])
        self._box = np.stack([self._lo, self._hi])
        self._tree_rows = np.stack([self._cx, self._cy, self._rr])
        self._check_buf = np.zeros(self.n, dtype=np.int64)
        self._idx_buf = np.zeros(self.n, dtype=np.int64)

    def _push_velocities(self, v: np.ndarray) -> None:
        if self._batch:
            self._vel_rec[self._rows] = v
            _batch.set_space_bodies(self.space, _batch.BodyFields.VELOCITY, self._vel_buf)
        else:  # pragma: no cover
            for b, (vx, vy) in zip(self.bodies, v.tolist()):
                b.velocity = (vx, vy)

    def _pull_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities of the robots after a pymunk step (copies)."""
        if self._batch:
            self._pos_buf.clear()
            _batch.get_space_bodies(self.space, _batch.BodyFields.POSITION | _batch.BodyFields.VELOCITY,
                                    self._pos_buf)
            rec = np.frombuffer(self._pos_buf.float_buf(), dtype=np.float64).reshape(-1, 4)[self._rows]
            return rec[:, :2].copy(), rec[:, 2:].copy()
        return (np.array([tuple(b.position) for b in self.bodies]),  # pragma: no cover
                np.array([tuple(b.velocity) for b in self.bodies]))

    # --- public state ------------------------------------------------------------------
    @property
    def positions(self) -> np.ndarray:
        """``(n, 2)`` robot centres (m), a copy."""
        return self._p.copy()

    @property
    def velocities(self) -> np.ndarray:
        """``(n, 2)`` velocities commanded over the last step (m/s), a copy."""
        return self._v.copy()

    @property
    def targets(self) -> np.ndarray:
        """``(n, 2)`` current target points (m, after :meth:`set_targets` moved blocked ones), a copy."""
        return self._targets.copy()

    @property
    def following_path(self) -> np.ndarray:
        """``(n,)`` bool: which robots follow a planned path right now."""
        out = np.zeros(self.n, bool)
        out[list(self._paths)] = True
        return out

    def set_targets(self, points) -> None:
        """Set every robot's target point.

        A target the robot disc cannot occupy is moved first: into the box (inset by the
        robot radius), then out of any tree it overlaps along the normal from the tree
        centre, and if it is wedged between trees to the nearest free cell of the planning
        grid (:attr:`targets` shows the result). A robot whose target moves by more than
        :data:`PROGRESS_STEP` drops its path and its cluster commitment.

        Args:
            points: ``(n, 2)`` finite target points (m).

        Raises:
            InputError: wrong shape or non-finite values.
        """
        t = np.array(points, dtype=np.float64)
        if t.shape != (self.n, 2):
            raise InputError(f"targets must have shape (n, 2) = ({self.n}, 2); got {t.shape}")
        kern = _jit.kernel("team_targets") if self._trees else None
        if kern is not None:  # the check, the projection and the resets below in one compiled call
            g = self.grid
            q, _, status, moved = kern(t, self._lo, self._hi, g._table, g._inv, g._nx, g._ny, self._cx, self._cy,
                                       self._rr, self._A_reach, PROJECTION_MARGIN, self._targets, PROGRESS_STEP,
                                       self._commit_label, self._stalls, self._best, self._stuck_for)
            if status == 0:
                raise InputError("targets must be finite")
            if status == 1:
                if self._paths:
                    for i in np.flatnonzero(moved).tolist():
                        self._paths.pop(i, None)
                self._targets = q
                return
            # a target still overlaps a tree: the exact search below (nothing was reset)
        if not np.all(np.isfinite(t)):
            raise InputError("targets must be finite")
        t, _, bad, _ = self._project_out(t)
        if bad.any():
            t[bad] = self._planner_grid().nearest_free_point(t[bad])
        moved = np.hypot(t[:, 0] - self._targets[:, 0], t[:, 1] - self._targets[:, 1]) > PROGRESS_STEP
        if moved.any():
            self._commit_label[moved] = -1
            self._stalls[moved] = 0
            self._best[moved] = np.inf
            self._stuck_for[moved] = 0.0
            for i in np.nonzero(moved)[0].tolist():
                self._paths.pop(i, None)
        self._targets = t

    # --- one physics step --------------------------------------------------------------
    def step(self) -> np.ndarray:
        """One physics step: (every ``physics_hz / control_hz`` steps) the controller, then
        the acceleration-limited velocity update, ``substeps`` pymunk steps and the contacts.

        A *resting* team (every robot exactly at its target with zero velocity and zero
        command, no planned paths, no robot near a tree edge or another robot, and nothing
        moved over the last ``max(physics_hz / control_hz, collision_persistence) + 1``
        steps) takes a shortcut with the same result bit for bit: the full step would compute
        zero commands, pymunk would integrate zero velocities with no contact to resolve (and
        no cached one left), and the contact check would find nothing; only the progress
        watchdog and the track history advance.

        Returns:
            ``(n,)`` bool: which robots had a contact with a tree or a box edge this step.
        """
        return self._step(_jit.kernels())

    def _step(self, K: dict | None) -> np.ndarray:
        """:meth:`step` with the compiled kernels ``K`` (:func:`rhcast.comms._jit.kernels`;
        ``None``: the numpy path) that the world looked up for this physics step."""
        if self._resting():
            return self._rest_step()
        if K is not None and self._batch:
            return self._step_compiled(K)
        p0 = self._p
        if self._steps % self._every == 0:
            self._control()
        # The arrival profile at every step: never faster than what can still stop at the
        # goal braking at a_max in steps of h (the held command would overshoot).
        p, a, h = self._p, self._amax, self.h
        kern = _jit.kernel("arrival_velocity")
        if kern is not None:
            self._v = kern(p, self._goal, self._beyond, self._vd, self._v, a, h, self._dv_max)
        else:
            d = np.hypot(self._goal[:, 0] - p[:, 0], self._goal[:, 1] - p[:, 1]) + self._beyond
            ah2 = 0.5 * a * h
            vd = self._vd.copy()
            _scale_to(vd, np.minimum(np.sqrt(ah2 * ah2 + 2.0 * a * d) - ah2, d / h))
            dv = vd - self._v
            _scale_to(dv, self._dv_max)
            self._v = self._v + dv
        self._push_velocities(self._v)
        dt = self.h / self.substeps
        for _ in range(self.substeps):
            self.space.step(dt)
        contacts = self._settle()
        if self._v.any() or self._vd.any() or contacts.any() or not np.array_equal(self._p, p0):
            self._rest, self._rest_apart = 0, None
        else:
            self._rest += 1
        return contacts

    def _step_compiled(self, K: dict) -> np.ndarray:
        """:meth:`step` through the compiled kernels ``K`` (``motion_push``, ``settle_step``;
        the controller's ``motion_control``): the same operations, with the velocities written
        straight into pymunk's batch records and the positions read from them. The rare
        cases (a checked robot inside a tree, a stalled robot, a planned path) run the numpy
        code."""
        p0 = self._p
        if self._steps % self._every == 0:
            self._control()
        self._v = K["motion_push"](p0, self._goal, self._beyond, self._vd, self._v, self._amax, self.h,
                                   self._dv_max, self._vel_rec, self._rows)
        rec = self._fast_pymunk() if self._fast else None
        if rec is None:
            space = self.space
            _batch.set_space_bodies(space, self._f_vel, self._vel_buf)
            dt = self.h / self.substeps
            for _ in range(self.substeps):
                space.step(dt)
            buf = self._pos_buf
            buf.clear()
            _batch.get_space_bodies(space, self._f_pos_vel, buf)
            rec = np.frombuffer(buf.float_buf(), dtype=np.float64)
        status, p, flags, n_check, n_idx, n_bumped, still = K["settle_step"](
            rec, self._rows, self._v, self._vd, p0, self._budget, self._settle_par, self._box, self.grid._table,
            self._tree_rows, self._check_buf, self._idx_buf)
        if status:  # a checked robot is wedged in a thicket: the full projection
            contacts = self._settle_end(p, p0, self._check_buf[:n_check].copy(), flags)
            still = not (self._v.any() or self._vd.any() or contacts.any() or not np.array_equal(self._p, p0))
        else:
            if n_idx:
                self._sync_bodies(p, self._idx_buf[:n_idx])
            self._end_step(p, n_idx, n_bumped)
            # no contact: the shared read-only flags (the world then need not copy them)
            contacts = flags if n_idx or n_bumped else self._no_contacts
        if still:
            self._rest += 1
        else:
            self._rest, self._rest_apart = 0, None
        return contacts

    def _fast_pymunk(self) -> np.ndarray | None:
        """The velocities to pymunk, its steps, and its position and velocity records back
        (flat, 4 per body, a view of pymunk's memory valid until the next step): what
        ``set_space_bodies``, ``Space.step`` and ``get_space_bodies`` do, when the space has
        nothing queued in Python (no bodies to check, adds or removes pending, post-step
        callbacks, threads). Returns ``None`` (nothing done) otherwise."""
        space = self.space
        if (space._bodies_to_check or space._add_later or space._remove_later or space._post_step_callbacks
                or space.threaded):
            return None
        sp = space._space
        vel = self._set_data.floatArray
        vel.num = 0  # the set iterates from the first record
        _lib.cpSpaceEachBody(sp, _SET_FN, self._set_data)
        vel.num = self._vel_num
        dt = self.h / self.substeps
        space._locked = True
        try:
            for _ in range(self.substeps):
                _lib.cpSpaceStep(sp, dt)
            space._removed_shapes.clear()
        finally:
            space._locked = False
        arr = self._get_data.floatArray
        arr.num = 0
        _lib.cpSpaceEachBody(sp, _GET_FN, self._get_data)
        view = self._pos_view
        # pymunk's array moves only when it grows: the view of it is kept while its size stands
        if view is None or view[0] != arr.max or view[2] != arr.num:
            view = (arr.max, np.frombuffer(_ffi.buffer(arr.arr, 8 * arr.num), dtype=np.float64), arr.num)
            self._pos_view = view
        return view[1]

    def _resting(self) -> bool:
        """Whether the next step may take the resting-team shortcut (see :meth:`step`)."""
        if not REST_SHORTCUT or self._rest < self._rest_need or self._paths or self._budget.min(initial=np.inf) <= 0:
            return False
        p = self._p
        if not (np.array_equal(self._targets, p) and np.array_equal(self._goal, p)) or self._beyond.any():
            return False
        if self._rest_apart is None:  # positions are fixed while resting: check once
            near = 2.0 * self.radius + REST_CLEARANCE
            if self.n < 2:
                self._rest_apart = True
            elif self._pairs is not None:
                i, j = self._pairs
                self._rest_apart = bool(np.min(np.hypot(p[i, 0] - p[j, 0], p[i, 1] - p[j, 1])) > near)
            else:
                self._rest_apart = not cKDTree(p).query_pairs(near)
        return self._rest_apart

    def _rest_step(self) -> np.ndarray:
        """The step of a resting team: what the full step changes when nothing moves."""
        if self._steps % self._every == 0:
            # the controller's state: goal = target (no paths), distance to go exactly 0
            self._goal = self._targets
            self._beyond = np.zeros(self.n)
            self._watch_progress(self._p, np.zeros(self.n))
        self._steps += 1
        if self._steps % self._hist_every == 0:
            self._hist[self._hist_count % HISTORY_LENGTH] = self._p
            self._hist_count += 1
        self.rest_steps_total += 1
        return self._no_contacts

    def _control(self) -> None:
        """The controller: the desired velocity ``vd`` held until the next control step."""
        p = self._p
        goal, beyond = self._path_goals(p) if self._paths else (self._targets, None)
        self._goal = goal
        self._beyond = np.zeros(self.n) if beyond is None else beyond
        kern = _jit.kernel("motion_control")
        if kern is not None:
            self._control_compiled(kern, p, goal)
            return
        ex, ey = goal[:, 0] - p[:, 0], goal[:, 1] - p[:, 1]
        dg = np.hypot(ex, ey)
        d = dg if beyond is None else dg + beyond
        a, T = self._amax, self._T
        aT2 = 0.5 * a * T
        # The braking profile of a speed held for T: s T / 2 + s^2 / (2 a) <= d; and never
        # more than the distance to go in one hold.
        s_goal = np.minimum(np.minimum(self._vmax, np.sqrt(aT2 * aT2 + 2.0 * a * d) - aT2), d / T)
        k = np.divide(s_goal, dg, out=np.zeros_like(dg), where=dg > 0)
        vg = np.empty_like(p)
        vg[:, 0], vg[:, 1] = ex * k, ey * k
        self._watch_progress(p, d)

        vd = vg.copy()
        geo = self._geometry(p) if self._trees else None
        if geo is not None:
            self._budget = np.minimum(np.minimum(geo[4].min(axis=1), self._A_reach), self._box_gap(p))
        else:
            self._budget = self._box_gap(p)
        near = None
        if geo is not None and self._A > 0:
            near = self._tree_push(geo, vg, d, goal, vd, s_goal)
        if self._Ar > 0 and self.n > 1:
            self._robot_push(p, vd.copy(), vd)
        if near is not None:
            self._brake(vd, near)
        # The same braking limit toward the box edges.
        sq = np.sqrt(a * np.maximum(p - self._lo, 0.0))
        np.maximum(vd, -sq, out=vd)
        sq = np.sqrt(a * np.maximum(self._hi - p, 0.0))
        np.minimum(vd, sq, out=vd)
        _scale_to(vd, s_goal)
        self._vd = vd

    def _control_compiled(self, kern: Callable[..., tuple], p: np.ndarray, goal: np.ndarray) -> None:
        """:meth:`_control` from the goal on, through the compiled twin ``motion_control``
        (the same operations); a robot that stalls is handled by :meth:`_react` between its
        two phases."""
        if self._Ar > 0 and self.n > BRUTE_FORCE_ROBOTS:
            pairs = np.ascontiguousarray(cKDTree(p).query_pairs(2.0 * self.radius + self._Ar, output_type="ndarray"),
                                         dtype=np.int64).reshape(-1, 2)
        else:
            pairs = self._no_pairs
        g = self.grid
        vg, d, s_goal = self._work
        phase = 0
        while True:
            on_path = self.following_path if self._paths else self._no_path
            status, stuck, vd, budget = kern(
                phase, p, goal, self._beyond, self._par, self._best, self._stuck_for, self._stalls,
                self._commit_label, self._commit_side, on_path, bool(self._paths), vg, d, s_goal, g._table, g._inv,
                g._nx, g._ny, self._cx, self._cy, self._rr, self._labels, self._n_labels, self._trees, pairs,
                self._pairs is not None)
            if status == 0:
                break
            self._react(p, stuck)  # plans paths, turns robots: then the rest of the controller
            phase = 1
        self._vd = vd
        self._budget = budget

    def _box_gap(self, p: np.ndarray) -> np.ndarray:
        return np.minimum((p - self._lo).min(axis=1), (self._hi - p).min(axis=1))

    def _brake(self, vd: np.ndarray, near: tuple) -> None:
        """Braking feasibility: approach every near tree no faster than ``sqrt(a_max * gap)``,
        so that the acceleration-limited command can still stop before touching it.

        A robot with one binding tree gets the excess approach speed removed along that
        tree's normal. A robot with several (heading into the throat between two trees)
        gets three Gauss-Seidel sweeps over them; what is left over is a contact that the
        projection of :meth:`_settle` resolves.
        """
        rows, nx, ny, gap = near
        lim = np.sqrt(self._amax * np.maximum(gap, 0.0))
        vn = vd[rows, 0] * nx + vd[rows, 1] * ny
        x = -vn - lim
        act = np.nonzero(x > 0)[0]
        if act.size == 0:
            return
        r = rows[act]
        many = np.bincount(r, minlength=self.n)
        single = many[r] == 1
        rs, xs = r[single], x[act[single]]
        vd[rs, 0] += xs * nx[act[single]]
        vd[rs, 1] += xs * ny[act[single]]
        for i in np.unique(r[~single]).tolist():
            e = np.nonzero(rows == i)[0]
            ex, ey, el = nx[e].tolist(), ny[e].tolist(), lim[e].tolist()
            v0, v1 = float(vd[i, 0]), float(vd[i, 1])
            for _ in range(3):
                for k in range(len(ex)):
                    xk = -(v0 * ex[k] + v1 * ey[k]) - el[k]
                    if xk > 0:
                        v0 += xk * ex[k]
                        v1 += xk * ey[k]
            vd[i, 0], vd[i, 1] = v0, v1

    def _settle(self) -> np.ndarray:
        """After the pymunk step: read positions, resolve contacts with trees and box edges.

        Robot-robot contacts are pymunk's; their effect on the velocities is kept. Each
        robot carries a clearance budget: its smallest gap to a tree or box edge at
        the last check, less the distance it has moved since. Only robots whose budget is
        used up can overlap anything; they are checked, and one that overlaps a tree or left
        the box is moved to the nearest free point (:meth:`_project_out`). The contact is
        perfectly inelastic: the component of the robot's velocity into the obstacle (along
        the correction) is removed.

        Returns:
            ``(n,)`` bool: which robots had a contact this step (with a tree, a box edge or
            another robot).
        """
        raw, vel = self._pull_state()
        prev = self._p
        kern = _jit.kernel("settle_begin")
        if kern is not None:  # the same three steps below, compiled
            bumped, any_bumped, check = kern(raw, vel, self._v, prev, self._budget, self._vmax)
            if any_bumped:
                self._v = vel
        else:
            # pymunk's robot-robot contacts act on the velocities (inelastic: the approach
            # component is removed); those velocities are the robots' state from here on.
            bumped = (vel[:, 0] != self._v[:, 0]) | (vel[:, 1] != self._v[:, 1])
            if bumped.any():
                # A push from behind can hand a robot more than v_max; its drive holds it to v_max.
                _scale_to(vel, np.full(self.n, self._vmax))
                self._v = vel
            self._budget -= np.hypot(raw[:, 0] - prev[:, 0], raw[:, 1] - prev[:, 1])
            check = np.nonzero(self._budget <= 0)[0]
        return self._settle_end(raw, prev, check, bumped)

    def _settle_end(self, raw: np.ndarray, prev: np.ndarray, check: np.ndarray, bumped: np.ndarray) -> np.ndarray:
        """The rest of :meth:`_settle` once the budgets are spent: project the robots
        ``check`` whose budget is used up, the contact update, the step's bookkeeping."""
        moved = np.zeros(self.n, bool)
        p = raw.copy()  # raw stays what pymunk gave: the correction p - raw sets the contact's normal
        if check.size:
            q, mv, bad, gmin = self._project_out(raw[check])
            if bad.any():
                q[bad] = prev[check[bad]]
                self.reverts_total += int(bad.sum())
                gmin[bad] = 0.0
            p[check] = q
            self._budget[check] = np.minimum(gmin, self._box_gap(q))
            idx = check[mv | bad]
            if idx.size:
                moved[idx] = True
                c = p[idx] - raw[idx]
                u = c / np.maximum(np.hypot(c[:, 0], c[:, 1]), 1e-300)[:, None]
                vn = np.minimum((self._v[idx] * u).sum(axis=1), 0.0)
                self._v[idx] -= vn[:, None] * u
                self._vd[idx] -= np.minimum((self._vd[idx] * u).sum(axis=1), 0.0)[:, None] * u
                self._sync_bodies(p, idx)
        self._end_step(p, int(moved.sum()), int(bumped.sum()))
        return moved | bumped

    def _sync_bodies(self, p: np.ndarray, idx: np.ndarray) -> None:
        """Hand the corrected positions and velocities of robots ``idx`` back to pymunk."""
        for i in idx.tolist():
            self.bodies[i].position = (float(p[i, 0]), float(p[i, 1]))
            self.bodies[i].velocity = (float(self._v[i, 0]), float(self._v[i, 1]))

    def _end_step(self, p: np.ndarray, corrections: int, bumps: int) -> None:
        """The step's bookkeeping: new positions, step count, track history, counters."""
        self._p = p
        self._steps += 1
        if self._steps % self._hist_every == 0:
            self._hist[self._hist_count % HISTORY_LENGTH] = p
            self._hist_count += 1
        self.corrections_total += corrections
        self.bumps_total += bumps

    # --- geometry ------------------------------------------------------------------------
    def _geometry(self, p: np.ndarray) -> tuple[np.ndarray, ...]:
        """Candidate trees of discs at ``p``: ``(cand, dx, dy, dist, gap)``, each ``(k, K)``.

        ``(dx, dy)`` points from the tree centre to the disc; ``gap`` is the surface gap
        between disc and tree (negative = overlap).
        """
        cand = self.grid.candidates(p)
        dx = p[:, 0, None] - self._cx[cand]
        dy = p[:, 1, None] - self._cy[cand]
        dist = np.hypot(dx, dy)
        return cand, dx, dy, dist, dist - self._rr[cand]

    def _min_gap(self, p: np.ndarray) -> np.ndarray:
        """``(k,)`` smallest surface gap of discs at ``p`` to their candidate trees
        (``_geometry(p)[4].min(axis=1)``, compiled when the kernels are available)."""
        kern = _jit.kernel("min_disc_gap")
        if kern is None:
            return self._geometry(p)[4].min(axis=1)
        g = self.grid
        return kern(np.ascontiguousarray(p), g._table, g._inv, g._nx, g._ny, self._cx, self._cy, self._rr)

    def _project_out(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Move discs at ``p`` into the box and out of trees, to the nearest free point.

        A first pass moves every overlapping disc out of its deepest tree along the normal,
        to ``rho + r_b +`` :data:`PROJECTION_MARGIN` from its centre; a second puts a disc
        that still overlaps (wedged between two trees) at the nearer intersection of the
        two trees' touching circles; what still overlaps (three trees, a tree and the box
        edge) goes to the exact nearest free point (:meth:`_nearest_free_point`).

        Returns:
            ``(q, moved, bad, gmin)``: new positions, which moved, which still overlap a
            tree (no free point within ``r_b``), and each disc's smallest gap to a tree
            (capped at the avoidance reach).
        """
        bad = np.zeros(len(p), bool)
        kern = _jit.kernel("project_discs") if self._trees else None
        if kern is not None:  # the box and the two attempts of _project_attempts, compiled
            g = self.grid
            q, moved, gmin, rows = kern(np.ascontiguousarray(p), self._lo, self._hi, g._table, g._inv, g._nx,
                                        g._ny, self._cx, self._cy, self._rr, self._A_reach, PROJECTION_MARGIN)
        else:
            q = np.minimum(np.maximum(p, self._lo), self._hi)
            moved = (q[:, 0] != p[:, 0]) | (q[:, 1] != p[:, 1])
            if not self._trees:
                return q, moved, bad, np.full(len(q), self._A_reach)
            gmin = np.minimum(self._min_gap(q), self._A_reach)
            rows = self._project_attempts(q, moved, gmin)
        for i in rows.tolist():
            x = self._nearest_free_point(p[i])
            # A free point much farther than a step's motion means the disc is enclosed:
            # better to go back to the start of the step than to jump.
            if x is None or math.hypot(*(x - p[i])) > self.radius:
                bad[i] = True
            else:
                q[i] = x
                gmin[i] = max(0.0, min(float(self._geometry(x[None])[4].min()), self._A_reach))
        return q, moved, bad, gmin

    def _project_attempts(self, q: np.ndarray, moved: np.ndarray, gmin: np.ndarray) -> np.ndarray:
        """The two projection attempts of :meth:`_project_out` on the discs that overlap a
        tree (``gmin < 0``), in place on ``q``, ``moved`` and ``gmin``. Returns the discs that
        still overlap."""
        rows = np.nonzero(gmin < 0)[0]
        for attempt in range(2):
            if rows.size == 0:
                return rows
            moved[rows] = True
            cand, dx, dy, dist, gap = self._geometry(q[rows])
            r = np.arange(rows.size)
            order = np.argsort(gap, axis=1)
            k = order[:, 0]
            t = cand[r, k]
            scale = (self._rr[t] + PROJECTION_MARGIN) / np.maximum(dist[r, k], 1e-12)
            qq = np.empty((rows.size, 2))
            qq[:, 0] = self._cx[t] + dx[r, k] * scale
            qq[:, 1] = self._cy[t] + dy[r, k] * scale
            if attempt == 1 and cand.shape[1] > 1:
                # Still overlapping after one projection: wedged between two trees. Their
                # touching circles' intersection nearest to the disc is the free corner.
                t2 = cand[r, order[:, 1]]
                c1 = np.stack([self._cx[t], self._cy[t]], axis=1)
                c2 = np.stack([self._cx[t2], self._cy[t2]], axis=1)
                R1, R2 = self._rr[t] + PROJECTION_MARGIN, self._rr[t2] + PROJECTION_MARGIN
                e = c2 - c1
                L = np.maximum(np.hypot(e[:, 0], e[:, 1]), 1e-12)
                ok = (L < R1 + R2) & (L > np.abs(R1 - R2))
                aa = (R1 ** 2 - R2 ** 2 + L ** 2) / (2 * L)
                hh = np.sqrt(np.maximum(R1 ** 2 - aa ** 2, 0.0))
                u = e / L[:, None]
                base = c1 + u * aa[:, None]
                perp = np.stack([-u[:, 1], u[:, 0]], axis=1) * hh[:, None]
                x0 = q[rows]
                ca, cb = base + perp, base - perp
                pick = np.where((np.hypot(*(ca - x0).T) <= np.hypot(*(cb - x0).T))[:, None], ca, cb)
                qq = np.where(ok[:, None], pick, qq)
            q[rows] = np.minimum(np.maximum(qq, self._lo), self._hi)
            gmin[rows] = np.minimum(self._min_gap(q[rows]), self._A_reach)
            rows = rows[gmin[rows] < 0]
        return rows

    def _nearest_free_point(self, x: np.ndarray) -> np.ndarray | None:
        """The free point nearest to ``x`` for one disc: in the box, touching no tree.

        The nearest point of the free set lies on its boundary: the projection onto one
        tree circle or box edge, or a corner where two of them meet. All of these are
        enumerated for the trees near ``x`` and the nearest feasible one is returned
        (``None`` if there is none nearby).
        """
        cand = np.unique(self.grid.candidates(x[None])[0])
        cand = cand[cand != self.grid.sentinel]
        # The answer is within r_b of x (farther is refused), so only trees that reach
        # that far matter.
        cand = cand[np.hypot(self._cx[cand] - x[0], self._cy[cand] - x[1]) < self._rr[cand] + self.radius + 1e-9]
        C = np.stack([self._cx[cand], self._cy[cand]], axis=1)
        R = self._rr[cand] + PROJECTION_MARGIN
        pts = [np.minimum(np.maximum(x, self._lo), self._hi)[None]]
        d = x - C
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
        pts.append(C + d * (R / dist)[:, None])
        if cand.size > 1:  # circle-circle corners
            i, j = np.triu_indices(cand.size, 1)
            e = C[j] - C[i]
            L = np.hypot(e[:, 0], e[:, 1])
            ok = (L < R[i] + R[j]) & (L > np.abs(R[i] - R[j])) & (L > 0)
            i, j, e, L = i[ok], j[ok], e[ok], L[ok]
            a = (R[i] ** 2 - R[j] ** 2 + L ** 2) / (2 * L)
            hgt = np.sqrt(np.maximum(R[i] ** 2 - a ** 2, 0.0))
            u = e / L[:, None]
            base = C[i] + u * a[:, None]
            perp = np.stack([-u[:, 1], u[:, 0]], axis=1) * hgt[:, None]
            pts += [base + perp, base - perp]
        # circle-edge corners (each edge is the line x = c or y = c) and the box corners
        for axis, c in ((0, self._lo[0]), (0, self._hi[0]), (1, self._lo[1]), (1, self._hi[1])):
            off = c - C[:, axis]
            ok = np.abs(off) < R
            hgt = np.sqrt(np.maximum(R[ok] ** 2 - off[ok] ** 2, 0.0))
            for sgn in (1.0, -1.0):
                q = np.empty((int(ok.sum()), 2))
                q[:, axis] = c
                q[:, 1 - axis] = C[ok, 1 - axis] + sgn * hgt
                pts.append(q)
        pts.append(np.array([[self._lo[0], self._lo[1]], [self._lo[0], self._hi[1]],
                             [self._hi[0], self._lo[1]], [self._hi[0], self._hi[1]]]))
        P = np.vstack(pts)
        inside = np.all((P >= self._lo) & (P <= self._hi), axis=1)
        if cand.size:
            gap = np.hypot(P[:, None, 0] - C[None, :, 0], P[:, None, 1] - C[None, :, 1]) - self._rr[cand]
            inside &= gap.min(axis=1) >= 0
        if not inside.any():
            return None
        P = P[inside]
        k = int(np.argmin(np.hypot(P[:, 0] - x[0], P[:, 1] - x[1])))
        return P[k].copy()

    # --- avoidance -----------------------------------------------------------------------
    def _tree_push(self, geo, vg: np.ndarray, d: np.ndarray, goal: np.ndarray, out: np.ndarray,
                   cap: np.ndarray):
        """Add the tree avoidance term for the goal velocities ``vg`` to ``out``, and lower
        the speed ``cap`` of robots that slide closely around a tree.

        For every tree within ``avoidance_range`` (surface gap), the approaching normal
        component of ``vg`` is removed and the same amount added along the tangent, weighted
        by ``w = (1 - gap / avoidance_range)^2``. The trees of one cluster are passed on one
        side: the side on which the cluster, seen from the robot, ends closer to the goal
        direction, or the side the robot committed to for that cluster.

        Returns:
            The near-tree entries ``(rows, nx, ny, gap)`` (for the braking limit), or
            ``None`` when no robot is near a tree.
        """
        cand, dx, dy, dist, gap = geo
        rows, cols = np.nonzero(gap < self._A)
        if rows.size == 0:
            return None
        tree = cand[rows, cols]
        dist = np.maximum(dist[rows, cols], 1e-12)
        gap = gap[rows, cols]
        nx, ny = dx[rows, cols] / dist, dy[rows, cols] / dist
        near = (rows, nx, ny, gap)
        vx, vy = vg[rows, 0], vg[rows, 1]
        vn = vx * nx + vy * ny
        app = np.nonzero(vn < 0)[0]  # only approaching entries are bent
        if app.size == 0:
            return near
        rows, tree, dist, gap, nx, ny, vx, vy, vn = (x[app] for x in (rows, tree, dist, gap, nx, ny, vx, vy, vn))
        w = 1.0 - np.maximum(gap, 0.0) / self._A
        w *= w

        # Angular extent of each tree (grown by r_b) around the goal direction: phi is the
        # angle of the tree centre left of the goal direction, alpha its half-width.
        # The C library's atan2 and asin, element by element: numpy's own (vectorised) loops
        # differ from them in the last bit for a few percent of inputs, and the compiled twin
        # of this method (motion_control) can only call the C library's.
        phi = np.array(list(map(math.atan2, (vy * nx - vx * ny).tolist(), (-vn).tolist())))
        alpha = np.array(list(map(math.asin, np.minimum(self._rr[tree] / dist, 1.0).tolist())))
        key = rows * self._n_labels + self._labels[tree]
        order = np.argsort(key, kind="stable")
        ks = key[order]
        head = np.empty(ks.size, bool)
        head[0] = True
        np.not_equal(ks[1:], ks[:-1], out=head[1:])
        starts = np.nonzero(head)[0]
        lo = np.minimum.reduceat((phi - alpha)[order], starts)
        hi = np.maximum.reduceat((phi + alpha)[order], starts)
        inv = np.empty(ks.size, np.int64)
        inv[order] = np.cumsum(head) - 1
        g_robot, g_label = np.divmod(ks[starts], self._n_labels)
        # side +1 slides along (-ny, nx), counter-clockwise around the tree: the robot turns
        # right. Turning left (toward the upper end ``hi`` of the extent) is side -1.
        side = np.where(hi < -lo, -1.0, 1.0)
        committed = self._commit_label[g_robot] == g_label
        blocked = (lo < 0.0) & (hi > 0.0) & ~committed
        if blocked.any():
            # A robot whose committed cluster is out of view commits to its nearest blocking one.
            seen = np.zeros(self.n, bool)
            seen[g_robot[committed]] = True
            b = np.nonzero(blocked & ~seen[g_robot])[0]
            if b.size:
                gmin = np.minimum.reduceat(gap[order], starts)
                b = b[np.lexsort((gmin[b], g_robot[b]))]
                first = b[np.unique(g_robot[b], return_index=True)[1]]
                self._commit_label[g_robot[first]] = g_label[first]
                self._commit_side[g_robot[first]] = side[first]
                committed = self._commit_label[g_robot] == g_label
        side = np.where(committed, self._commit_side[g_robot], side)[inv]

        # Near its goal (and on a path, whose waypoints already choose the way around) a
        # robot that has not stalled slides to whichever side its goal velocity points to.
        local = (d < LOCAL_RANGE) & (self._stalls == 0)
        if self._paths:
            local[list(self._paths)] = True
        if local.any():
            vt = vy * nx - vx * ny
            side = np.where(local[rows], np.where(vt >= 0, 1.0, -1.0), side)
        # Within avoidance_range of its goal with a clear straight line to it, a robot just
        # goes there (the braking limit still applies): the field would otherwise hold it
        # off a goal in a notch between trees.
        close = d <= self._A
        if close.any():
            m = close[rows]
            if m.any():
                r_m = rows[m]
                ex, ey = goal[r_m, 0] - self._p[r_m, 0], goal[r_m, 1] - self._p[r_m, 1]
                cxr, cyr = -nx[m] * dist[m], -ny[m] * dist[m]  # tree centre relative to the robot
                tt = np.clip((cxr * ex + cyr * ey) / np.maximum(ex * ex + ey * ey, 1e-300), 0.0, 1.0)
                hit = np.hypot(cxr - tt * ex, cyr - tt * ey) < self._rr[tree[m]]
                direct = close.copy()
                direct[r_m[hit]] = False
                w = np.where(direct[rows], 0.0, w)
        push = -w * vn
        out[:, 0] += np.bincount(rows, push * (nx - side * ny), minlength=self.n)
        out[:, 1] += np.bincount(rows, push * (ny + side * nx), minlength=self.n)
        # Sliding around a tree of grown radius rho + r_b at speed s takes a centripetal
        # acceleration s^2 / (rho + r_b): keep it within a_max where the robot is close.
        tight = gap < 0.5 * self._A
        if tight.any():
            np.minimum.at(cap, rows[tight], np.sqrt(self._amax * self._rr[tree[tight]]))
        return near

    def _robot_push(self, p: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
        """Add the robot-robot avoidance term for velocities ``v`` to ``out``."""
        reach = 2.0 * self.radius + self._Ar
        if self.n <= BRUTE_FORCE_ROBOTS:
            i, j = self._pairs
            dx, dy = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1]
            keep = np.nonzero(dx * dx + dy * dy < reach * reach)[0]
            if keep.size == 0:
                return
            i, j = i[keep], j[keep]
        else:
            pairs = cKDTree(p).query_pairs(reach, output_type="ndarray")
            i, j = pairs[:, 0], pairs[:, 1]
        if i.size == 0:
            return
        i, j = np.concatenate([i, j]), np.concatenate([j, i])
        dx, dy = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1]
        dist = np.maximum(np.hypot(dx, dy), 1e-12)
        nx, ny = dx / dist, dy / dist
        w = np.minimum(1.0, 1.0 - (dist - 2.0 * self.radius) / self._Ar)
        w *= w
        # Everyone turns the same way around another robot (counter-clockwise), so two
        # robots meeting head on pass each other instead of dodging into each other.
        push = w * np.maximum(-(v[i, 0] * nx + v[i, 1] * ny), 0.0)
        out[:, 0] += np.bincount(i, push * (nx - ny), minlength=self.n)
        out[:, 1] += np.bincount(i, push * (ny + nx), minlength=self.n)

    # --- getting unstuck -----------------------------------------------------------------
    def _path_goals(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Current goal of every robot (its next waypoint, or its target) and the path
        length beyond it, so that robots brake only for the end of a path."""
        goal = self._targets.copy()
        beyond = np.zeros(self.n)
        for i in sorted(self._paths):
            pts, rest, k = self._paths[i]
            while k < len(pts) - 1 and math.hypot(*(p[i] - pts[k])) < PATH_LOOKAHEAD:
                k += 1
            if k == len(pts) - 1 and math.hypot(*(p[i] - pts[k])) < PATH_LOOKAHEAD:
                del self._paths[i]  # the end is in reach: back to the target itself
                continue
            self._paths[i] = (pts, rest, k)
            goal[i] = pts[k]
            beyond[i] = rest[k] + math.hypot(*(pts[-1] - self._targets[i]))
        return goal, beyond

    def _watch_progress(self, p: np.ndarray, d: np.ndarray) -> None:
        """React to robots that make no progress on their distance to go for a while.

        First stall: plan a grid path (coarse grid, then fine grid, then retracing the
        robot's own recent track and planning from there). A stall on a path drops the
        path and turns the robot to the other side of its committed cluster; so does a
        stall when no path exists.
        """
        # Progress is PROGRESS_STEP, or half the distance still to go when that is less.
        better = d < self._best - np.minimum(PROGRESS_STEP, 0.5 * self._best)
        self._best = np.where(better, d, self._best)
        self._stuck_for = np.where(better, 0.0, self._stuck_for + self._T)
        self._stalls[better] = 0
        patience = NO_PROGRESS_TIME * np.exp2(np.minimum(self._stalls, 3))
        stuck = np.nonzero((self._stuck_for > patience) & (d > ARRIVED))[0]
        if stuck.size == 0:
            return
        self._stuck_for[stuck] = 0.0
        self._stalls[stuck] += 1
        self._react(p, stuck)

    def _react(self, p: np.ndarray, stuck: np.ndarray) -> None:
        """The stalled robots ``stuck`` plan a path, or drop theirs and turn (see
        :meth:`_watch_progress`)."""
        if self._A <= 0 or not self._trees:
            return
        for i in stuck.tolist():
            if i in self._paths:
                del self._paths[i]
                self._commit_side[i] *= -1.0
                continue
            self.replans_total += 1
            path = self._planner_grid().plan(p[i], self._targets[i])
            if path is None:
                path = self._planner_grid(fine=True).plan(p[i], self._targets[i])
            if path is None:
                path = self._backtrack_plan(i, self._planner_grid(fine=True))
            if path is None or len(path) < 2:
                self._commit_side[i] *= -1.0
                continue
            seg = np.hypot(*np.diff(path, axis=0).T)
            rest = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])
            self._paths[i] = (path, rest, 0)
            self._best[i] = np.inf

    def _planner_grid(self, fine: bool = False) -> GridPlanner:
        """The coarse planning grid, or (``fine``) the one that resolves narrow passages."""
        if fine:
            if self._fine_planner is None:
                self._fine_planner = GridPlanner(self.forest, self.radius, margin=0.2 * PASS_MARGIN,
                                                 cell=FINE_PLAN_CELL)
            return self._fine_planner
        if self._planner is None:
            self._planner = GridPlanner(self.forest, self.radius, margin=PASS_MARGIN, cell=PLAN_CELL)
        return self._planner

    def _backtrack_plan(self, i: int, planner: GridPlanner) -> np.ndarray | None:
        """Robot ``i``'s recent track back to a point the planner can start from, then a path."""
        k = min(self._hist_count, HISTORY_LENGTH)
        track = self._hist[(self._hist_count - 1 - np.arange(k)) % HISTORY_LENGTH, i]  # newest first
        for back in (k // 2, k - 1):
            if back < 1:
                continue
            path = planner.plan(track[back], self._targets[i])
            if path is not None:
                return np.vstack([track[:back + 1], path])
        return None
