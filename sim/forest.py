"""The Poisson forest: disc trees in a box, as numpy arrays and as static pymunk circles.

The number of trees is ``Poisson(lambda * W * H)``; given the number, the centres are i.i.d.
uniform in ``[0, W] x [0, H]`` (a homogeneous Poisson point process restricted to the
box) and the radii i.i.d. from :class:`rhcast.sim.config.TreeRadius`. Trees may overlap
each other and the box edge. See ``docs/world.md``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pymunk
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from rhcast import records
from rhcast.comms._validate import as_rng
from rhcast.comms.channel import ROBOT_CATEGORY, TREE_CATEGORY, TREE_FILTER
from rhcast.errors import InputError
from rhcast.sim.config import ForestConfig

__all__ = ["TREE_CATEGORY", "ROBOT_CATEGORY", "Forest", "generate_forest", "NeighbourGrid"]

# TREE_CATEGORY and ROBOT_CATEGORY belong to the channel, whose line-of-sight queries
# filter on them; they are re-exported here for the world's users.


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Forest:
    """A generated forest: ``m`` disc trees in the box ``[0, width] x [0, height]``.

    Attributes:
        width: box width (m).
        height: box height (m).
        centers: ``(m, 2)`` tree centres (m), read-only.
        radii: ``(m,)`` tree radii (m), read-only.
    """

    width: float
    height: float
    centers: np.ndarray
    radii: np.ndarray

    def __post_init__(self) -> None:
        c = np.asarray(self.centers, dtype=np.float64).reshape(-1, 2) if np.size(self.centers) else np.zeros((0, 2))
        r = np.asarray(self.radii, dtype=np.float64).reshape(-1)
        if c.shape[0] != r.shape[0]:
            raise InputError(f"Forest.centers and radii must describe the same trees; got {c.shape[0]} "
                             f"centres and {r.shape[0]} radii")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r)) and np.all(r > 0)):
            raise InputError("Forest.centers must be finite and Forest.radii finite and > 0")
        if not (self.width > 0 and self.height > 0):
            raise InputError(f"Forest.width and height must be > 0; got {self.width} x {self.height}")
        object.__setattr__(self, "width", float(self.width))
        object.__setattr__(self, "height", float(self.height))
        object.__setattr__(self, "centers", _readonly(c))
        object.__setattr__(self, "radii", _readonly(r))

    @property
    def n_trees(self) -> int:
        """Number of trees ``m``."""
        return int(self.radii.size)

    @property
    def max_radius(self) -> float:
        """Largest tree radius (0 when there are no trees)."""
        return float(self.radii.max()) if self.radii.size else 0.0

    @cached_property
    def kdtree(self) -> cKDTree:
        """A ``scipy.spatial.cKDTree`` over the tree centres (built on first use)."""
        return cKDTree(self.centers if self.n_trees else np.zeros((0, 2)))

    def clusters(self, robot_radius: float, margin: float = 0.0) -> np.ndarray:
        """Label trees that a robot of ``robot_radius`` cannot pass between.

        Trees ``j`` and ``k`` are joined when their surface gap
        ``|c_j - c_k| - rho_j - rho_k`` is below ``2 * robot_radius + margin``; clusters are
        the connected components, labelled ``0, 1, ...`` in order of their first tree.

        Returns:
            ``(m,)`` int64 cluster labels.
        """
        m = self.n_trees
        if m == 0:
            return np.zeros(0, dtype=np.int64)
        wall = 2.0 * robot_radius + margin
        pairs = self.kdtree.query_pairs(2.0 * self.max_radius + wall, output_type="ndarray")
        if pairs.size:
            gap = (np.hypot(*(self.centers[pairs[:, 0]] - self.centers[pairs[:, 1]]).T)
                   - self.radii[pairs[:, 0]] - self.radii[pairs[:, 1]])
            pairs = pairs[gap < wall]
        A = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(m, m)) if len(pairs) \
            else sp.coo_matrix((m, m))
        _, labels = connected_components(A, directed=False)
        # connected_components numbers components by their smallest member already; make it explicit.
        _, first = np.unique(labels, return_index=True)
        remap = np.empty(first.size, dtype=np.int64)
        remap[np.argsort(first)] = np.arange(first.size)
        return remap[labels]

    def to_record(self) -> records.Forest:
        """The forest as a :class:`rhcast.records.Forest` (for observers and logs)."""
        return records.Forest(width=self.width, height=self.height, centers=np.array(self.centers),
                              radii=np.array(self.radii))

    @classmethod
    def from_record(cls, rec: records.Forest) -> Forest:
        """Rebuild a forest from its record."""
        return cls(width=rec.width, height=rec.height, centers=rec.centers, radii=rec.radii)

    def add_to_space(self, space: pymunk.Space) -> list[pymunk.Circle]:
        """Add every tree to ``space`` as a static circle on ``space.static_body``.

        The circles carry the channel's ``TREE_FILTER`` (``categories=TREE_CATEGORY``, which
        its line-of-sight queries see), no friction and no elasticity.

        Returns:
            The shapes, in tree order.
        """
        body = space.static_body
        flt = TREE_FILTER
        shapes = []
        for (x, y), r in zip(self.centers.tolist(), self.radii.tolist()):
            s = pymunk.Circle(body, r, (x, y))
            s.filter = flt
            s.friction = 0.0
            s.elasticity = 0.0
            shapes.append(s)
        if shapes:
            space.add(*shapes)
        return shapes

    def clearance(self, points, radius: float = 0.0) -> np.ndarray:
        """Gap between discs of ``radius`` at ``points`` and the nearest tree surface.

        ``min_j |p - c_j| - rho_j - radius`` for every point (``inf`` without trees); negative
        means the disc overlaps a tree.

        Args:
            points: ``(k, 2)`` disc centres (m).
            radius: disc radius (m, >= 0).

        Returns:
            ``(k,)`` gaps (m).
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if self.n_trees == 0 or p.shape[0] == 0:
            return np.full(p.shape[0], np.inf)
        d0, _ = self.kdtree.query(p)
        # The tree with the smallest gap lies within d0 + (rho_max - rho_min) of p.
        reach = d0 + (self.max_radius - float(self.radii.min())) + 1e-12
        lists = self.kdtree.query_ball_point(p, reach)
        lens = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
        idx = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(lens.sum()))
        rows = np.repeat(np.arange(p.shape[0]), lens)
        gap = np.hypot(p[rows, 0] - self.centers[idx, 0], p[rows, 1] - self.centers[idx, 1]) - self.radii[idx]
        starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
        out = np.minimum.reduceat(gap, starts)  # every list holds at least the nearest tree
        return out - radius


