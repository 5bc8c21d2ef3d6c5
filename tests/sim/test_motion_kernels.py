"""The compiled robot motion (``motion_control``, ``motion_push``, ``motion_settle``,
``project_discs`` in ``rhcast.comms._jit_kernels``) against the numpy reference in
``rhcast.sim.robots``: the same bits at every step, over thickets, stalls and planned paths,
crowds that bump, wedged robots and teams above the brute-force size; and both paths
against the controller's rules computed independently (docs/world.md, "Motion")."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pymunk
import pytest

from rhcast.comms import _jit
from rhcast.sim import World, WorldConfig
from rhcast.sim import robots as robots_mod
from rhcast.sim.config import RobotConfig
from rhcast.sim.forest import Forest
from rhcast.sim.robots import RobotTeam

pytestmark = pytest.mark.skipif(not _jit.jit_available(), reason="numba kernels unavailable")

H = 0.02


@contextlib.contextmanager
def _jit_on(flag: bool):
    _jit.use_jit(flag)
    try:
        yield
    finally:
        _jit.use_jit(True)


def _bits(a) -> bytes:
    a = np.asarray(a)
    return a.dtype.str.encode() + str(a.shape).encode() + a.tobytes()


def _team_state(t: RobotTeam) -> dict:
    """Everything the motion carries from step to step, as bytes (signed zeros count)."""
    s = {k: _bits(getattr(t, k)) for k in (
        "_p", "_v", "_vd", "_budget", "_goal", "_beyond", "_targets", "_best", "_stuck_for", "_stalls",
        "_commit_label", "_commit_side", "_hist")}
    s.update(steps=t._steps, hist_count=t._hist_count, rest=t._rest, corrections=t.corrections_total,
             reverts=t.reverts_total, bumps=t.bumps_total, replans=t.replans_total, rest_steps=t.rest_steps_total,
             paths={i: (_bits(pts), _bits(rest), k) for i, (pts, rest, k) in t._paths.items()})
    return s


def _exact_tree_gap(forest: Forest, p: np.ndarray, rb: float) -> np.ndarray:
    if forest.n_trees == 0:
        return np.full(len(p), np.inf)
    return (np.hypot(p[:, None, 0] - forest.centers[None, :, 0], p[:, None, 1] - forest.centers[None, :, 1])
            - forest.radii[None, :] - rb).min(axis=1)


def _twin(cfg: WorldConfig, seed: int, steps: int, targets, tamper=None) -> dict:
    """Step a compiled and a numpy world side by side; every step the same bits, and the
    motion's guarantees (docs/world.md) hold. Returns what the run exercised."""
    worlds = {True: World(cfg), False: World(cfg)}
    prev = {}
    for flag, w in worlds.items():
        prev[flag] = w.reset(seed=seed)
    rc = cfg.robots
    rb, vmax, amax = rc.radius, rc.max_speed, rc.max_accel
    W, Hh = cfg.forest.width, cfg.forest.height
    seen = {"commits": 0, "paths": 0, "stalls": 0, "fallbacks": 0, "contacts": 0}
    team = worlds[True].team
    for k in range(steps):
        T = targets(k, worlds[True])
        control = team._steps % team._every == 0
        p_before = worlds[True].positions
        infos = {}
        for flag, w in worlds.items():
            with _jit_on(flag):
                if T is not None:
                    w.set_targets(T)
                if tamper is not None:
                    tamper(k, w)
                infos[flag] = w.step()
        a, b = infos[True], infos[False]
        for field in ("positions", "velocities", "contacts"):
            assert _bits(getattr(a, field)) == _bits(getattr(b, field)), (k, field)
        assert _team_state(worlds[True].team) == _team_state(worlds[False].team), k
        # the guarantees, from the forest's own arrays
        assert _exact_tree_gap(worlds[True].forest, a.positions, rb).min() >= -1e-9
        assert np.all((a.positions >= rb - 1e-12) & (a.positions <= np.array([W, Hh]) - rb + 1e-12))
        assert np.all(np.hypot(*a.velocities.T) <= vmax * (1 + 1e-12))
        free = ~np.asarray(a.contacts)
        dv = np.hypot(*(a.velocities - prev[True].velocities).T)
        assert np.all(dv[free] <= amax * H * (1 + 1e-9))
        if control:  # the held command of this step: within v_max, braking toward the box edges
            vd = team._vd
            assert np.all(np.hypot(*vd.T) <= vmax * (1 + 1e-12))
            # a contact removes the command's component into the obstacle after the
            # controller ran, which may turn it toward a box edge: the limit is the controller's
            lo, hi = (p_before - rb)[free], (np.array([W, Hh]) - rb - p_before)[free]
            assert np.all(vd[free] >= -np.sqrt(amax * np.maximum(lo, 0.0)) - 1e-12)
            assert np.all(vd[free] <= np.sqrt(amax * np.maximum(hi, 0.0)) + 1e-12)
        prev = infos
        seen["commits"] += int((team._commit_label >= 0).sum())
        seen["paths"] = max(seen["paths"], len(team._paths))
        seen["stalls"] = max(seen["stalls"], int(team._stalls.max()))
        seen["contacts"] += int(np.asarray(a.contacts).sum())
    seen.update(corrections=team.corrections_total, bumps=team.bumps_total, replans=team.replans_total,
                reverts=team.reverts_total)
    return seen


