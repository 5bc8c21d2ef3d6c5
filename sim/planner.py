"""A grid path planner through the forest: the motion controller's way out of traps.

The reactive avoidance of :mod:`rhcast.sim.robots` gets around single trees and convex
clusters, but a robot can still stall in the concave pocket of a cluster. A robot that
stops making progress asks this planner for a path: Dijkstra on an 8-connected grid whose
free cells are those where the robot disc keeps ``margin`` from every tree and stays in
the box. The grid covers a window around the start and the goal (grown when the shortest
path may leave it), so a query costs in proportion to the area it concerns.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from rhcast.sim.forest import Forest, NeighbourGrid

__all__ = ["GridPlanner"]

#: Upper bound on the number of cells of one window (the cell grows beyond it).
MAX_CELLS = 250_000
#: Nearest free cells examined when snapping the start.
SNAP_CANDIDATES = 64


class _Window:
    """Free cells and their graph over one rectangle ``[x0, x1] x [y0, y1]``."""

    def __init__(self, planner: GridPlanner, x0: float, y0: float, x1: float, y1: float) -> None:
        cell = max(planner.cell, math.sqrt((x1 - x0) * (y1 - y0) / MAX_CELLS))
        nx = max(1, int(math.ceil((x1 - x0) / cell)))
        ny = max(1, int(math.ceil((y1 - y0) / cell)))
        self.nx, self.ny, self.cell = nx, ny, cell
        self.bounds = (x0, y0, x1, y1)
        xs = x0 + (np.arange(nx) + 0.5) * cell
        ys = y0 + (np.arange(ny) + 0.5) * cell
        pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
        f, rb = planner.forest, planner.robot_radius
        free = np.all((pts >= rb) & (pts <= [f.width - rb, f.height - rb]), axis=1)
        if f.n_trees:
            grid = planner.grid
            for lo in range(0, pts.shape[0], 20_000):  # chunks bound the (k, K) temporaries
                q = pts[lo:lo + 20_000]
                cand = grid.candidates(q)
                gap = (np.hypot(q[:, None, 0] - grid.centers[cand, 0], q[:, None, 1] - grid.centers[cand, 1])
                       - grid.radii[cand])
                free[lo:lo + q.shape[0]] &= gap.min(axis=1) >= rb + planner.margin
        self.pts = pts
        self.free = free
        self.free_idx = np.flatnonzero(free)
        self.free_tree = cKDTree(pts[self.free_idx]) if self.free_idx.size else None
        self.graph = self._build_graph(free.reshape(nx, ny))

    def _build_graph(self, F: np.ndarray) -> sp.csr_matrix:
        nx, ny = F.shape
        ids = np.arange(nx * ny).reshape(nx, ny)
        rows, cols, w = [], [], []

        def sl(d: int, n: int, src: bool) -> slice:
            # cells (k, k + d) for k in range: the source slice and the shifted one
            lo, hi = max(0, -d), n - max(0, d)
            return slice(lo, hi) if src else slice(lo + d, hi + d)

        for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
            a = (sl(dx, nx, True), sl(dy, ny, True))
            b = (sl(dx, nx, False), sl(dy, ny, False))
            ok = F[a] & F[b]
            if dx and dy:  # no corner cutting: both orthogonal neighbours must be free too
                ok &= F[sl(dx, nx, False), sl(dy, ny, True)] & F[sl(dx, nx, True), sl(dy, ny, False)]
            rows.append(ids[a][ok])
            cols.append(ids[b][ok])
            w.append(np.full(int(ok.sum()), self.cell * math.hypot(dx, dy)))
        r, c, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
        return sp.csr_matrix((ww, (r, c)), shape=(nx * ny, nx * ny))

    def contains(self, p: np.ndarray) -> bool:
        x0, y0, x1, y1 = self.bounds
        return x0 <= p[0] <= x1 and y0 <= p[1] <= y1


class GridPlanner:
    """Shortest paths for a disc robot among the trees, on grids over windows of the box.

    Args:
        forest: the trees.
        robot_radius: robot radius ``r_b`` (m).
        margin: clearance (m) that a free cell's centre keeps from every tree beyond ``r_b``.
        cell: grid spacing (m); grown for windows that would need more than
            :data:`MAX_CELLS` cells.
    """

    def __init__(self, forest: Forest, robot_radius: float, *, margin: float = 0.05, cell: float = 0.25) -> None:
        self.forest = forest
        self.robot_radius = float(robot_radius)
        self.margin = float(margin)
        self.cell = float(cell)
        self.grid = NeighbourGrid(forest, self.robot_radius + self.margin + forest.max_radius + 1e-9)
        self.windows_built = 0

    def _window(self, a: np.ndarray, b: np.ndarray, pad: float) -> _Window:
        f = self.forest
        x0, y0 = max(0.0, min(a[0], b[0]) - pad), max(0.0, min(a[1], b[1]) - pad)
        x1, y1 = min(f.width, max(a[0], b[0]) + pad), min(f.height, max(a[1], b[1]) + pad)
        self.windows_built += 1
        return _Window(self, x0, y0, x1, y1)

    def _snap(self, w: _Window, p: np.ndarray, *, visible: bool) -> int | None:
        """The free cell of ``w`` nearest to ``p``; with ``visible``, the nearest that ``p``
        sees along a straight line clear of trees (a cell beyond a wall of trees is no
        start), ``None`` if none of the closest :data:`SNAP_CANDIDATES` is."""
        if w.free_tree is None:
            return None
        k = min(SNAP_CANDIDATES if visible else 1, w.free_idx.size)
        _, ks = w.free_tree.query(p, k=k)
        ks = np.atleast_1d(ks)
        if not visible or self.forest.n_trees == 0:
            return int(w.free_idx[ks[0]])
        cells = w.pts[w.free_idx[ks]]
        f, rb = self.forest, self.robot_radius
        reach = float(np.hypot(*(cells[-1] - p))) + f.max_radius + rb
        near = np.asarray(f.kdtree.query_ball_point(p, reach), dtype=np.int64)
        if near.size == 0:
            return int(w.free_idx[ks[0]])
        c, r = f.centers[near], f.radii[near] + rb
        e = cells - p
        v = c - p
        t = np.clip((v @ e.T) / np.maximum((e * e).sum(axis=1), 1e-300), 0.0, 1.0)  # (trees, cells)
        clear = np.all(np.hypot(v[:, 0:1] - t * e[:, 0], v[:, 1:2] - t * e[:, 1]) >= r[:, None], axis=0)
        return int(w.free_idx[ks[int(np.argmax(clear))]]) if clear.any() else None

    def nearest_free_point(self, points) -> np.ndarray:
        """The free-cell centre nearest to each of ``points`` (``(k, 2)``); the point itself
        where no cell within 3 m is free."""
        q = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = q.copy()
        for i, p in enumerate(q):
            w = self._window(p, p, 3.0)
            j = self._snap(w, p, visible=False)
            if j is not None:
                out[i] = w.pts[j]
        return out

    def plan(self, start, goal) -> np.ndarray | None:
        """A collision-free polyline from ``start`` toward ``goal``.

        The start snaps to the nearest free cell it sees along a clear straight line, the
        goal to its nearest free cell. The window is the bounding box of both, padded by
        ``max(5 m, |goal - start| / 2)``; when the path found (or the lack of one) might be
        an artefact of the window, the search repeats once on the whole box.

        Returns:
            ``(k, 2)`` waypoints from the start cell to ``goal`` (or to the free cell nearest
            to ``goal`` when ``goal`` itself is blocked), or ``None`` if no path exists.
        """
        s, g = np.asarray(start, dtype=np.float64), np.asarray(goal, dtype=np.float64)
        L = float(np.hypot(*(g - s)))
        f = self.forest
        pad = max(5.0, 0.5 * L)
        for whole in (False, True):
            w = self._window(s, g, max(f.width, f.height) if whole else pad)
            a = self._snap(w, s, visible=True)
            b = self._snap(w, g, visible=True)
            if b is None:
                b = self._snap(w, g, visible=False)
            if a is None or b is None:
                return None
            dist, pred = dijkstra(w.graph, directed=False, indices=a, return_predecessors=True)
            x0, y0, x1, y1 = w.bounds
            full = x0 <= 0 and y0 <= 0 and x1 >= f.width and y1 >= f.height
            # Any path longer than the distance to the window edge and back could be beaten
            # by one that leaves the window: then (or when none is found) look at all of it.
            if np.isfinite(dist[b]) and (full or dist[b] <= L + 2 * (pad - 1.0)):
                break
            if full:
                return None
        else:
            return None
        path = [b]
        while path[-1] != a:
            path.append(int(pred[path[-1]]))
        pts = w.pts[np.array(path[::-1])]
        if float(np.hypot(*(w.pts[b] - g))) <= w.cell:
            pts = np.vstack([pts, g])
        return pts
