"""Motion: arrival times, speed and acceleration bounds, no overlap, no tunnelling,
getting around trees, and bit-for-bit determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from rhcast import InputError
from rhcast.sim import World, WorldConfig, arrival_time

H = 0.02  # default physics step


def _empty(n=1, points=((10.0, 10.0),), **robots):
    return WorldConfig.from_dict({
        "forest": {"density": 0.0, "width": 60.0, "height": 40.0},
        "robots": {"count": n, "placement": "points", "points": [list(p) for p in points], **robots},
    })


@pytest.mark.parametrize("vmax, amax", [(1.0, 1.0), (2.0, 0.5), (0.5, 2.0), (3.0, 3.0)])
@pytest.mark.parametrize("D", [0.3, 1.0, 4.0, 25.0])
def test_arrival_in_an_empty_world_follows_the_bang_coast_bang_time(vmax, amax, D):
    """From rest to rest, the fastest motion with |v| <= v and |dv/dt| <= a takes
    T* = 2 sqrt(D / a) (D <= v^2 / a) or D / v + v / a. The robot must not beat it by more
    than one physics step (a discrete step moves with the new velocity), must be within
    1 cm of the target by T* + 2 h, stop on it exactly within T* + 0.25 s (the creep over
    the last millimetre of a command held for 1 / control_hz), and never overshoot by more
    than 1 mm."""
    u = np.array([math.cos(0.4), math.sin(0.4)])
    start = np.array([12.0, 8.0])
    w = World(_empty(points=[start], max_speed=vmax, max_accel=amax))
    w.reset(seed=0)
    w.set_targets([start + D * u])
    T = arrival_time(D, vmax, amax)
    t_near = t_stop = None
    along_max = 0.0
    for _ in range(int((T + 1.0) / H)):
        info = w.step()
        rel = info.positions[0] - start
        along_max = max(along_max, float(rel @ u))
        err = float(np.hypot(*(rel - D * u)))
        if t_near is None and err < 1e-2:
            t_near = info.t
        if t_stop is None and err < 1e-9 and np.all(np.abs(info.velocities[0]) < 1e-9):
            t_stop = info.t
    assert t_near is not None and t_stop is not None
    assert T - H - 1e-9 <= t_stop <= T + 0.25
    assert t_near <= T + 2 * H
    assert along_max <= D + 1e-3


def test_an_empty_world_moves_robots_by_exactly_v_h_and_never_too_fast():
    w = World(_empty(n=3, points=((10.0, 10.0), (30.0, 10.0), (10.0, 30.0)), max_speed=1.5, max_accel=0.8))
    w.reset(seed=0)
    rng = np.random.default_rng(0)
    prev = w.reset(seed=0)
    for k in range(1500):
        if k % 200 == 0:
            w.set_targets(rng.uniform([5, 5], [55, 35], (3, 2)))
        info = w.step()
        assert np.allclose(info.positions - prev.positions, info.velocities * H, atol=1e-12, rtol=0)
        assert np.all(np.hypot(*info.velocities.T) <= 1.5 * (1 + 1e-12))
        assert np.all(np.hypot(*(info.velocities - prev.velocities).T) <= 0.8 * H * (1 + 1e-9))
        prev = info


# The channel is not under test here: a short range keeps its per-step cost negligible.
DENSE = {"forest": {"width": 40.0, "height": 40.0, "density": 0.35,
                    "radius": {"dist": "uniform", "low": 0.15, "high": 0.6}},
         "robots": {"count": 20, "placement": "uniform", "max_speed": 1.2, "max_accel": 1.0},
         "channel": {"range": 1.0}}


def _exact_tree_gap(forest, p, rb):
    return (np.hypot(p[:, None, 0] - forest.centers[None, :, 0], p[:, None, 1] - forest.centers[None, :, 1])
            - forest.radii[None, :] - rb).min(axis=1)


@pytest.mark.parametrize("seed, changes", [
    (0, {}),
    (1, {"robots": {"count": 30, "placement": "cluster", "spread": 8.0}}),
    (2, {"forest": {"density": 0.5, "radius": {"dist": "lognormal", "median": 0.25, "sigma": 0.5, "max": 1.2}}}),
    (3, {"robots": {"radius": 0.15, "max_speed": 3.0, "max_accel": 4.0}}),
    (4, {"robots": {"avoidance_range": 0.0, "robot_avoidance_range": 0.0}}),
])
def test_no_robot_ever_ends_a_step_overlapping_a_tree_and_bounds_hold(seed, changes):
    """Exact geometry from the forest arrays at every step, in dense forests with random
    targets (and with avoidance switched off, where robots run into trees). Speed never
    exceeds v_max; between steps without a contact the velocity changes by <= a_max h."""
    cfg = WorldConfig.from_dict(DENSE).updated(changes)
    rb, vmax, amax = cfg.robots.radius, cfg.robots.max_speed, cfg.robots.max_accel
    w = World(cfg)
    prev = w.reset(seed=seed)
    rng = np.random.default_rng(seed)
    f = w.forest
    for k in range(1200):
        if k % 150 == 0:
            w.set_targets(rng.uniform(0, 40, (cfg.robots.count, 2)))
        info = w.step()
        assert _exact_tree_gap(f, info.positions, rb).min() >= -1e-9
        assert np.all((info.positions >= rb - 1e-12) & (info.positions <= 40.0 - rb + 1e-12))
        assert np.all(np.hypot(*info.velocities.T) <= vmax * (1 + 1e-12))
        free = ~info.contacts
        dv = np.hypot(*(info.velocities - prev.velocities).T)
        assert np.all(dv[free] <= amax * H * (1 + 1e-9))
        prev = info
    assert w.team.reverts_total == 0


@pytest.mark.parametrize("offset", [0.0, 1e-3, 0.05, 0.2])
def test_no_tunnelling_through_a_thin_tree_at_the_top_speed(offset):
    """A robot at the highest speed the config allows at 50 Hz (v h = r_b / 2), avoidance
    off, aimed at a tree of radius 5 cm with its target behind it. Every step's straight
    motion stays farther than rho + r_b - v h from the tree centre, so the robot never
    passes through it (it stops against it, or slides around it when off-centre)."""
    rb = 0.25
    vmax = 0.5 * rb / H
    tree = np.array([20.0, 20.0])
    cfg = WorldConfig.from_dict({
        "forest": {"density": 0.0, "width": 40.0, "height": 40.0},
        "robots": {"count": 1, "radius": rb, "max_speed": vmax, "max_accel": 50.0, "placement": "points",
                   "points": [[5.0, 20.0 + offset]], "avoidance_range": 0.0},
    })
    w = World(cfg)
    w.reset(seed=0)
    # put one thin tree in the world (the config's forest is empty)
    from rhcast.sim.forest import Forest
    from rhcast.sim.robots import RobotTeam
    import pymunk
    forest = Forest(width=40.0, height=40.0, centers=[tree], radii=[0.05])
    space = pymunk.Space()
    forest.add_to_space(space)
    team = RobotTeam(space, forest, cfg.robots, [[5.0, 20.0 + offset]], h=H)
    team.set_targets([[35.0, 20.0 + offset]])
    rr = 0.05 + rb
    p0 = team.positions[0]
    for _ in range(400):
        team.step()
        p1 = team.positions[0]
        e = p1 - p0
        t = np.clip(((tree - p0) @ e) / max(e @ e, 1e-300), 0.0, 1.0)
        assert np.hypot(*(p0 + t * e - tree)) >= rr - vmax * H - 1e-9
        assert np.hypot(*(p1 - tree)) >= rr - 1e-9
        p0 = p1
    if offset == 0.0:
        assert p0[0] < tree[0]  # head on: it stays in front


def test_robots_do_not_pass_through_each_other():
    """Two robots head on, all avoidance off, each with a target beyond the other: they
    stop against each other (pymunk contact), and their order never swaps."""
    cfg = _empty(n=2, points=((10.0, 20.0), (20.0, 20.0)), max_speed=6.0, max_accel=20.0,
                 avoidance_range=0.0, robot_avoidance_range=0.0)
    w = World(cfg)
    w.reset(seed=0)
    w.set_targets([[30.0, 20.0], [0.5, 20.0]])
    closest = np.inf
    for _ in range(300):
        info = w.step()
        a, b = info.positions
        assert a[0] < b[0]
        closest = min(closest, float(np.hypot(*(a - b))))
    assert closest > 2 * 0.25 - 6.0 * H * 2  # they touched, at most two steps' travel deep


def test_robots_pass_each_other_with_avoidance():
    cfg = _empty(n=2, points=((10.0, 20.0), (20.0, 20.0)))
    w = World(cfg)
    w.reset(seed=0)
    w.set_targets([[20.0, 20.0], [10.0, 20.0]])
    for _ in range(int(20 / H)):
        info = w.step()
    assert np.allclose(info.positions, [[20.0, 20.0], [10.0, 20.0]], atol=1e-6)


def _reachable(forest, rb, starts, goals, cell=0.1, margin=0.02):
    """Which goals a disc robot can reach from its start: a flood fill over a fine grid of
    cells whose centre keeps ``margin`` from every tree (fixed radius: the nearest centre
    decides exactly) and from the box edge."""
    W, Hh = forest.width, forest.height
    xs, ys = (np.arange(int(W / cell)) + 0.5) * cell, (np.arange(int(Hh / cell)) + 0.5) * cell
    P = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    d, _ = cKDTree(forest.centers).query(P)
    free = (d >= forest.radii[0] + rb + margin) & np.all((P >= rb + margin) & (P <= [W - rb - margin, Hh - rb - margin]), axis=1)
    lab, _ = ndimage.label(free.reshape(xs.size, ys.size))
    flat = lab.reshape(-1)
    idx = np.flatnonzero(flat > 0)
    tree = cKDTree(P[idx])

    def comp(q):
        dd, k = tree.query(q)
        return np.where(dd < 0.3, flat[idx[k]], -1)

    a, b = comp(np.asarray(starts)), comp(np.asarray(goals))
    return (a == b) & (a > 0)


def test_robots_get_around_trees_in_a_dense_forest():
    """Fixed-radius forest with 38 % of the area out of reach of robot centres (lambda 0.5,
    rho 0.3, r_b 0.25); 20 robots per seed, 5 seeds, each sent 30 m east. Of the targets
    reachable at all (flood fill above) and not contested (no other robot's target within
    a robot diameter), at least 95 % are reached (within 5 cm) within four times the
    empty-world arrival time."""
    reached = total = 0
    for seed in range(5):
        cfg = WorldConfig.from_dict({
            "forest": {"width": 60.0, "height": 40.0, "density": 0.5, "radius": 0.3},
            "robots": {"count": 20, "placement": "cluster", "center": [14.0, 20.0], "spread": 10.0},
            "channel": {"range": 1.0},
        })
        w = World(cfg)
        w.reset(seed=seed)
        start = w.positions
        w.set_targets(start + [30.0, 0.0])
        goals = w.targets
        D = np.hypot(*(goals[:, None, :] - goals[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(D, np.inf)
        ok = _reachable(w.forest, 0.25, start, goals) & (D.min(axis=1) > 0.5)
        for k in range(int(4 * arrival_time(30.0, 1.0, 1.0) / H)):
            info = w.step()
            if k % 50 == 0 and np.all(np.hypot(*(info.positions - goals).T)[ok] < 0.05):
                break
        d = np.hypot(*(info.positions - goals).T)
        reached += int(((d < 0.05) & ok).sum())
        total += int(ok.sum())
    assert total >= 80
    assert reached >= 0.95 * total, f"{reached} of {total} reachable targets reached"


def test_targets_in_trees_or_outside_the_box_are_moved_to_where_a_robot_fits():
    cfg = WorldConfig.from_dict({"forest": {"density": 0.3}, "robots": {"count": 3}})
    w = World(cfg)
    w.reset(seed=1)
    f = w.forest
    w.set_targets([f.centers[0], [-5.0, 70.0], f.centers[1] + [0.01, 0.0]])
    t = w.targets
    assert _exact_tree_gap(f, t, 0.25).min() >= 0.0
    assert np.all((t >= 0.25) & (t <= 50.0 - 0.25))
    with pytest.raises(InputError, match=r"shape \(n, 2\) = \(3, 2\)"):
        w.set_targets(np.zeros((2, 2)))
    with pytest.raises(InputError, match="finite"):
        w.set_targets([[np.nan, 1.0]] * 3)


def _rollout(seed, n_steps=600):
    cfg = WorldConfig.from_dict(DENSE)
    w = World(cfg)
    w.reset(seed=seed)
    rng = np.random.default_rng(99)
    out = []
    for k in range(n_steps):
        if k % 100 == 0:
            w.set_targets(rng.uniform(0, 40, (20, 2)))
        info = w.step()
        out.append((info.positions, info.velocities, info.contacts))
    return out


def test_two_seeded_rollouts_are_identical_bit_for_bit():
    a, b = _rollout(5), _rollout(5)
    for (pa, va, ca), (pb, vb, cb) in zip(a, b):
        assert np.array_equal(pa, pb) and np.array_equal(va, vb) and np.array_equal(ca, cb)
    c = _rollout(6, n_steps=10)
    assert not np.array_equal(c[-1][0], a[9][0])