def _random_targets(every, count, W, Hh, seed):
    rng = np.random.default_rng(seed)

    def targets(k, w):
        return rng.uniform(1.0, [W - 1.0, Hh - 1.0], (count, 2)) if k % every == 0 else None
    return targets


THICKET = {"forest": {"width": 30.0, "height": 30.0, "density": 0.5,
                      "radius": {"dist": "lognormal", "median": 0.25, "sigma": 0.5, "max": 1.2}},
           "robots": {"count": 20, "placement": "uniform"}, "channel": {"range": 1.0}}


@pytest.mark.parametrize("seed", [0, 1])
def test_thickets_give_the_numpy_steps_bit_for_bit(seed):
    # lognormal trees, random targets (some inside thickets): contacts, projections, cluster
    # commitments, robots bumping into each other
    cfg = WorldConfig.from_dict(THICKET)
    seen = _twin(cfg, seed, 700, _random_targets(100, 20, 30.0, 30.0, seed))
    assert seen["corrections"] > 5 and seen["commits"] > 100 and seen["bumps"] > 0


def test_stalled_robots_plan_paths_the_same_way():
    # a dense forest where targets lie behind walls: stalls, grid paths, turns on a path
    cfg = WorldConfig.from_dict({"forest": {"width": 25.0, "height": 25.0, "density": 0.7, "radius": 0.3},
                                 "robots": {"count": 10, "placement": "uniform"}, "channel": {"range": 1.0}})
    rng = np.random.default_rng(2)
    T = rng.uniform(1.0, 24.0, (10, 2))
    seen = _twin(cfg, 2, 1000, lambda k, w: T if k == 0 else None)
    assert seen["replans"] >= 3 and seen["paths"] >= 2 and seen["stalls"] >= 2


def test_a_crowd_meeting_head_on_bumps_the_same_way():
    # a tight cluster sent to the mirror image of itself: robots meet head on, pymunk's
    # contacts change their velocities, robot avoidance bends every command
    cfg = WorldConfig.from_dict({"forest": {"width": 30.0, "height": 30.0, "density": 0.1},
                                 "robots": {"count": 24, "placement": "cluster", "spread": 4.0,
                                            "robot_avoidance_range": 0.1},
                                 "channel": {"range": 1.0}})

    def targets(k, w):
        return 30.0 - w.positions if k % 150 == 0 else None
    seen = _twin(cfg, 2, 450, targets)
    assert seen["bumps"] > 200


