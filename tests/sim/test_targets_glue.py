"""``RobotTeam.set_targets`` in one compiled call against the numpy path, bit for bit: the
projected targets and the resets of the robots whose target moved (docs/world.md)."""

from __future__ import annotations

import numpy as np
import pymunk
import pytest

from rhcast.errors import InputError
from rhcast.sim import robots as robots_mod
from rhcast.sim.config import RobotConfig
from rhcast.sim.forest import Forest
from rhcast.sim.robots import RobotTeam
from tests.conftest import float_bits, on_numpy_path


@pytest.fixture(autouse=True)
def _kernels_on(kernels_on):
    """Every test here starts with the kernels on (``kernels_on`` in tests/conftest.py)."""


def _team(seed: int, n: int = 12) -> RobotTeam:
    rng = np.random.default_rng(seed)
    centers = rng.uniform(0.0, 40.0, (60, 2))
    forest = Forest(width=40.0, height=40.0, centers=centers, radii=rng.uniform(0.3, 1.2, 60))
    space = pymunk.Space()
    forest.add_to_space(space)
    # robots on a lattice between the trees (free points of this forest)
    cand = np.array([[x, y] for x in np.arange(2.0, 39.0, 1.5) for y in np.arange(2.0, 39.0, 1.5)])
    free = cand[forest.clearance(cand, 0.3) > 0.5]
    points = free[rng.choice(free.shape[0], n, replace=False)]
    rc = RobotConfig.from_dict({"count": n, "placement": "points", "points": points.tolist(), "radius": 0.3})
    return RobotTeam(space, forest, rc, points, h=0.02)


def _state(team):
    return [team.targets, team._commit_label.copy(), team._stalls.copy(), team._best.copy(),
            team._stuck_for.copy(), np.array(sorted(team._paths))]


def _drive(seed):
    team = _team(seed)
    rng = np.random.default_rng(100 + seed)
    out = []
    for k in range(25):
        # some robots hold a commitment, a stall count, a best distance and a path to reset
        team._commit_label[:] = rng.integers(-1, 3, team.n)
        team._stalls[:] = rng.integers(0, 4, team.n)
        team._best[:] = rng.uniform(0.0, 9.0, team.n)
        team._stuck_for[:] = rng.uniform(0.0, 3.0, team.n)
        team._paths = {int(i): np.zeros((1, 2)) for i in rng.choice(team.n, 3, replace=False)}
        T = team.targets
        step = rng.choice([0.0, 0.3, 0.7, 5.0], (team.n, 1))
        T = T + step * rng.normal(size=(team.n, 2))
        if k % 4 == 0:  # into trees (projected out along the normal) and out of the box
            T[:4] = team.forest.centers[rng.choice(team.forest.n_trees, 4)] + rng.normal(0.0, 0.2, (4, 2))
            T[4] = [-3.0, 50.0]
        team.set_targets(T)
        out += _state(team)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_set_targets_compiled_equals_the_numpy_path(seed):
    fast, slow = _drive(seed), on_numpy_path(_drive, seed)
    assert len(fast) == len(slow)
    for a, b in zip(fast, slow):
        assert a.shape == b.shape
        np.testing.assert_array_equal(float_bits(a), float_bits(b))


def test_set_targets_moves_a_target_out_of_a_tree_and_resets_only_moved_robots():
    team = _team(4)
    c, r = team.forest.centers[0], team.forest.radii[0]
    T = team.targets
    T[0] = c + np.array([0.05, 0.0])  # inside the tree, right of its centre
    T[1] = T[1] + 0.1  # a small move: no reset
    team._commit_label[:] = 2
    team._stalls[:] = 3
    team.set_targets(T)
    got = team.targets
    d = np.hypot(*(got[0] - c))
    if d > r + team.radius - 1e-9:  # moved out along the normal (unless a neighbour tree intervened)
        assert got[0, 0] > c[0]
    assert team._commit_label[0] == -1 and team._stalls[0] == 0
    assert team._commit_label[1] == 2 and team._stalls[1] == 3
    assert robots_mod.PROGRESS_STEP > 0.1 * np.sqrt(2)


def test_set_targets_rejects_non_finite_targets_on_both_paths():
    team = _team(5)
    T = team.targets
    T[3, 1] = np.nan
    with pytest.raises(InputError, match="finite"):
        team.set_targets(T)
    with pytest.raises(InputError, match="finite"):
        on_numpy_path(team.set_targets, T)
