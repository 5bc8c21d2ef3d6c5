"""From desired link rates to motion targets (docs/cosim.md, "Mapping rates to motion").

The controller speaks rates (``W[i, j]`` = desired Poisson rate of the transmission
``j -> i``); robots need points to drive to. Two mappings turn the rates of one sample into
targets, and both leave the realised rates to physics and the channel:

- :class:`FormationMapping` (*separation targets*): the rate of a link is a decreasing
  function of the separation, ``expected_rate(d) = beta(d) Pr(LOS at d) 1[d <= R]``, so a
  desired rate is a separation ``d* = separation_for_rate(omega)``. Every robot balances its
  coverage anchor against the separation targets of its links (a weighted least-squares
  problem solved jointly for the team at every sample, :func:`formation_targets`).
- :class:`PatrolMapping` (*visit frequencies*): robots keep home sites out of each other's
  range and raise a link's rate by visiting; a deficit-counter schedule turns contact
  frequencies into trips (see the class docstring for who visits whom, what happens when
  the host is away, and how the robot's time maps onto the controller's budget).

Both implement :class:`MotionMapping`: ``candidates`` (the links the controller may use now and
their per-edge upper bounds), ``plan`` (once per sample, with the decided rates) and
``targets`` (every physics step, cheap). The channel enters only through two callables,
``expected_rate(d)`` and its inverse ``separation_for_rate(omega)``, both vectorised, so the
mappings are tested without a forest.

Coverage helpers: :func:`coverage_anchors` (deterministic spread-out points, Lloyd
relaxation towards a centroidal Voronoi tessellation of the box) and
:func:`coverage_fraction` (share of the box within sensing radius of a robot, on a grid).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable, Protocol, runtime_checkable

import numpy as np
from scipy.spatial import cKDTree

from rhcast.comms import _jit
from rhcast.errors import ConfigError, InputError

__all__ = [
    "MotionMapping", "RateFn", "coverage_anchors", "coverage_fraction", "pair_rates",
    "FormationMapping", "FormationPlan", "formation_targets", "formation_objective",
    "PatrolMapping", "PatrolPlan", "visit_hazard", "SUCCESS_MODELS", "BOUNDS",
]

#: A vectorised map from separations (m) to rates (1/s), or from rates to separations.
RateFn = Callable[[np.ndarray], np.ndarray]

#: Per-edge bounds of :class:`FormationMapping`.
BOUNDS = ("endpoint", "average")

_GL_X, _GL_W = np.polynomial.legendre.leggauss(12)

#: How :class:`PatrolMapping` converts a desired rate into a contact frequency.
SUCCESS_MODELS = ("hazard", "probability")

_PLASTIC = 1.324717957244746025960908854  # root of x^3 = x + 1: the R2 low-discrepancy sequence


def _box(width, height) -> tuple[float, float]:
    try:
        w, h = float(width), float(height)
    except (TypeError, ValueError) as exc:
        raise InputError(f"width and height must be numbers > 0; got {width!r}, {height!r}") from exc
    if not (np.isfinite(w) and np.isfinite(h) and w > 0 and h > 0):
        raise InputError(f"width and height must be finite numbers > 0; got {width!r}, {height!r}")
    return w, h


def _points(p, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(p, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or (n is not None and a.shape[0] != n):
        want = f"({n}, 2)" if n is not None else "(n, 2)"
        raise InputError(f"{name} must be an array of shape {want}; got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be finite")
    return a


# ---------------------------------------------------------------------------------- coverage
def coverage_anchors(n: int, width: float, height: float, *, iterations: int = 80,
                     samples_per_robot: int = 400) -> np.ndarray:
    """``n`` spread-out points over the ``width x height`` box (origin at a corner).

    Lloyd's algorithm on a regular grid of sample points: start from the R2 low-discrepancy
    sequence (deterministic), assign every sample to its nearest point, move each point to
    the mean of its samples, repeat. The fixed point is a centroidal Voronoi tessellation:
    each point sits at the centroid of its own cell, which is what minimises the mean
    squared distance from the box to the nearest robot. The result depends only on ``n``
    and the box (no randomness), and is cached.

    Args:
        n: number of points (>= 1).
        width, height: box size, m.
        iterations: cap on Lloyd iterations (stops earlier once no point moves by more than
            1e-6 of the box size).
        samples_per_robot: density of the sample grid (at least 4000 samples, at most 80000).

    Returns:
        ``(n, 2)`` points strictly inside the box.

    Raises:
        InputError: bad ``n`` or box.
    """
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise InputError(f"n must be an integer >= 1; got {n!r}")
    w, h = _box(width, height)
    return _anchors_cached(int(n), w, h, int(iterations), int(samples_per_robot)).copy()


@lru_cache(maxsize=64)
def _anchors_cached(n: int, w: float, h: float, iterations: int, samples_per_robot: int) -> np.ndarray:
    total = int(np.clip(samples_per_robot * n, 4000, 80000))
    nx = max(2, int(round(math.sqrt(total * w / h))))
    ny = max(2, int(round(total / nx)))
    gx = (np.arange(nx) + 0.5) * (w / nx)
    gy = (np.arange(ny) + 0.5) * (h / ny)
    grid = np.column_stack([np.repeat(gx, ny), np.tile(gy, nx)])
    k = np.arange(1, n + 1)[:, None]
    alpha = np.array([1.0 / _PLASTIC, 1.0 / _PLASTIC**2])
    p = np.mod(0.5 + alpha * k, 1.0) * np.array([w, h])
    tol = 1e-6 * max(w, h)
    for _ in range(iterations):
        # every query is independent, so the owners are the same whatever the threads
        _, owner = cKDTree(p).query(grid, workers=-1)
        counts = np.bincount(owner, minlength=n)
        sx = np.bincount(owner, weights=grid[:, 0], minlength=n)
        sy = np.bincount(owner, weights=grid[:, 1], minlength=n)
        # a point that owns no sample (only possible if n approaches the sample count) stays
        new = np.where(counts[:, None] > 0, np.column_stack([sx, sy]) / np.maximum(counts, 1)[:, None], p)
        moved = float(np.max(np.abs(new - p)))
        p = new
        if moved <= tol:
            break
    p.setflags(write=False)
    return p


def coverage_fraction(positions, width: float, height: float, radius: float, *,
                      resolution: float | None = None) -> float:
    """Fraction of the box within ``radius`` of at least one robot, measured on a grid.

    The box is divided into square-ish cells of side about ``resolution``; a cell counts as
    covered when its centre lies within ``radius`` of a robot. Every robot marks the cells
    of its bounding window in one vectorised pass, so the cost is ``O(n (radius/res)^2)``,
    independent of the box area beyond the grid allocation. The grid error is of order
    ``perimeter(covered) * resolution / area``.

    Args:
        positions: ``(n, 2)`` robot positions, m (robots outside the box cover what they
            reach inside it).
        width, height: box size, m.
        radius: sensing radius, m (>= 0).
        resolution: cell size, m; default ``min(radius, width, height) / 20``.

    Returns:
        Covered fraction in [0, 1].
    """
    w, h = _box(width, height)
    P = _points(positions, "positions")
    if not (np.isfinite(radius) and radius >= 0):
        raise InputError(f"radius must be a finite number >= 0; got {radius!r}")
    if resolution is None:
        resolution = max(min(radius, w, h) / 20.0, 1e-9 * max(w, h))
    if not (np.isfinite(resolution) and resolution > 0):
        raise InputError(f"resolution must be a finite number > 0; got {resolution!r}")
    if P.shape[0] == 0 or radius == 0:
        return 0.0
    nx = max(1, int(round(w / resolution)))
    ny = max(1, int(round(h / resolution)))
    cx, cy = w / nx, h / ny
    kx = int(math.ceil(2 * radius / cx)) + 2
    ky = int(math.ceil(2 * radius / cy)) + 2
    kern = _jit.kernel("coverage_count")
    if kern is not None:  # the same cells, counted in one compiled pass
        return kern(np.ascontiguousarray(P), float(radius), nx, ny, cx, cy, kx, ky) / (nx * ny)
    ix0 = np.floor((P[:, 0] - radius) / cx).astype(np.int64)
    iy0 = np.floor((P[:, 1] - radius) / cy).astype(np.int64)
    ix = ix0[:, None, None] + np.arange(kx)[None, :, None]  # (n, kx, 1)
    iy = iy0[:, None, None] + np.arange(ky)[None, None, :]  # (n, 1, ky)
    dx = (ix + 0.5) * cx - P[:, 0, None, None]
    dy = (iy + 0.5) * cy - P[:, 1, None, None]
    hit = (dx * dx + dy * dy <= radius * radius) & (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    grid = np.zeros((nx, ny), dtype=bool)
    ixb, iyb = np.broadcast_arrays(ix, iy)
    grid[ixb[hit], iyb[hit]] = True
    return float(grid.mean())


# ---------------------------------------------------------------------------------- protocol
@runtime_checkable
class MotionMapping(Protocol):
    """What the co-simulation drives: rates in, motion targets out.

    Call order in a run: ``reset()``; then at every sample ``candidates`` (to build the
    controller's topology), the policy decides, ``plan`` (with the decided rates); at every
    physics step ``targets``; between samples (at the re-plan rate) ``observe`` of the
    elapsed part of the interval and ``replan``; and at the end of each interval
    ``observe`` of its rest.
    """

    def reset(self) -> None:
        """Forget all schedule state (called before each run)."""

    def candidates(self, positions: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Links the controller may use on the coming interval.

        Returns:
            ``(pairs, omega_max)``: ``(L, 2)`` unordered pairs ``i < j`` and ``(L,)`` upper
            bounds on the rate each pair can physically realise within ``dt``.
        """

    def plan(self, t: float, positions: np.ndarray, edges: np.ndarray, omega: np.ndarray,
             dt: float) -> None:
        """Take the decided rates (``edges`` ``(E, 2)`` of ``(i, j)``, rate ``j -> i``)."""

    def observe(self, t0: float, t1: float, edges: np.ndarray, desired: np.ndarray, realised: np.ndarray) -> None:
        """What ``[t0, t1)`` (an interval or part of one) realised on the decision edges (integrals)."""

    def replan(self, t: float, positions: np.ndarray) -> None:
        """Update the targets between samples (after :meth:`observe`)."""

    def targets(self, t: float, positions: np.ndarray) -> tuple[np.ndarray, list[str]]:
        """Target point of every robot now, and what each is doing (free text)."""


def pair_rates(n: int, edges, omega) -> tuple[np.ndarray, np.ndarray]:
    """Collapse directed desired rates to one rate per unordered pair: the larger direction.

    The channel is symmetric (while a link is up both directions complete at ``beta(d)``),
    so a pair must realise the larger of ``omega_ij`` and ``omega_ji``; the other direction
    then gets at least what it asked for.

    Returns:
        ``(pairs, rate)``: ``(L, 2)`` pairs ``i < j`` (sorted) and ``(L,)`` rates.
    """
    E = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    w = np.asarray(omega, dtype=np.float64).reshape(-1)
    if E.shape[0] != w.size:
        raise InputError(f"edges and omega must have the same length; got {E.shape[0]} and {w.size}")
    if E.size == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    pairs, inv = _pair_index(n, E)
    return pairs, _pair_max(inv, w, pairs.shape[0])


def _pair_index(n: int, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The sorted unordered pairs ``(L, 2)`` of the directed edges ``E`` (non-empty) and the
    pair of every edge."""
    kern = _jit.kernel("pair_index")
    if kern is not None:  # the same pairs, sorted in one compiled pass
        return kern(np.ascontiguousarray(E), n)
    lo, hi = np.minimum(E[:, 0], E[:, 1]), np.maximum(E[:, 0], E[:, 1])
    key = lo * n + hi
    uniq, inv = np.unique(key, return_inverse=True)
    return np.column_stack([uniq // n, uniq % n]), np.ascontiguousarray(inv.reshape(-1), dtype=np.int64)


def _pair_max(inv: np.ndarray, w: np.ndarray, L: int) -> np.ndarray:
    """Per pair, the largest of 0 and the values ``w`` of its edges (``np.maximum.at``)."""
    k = _jit.kernel("pair_max")
    if k is not None:
        return k(inv, np.ascontiguousarray(w, dtype=np.float64), L)
    rate = np.zeros(L)
    np.maximum.at(rate, inv, w)
    return rate


# ---------------------------------------------------------------------------------- formation
def formation_objective(P, anchors, pairs, d_star, *, w_anchor: float, w_link: float) -> float:
    """The separation-target objective (docs/cosim.md)::

        F(P) = w_anchor sum_i |p_i - a_i|^2 + w_link sum_(i,j) max(0, |p_i - p_j| - d*_ij)^2

    A link only pulls (the hinge): a pair closer than ``d*`` already realises at least its
    rate, and closer robots cover less, so nothing pushes them apart but their anchors.
    """
    P = np.asarray(P, dtype=np.float64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    F = w_anchor * float(np.sum((P - anchors) ** 2))
    if pairs.size:
        d = np.linalg.norm(P[pairs[:, 0]] - P[pairs[:, 1]], axis=1)
        F += w_link * float(np.sum(np.maximum(0.0, d - d_star) ** 2))
    return F


def formation_targets(anchors, pairs, d_star, *, w_anchor: float = 1.0, w_link: float = 100.0,
                      start=None, max_iter: int = 50, gtol: float = 1e-9) -> np.ndarray:
    """Minimise :func:`formation_objective` over the team's target points.

    The objective is convex (a squared hinge of the convex ``|p_i - p_j|`` plus a strictly
    convex quadratic) and continuously differentiable, with a piecewise smooth gradient, so
    Newton's method with the exact Hessian of the active links and an Armijo backtracking
    line search converges in a handful of iterations (about 8 from a warm start on the
    scenarios). Per active link the Hessian block is
    ``2 w_link (u u^T + r / d (I - u u^T))`` with ``u`` the unit vector between the pair,
    ``d`` its distance and ``r = d - d*`` its excess; the anchors add ``2 w_anchor I``, which
    keeps the matrix positive definite. No box constraint is needed: projecting every
    point onto the convex hull of the anchors shortens every anchor offset and every
    pairwise distance, so the minimiser lies in that hull, inside the box.

    Up to 40 robots (80 unknowns) the Newton system is solved densely (LU); above, where a
    robot has a handful of links, by a sparse Cholesky factor in 2 x 2 blocks (one per robot)
    after a minimum-degree ordering of the pair graph (docs/cosim.md, "Separation targets").

    Args:
        anchors: ``(n, 2)`` anchor points.
        pairs: ``(L, 2)`` linked pairs.
        d_star: ``(L,)`` separation targets, m (finite, >= 0).
        w_anchor, w_link: weights (> 0). With one link between two anchors ``D`` apart, the
            link ends ``(D - d*) / (1 + 2 w_link / w_anchor)`` longer than ``d*``.
        start: initial points (default: the anchors).
        max_iter: iteration cap.
        gtol: stop when the largest gradient component is below ``gtol (1 + w_anchor)``.

    Returns:
        ``(n, 2)`` target points.

    Raises:
        InputError: bad shapes, non-finite points or separation targets, weights not > 0,
            pairs that do not index the anchors.
    """
    A = np.ascontiguousarray(_points(anchors, "anchors"))
    n = A.shape[0]
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    ds = np.ascontiguousarray(np.asarray(d_star, dtype=np.float64).reshape(-1))
    if ds.size != pairs.shape[0]:
        raise InputError(f"d_star must have one entry per pair; got {ds.size} for {pairs.shape[0]} pairs")
    if not (w_anchor > 0 and w_link > 0):
        raise InputError(f"w_anchor and w_link must be > 0; got {w_anchor!r}, {w_link!r}")
    if ds.size and not (np.all(np.isfinite(ds)) and ds.min() >= 0):
        bad = float(ds[~(np.isfinite(ds) & (ds >= 0))][0])
        raise InputError(f"d_star must be finite and >= 0; got {bad!r}")
    if pairs.size and (pairs.min() < 0 or pairs.max() >= n):
        raise InputError(f"pairs must index the {n} anchors (0 .. {n - 1}); got {int(pairs.min())} .. "
                         f"{int(pairs.max())}")
    if pairs.shape[0] == 0:
        return A.copy()
    P = A if start is None else np.ascontiguousarray(_points(start, "start", n))
    return _solve_targets(A, np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1]), ds,
                          float(w_anchor), float(w_link), P, int(max_iter), float(gtol))


def _solve_targets(A, i, j, ds, w_anchor, w_link, start, max_iter=50, gtol=1e-9) -> np.ndarray:
    """:func:`formation_targets` on checked input: contiguous float ``A``, ``start`` ``(n, 2)``
    and ``ds``, contiguous int64 ``i``, ``j`` (at least one pair), float weights."""
    dense = 2 * A.shape[0] <= _DENSE_MAX
    kn = _jit.kernel("formation_newton")
    if kn is not None:  # the loop below, compiled whole (its twin: the same operations)
        out, ok = kn(start, A, i, j, ds, w_anchor, w_link, max_iter, gtol, dense)
        if ok:
            return out
        # a singular system: the loop below raises as numpy does
    return _formation_newton(start.copy(), A, i, j, ds, w_anchor, w_link, max_iter, gtol, dense)


def _formation_newton(P, A, i, j, ds, w_anchor, w_link, max_iter, gtol, dense):
    """The Newton loop of :func:`formation_targets` (numpy; checked inputs, ``P`` a copy)."""
    n = A.shape[0]
    m = 2 * n
    pq_r = np.array([0, 0, 1, 1])
    pq_c = np.array([0, 1, 0, 1])
    eye = np.array([1.0, 0.0, 0.0, 1.0])
    # the objective and the system alone compiled (when the whole loop is not: a numpy
    # without the BLAS symbols the loop kernel binds), the same numbers either way
    kp, ks = _jit.kernel("formation_parts"), _jit.kernel("formation_system")
    elim = None if dense else _block_elimination(n, i, j)

    def parts(P):
        if kp is not None:
            return kp(P, A, i, j, ds, w_anchor, w_link)
        diff = P[i] - P[j]
        d = np.sqrt(np.sum(diff * diff, axis=1))
        r = np.maximum(0.0, d - ds)
        return w_anchor * float(np.sum((P - A) ** 2)) + w_link * float(np.sum(r * r)), diff, d, r

    F, diff, d, r = parts(P)
    for _ in range(max_iter):
        H = None
        if ks is not None:  # the same gradient and Hessian (or triplets) as below, compiled
            g, H, rr, cc, vv = ks(P, A, i, j, diff, d, r, w_anchor, w_link, dense)
            H = H if dense else None
            g = g.reshape(n, 2)
        else:
            g, rr, cc, vv = _formation_system(P, A, i, j, diff, d, r, w_anchor, w_link, n, pq_r, pq_c, eye)
        gv = g.reshape(-1)
        if float(np.max(np.abs(gv))) <= gtol * (1.0 + w_anchor):
            break
        if dense:
            if H is None:
                H = np.bincount(rr * m + cc, weights=vv, minlength=m * m).reshape(m, m)
            step = np.linalg.solve(H, -gv)
        else:
            active = np.flatnonzero(r > 0)
            # after the diagonal, the triplets start with the (i, i) block of every active link
            blk = vv[m:m + 4 * active.size].reshape(-1, 4)
            step = _block_cholesky_solve(n, *elim, i, j, active, blk, 2.0 * w_anchor, -gv)
        step = step.reshape(n, 2)
        slope = float(gv @ step.reshape(-1))
        s = 1.0
        while True:  # Armijo backtracking (the Newton direction descends: H is positive definite)
            Fn, diffn, dn, rn = parts(P + s * step)
            if Fn <= F + 1e-4 * s * slope or s < 1e-8:
                break
            s *= 0.5
        moved = s * float(np.max(np.abs(step)))
        P = P + s * step
        F, diff, d, r = Fn, diffn, dn, rn
        if moved <= 1e-10 * (1.0 + float(np.max(np.abs(A)))):
            break
    return P


def _formation_system(P, A, i, j, diff, d, r, w_anchor, w_link, n, pq_r, pq_c, eye):
    """The gradient ``(n, 2)`` and the Hessian's COO triplets of :func:`formation_targets`
    at ``P`` (numpy; :mod:`rhcast.comms._jit_kernels` has the same computation compiled)."""
    m = 2 * n
    act = r > 0
    g = 2.0 * w_anchor * (P - A)
    rows, cols, vals = [np.arange(m)], [np.arange(m)], [np.full(m, 2.0 * w_anchor)]
    if np.any(act):
        ia, ja, da, ra = i[act], j[act], d[act], r[act]
        u = diff[act] / np.maximum(da, 1e-12)[:, None]  # d|p_i - p_j| / dp_i
        gl = 2.0 * w_link * ra[:, None] * u
        g[:, 0] += np.bincount(ia, gl[:, 0], minlength=n) - np.bincount(ja, gl[:, 0], minlength=n)
        g[:, 1] += np.bincount(ia, gl[:, 1], minlength=n) - np.bincount(ja, gl[:, 1], minlength=n)
        c = (ra / np.maximum(da, 1e-12))[:, None]
        uu = (u[:, :, None] * u[:, None, :]).reshape(-1, 4)
        blk = 2.0 * w_link * ((1.0 - c) * uu + c * eye)  # (La, 4): rows of the 2x2 blocks
        a_blk = np.concatenate([ia, ja, ia, ja])
        b_blk = np.concatenate([ia, ja, ja, ia])
        sgn = np.repeat([1.0, 1.0, -1.0, -1.0], ia.size)
        rows.append((2 * a_blk[:, None] + pq_r).reshape(-1))
        cols.append((2 * b_blk[:, None] + pq_c).reshape(-1))
        vals.append((sgn[:, None] * np.tile(blk, (4, 1))).reshape(-1))
    return g, np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)


#: Largest system (2n unknowns) solved densely by :func:`formation_targets`.
_DENSE_MAX = 80


def _block_elimination(n: int, i: np.ndarray, j: np.ndarray):
    """Minimum-degree elimination order of the pair graph and the block pattern of the factor.

    The robots are eliminated one at a time, always one of smallest degree in the graph
    that remains (the lowest index on ties); eliminating a robot joins its remaining
    neighbours to each other (the fill of the factor). The block column of the robot
    eliminated ``k``-th holds its neighbours at that moment. A pair graph that is close to a
    forest (the scenarios: a few links per robot) gets next to no fill.

    Returns:
        ``(order, pos, colptr, rowpos, link_slot)``: ``order[k]`` the robot eliminated
        ``k``-th, ``pos`` its inverse; block column ``k`` has the rows (positions, ascending)
        ``rowpos[colptr[k]:colptr[k + 1]]``; ``link_slot[q]`` is the block of pair ``q``
        (-1 for a pair of a robot with itself). The same as the compiled
        ``block_elimination``.
    """
    adj = [set() for _ in range(n)]
    for a, b in zip(i.tolist(), j.tolist()):
        if a != b:
            adj[a].add(b)
            adj[b].add(a)
    alive = set(range(n))
    order, struct = [], []
    for _ in range(n):
        v = min(alive, key=lambda u: (len(adj[u]), u))
        nb = sorted(adj[v])
        order.append(v)
        struct.append(nb)
        alive.remove(v)
        for t, a in enumerate(nb):
            adj[a].update(nb[t + 1:])
            for b in nb[t + 1:]:
                adj[b].add(a)
        for a in nb:
            adj[a].discard(v)
        adj[v].clear()
    pos = np.empty(n, dtype=np.int64)
    pos[order] = np.arange(n)
    cols = [sorted(int(pos[u]) for u in nb) for nb in struct]
    colptr = np.zeros(n + 1, dtype=np.int64)
    colptr[1:] = np.cumsum([len(c) for c in cols])
    rowpos = np.array([r for c in cols for r in c], dtype=np.int64)
    slot = {(k, r): colptr[k] + t for k, c in enumerate(cols) for t, r in enumerate(c)}
    link_slot = np.array([-1 if a == b else slot[(min(pos[a], pos[b]), max(pos[a], pos[b]))]
                          for a, b in zip(i.tolist(), j.tolist())], dtype=np.int64)
    return np.array(order, dtype=np.int64), pos, colptr, rowpos, link_slot


def _block_cholesky_solve(n, order, pos, colptr, rowpos, link_slot, i, j, active, blk, c2, rhs) -> np.ndarray:
    """Solve the sparse Newton system by its block Cholesky factor ``L L^T``.

    The matrix is ``c2 I`` plus, for every active link ``q`` with 2 x 2 block ``B``
    (``blk``), ``B`` on the diagonal blocks of both robots and ``-B`` on their off-diagonal
    block. In the order of :func:`_block_elimination`, each robot's diagonal block ``D`` is
    factored as ``[[a, 0], [b, c]]`` (``a = sqrt(D00)``, ``b = D10 / a``,
    ``c = sqrt(D11 - b^2)``), its column blocks are divided by the transpose of that, and
    their products update the blocks of the later robots (right-looking, in elimination
    order); then a forward and a backward block substitution. Scalar loops in this exact
    order: the compiled ``block_cholesky_solve`` performs the same operations.

    Raises:
        numpy.linalg.LinAlgError: a pivot is not positive (impossible for finite input: the
            matrix is at least ``c2 I``).
    """
    order_l, pos_l, ptr, rows, lslot = order.tolist(), pos.tolist(), colptr.tolist(), rowpos.tolist(), link_slot.tolist()
    D = [[c2, 0.0, c2] for _ in range(n)]
    S = [[0.0, 0.0, 0.0, 0.0] for _ in range(len(rows))]
    for q, (b00, b01, b10, b11) in zip(active.tolist(), blk.tolist()):
        for p in (pos_l[int(i[q])], pos_l[int(j[q])]):
            D[p][0] = D[p][0] + b00
            D[p][1] = D[p][1] + b10
            D[p][2] = D[p][2] + b11
        s = lslot[q]
        if s >= 0:
            S[s] = [S[s][0] - b00, S[s][1] - b01, S[s][2] - b10, S[s][3] - b11]
    for k in range(n):
        d0, d1, d2 = D[k]
        if not d0 > 0.0:
            raise np.linalg.LinAlgError("formation_targets: the Newton system is not positive definite")
        a = math.sqrt(d0)
        bq = d1 / a
        e = d2 - bq * bq
        if not e > 0.0:
            raise np.linalg.LinAlgError("formation_targets: the Newton system is not positive definite")
        c = math.sqrt(e)
        D[k] = [a, bq, c]
        lo, hi = ptr[k], ptr[k + 1]
        for s in range(lo, hi):
            x00, x01, x10, x11 = S[s]
            l00 = x00 / a
            l10 = x10 / a
            S[s] = [l00, (x01 - l00 * bq) / c, l10, (x11 - l10 * bq) / c]
        for s2 in range(lo, hi):
            jj = rows[s2]
            mark = {rows[t]: t for t in range(ptr[jj], ptr[jj + 1])}
            m00, m01, m10, m11 = S[s2]
            dj = D[jj]
            D[jj] = [dj[0] - (m00 * m00 + m01 * m01), dj[1] - (m10 * m00 + m11 * m01),
                     dj[2] - (m10 * m10 + m11 * m11)]
            for s1 in range(s2 + 1, hi):
                tt = mark[rows[s1]]
                x00, x01, x10, x11 = S[s1]
                St = S[tt]
                S[tt] = [St[0] - (x00 * m00 + x01 * m01), St[1] - (x00 * m10 + x01 * m11),
                         St[2] - (x10 * m00 + x11 * m01), St[3] - (x10 * m10 + x11 * m11)]
    rhs_l = rhs.tolist()
    y = [[rhs_l[2 * order_l[k]], rhs_l[2 * order_l[k] + 1]] for k in range(n)]
    for k in range(n):
        a, bq, c = D[k]
        y0 = y[k][0] / a
        y1 = (y[k][1] - bq * y0) / c
        y[k] = [y0, y1]
        for s in range(ptr[k], ptr[k + 1]):
            r = rows[s]
            l00, l01, l10, l11 = S[s]
            y[r] = [y[r][0] - (l00 * y0 + l01 * y1), y[r][1] - (l10 * y0 + l11 * y1)]
    x = np.empty(2 * n)
    for k in range(n - 1, -1, -1):
        a, bq, c = D[k]
        z0, z1 = y[k]
        for s in range(ptr[k], ptr[k + 1]):
            r = rows[s]
            l00, l01, l10, l11 = S[s]
            z0 = z0 - (l00 * y[r][0] + l10 * y[r][1])
            z1 = z1 - (l01 * y[r][0] + l11 * y[r][1])
        x1 = z1 / c
        x0 = (z0 - bq * x1) / a
        y[k] = [x0, x1]  # the rows below k are solved: y holds x there
        x[2 * order_l[k]] = x0
        x[2 * order_l[k] + 1] = x1
    return x


def _feedback_gains(g, dsum, rsum, eps: float, k_tau: float, g_max: float) -> np.ndarray:
    """One feedback step of :meth:`FormationMapping.observe` for the asked-for pairs:
    ``clip(g - k tau clip(ln((R + eps) / (D + eps)), -1, 1), 0, g_max)`` per pair, with the
    library ``log`` and Python's ``min``/``max`` (the compiled ``feedback_gains`` does the same)."""
    kern = _jit.kernel("feedback_gains")
    if kern is not None and g.size:
        out, ok = kern(g.astype(np.float64, copy=False), dsum, rsum, eps, k_tau, g_max)
        if ok:
            return out
        # a ratio out of the log's domain: the loop below raises as before
    out = []
    for g0, d_, r_ in zip(g.tolist(), dsum.tolist(), rsum.tolist()):
        e = min(1.0, max(-1.0, math.log((r_ + eps) / (d_ + eps))))
        out.append(min(g_max, max(0.0, g0 - k_tau * e)))
    return np.array(out, dtype=np.float64)


@dataclass(frozen=True)
class FormationPlan:
    """What :class:`FormationMapping` decided at one sample.

    Attributes:
        t: sample time.
        pairs: ``(L, 2)`` pairs that carry a separation target.
        rate: ``(L,)`` desired pair rate (the larger direction, clipped to the achievable
            range).
        d_star: ``(L,)`` separation targets, m.
        targets: ``(n, 2)`` target points.
    """

    t: float
    pairs: np.ndarray = field(repr=False)
    rate: np.ndarray = field(repr=False)
    d_star: np.ndarray = field(repr=False)
    targets: np.ndarray = field(repr=False)


_MODES = ("anchor", "formation")
_NO_SEPARATIONS = np.zeros(0)  # (writeable: the kernel then sees one array type for d_old)

#: Up to this many robots the candidate pairs come from one pass over all pairs (compiled,
#: or numpy); above, from a k-d tree.
_ALL_PAIRS_MAX = 400


def _pairs_within(P: np.ndarray, r: float) -> np.ndarray:
    """The pairs ``i < j`` of the points ``P`` (``(n, 2)``, finite) within distance ``r``,
    sorted: the pairs ``cKDTree(P).query_pairs(r)`` finds (``dx^2 + dy^2 <= r^2``).

    Up to :data:`_ALL_PAIRS_MAX` points one pass over all pairs (the compiled
    ``pairs_within``, or :func:`_pairs_within_numpy`) is cheaper than building a tree.
    """
    n = P.shape[0]
    if n <= _ALL_PAIRS_MAX:
        kern = _jit.kernel("pairs_within")
        if kern is not None:
            return kern(np.ascontiguousarray(P, dtype=np.float64), float(r))
        return _pairs_within_numpy(P, float(r))
    found = cKDTree(P).query_pairs(r, output_type="ndarray").astype(np.int64, copy=False).reshape(-1, 2)
    return found[np.argsort(found[:, 0] * n + found[:, 1])]


def _pairs_within_numpy(P: np.ndarray, r: float) -> np.ndarray:
    """:func:`_pairs_within` by one vectorised pass over all pairs (the twin of the compiled
    ``pairs_within``)."""
    a, b = np.triu_indices(P.shape[0], k=1)  # (i, j) in sorted order
    dx = P[a, 0] - P[b, 0]
    dy = P[a, 1] - P[b, 1]
    hit = dx * dx + dy * dy <= r * r
    return np.column_stack([a[hit], b[hit]]).astype(np.int64).reshape(-1, 2)


class FormationMapping:
    """Separation targets: robots hold their coverage anchors and close in where rates are wanted.

    At each sample the desired rates are collapsed to one rate per pair (:func:`pair_rates`,
    the larger direction). A pair whose rate is at least ``omega_floor`` gets the separation
    target ``d* = separation_for_rate(omega)`` (rates above what ``d_min`` gives are capped
    there; rates below ``expected_rate(R)`` ask for ``d* = R``, staying in range); smaller
    rates are ignored, so a link the controller has switched off does not hold robots
    together. The team's targets minimise :func:`formation_objective`, warm-started from
    the previous sample's targets.

    Candidate links (:meth:`candidates`) are the pairs within the planning range
    ``R + 2 v_max dt``: beyond it no pair can come within ``R`` before the next sample. A
    pair's bound is the rate at the closest separation reachable within ``dt`` when both
    robots close in at full speed, ``omega_max = expected_rate(max(d - 2 v_max dt, d_min))``.

    The inverse is read from a table of ``expected_rate`` on ``table_points`` separations
    in ``[d_min, R]`` (built once; the largest tabulated separation whose rate is at least
    ``omega``, refined by linear interpolation to the next point), accurate to
    ``(R - d_min) / table_points`` in distance, unless an exact ``separation_for_rate`` is
    given; the bounds of :meth:`candidates` interpolate the same table (relative error
    ~1e-6 at 4096 points).

    Args:
        anchors: ``(n, 2)`` coverage anchors (e.g. :func:`coverage_anchors`).
        expected_rate: vectorised ``d -> rate`` (0 beyond ``R``), non-increasing.
        separation_for_rate: optional exact vectorised inverse on
            ``[expected_rate(R), expected_rate(d_min)]`` (default: the table).
        R: communication range, m.
        v_max: robot speed bound, m/s.
        d_min: closest separation a target may ask for (robot discs plus clearance), m.
        w_anchor, w_link: objective weights.
        omega_floor: rates below this (1/s) carry no separation target.
        table_points: size of the inverse table.
        feedback_gain: gain ``k`` of the realised-rate feedback, per second (0 turns it off:
            the pure expected-rate mapping); see :meth:`observe`.
        feedback_max: cap on the log-gain of a pair.
        bound: ``"endpoint"`` (``omega_max`` is the rate at the closest separation reachable
            within ``dt``) or ``"average"`` (the rate averaged over the interval while the
            pair closes at full speed: what the pair can deliver over the interval).
    """

    def __init__(self, anchors, *, expected_rate: RateFn, separation_for_rate: RateFn | None = None, R: float,
                 v_max: float, d_min: float, w_anchor: float = 1.0, w_link: float = 100.0, omega_floor: float = 1e-3,
                 table_points: int = 4096, feedback_gain: float = 0.0, feedback_max: float = 5.0,
                 bound: str = "endpoint"):
        # a read-only copy: targets() hands it out before the first plan
        self.anchors = np.array(_points(anchors, "anchors"), dtype=np.float64, order="C")
        self.anchors.setflags(write=False)
        for name, v in (("R", R), ("v_max", v_max), ("d_min", d_min), ("w_anchor", w_anchor),
                        ("w_link", w_link)):
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0; got {v!r}")
        if d_min >= R:
            raise ConfigError(f"d_min must be below R; got d_min = {d_min!r}, R = {R!r}")
        if not (np.isfinite(omega_floor) and omega_floor >= 0):
            raise ConfigError(f"omega_floor must be a finite number >= 0; got {omega_floor!r}")
        for name, v in (("feedback_gain", feedback_gain), ("feedback_max", feedback_max)):
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0; got {v!r}")
        self.feedback_gain, self.feedback_max = float(feedback_gain), float(feedback_max)
        if bound not in BOUNDS:
            raise ConfigError(f"bound must be one of {', '.join(BOUNDS)}; got {bound!r}")
        self.bound = bound
        self.n = self.anchors.shape[0]
        self.expected_rate = expected_rate
        self.separation_for_rate = separation_for_rate
        self.R, self.v_max, self.d_min = float(R), float(v_max), float(d_min)
        self.w_anchor, self.w_link, self.omega_floor = float(w_anchor), float(w_link), float(omega_floor)
        ends = np.asarray(expected_rate(np.array([self.d_min, self.R])), dtype=np.float64)
        self.rate_max, self.rate_at_R = float(ends[0]), float(ends[1])
        if not (self.rate_max > 0 and self.rate_max >= self.rate_at_R >= 0):
            raise ConfigError(f"expected_rate must be positive and non-increasing on [d_min, R]; got "
                              f"{self.rate_max!r} at d_min and {self.rate_at_R!r} at R")
        self._table_d = np.linspace(self.d_min, self.R, max(int(table_points), 2))
        # a running minimum makes the table non-increasing even if rounding is not
        self._table_w = np.minimum.accumulate(np.asarray(expected_rate(self._table_d), dtype=np.float64))
        self.plan_: FormationPlan | None = None
        self._modes: list[str] = ["anchor"] * self.n
        # the pairs of the last edge list (an interval's plan and observations share one)
        self._edge_pairs: tuple | None = None
        self.reset()

    def reset(self) -> None:
        """Targets go back to the anchors; the feedback forgets every pair."""
        self.plan_ = None
        # the feedback's log-gains, held densely by pair code i n + j (an absent pair: 0)
        self._gain = np.zeros(self.n * self.n)
        self._present = np.zeros(self.n * self.n, dtype=bool)
        self._plan_codes = np.zeros(0, dtype=np.int64)
        self._plan_ij: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def gain(self) -> dict[int, float]:
        """The feedback's log-gain of every pair that holds one, by pair code ``i n + j``
        (``i < j``), ascending; a copy (see :meth:`observe`)."""
        codes = np.flatnonzero(self._present)
        return dict(zip(codes.tolist(), self._gain[codes].tolist()))

    def _asked(self, rate: np.ndarray, codes: np.ndarray) -> np.ndarray:
        """``rate e^g`` with the pairs' gains (``rate`` itself while no pair holds one).

        numpy's ``exp`` (its SIMD loop, whose last bits differ from the C library's on
        some inputs), so the compiled paths take the asked rates from here.
        """
        if not self._present.any():
            return rate
        return rate * np.exp(self._gain[codes])

    def planning_range(self, dt: float) -> float:
        """``R + 2 v_max dt``: pairs farther apart cannot come in range within ``dt``."""
        return self.R + 2.0 * self.v_max * float(dt)

    def candidates(self, positions, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Pairs within the planning range and the rate each can reach within ``dt``."""
        P = _points(positions, "positions", self.n)
        pairs = _pairs_within(P, self.planning_range(dt))
        if pairs.shape[0] == 0:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
        average = self.bound != "endpoint"
        # how much closer the pair gets: by dt (endpoint), by each Gauss-Legendre node s (average)
        closing = (2.0 * self.v_max * (0.5 * float(dt) * (_GL_X + 1.0)) if average
                   else np.array([2.0 * self.v_max * float(dt)]))
        kern = _jit.kernel("formation_bounds")
        if kern is not None:  # the distances and bounds below, compiled
            return pairs, kern(np.ascontiguousarray(P), pairs, closing, self.d_min, self.R, self._table_d,
                               self._table_w, _GL_W, average)
        d = np.linalg.norm(P[pairs[:, 0]] - P[pairs[:, 1]], axis=1)
        if not average:
            reach = np.maximum(d - closing[0], self.d_min)
            return pairs, self._table_rate(reach)
        # mean of the rate along the closing trajectory d(s) = max(d - 2 v s, d_min), s in [0, dt]
        traj = np.maximum(d[:, None] - closing[None, :], self.d_min)
        w = self._table_rate(traj.reshape(-1)).reshape(traj.shape)
        return pairs, 0.5 * (w @ _GL_W)

    def _table_rate(self, d: np.ndarray) -> np.ndarray:
        """``expected_rate`` read from the table (linear interpolation; 0 beyond ``R``)."""
        d = np.asarray(d, dtype=np.float64)
        return np.where(d <= self.R, np.interp(d, self._table_d, self._table_w), 0.0)

    def separations(self, rate) -> np.ndarray:
        """Separation targets for pair rates (capped to ``[d_min, R]``)."""
        w = np.asarray(rate, dtype=np.float64)
        kern = _jit.kernel("table_separations") if self.separation_for_rate is None else None
        if kern is not None:  # the same steps for the table inverse, compiled
            return kern(np.ascontiguousarray(w).reshape(-1), self._table_w, self._table_d, self.rate_at_R,
                        self.rate_max, self.d_min, self.R).reshape(w.shape)
        out = np.full(w.shape, self.R)
        mid = w > self.rate_at_R
        top = w >= self.rate_max
        out[top] = self.d_min
        inner = mid & ~top
        if np.any(inner):
            if self.separation_for_rate is not None:
                d = np.asarray(self.separation_for_rate(w[inner]), dtype=np.float64)
            else:
                d = self._table_inverse(w[inner])
            out[inner] = np.clip(d, self.d_min, self.R)
        return out

    def _table_inverse(self, w: np.ndarray) -> np.ndarray:
        """Largest tabulated-and-interpolated separation whose rate is at least ``w``."""
        tw, td = self._table_w, self._table_d
        # k: last index with tw[k] >= w (tw is non-increasing, so search the negated table)
        k = np.clip(np.searchsorted(-tw, -w, side="right") - 1, 0, td.size - 2)
        w0, w1 = tw[k], tw[k + 1]
        frac = np.where(w0 > w1, (w0 - w) / np.where(w0 > w1, w0 - w1, 1.0), 0.0)
        return td[k] + np.clip(frac, 0.0, 1.0) * (td[k + 1] - td[k])

    def plan(self, t: float, positions, edges, omega, dt: float) -> FormationPlan:
        """Separation targets for the decided rates and the team's new target points."""
        all_pairs, inv, all_codes = self._pairs_of(edges)
        rate = _pair_max(inv, self._values(omega, inv.size, "omega"), all_pairs.shape[0])
        keep = rate >= max(self.omega_floor, 1e-300)
        pairs, rate = all_pairs[keep], rate[keep]
        codes = all_codes[keep]
        asked = self._asked(rate, codes)
        self._plan_codes = codes
        self._plan_ij = (np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1]))
        start = self.plan_.targets if self.plan_ is not None else self.anchors
        d_star, P = self._separations_and_targets(asked, None, start)
        self.plan_ = FormationPlan(t=float(t), pairs=pairs, rate=np.minimum(rate, self.rate_max), d_star=d_star,
                                   targets=P)
        linked = np.zeros(self.n, dtype=bool)
        linked[pairs.reshape(-1)] = True
        self._modes = [_MODES[k] for k in linked.tolist()]
        return self.plan_

    def replan(self, t: float, positions) -> FormationPlan | None:
        """Re-solve the targets for the current rates with the feedback's updated gains.

        Called between samples, after :meth:`observe` of the elapsed part of the interval,
        so a blocked pair closes in without waiting for the next sample.
        """
        p = self.plan_
        if p is None or p.pairs.shape[0] == 0 or not self._present.any():
            return p
        d_star, P = self._separations_and_targets(self._asked(p.rate, self._plan_codes), p.d_star, p.targets)
        if P is None:
            return p
        self.plan_ = FormationPlan(t=p.t, pairs=p.pairs, rate=p.rate, d_star=d_star, targets=P)
        return self.plan_

    def _separations_and_targets(self, asked: np.ndarray, d_old: np.ndarray | None, start: np.ndarray):
        """``(d_star, P)``: the separations of the asked rates and the targets solved from
        ``start`` for the plan's pairs; ``P`` is ``None`` when ``d_star`` equals ``d_old``
        (``np.array_equal``: nothing to re-solve). With the table inverse and the compiled
        Newton loop, one compiled call (``separation_solve``)."""
        kern = _jit.kernel("separation_solve") if self.separation_for_rate is None and self._plan_codes.size else None
        if kern is not None:
            i, j = self._plan_ij
            d_star, P, status = kern(np.ascontiguousarray(asked, dtype=np.float64), self._table_w, self._table_d,
                                     self.rate_at_R, self.rate_max, self.d_min, self.R,
                                     _NO_SEPARATIONS if d_old is None else d_old, start, self.anchors, i, j,
                                     self.w_anchor, self.w_link, 50, 1e-9, 2 * self.n <= _DENSE_MAX)
            if status == 0:
                return d_star, None
            if status == 1:
                P.setflags(write=False)
                return d_star, P
            # a singular system: the numpy loop raises as before
        d_star = self.separations(asked)
        if d_old is not None and np.array_equal(d_star, d_old):
            return d_star, None
        return d_star, self._solve(d_star, start)

    def _solve(self, d_star: np.ndarray, start: np.ndarray) -> np.ndarray:
        """:func:`formation_targets` for the plan's pairs (read-only result: targets() hands
        out the same array until the next solve)."""
        if not self._plan_codes.size:
            P = self.anchors.copy()
        else:
            i, j = self._plan_ij
            P = _solve_targets(self.anchors, i, j, np.ascontiguousarray(d_star, dtype=np.float64), self.w_anchor,
                               self.w_link, start)
        P.setflags(write=False)
        return P

    def _pairs_of(self, edges) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(pairs, inv, codes)`` of an edge list (:func:`pair_rates`'s pairs, the pair of every
        edge, ``i n + j`` of every pair), kept for the next call with the same edges."""
        E = np.ascontiguousarray(edges, dtype=np.int64).reshape(-1, 2)
        key = E.tobytes()  # (an interval passes the same edges several times)
        c = self._edge_pairs
        if c is not None and c[0] == key:
            return c[1], c[2], c[3]
        if E.size == 0:
            pairs, inv = np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
        else:
            pairs, inv = _pair_index(self.n, E)
        codes = pairs[:, 0] * self.n + pairs[:, 1]
        for a in (pairs, inv, codes):
            a.setflags(write=False)
        self._edge_pairs = (key, pairs, inv, codes)
        return pairs, inv, codes

    @staticmethod
    def _values(v, size: int, name: str) -> np.ndarray:
        w = np.ascontiguousarray(v, dtype=np.float64).reshape(-1)
        if w.size != size:
            raise InputError(f"edges and {name} must have the same length; got {size} and {w.size}")
        return w

    def observe(self, t0: float, t1: float, edges, desired, realised) -> None:
        """Realised-rate feedback over ``[t0, t1)`` (a sample interval or a part of one).

        A pair's separation target assumes the *expected* line of sight at that distance;
        in the actual forest the link may be blocked there, and a static pair stays
        blocked. So every pair that is asked for a rate keeps a log-gain ``g`` (0 at first)
        and asks the channel for ``omega e^g``: over each observed span of length ``tau``
        ``g <- clip(g - k tau clip(ln((R + eps) / (D + eps)), -1, 1), 0, feedback_max)``,
        with ``D`` and ``R`` the pair's desired and realised integrals over the span (the
        larger direction) and ``k`` the gain per second, so the target tightens while the
        pair realises less than asked and relaxes back when it realises more. Pairs not
        asked for decay towards 0 (``g <- g / 2`` per call).

        Args:
            t0, t1: the span.
            edges: ``(E, 2)`` the interval's decision edges ``(i, j)``.
            desired, realised: ``(E,)`` their integrals over the span.
        """
        if self.feedback_gain == 0.0:
            return
        pairs, inv, codes = self._pairs_of(edges)
        L = pairs.shape[0]
        desired = self._values(desired, inv.size, "desired")
        realised = self._values(realised, inv.size, "realised")
        tau = max(float(t1) - float(t0), 1e-12)
        eps = 1e-3 * tau * max(self.omega_floor, 1e-6)
        floor_tau, k_tau = self.omega_floor * tau, self.feedback_gain * tau
        kern = _jit.kernel("observe_feedback")
        if kern is not None and kern(inv, desired, realised, codes, L, floor_tau, eps, k_tau, self.feedback_max,
                                     self._gain, self._present):
            return  # the lines below in one compiled pass, in place
        kern = _jit.kernel("observe_sums")
        if kern is not None:  # the three lines below in one compiled pass
            active, d_act, r_act = kern(inv, desired, realised, L, floor_tau)
        else:
            dsum, rsum = _pair_max(inv, desired, L), _pair_max(inv, realised, L)
            active = np.flatnonzero(dsum >= floor_tau)
            d_act, r_act = dsum[active], rsum[active]
        seen = codes[active]
        new = _feedback_gains(self._gain[seen], d_act, r_act, eps, k_tau, self.feedback_max)
        # every other pair that holds a gain decays; below 1e-3 it is dropped (its gain: 0)
        rest = self._present.copy()
        rest[seen] = False
        rest = np.flatnonzero(rest)
        half = self._gain[rest] * 0.5
        drop = half < 1e-3
        self._gain[rest] = np.where(drop, 0.0, half)
        self._present[rest[drop]] = False
        self._gain[seen] = new
        self._present[seen] = True

    def targets(self, t: float, positions) -> tuple[np.ndarray, list[str]]:
        """The last plan's targets (the anchors before the first plan).

        The array is read-only and the same object until the next solve changes the targets,
        so a caller may compare by identity before comparing values.
        """
        if self.plan_ is None:
            return self.anchors, ["anchor"] * self.n
        return self.plan_.targets, self._modes


# ---------------------------------------------------------------------------------- patrol
def visit_hazard(expected_rate: RateFn, *, tau_c: float, contact_distance: float, R: float, speed: float,
                 nodes: int = 64) -> float:
    """Expected hazard integral of one visit, ``H = int rate dt`` over the visit.

    The visitor drives in from range ``R`` to ``contact_distance``, dwells ``tau_c`` there,
    and drives out again; at speed ``v`` the in-range legs contribute
    ``(2 / v) int_{d_c}^{R} expected_rate(s) ds`` (Gauss-Legendre), the dwell
    ``tau_c expected_rate(d_c)``. With ``R -> d_c`` this is the ``beta tau_c`` of a bare
    contact.
    """
    dwell = tau_c * float(np.asarray(expected_rate(np.array([contact_distance])))[0])
    if R <= contact_distance:
        return dwell
    x, w = np.polynomial.legendre.leggauss(nodes)
    s = 0.5 * (R - contact_distance) * (x + 1.0) + contact_distance
    legs = 0.5 * (R - contact_distance) * float(np.sum(w * np.asarray(expected_rate(s), dtype=np.float64)))
    return dwell + 2.0 * legs / speed


@dataclass(frozen=True)
class PatrolPlan:
    """What :class:`PatrolMapping` decided at one sample.

    Attributes:
        t: sample time.
        pairs: ``(L, 2)`` candidate pairs ``i < j`` (the home graph).
        rate: ``(L,)`` desired pair rate (the larger direction).
        frequency: ``(L,)`` contact frequency the pair needs, 1/s (before scaling).
        visits: ``(n, n)`` visit frequency ``f[i, j]`` of robot ``i`` to ``j``'s site after
            scaling, 1/s.
        load: ``(n,)`` share of each robot's time the unscaled visits would take.
        scale: ``(L,)`` factor applied to each pair's frequency to fit every robot's time.
    """

    t: float
    pairs: np.ndarray = field(repr=False)
    rate: np.ndarray = field(repr=False)
    frequency: np.ndarray = field(repr=False)
    visits: np.ndarray = field(repr=False)
    load: np.ndarray = field(repr=False)
    scale: np.ndarray = field(repr=False)


class PatrolMapping:
    """Visit frequencies: robots guard home sites and raise a link's rate by visiting.

    **Contacts.** A visit from ``i`` to ``j`` takes ``c_ij = travel_ij + tau_c``: the round
    trip between the homes at ``speed`` (straight-line distance times ``detour``, for the
    trees) and a dwell of ``tau_c`` at ``contact_distance`` from ``j``'s site. Its expected
    hazard is ``H_ij`` (:func:`visit_hazard`: the dwell plus the in-range legs), so the
    contact succeeds with ``p_ij = 1 - exp(-H_ij)``.

    **Frequencies.** A pair needs contacts at ``f_ij = omega_ij / H_ij`` (``success =
    "hazard"``, default) or ``f_ij = omega_ij / p_ij`` (``"probability"``). The first
    matches the Poisson semantics of the controller: ``k`` contacts fail together with
    probability ``(1 - p)^k = exp(-k H)``, the same as a constant rate whose integral is
    ``k H``; the second counts expected successful contacts and over-visits by the factor
    ``H / p`` (the two agree as ``H -> 0``). ``omega_ij`` is the larger direction of the
    pair (a contact serves both).

    **Who visits whom.** The pair's contacts are shared in proportion to the directed
    demands: ``i`` visits ``j`` at ``f_ij omega_ij / (omega_ij + omega_ji)`` (the receiver
    goes to the sender; a symmetric link budget splits evenly).

    **Time budget.** Robot ``i``'s load is ``L_i = sum_j f[i, j] c_ij``; it must stay within
    ``utilisation`` (< 1: the schedule needs slack to wait for hosts). A pair's frequency is
    scaled by ``min(1, u / L_i, u / L_j)``, which brings every load within ``u``. The
    controller's budget models have unit edge weights; the exact time budget is the weighted
    ``sum_j omega_ij c_ij / H_ij <= u``, so pick ``mu`` near ``u H / c`` for typical ``c``,
    and the scaling absorbs the rest (it shows in the realised-rate accounting).

    **Schedule.** Deficit counters: ``D[i, j]`` starts at 1/2 and grows by ``f[i, j]`` per
    second (capped at ``credit_cap``), so the ``k``-th visit of a steady frequency is due at
    ``(k - 1/2) / f``. A robot is *free* when it is at home, not visiting and hosting nobody.
    At every call of :meth:`targets` the due visits (``D >= 1``) are dispatched in order of
    decreasing deficit, each to a host that is not away (at home, possibly already hosting);
    dispatching spends one credit and *locks* the host, which may not leave until the
    visitor's dwell ends. So a visitor never finds its host away; a visit due to a host
    that is away waits (its credit keeps growing up to the cap), which lowers the realised
    rate below the desired one. A visitor that has not arrived after
    ``3 x`` its expected travel time (a robot stuck on trees) gives up and goes home.

    Candidate links (:meth:`candidates`) are the pairs whose homes are within
    ``visit_range``; a pair's bound is its rate when both robots spend all their ``u`` on
    visiting each other, ``omega_max = 2 u H_ij / c_ij`` (hazard) or ``2 u p_ij / c_ij``.

    Args:
        homes: ``(n, 2)`` home sites.
        expected_rate: vectorised ``d -> rate``.
        R: communication range, m.
        speed: cruise speed used for travel times, m/s.
        tau_c: dwell per contact, s.
        contact_distance: distance from the host's site at which the visitor dwells, m.
        visit_range: largest home distance of a candidate pair, m.
        detour: travel-time factor over the straight line (trees), >= 1.
        utilisation: share of a robot's time visits may use, in (0, 1].
        success: one of :data:`SUCCESS_MODELS`.
        credit_cap: largest deficit a pair can build up, >= 1.
        arrive_tol: a visitor has arrived within this distance of its dwell point, m.
    """

    def __init__(self, homes, *, expected_rate: RateFn, R: float, speed: float, tau_c: float,
                 contact_distance: float, visit_range: float, detour: float = 1.3, utilisation: float = 0.5,
                 success: str = "hazard", credit_cap: float = 2.0, arrive_tol: float = 0.75):
        self.homes = _points(homes, "homes")
        self.n = n = self.homes.shape[0]
        for name, v in (("R", R), ("speed", speed), ("tau_c", tau_c), ("contact_distance", contact_distance),
                        ("visit_range", visit_range), ("arrive_tol", arrive_tol)):
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0; got {v!r}")
        if not (np.isfinite(detour) and detour >= 1):
            raise ConfigError(f"detour must be a finite number >= 1; got {detour!r}")
        if not (0 < utilisation <= 1):
            raise ConfigError(f"utilisation must be in (0, 1]; got {utilisation!r}")
        if success not in SUCCESS_MODELS:
            raise ConfigError(f"success must be one of {', '.join(SUCCESS_MODELS)}; got {success!r}")
        if not (np.isfinite(credit_cap) and credit_cap >= 1):
            raise ConfigError(f"credit_cap must be a finite number >= 1; got {credit_cap!r}")
        if contact_distance >= R:
            raise ConfigError(f"contact_distance must be below R; got {contact_distance!r} >= R = {R!r}")
        self.R, self.speed, self.tau_c = float(R), float(speed), float(tau_c)
        self.contact_distance, self.detour = float(contact_distance), float(detour)
        self.utilisation, self.success, self.credit_cap = float(utilisation), success, float(credit_cap)
        self.arrive_tol = float(arrive_tol)
        pairs = np.array(sorted(cKDTree(self.homes).query_pairs(float(visit_range))), dtype=np.int64).reshape(-1, 2)
        self.pairs = pairs
        dist = np.linalg.norm(self.homes[pairs[:, 0]] - self.homes[pairs[:, 1]], axis=1) if pairs.size else np.zeros(0)
        self.home_distance = dist
        self.H = visit_hazard(expected_rate, tau_c=self.tau_c, contact_distance=self.contact_distance, R=self.R,
                              speed=self.speed)
        self.p_contact = 1.0 - math.exp(-self.H)
        self.per_contact = self.H if success == "hazard" else self.p_contact
        # round trip in the forest: the dwell point is contact_distance short of the host's site
        self.travel = 2.0 * self.detour * np.maximum(dist - self.contact_distance, 0.0) / self.speed
        self.cost = self.travel + self.tau_c
        self._cost = np.zeros((n, n))
        if pairs.size:
            self._cost[pairs[:, 0], pairs[:, 1]] = self.cost
            self._cost[pairs[:, 1], pairs[:, 0]] = self.cost
        self.reset()

    # ---------------------------------------------------------------- state
    def reset(self) -> None:
        """Everyone at home, no credits, no visits."""
        n = self.n
        # half a credit each: the k-th visit of a steady frequency f is due at (k - 1/2) / f,
        # the midpoint schedule, rather than a whole period late
        self.credit = np.full((n, n), 0.5)
        self.visits = np.zeros((n, n))
        self.mode = np.zeros(n, dtype=np.int64)  # 0 home, 1 outbound, 2 dwell, 3 inbound
        self.peer = np.full(n, -1, dtype=np.int64)  # host of a visitor
        self.until = np.zeros(n)  # dwell end (mode 2) or give-up time (mode 1)
        self.hosting = np.zeros(n, dtype=np.int64)  # visitors committed to this host
        self._dwell: dict[tuple[int, int], np.ndarray] = {}
        self.t_last: float | None = None
        self.plan_: PatrolPlan | None = None
        self.completed = np.zeros((n, n), dtype=np.int64)  # finished dwells, visitor x host

    def omega_max(self) -> np.ndarray:
        """Per-pair rate when both robots spend their whole ``utilisation`` on each other."""
        return 2.0 * self.utilisation * self.per_contact / self.cost

    def candidates(self, positions, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The home graph and :meth:`omega_max` (fixed: homes do not move)."""
        return self.pairs.copy(), self.omega_max()

    def frequencies(self, edges, omega) -> PatrolPlan:
        """Visit frequencies for decided rates (no state change)."""
        n = self.n
        E = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        w = np.asarray(omega, dtype=np.float64).reshape(-1)
        Wd = np.zeros((n, n))
        if E.size:
            np.maximum.at(Wd, (E[:, 0], E[:, 1]), np.maximum(w, 0.0))
        pi, pj = self.pairs[:, 0], self.pairs[:, 1]
        a, b = Wd[pi, pj], Wd[pj, pi]  # omega_ij (j -> i, i receives) and omega_ji
        rate = np.maximum(a, b)
        f = rate / self.per_contact
        tot = a + b
        share_i = np.where(tot > 0, a / np.where(tot > 0, tot, 1.0), 0.5)
        F = np.zeros((n, n))
        F[pi, pj] = f * share_i
        F[pj, pi] = f * (1.0 - share_i)
        load = np.sum(F * self._cost, axis=1)
        s = np.minimum(1.0, self.utilisation / np.maximum(load, 1e-300))
        scale = np.minimum(s[pi], s[pj]) if pi.size else np.zeros(0)
        V = np.zeros((n, n))
        V[pi, pj] = F[pi, pj] * scale
        V[pj, pi] = F[pj, pi] * scale
        return PatrolPlan(t=0.0, pairs=self.pairs, rate=rate, frequency=f, visits=V, load=load, scale=scale)

    def plan(self, t: float, positions, edges, omega, dt: float) -> PatrolPlan:
        """Re-plan the visit frequencies from the decided rates (counters carry over)."""
        p = self.frequencies(edges, omega)
        self.plan_ = PatrolPlan(t=float(t), pairs=p.pairs, rate=p.rate, frequency=p.frequency, visits=p.visits,
                                load=p.load, scale=p.scale)
        self.visits = p.visits
        return self.plan_

    def observe(self, t0: float, t1: float, edges, desired, realised) -> None:
        """No feedback: the schedule is driven by the frequencies alone."""

    def replan(self, t: float, positions) -> None:
        """Nothing to do between samples (:meth:`targets` runs the schedule at every step)."""

    def _dwell_point(self, i: int, j: int) -> np.ndarray:
        # the homes do not move: each point is computed once (the schedule asks at every step)
        key = (i, j)
        pt = self._dwell.get(key)
        if pt is None:
            pt = self._dwell[key] = self._dwell_point_of(i, j)
        return pt

    def _dwell_point_of(self, i: int, j: int) -> np.ndarray:
        v = self.homes[i] - self.homes[j]
        nv = float(np.hypot(v[0], v[1]))
        u = v / nv if nv > 0 else np.array([1.0, 0.0])
        return self.homes[j] + self.contact_distance * u

    def targets(self, t: float, positions) -> tuple[np.ndarray, list[str]]:
        """Advance the schedule to time ``t`` and return every robot's target.

        Credits accrue over the time since the previous call; visitors that reached their
        dwell point start dwelling, finished dwells release their host and head home, and
        due visits are dispatched.
        """
        P = _points(positions, "positions", self.n)
        t = float(t)
        gap = 0.0 if self.t_last is None else max(0.0, t - self.t_last)
        self.t_last = t
        if gap > 0:
            np.minimum(self.credit + self.visits * gap, self.credit_cap, out=self.credit)
        if not self.mode.any() and not self.hosting.any() and not (self.credit >= 1.0).any():
            # everyone at home and nothing due: what the steps below would return
            return self.homes.copy(), ["home"] * self.n
        for i in np.flatnonzero(self.mode == 1):
            j = int(self.peer[i])
            if np.linalg.norm(P[i] - self._dwell_point(i, j)) <= self.arrive_tol:
                self.mode[i], self.until[i] = 2, t + self.tau_c
            elif t >= self.until[i]:  # stuck: give up, free the host
                self.mode[i] = 3
                self.hosting[j] -= 1
        for i in np.flatnonzero((self.mode == 2) & (self.until <= t)):
            j = int(self.peer[i])
            self.mode[i] = 3
            self.hosting[j] -= 1
            self.completed[i, j] += 1
        at_home = np.linalg.norm(P - self.homes, axis=1) <= self.arrive_tol
        back = (self.mode == 3) & at_home
        self.mode[back] = 0
        self.peer[back] = -1
        self._dispatch(t, at_home)
        T = self.homes.copy()
        modes = ["home"] * self.n
        for i in np.flatnonzero(self.mode != 0):
            if self.mode[i] in (1, 2):
                j = int(self.peer[i])
                T[i] = self._dwell_point(i, j)
                modes[i] = f"visit:{j}"
            else:
                modes[i] = "return"
        for i in np.flatnonzero((self.mode == 0) & (self.hosting > 0)):
            modes[i] = "host"
        return T, modes

    def _dispatch(self, t: float, at_home: np.ndarray) -> None:
        due_i, due_j = np.nonzero(self.credit >= 1.0)
        if due_i.size == 0:
            return
        order = np.lexsort((due_j, due_i, -self.credit[due_i, due_j]))
        for k in order:
            i, j = int(due_i[k]), int(due_j[k])
            free = self.mode[i] == 0 and self.hosting[i] == 0 and at_home[i]
            host_there = self.mode[j] == 0 and at_home[j]
            if not (free and host_there):
                continue
            self.mode[i], self.peer[i] = 1, j
            self.until[i] = t + 3.0 * max(self._cost[i, j] - self.tau_c, 1.0) / 2.0
            self.hosting[j] += 1
            self.credit[i, j] -= 1.0