def generate_forest(config: ForestConfig, *, rng) -> Forest:
    """Draw a Poisson forest.

    Draw order (part of the reproducibility contract): the number of trees
    ``m ~ Poisson(density * width * height)``, then the ``(m, 2)`` centres uniform in the
    box, then the ``m`` radii.

    Args:
        config: the forest parameters.
        rng: a Generator, int seed or SeedSequence (keyword-only).

    Returns:
        The :class:`Forest`.
    """
    g = as_rng(rng)
    m = int(g.poisson(config.expected_trees))
    centers = g.uniform((0.0, 0.0), (config.width, config.height), size=(m, 2))
    radii = config.radius.sample(g, m)
    return Forest(width=config.width, height=config.height, centers=centers, radii=radii)


class NeighbourGrid:
    """Trees near any point, as fixed-width index arrays (for vectorised per-step queries).

    The box is cut into square cells of side ``reach``; cell ``(a, b)`` lists every tree
    whose centre lies in the 3 x 3 block of cells around it, padded with a sentinel tree at
    infinity. So for any point ``p`` in the box, every tree with ``|p - c_j| <= reach`` is
    among ``candidates(p)``. A per-step lookup is then two integer divisions and a gather,
    which beats a k-d tree query for a hundred points.

    Attributes:
        reach: the guaranteed neighbourhood radius (m).
        centers: ``(m + 1, 2)`` tree centres with the sentinel last (at ``1e12``).
        radii: ``(m + 1,)`` tree radii with the sentinel last (0).
        width: the number of candidate slots per cell ``K``.
    """

    def __init__(self, forest: Forest, reach: float) -> None:
        if not reach > 0:
            raise InputError(f"reach must be > 0; got {reach}")
        self.reach = float(reach)
        self._inv = 1.0 / self.reach
        m = forest.n_trees
        self.sentinel = m
        self.centers = np.vstack([forest.centers, [[1e12, 1e12]]])
        self.radii = np.append(forest.radii, 0.0)
        self._nx = max(1, int(np.ceil(forest.width / self.reach)))
        self._ny = max(1, int(np.ceil(forest.height / self.reach)))
        cell_x = np.clip((forest.centers[:, 0] * self._inv).astype(np.int64), 0, self._nx - 1)
        cell_y = np.clip((forest.centers[:, 1] * self._inv).astype(np.int64), 0, self._ny - 1)
        # Each tree is listed in the 9 cells around its own; stable sort keeps tree order.
        off = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)])
        gx = (cell_x[:, None] + off[None, :, 0]).ravel()
        gy = (cell_y[:, None] + off[None, :, 1]).ravel()
        tree = np.repeat(np.arange(m), 9)
        ok = (gx >= 0) & (gx < self._nx) & (gy >= 0) & (gy < self._ny)
        cell = gx[ok] * self._ny + gy[ok]
        tree = tree[ok]
        order = np.argsort(cell, kind="stable")
        cell, tree = cell[order], tree[order]
        counts = np.bincount(cell, minlength=self._nx * self._ny)
        self.width = max(1, int(counts.max()) if counts.size else 1)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rank = np.arange(cell.size) - starts[cell]
        table = np.full((self._nx * self._ny, self.width), self.sentinel, dtype=np.int64)
        table[cell, rank] = tree
        self._table = table

    def candidates(self, points: np.ndarray) -> np.ndarray:
        """``(k, K)`` tree indices near each of ``points`` (``(k, 2)``, in the box); pad = sentinel."""
        cx = np.minimum(np.maximum((points[:, 0] * self._inv).astype(np.int64), 0), self._nx - 1)
        cy = np.minimum(np.maximum((points[:, 1] * self._inv).astype(np.int64), 0), self._ny - 1)
        return self._table[cx * self._ny + cy]
