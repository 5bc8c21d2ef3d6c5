"""Start placement: never inside or touching a tree or another robot; impossible is an error."""

from __future__ import annotations

import numpy as np
import pytest

from rhcast import ConfigError
from rhcast.sim import ForestConfig, RobotConfig, WorldConfig, generate_forest, place_robots


def _gaps(forest, p, rb):
    """Exact smallest robot-tree and robot-robot surface gaps (brute force)."""
    tree = np.inf
    if forest.n_trees:
        tree = (np.hypot(p[:, None, 0] - forest.centers[None, :, 0], p[:, None, 1] - forest.centers[None, :, 1])
                - forest.radii[None, :] - rb).min()
    D = np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(D, np.inf)
    return tree, D.min() - 2 * rb


@pytest.mark.parametrize("placement, extra", [("cluster", {"spread": 6.0}), ("uniform", {})])
def test_placement_never_overlaps_over_many_seeds(placement, extra):
    fc = ForestConfig(width=40.0, height=40.0, density=0.4, radius={"dist": "uniform", "low": 0.2, "high": 0.6})
    rc = RobotConfig(count=25, radius=0.3, clearance=0.05, placement=placement, **extra)
    for seed in range(40):
        f = generate_forest(fc, rng=seed)
        p = place_robots(f, rc, rng=1000 + seed)
        tree_gap, robot_gap = _gaps(f, p, rc.radius)
        assert tree_gap >= rc.clearance and robot_gap >= rc.clearance
        assert np.all((p >= rc.radius) & (p <= 40.0 - rc.radius))
        if placement == "cluster":
            assert np.all(np.hypot(*(p - 20.0).T) <= rc.spread)


def test_placement_is_seeded():
    f = generate_forest(ForestConfig(), rng=0)
    a, b = (place_robots(f, RobotConfig(), rng=4) for _ in range(2))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, place_robots(f, RobotConfig(), rng=5))


def test_given_points_are_checked_against_this_forest():
    f = generate_forest(ForestConfig(density=0.3), rng=0)
    c = f.centers[0]
    pts = [[c[0], c[1]], [10.0, 10.0]]
    with pytest.raises(ConfigError, match=r"robots\.points\.0: .* from a tree"):
        place_robots(f, RobotConfig(count=2, placement="points", points=pts), rng=0)
    empty = generate_forest(ForestConfig(density=0.0), rng=0)
    with pytest.raises(ConfigError, match=r"robots\.points\.1: .* closer than"):
        place_robots(empty, RobotConfig(count=2, placement="points", points=[[5.0, 5.0], [5.3, 5.0]]), rng=0)
    p = place_robots(empty, RobotConfig(count=2, placement="points", points=[[5.0, 5.0], [6.0, 5.0]]), rng=0)
    assert p.tolist() == [[5.0, 5.0], [6.0, 5.0]]


@pytest.mark.parametrize("changes", [
    {"forest": {"density": 3.0, "radius": 0.4}},                      # trees cover the box
    {"robots": {"count": 400, "spread": 3.0}},                         # cluster too small
    {"robots": {"count": 3000, "placement": "uniform", "radius": 0.4}, "forest": {"density": 0.0}},
])
def test_impossible_placement_is_a_config_error_not_a_loop(changes):
    cfg = WorldConfig().updated(changes)
    f = generate_forest(cfg.forest, rng=0)
    with pytest.raises(ConfigError, match="robots.count"):
        place_robots(f, cfg.robots, rng=0)


def test_a_borderline_placement_that_the_estimate_lets_through_still_ends():
    """Where the free-area estimate passes but sampling cannot finish, the attempt budget
    ends it with the same error."""
    cfg = WorldConfig().updated({"robots": {"count": 170, "spread": 5.0, "radius": 0.25, "clearance": 0.0},
                                 "forest": {"density": 0.0}})
    f = generate_forest(cfg.forest, rng=0)
    try:
        p = place_robots(f, cfg.robots, rng=0)
    except ConfigError as exc:
        assert "robots.count" in str(exc)
    else:
        assert _gaps(f, p, 0.25)[1] >= 0