@pytest.mark.parametrize("count", [40, 100])
def test_teams_above_the_brute_force_size_give_the_numpy_steps(count):
    # robot pairs from the k-d tree (in its order) instead of the brute-force triangle
    assert count > robots_mod.BRUTE_FORCE_ROBOTS
    cfg = WorldConfig.from_dict({"forest": {"width": 50.0, "height": 50.0, "density": 0.25},
                                 "robots": {"count": count, "placement": "cluster", "spread": 14.0},
                                 "channel": {"range": 1.0}})
    seen = _twin(cfg, 3, 250 if count == 100 else 400, _random_targets(120, count, 50.0, 50.0, count))
    assert seen["bumps"] > 0 and seen["corrections"] > 0


@pytest.mark.parametrize("changes", [
    {"forest": {"density": 0.0}},                                              # no trees at all
    {"robots": {"avoidance_range": 0.0, "robot_avoidance_range": 0.0}},        # robots run into trees
    {"robots": {"radius": 0.15, "max_speed": 3.0, "max_accel": 4.0}, "substeps": 2},
])
def test_switched_off_avoidance_empty_forests_and_fast_robots_give_the_numpy_steps(changes):
    # targets outside the box too: the box clip and the edge braking
    cfg = WorldConfig.from_dict(THICKET).updated(changes)
    rng = np.random.default_rng(4)

    def targets(k, w):
        return rng.uniform(-3.0, 33.0, (20, 2)) if k % 90 == 0 else None
    seen = _twin(cfg, 4, 360, targets)
    assert seen["contacts"] > 0


def _wedges(team: RobotTeam, rng, k: int) -> np.ndarray:
    """``k`` points where neither projection attempt frees a disc (the exact nearest free
    point decides), found with the numpy reference."""
    out = []
    while len(out) < k:
        P = rng.uniform(2.0, [team.forest.width - 2.0, team.forest.height - 2.0], (4000, 2))
        q = np.minimum(np.maximum(P, team._lo), team._hi)
        gmin = np.minimum(team._min_gap(q), team._A_reach)
        with _jit_on(False):
            rest = team._project_attempts(q, np.zeros(len(q), bool), gmin)
        out.extend(P[rest].tolist())
    return np.array(out[:k])


