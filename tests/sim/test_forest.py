"""The Poisson forest: statistics, seeding, geometry helpers and the pymunk shapes."""

from __future__ import annotations

import numpy as np
import pymunk
import pytest
from scipy import stats

from rhcast import records
from rhcast.sim import ROBOT_CATEGORY, TREE_CATEGORY, Forest, ForestConfig, World, WorldConfig, generate_forest
from rhcast.sim.forest import NeighbourGrid

CFG = ForestConfig(width=20.0, height=10.0, density=0.25, radius=0.3)  # mean 50 trees


def test_tree_count_is_poisson():
    """Mean and variance of the count over 600 seeds within 4 standard errors of lambda W H."""
    counts = np.array([generate_forest(CFG, rng=s).n_trees for s in range(600)], dtype=float)
    mu = CFG.expected_trees
    k = counts.size
    se_mean = np.sqrt(mu / k)
    # Var of the sample variance of a Poisson(mu): (mu + 2 mu^2 (k / (k - 1))) / k ~ (mu + 2 mu^2) / k
    se_var = np.sqrt((mu + 2 * mu ** 2) / k)
    assert abs(counts.mean() - mu) < 4 * se_mean
    assert abs(counts.var(ddof=1) - mu) < 4 * se_var


def test_tree_centres_are_uniform_in_the_box():
    f = generate_forest(ForestConfig(width=30.0, height=12.0, density=2.0, radius=0.1), rng=11)
    assert f.n_trees > 500
    assert np.all((f.centers >= 0) & (f.centers <= [30.0, 12.0]))
    assert stats.kstest(f.centers[:, 0] / 30.0, "uniform").pvalue > 1e-3
    assert stats.kstest(f.centers[:, 1] / 12.0, "uniform").pvalue > 1e-3
    # and independent: a 4 x 4 chi-square on the cell counts
    H, _, _ = np.histogram2d(f.centers[:, 0], f.centers[:, 1], bins=4, range=[[0, 30], [0, 12]])
    assert stats.chisquare(H.ravel()).pvalue > 1e-3


def test_uniform_radii_follow_their_law():
    f = generate_forest(ForestConfig(width=30.0, height=30.0, density=1.0,
                                     radius={"dist": "uniform", "low": 0.1, "high": 0.4}), rng=5)
    assert stats.kstest(f.radii, stats.uniform(0.1, 0.3).cdf).pvalue > 1e-3


def test_same_seed_same_forest_and_different_seed_different_forest():
    a, b, c = (generate_forest(CFG, rng=s) for s in (7, 7, 8))
    assert np.array_equal(a.centers, b.centers) and np.array_equal(a.radii, b.radii)
    assert a.n_trees != c.n_trees or not np.array_equal(a.centers, c.centers)


def test_robot_count_does_not_change_the_forest():
    trees = []
    for n in (1, 5, 30):
        w = World(WorldConfig().updated({"robots": {"count": n, "spread": 10.0}}))
        w.reset(seed=21)
        trees.append(w.forest)
    for f in trees[1:]:
        assert np.array_equal(f.centers, trees[0].centers) and np.array_equal(f.radii, trees[0].radii)


def test_empty_forest():
    f = generate_forest(ForestConfig(density=0.0), rng=0)
    assert f.n_trees == 0 and f.max_radius == 0.0
    assert np.all(np.isinf(f.clearance([[1.0, 1.0]])))
    assert f.clusters(0.25).size == 0


def test_record_round_trip_and_arrays_read_only():
    f = generate_forest(CFG, rng=1)
    rec = f.to_record()
    assert isinstance(rec, records.Forest)
    again = Forest.from_record(records.from_dict(records.Forest, rec.to_dict()))
    assert np.array_equal(again.centers, f.centers) and np.array_equal(again.radii, f.radii)
    with pytest.raises(ValueError):
        f.centers[0, 0] = 1.0


def test_clearance_matches_brute_force():
    f = generate_forest(ForestConfig(width=20.0, height=20.0, density=0.5,
                                     radius={"dist": "uniform", "low": 0.05, "high": 0.8}), rng=2)
    p = np.random.default_rng(0).uniform(0, 20, (300, 2))
    brute = (np.hypot(p[:, None, 0] - f.centers[None, :, 0], p[:, None, 1] - f.centers[None, :, 1])
             - f.radii[None, :]).min(axis=1) - 0.25
    assert np.allclose(f.clearance(p, 0.25), brute, atol=1e-12)


def test_clusters_are_the_components_of_impassable_pairs():
    f = generate_forest(ForestConfig(width=15.0, height=15.0, density=0.6,
                                     radius={"dist": "uniform", "low": 0.1, "high": 0.5}), rng=4)
    rb, margin = 0.25, 0.05
    lab = f.clusters(rb, margin)
    D = np.hypot(*(f.centers[:, None, :] - f.centers[None, :, :]).transpose(2, 0, 1))
    joined = D - f.radii[:, None] - f.radii[None, :] < 2 * rb + margin
    # union-find over the brute-force pairs
    parent = list(range(f.n_trees))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in zip(*np.nonzero(np.triu(joined, 1))):
        parent[find(i)] = find(j)
    roots = np.array([find(i) for i in range(f.n_trees)])
    # same partition: labels equal iff roots equal
    assert np.array_equal(lab[:, None] == lab[None, :], roots[:, None] == roots[None, :])
    assert lab[0] == 0 and np.all(np.diff(np.maximum.accumulate(lab)) <= 1)


def test_neighbour_grid_lists_every_tree_within_reach():
    f = generate_forest(ForestConfig(width=25.0, height=9.0, density=0.8, radius=0.2), rng=6)
    grid = NeighbourGrid(f, 1.3)
    p = np.random.default_rng(1).uniform([0, 0], [25, 9], (500, 2))
    cand = grid.candidates(p)
    for k in range(p.shape[0]):
        near = np.flatnonzero(np.hypot(*(f.centers - p[k]).T) <= 1.3)
        assert set(near) <= set(cand[k].tolist())
    assert np.all(grid.centers[grid.sentinel] > 1e11)


def test_trees_are_static_circles_with_the_tree_category():
    f = generate_forest(CFG, rng=3)
    space = pymunk.Space()
    shapes = f.add_to_space(space)
    assert len(shapes) == f.n_trees == len(space.shapes)
    for s, c, r in zip(shapes, f.centers, f.radii):
        assert s.body is space.static_body and isinstance(s, pymunk.Circle)
        assert s.radius == r and tuple(s.offset) == tuple(c)
        assert s.filter.categories == TREE_CATEGORY
    assert TREE_CATEGORY & ROBOT_CATEGORY == 0
    # a segment query through a tree centre that sees trees only hits it
    c = f.centers[0]
    hit = space.segment_query_first((c[0] - 5, c[1]), (c[0] + 5, c[1]), 0.0, pymunk.ShapeFilter(mask=TREE_CATEGORY))
    assert hit is not None


def test_bad_forest_arrays_are_rejected():
    with pytest.raises(ValueError, match="same trees"):
        Forest(width=1.0, height=1.0, centers=np.zeros((2, 2)), radii=np.ones(3))
    with pytest.raises(ValueError, match="radii finite and > 0"):
        Forest(width=1.0, height=1.0, centers=np.zeros((1, 2)), radii=np.zeros(1))
