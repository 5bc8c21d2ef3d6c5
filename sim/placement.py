"""Start positions of the robots: clear of every tree and of each other, or a clear error.

See ``docs/world.md`` (placement) for the rules.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from rhcast.comms._validate import as_rng
from rhcast.errors import ConfigError
from rhcast.sim.config import RobotConfig
from rhcast.sim.forest import Forest

__all__ = ["place_robots", "PLACEMENT_FILL_LIMIT", "PLACEMENT_ATTEMPTS_PER_ROBOT"]

#: Fraction of the free area that random placement may fill with exclusion discs before
#: the configuration is refused up front (random sequential adsorption jams near 0.547).
PLACEMENT_FILL_LIMIT = 0.5
#: Candidate draws allowed per robot before placement gives up.
PLACEMENT_ATTEMPTS_PER_ROBOT = 500


def _lattice(lo: np.ndarray, hi: np.ndarray, k: int = 96) -> np.ndarray:
    """A deterministic ``k x k`` cell-centred lattice over the rectangle ``[lo, hi]``."""
    xs = lo[0] + (np.arange(k) + 0.5) * (hi[0] - lo[0]) / k
    ys = lo[1] + (np.arange(k) + 0.5) * (hi[1] - lo[1]) / k
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)


def place_robots(forest: Forest, config: RobotConfig, *, rng) -> np.ndarray:
    """Start positions: no robot inside or within ``clearance`` of a tree or another robot.

    Candidates are drawn from the placement region (a disc of radius ``spread`` around
    ``center`` for ``"cluster"``, the box for ``"uniform"``, always inside the box by the
    robot radius) and accepted in draw order when they keep the clearance (rejection
    sampling). Before drawing, the free area of the region is estimated on a lattice; if
    the robots' exclusion discs would fill more than :data:`PLACEMENT_FILL_LIMIT` of it the
    configuration is refused. Drawing stops after
    :data:`PLACEMENT_ATTEMPTS_PER_ROBOT` candidates per robot.

    Args:
        forest: the trees.
        config: the robots.
        rng: a Generator, int seed or SeedSequence (keyword-only).

    Returns:
        ``(count, 2)`` positions (m).

    Raises:
        ConfigError: the robots cannot be placed (forest too dense, region too small, too
            many robots), or a given point overlaps a tree or another robot.
    """
    g = as_rng(rng)
    n, rb, clr = config.count, config.radius, config.clearance
    sep = 2.0 * rb + clr
    lo = np.array([rb, rb])
    hi = np.array([forest.width - rb, forest.height - rb])

    if config.placement == "points":
        p = np.array(config.points, dtype=np.float64).reshape(n, 2)
        gap = forest.clearance(p, rb)
        bad = np.flatnonzero(gap < clr)
        if bad.size:
            i = int(bad[0])
            raise ConfigError(f"robots.points.{i}: robot at {p[i].tolist()} is {gap[i]:.3g} m from a tree of "
                              f"this forest, less than robots.clearance = {clr}; move it or change the seed")
        if n > 1:
            pairs = cKDTree(p).query_pairs(sep * (1 - 1e-12), output_type="ndarray")
            if pairs.size:
                i, j = (int(v) for v in pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))[0]])
                raise ConfigError(f"robots.points.{j}: robot at {p[j].tolist()} is closer than 2 * radius + "
                                  f"clearance = {sep:.3g} m to robots.points.{i} at {p[i].tolist()}")
        return p

    if config.placement == "cluster":
        center = np.array(config.center if config.center is not None
                          else (forest.width / 2.0, forest.height / 2.0), dtype=np.float64)
        box_lo = np.maximum(lo, center - config.spread)
        box_hi = np.minimum(hi, center + config.spread)
        where = f"the cluster of radius robots.spread = {config.spread} m around {center.tolist()}"
    else:
        center = None
        box_lo, box_hi = lo, hi
        where = f"the {forest.width} x {forest.height} m box"

    # Free area of the region, on a lattice (no randomness used).
    grid = _lattice(box_lo, box_hi)
    inside = np.ones(len(grid), bool) if center is None else np.hypot(*(grid - center).T) <= config.spread
    cell = float(np.prod(box_hi - box_lo)) / len(grid)
    free = inside & (forest.clearance(grid, rb) >= clr)
    free_area = cell * float(free.sum())
    need = n * math.pi * (rb + clr / 2.0) ** 2
    if need > PLACEMENT_FILL_LIMIT * free_area:
        raise ConfigError(
            f"robots.count: {n} robots need about {need:.3g} m^2 of free space (exclusion discs of radius "
            f"radius + clearance / 2), more than {PLACEMENT_FILL_LIMIT:g} x the {free_area:.3g} m^2 that "
            f"the trees leave free in {where}; use fewer or smaller robots, a larger spread or box, or a "
            f"lower forest.density")

    placed = np.empty((n, 2))
    k = 0
    budget = PLACEMENT_ATTEMPTS_PER_ROBOT * n
    drawn = 0
    while k < n and drawn < budget:
        batch = int(min(budget - drawn, max(64, 4 * (n - k))))
        drawn += batch
        if center is None:
            cand = g.uniform(lo, hi, size=(batch, 2))
        else:
            rad = config.spread * np.sqrt(g.random(batch))
            ang = 2.0 * math.pi * g.random(batch)
            cand = center + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
            cand = cand[np.all((cand >= lo) & (cand <= hi), axis=1)]
        cand = cand[forest.clearance(cand, rb) >= clr]
        for q in cand:
            if k and np.min(np.hypot(*(placed[:k] - q).T)) < sep:
                continue
            placed[k] = q
            k += 1
            if k == n:
                break
    if k < n:
        raise ConfigError(f"robots.count: placed only {k} of {n} robots in {where} after {drawn} random "
                          f"candidates; use fewer robots, a larger spread or box, or a lower forest.density")
    return placed