def test_robots_wedged_between_three_trees_take_the_exact_projection_the_same_way(monkeypatch):
    # a robot put (between two steps) where only the exact nearest free point frees it, or
    # nothing near does (the revert): the compiled step hands it to the numpy projection
    cfg = WorldConfig.from_dict(THICKET).updated({"forest": {"density": 0.9}})
    probe = World(cfg)
    probe.reset(seed=5)
    spots = _wedges(probe.team, np.random.default_rng(5), 12)
    calls = {"end": 0}
    settle_end = RobotTeam._settle_end

    def counting(self, *args):
        calls["end"] += _jit.jit_active()
        return settle_end(self, *args)
    monkeypatch.setattr(RobotTeam, "_settle_end", counting)

    def tamper(k, w):
        if k % 25 == 10:
            i = (k // 25) % w.n
            w.team.bodies[i].position = tuple(spots[k // 25])
            w.team._budget[i] = 0.0

    seen = _twin(cfg, 5, 300, _random_targets(100, 20, 30.0, 30.0, 5), tamper)
    assert calls["end"] >= 6  # the compiled step handed the wedged robots over
    assert seen["corrections"] >= 12


def test_projection_of_discs_equals_the_numpy_projection_and_frees_them():
    cfg = WorldConfig.from_dict(THICKET).updated({"forest": {"density": 0.9}})
    w = World(cfg)
    w.reset(seed=6)
    team, f = w.team, w.forest
    rng = np.random.default_rng(6)
    P = np.vstack([rng.uniform(-1.0, 31.0, (3000, 2)), _wedges(team, rng, 40),
                   f.centers[:200] + rng.normal(0.0, 0.2, (200, 2))])
    with _jit_on(True):
        fast = team._project_out(P)
    with _jit_on(False):
        slow = team._project_out(P)
    for x, y in zip(fast, slow):
        assert _bits(x) == _bits(y)
    q, moved, bad, gmin = slow
    ok = ~bad
    assert moved.sum() > 300 and 0 < bad.sum() < moved.sum() / 4
    rb = cfg.robots.radius
    # a disc given up on (bad) has no free point within r_b: sampled on a polar grid
    rad, ang = np.meshgrid(np.linspace(0.0, 0.99 * rb, 34), np.linspace(0.0, 2 * np.pi, 90, endpoint=False))
    ring = np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1).reshape(-1, 2)
    for x in P[bad][:30]:
        S = x + ring
        inside = np.all((S >= rb) & (S <= 30.0 - rb), axis=1)
        assert not np.any(inside & (_exact_tree_gap(f, S, rb) >= 0.0))
    assert _exact_tree_gap(f, q[ok], rb).min() >= 0.0
    assert np.all((q >= rb) & (q <= 30.0 - rb))
    assert np.array_equal(moved, np.any(q != P, axis=1) | bad)
    # a disc inside exactly one tree (nothing else within reach, in the box) goes out along
    # the normal to rho + r_b + margin
    D = np.hypot(P[:, None, 0] - f.centers[None, :, 0], P[:, None, 1] - f.centers[None, :, 1])
    over = D - f.radii[None, :] - rb
    one = ((over < 0).sum(axis=1) == 1) & ((over < 2 * rb).sum(axis=1) == 1) & np.all((P > 1.0) & (P < 29.0), axis=1)
    assert one.sum() > 50
    j = over[one].argmin(axis=1)
    c, rr = f.centers[j], f.radii[j] + rb
    expect = c + (P[one] - c) * ((rr + robots_mod.PROJECTION_MARGIN) / D[one, j])[:, None]
    np.testing.assert_allclose(q[one], expect, rtol=0, atol=1e-12)
    # the smallest gap comes back capped at the avoidance reach
    np.testing.assert_allclose(gmin[ok], np.minimum(_exact_tree_gap(f, q[ok], rb), team._A_reach), atol=1e-12)


# --- the controller's rules, computed independently -------------------------------------

def _team(trees, radii, points, **robots) -> RobotTeam:
    forest = Forest(width=40.0, height=40.0, centers=np.array(trees, float).reshape(-1, 2),
                    radii=np.array(radii, float))
    space = pymunk.Space()
    forest.add_to_space(space)
    rc = RobotConfig.from_dict({"count": len(points), "placement": "points", "points": [list(p) for p in points],
                                **robots})
    return RobotTeam(space, forest, rc, points, h=H)


def _goal_speed(d, vmax, a, T):
    return min(vmax, math.sqrt((a * T / 2) ** 2 + 2 * a * d) - a * T / 2, d / T)


def _expected_command(p, goal, c, rho, rb, vmax, a, A, T, side_committed=None):
    """The command of docs/world.md for one robot near one tree, far from the box edges."""
    p, goal, c = (np.asarray(x, float) for x in (p, goal, c))
    e = goal - p
    d = math.hypot(*e)
    s = _goal_speed(d, vmax, a, T)
    vg = e / d * s
    rel = p - c
    dist = math.hypot(*rel)
    gap = dist - rho - rb
    n = rel / dist
    t = np.array([-n[1], n[0]])
    vd = vg.copy()
    cap = s
    side = None
    blocked = False
    if gap < A and vg @ n < 0:
        # the tree's angular extent left of the goal direction
        phi = math.atan2(vg[0] * (-n[1]) - vg[1] * (-n[0]), vg @ -n)
        half = math.asin(min((rho + rb) / dist, 1.0))
        lo, hi = phi - half, phi + half
        side = -1.0 if hi < -lo else 1.0
        blocked = lo < 0.0 < hi
        extent_side = side
        if side_committed is not None:
            side = side_committed
        if d < robots_mod.LOCAL_RANGE:
            side = 1.0 if vg @ t >= 0 else -1.0
        w = (1 - max(gap, 0.0) / A) ** 2
        # a clear straight line to a goal within A: no bending
        u = np.clip(((c - p) @ e) / (e @ e), 0.0, 1.0)
        if d <= A and math.hypot(*(c - p - u * e)) >= rho + rb:
            w = 0.0
        vd = vd + w * -(vg @ n) * (n + side * t)
        if gap < A / 2:
            cap = min(cap, math.sqrt(a * (rho + rb)))
    if gap < A:
        lim = math.sqrt(a * max(gap, 0.0))
        if -(vd @ n) > lim:
            vd = vd + (-(vd @ n) - lim) * n
    sp = math.hypot(*vd)
    if sp > cap:
        vd = vd * (cap / sp)
    return vd, (extent_side if blocked else None)


@pytest.mark.parametrize("flag", [True, False])
@pytest.mark.parametrize("start, goal, vmax", [
    ((8.8, 20.2), (30.0, 20.2), 1.0),    # heading just above a tree's centre
    ((8.8, 19.7), (30.0, 19.9), 1.0),    # just below
    ((9.35, 20.0), (30.0, 20.0), 3.0),   # fast and close: the braking limit binds
    ((9.2, 20.9), (30.0, 20.5), 1.5),    # grazing
    ((8.6, 20.3), (10.5, 20.3), 1.0),    # the goal within LOCAL_RANGE, just past the tree
    ((9.0, 20.8), (9.9, 20.9), 1.0),     # the goal within A with a clear line
    ((11.0, 20.8), (5.0, 19.5), 2.0),    # from the other side
    ((11.6, 21.3), (5.0, 21.3), 1.0),    # beyond the avoidance range: the goal velocity itself
])
def test_the_command_near_one_tree_follows_the_documented_rules(flag, start, goal, vmax):
    c, rho, rb, a, A = (10.0, 20.0), 0.3, 0.25, 1.0, 1.0
    with _jit_on(flag):
        team = _team([c], [rho], [start], max_speed=vmax)
        team.set_targets([goal])
        team.step()
    expect, side = _expected_command(start, goal, c, rho, rb, vmax, a, A, team._T)
    np.testing.assert_allclose(team._vd[0], expect, rtol=0, atol=1e-12)
    # a tree that blocks the goal direction: the robot commits to it and the side on which
    # its extent ends nearer; otherwise no commitment
    if side is None:
        assert team._commit_label[0] == -1
    else:
        assert team._commit_label[0] == 0 and team._commit_side[0] == side
    # the first step moves toward the command by at most a_max h
    assert np.all(np.hypot(*team.velocities.T) <= a * H * (1 + 1e-12))


@pytest.mark.parametrize("flag", [True, False])
def test_two_robots_head_on_turn_the_same_way_by_the_documented_weight(flag):
    # no trees; 0.8 m apart (within 2 r_b + 0.5), each heading for a target beyond the other
    with _jit_on(flag):
        team = _team(np.zeros((0, 2)), [], [(10.0, 20.0), (10.8, 20.0)])
        team.set_targets([(30.0, 20.0), (1.0, 20.0)])
        team.step()
    s0 = _goal_speed(20.0, 1.0, 1.0, team._T)
    s1 = _goal_speed(9.8, 1.0, 1.0, team._T)
    w = (1.0 - (0.8 - 0.5) / 0.5) ** 2
    # counter-clockwise around each other: robot 0 (heading +x) turns to -y, robot 1 to +y
    v0 = np.array([s0, 0.0]) + w * s0 * np.array([-1.0, -1.0])
    v1 = np.array([-s1, 0.0]) + w * s1 * np.array([1.0, 1.0])
    np.testing.assert_allclose(team._vd, [v0, v1], rtol=0, atol=1e-12)


@pytest.mark.parametrize("flag", [True, False])
@pytest.mark.parametrize("offset", [0.15, -0.15])
def test_a_wall_of_two_trees_is_passed_round_its_nearer_end(flag, offset):
    # two trees too close for a robot to pass between are one cluster; a robot in range of
    # both, heading at the wall a little above (below) its middle, commits to the cluster and
    # the side where its extent (the trees within range, seen from the robot) ends nearer to
    # the goal direction, and goes round that end
    trees, radii, rb = [(10.0, 19.6), (10.0, 20.4)], [0.3, 0.3], 0.25
    start, goal = np.array([8.9, 20.0 + offset]), np.array([16.0, 20.0 + offset])
    u = (goal - start) / np.hypot(*(goal - start))
    lo = hi = None
    for c, rho in zip(trees, radii):
        rel = np.array(c) - start
        dist = np.hypot(*rel)
        assert dist - rho - rb < 1.0  # within the avoidance range
        phi = math.atan2(u[0] * rel[1] - u[1] * rel[0], u @ rel)  # left of the goal direction
        half = math.asin((rho + rb) / dist)
        lo = phi - half if lo is None else min(lo, phi - half)
        hi = phi + half if hi is None else max(hi, phi + half)
    assert lo < 0 < hi  # the wall blocks the way
    side = -1.0 if hi < -lo else 1.0  # -1: round the upper end (left of +x)
    assert side == (-1.0 if offset > 0 else 1.0)
    with _jit_on(flag):
        team = _team(trees, radii, [start])
        team.set_targets([goal])
        team.step()
        assert team._commit_label[0] == 0 and team._commit_side[0] == side
        ys = []
        for _ in range(int(20.0 / H)):
            team.step()
            if abs(team.positions[0, 0] - 10.0) < 0.05:
                ys.append(team.positions[0, 1])
    assert ys, "the robot never got past the wall"
    y = np.array(ys)
    assert np.all(y > 20.4) if side < 0 else np.all(y < 19.6)
    assert team._commit_label[0] == 0 and team._commit_side[0] == side  # kept while passing
    assert np.hypot(*(team.positions[0] - goal)) < 1e-3


@pytest.mark.parametrize("flag", [True, False])
def test_the_patience_of_a_blocked_robot_doubles_up_to_32_s(flag):
    # no trees; two robots sent to the same point: the second can never get within 2 r_b of
    # it, so it stalls again and again, after 4, 8, 16, 32, 32 s without progress
    with _jit_on(flag):
        team = _team(np.zeros((0, 2)), [], [(11.0, 20.0), (15.0, 20.0)])
        team.set_targets([(12.0, 20.0), (12.0, 20.0)])
        times, last = [], 0
        for k in range(int(100.0 / H)):
            team.step()
            if team._stalls[1] != last:
                assert team._stalls[1] == last + 1
                last = int(team._stalls[1])
                times.append((k + 1) * H)
    assert team._stalls[0] == 0  # the first one arrived
    gaps = np.diff(times)
    np.testing.assert_allclose(gaps, [8.0, 16.0, 32.0, 32.0], atol=team._T + 1e-9)
    assert 4.0 < times[0] < 10.0


@pytest.mark.parametrize("flag", [True, False])
def test_a_stalled_robot_plans_and_one_stalled_on_its_path_drops_it_and_turns(flag):
    # robots 0 and 1 behind a wall of trees, their targets beyond it; made to stall at the
    # next control step: robot 0 (on a path) drops it and turns to the other side of its
    # cluster, robot 1 (no path) plans one around the wall
    trees = [(10.0, 15.0 + 0.5 * k) for k in range(21)]
    with _jit_on(flag):
        team = _team(trees, [0.3] * len(trees), [(7.0, 19.0), (7.0, 21.0)])
        team.set_targets([(13.0, 19.0), (13.0, 21.0)])
        for _ in range(3 * team._every):
            team.step()
        pts = np.array([[7.0, 19.0], [7.0, 30.0], [13.0, 30.0], [13.0, 19.0]])
        team._paths[0] = (pts, np.array([23.0, 17.0, 11.0, 0.0]), 1)
        side0 = float(team._commit_side[0])
        team._stuck_for[:] = 100.0  # beyond any patience
        best = team._best.copy()
        while True:
            control = team._steps % team._every == 0
            team.step()
            if control:
                break
    assert 0 not in team._paths and team._commit_side[0] == -side0
    assert team._stalls.tolist() == [1, 1] and team.replans_total == 1
    assert 1 in team._paths and team._best[1] == np.inf and team._best[0] == best[0]
    path = team._paths[1][0]
    # the planned path goes round the wall (beyond y = 25.3 + r_b, or below 14.7 - r_b) and
    # every waypoint keeps r_b from every tree
    assert path[:, 1].max() > 25.55 or path[:, 1].min() < 14.45
    assert _exact_tree_gap(team.forest, path, 0.25).min() > 0.0
