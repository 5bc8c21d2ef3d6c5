"""Adaptive Dormand-Prince 5(4) for the moment closure, with its switching times resolved locally.

The closure's right-hand side is a sum of edge terms ``w_e * opt_e(v_e)``: ``opt_e`` is the
min or max of two or three affine functions ("candidates") of at most three state entries
``v_e`` (listed below and in docs/models-closure-integrators.md). Along a solution every term
is smooth except where its optimal candidate changes: a *switching time* (kink), where the
term stays continuous but its time derivative jumps by ``J``. A Runge-Kutta step with a kink
at relative position ``theta`` makes an error ``~ psi(theta) J h^2`` whatever its order
(``psi``: the Peano kernel of the pair's quadrature, :func:`_psi`), so plain adaptive methods
shrink their steps at every kink; on a network the kinks of different edges fall at
different times, a few per node while the information spreads.

One step of :class:`KinkRK45`:

1. a global Dormand-Prince 5(4) step (scipy's ``RK45`` pair) over the whole state;
2. branch codes (the index of the optimal candidate of every term; ties within
   :data:`TIE_TOL` go to the lower index) at both ends of the step give the crossing terms;
   for each, the root ``theta`` of its switching function (the difference of the two
   candidates, affine in the state) on the step's cubic Hermite interpolant is found by a
   safeguarded Newton iteration, and its error is estimated as
   ``PSI_ENVELOPE theta (1 - theta) J h^2``; kinks above :data:`KINK_FRACTION` times the
   local tolerance are resolved;
3. the rows of the resolved kinks, grown by ``HOPS - 1`` dependency hops (rows whose terms
   read a row already in), are split into connected *clusters*; every cluster gets a
   subsystem of its own: its rows plus one more hop, as copies (neighbouring clusters'
   outer shells may overlap without merging their schedules);
4. every subsystem is integrated over the step on sub-intervals split at its cluster's
   switching times, with the same pair on each sub-interval, the state outside taken from
   the global step's Hermite interpolant, and an embedded error estimate;
5. the Hermite roots are off by ``O(J h^2)``; one Newton step on the resolved trajectory
   gives each switching time, and the pair's quadrature error for a kink at relative
   position ``theta`` inside its sub-interval of length ``H``, ``psi(theta) H^2`` times the
   term's rate and switching slope, is removed from the term's row;
6. every subsystem is also integrated in a single step with the same boundary data, and
   ``resolved - single step`` is added to the global step on its rows (a defect
   correction: the boundary interpolation error enters both and cancels; what remains is
   the single step's kink error, which is what the global step made);
7. the step's error norm is the largest ratio ``|estimate| / (atol + rtol |y|)`` of the global
   embedded estimate over the rows outside the subsystems and of the resolved passes'
   estimates over the copies (a maximum, not scipy's RMS: the errors near kinks are local,
   and an RMS over 4n rows would dilute them); step-size control as usual
   (``h ~ err^(-1/5)``).

Work per step: 6 global evaluations (first same as last) and one more after a correction,
plus about ``6 (P + 1) + P`` evaluations of the subsystems (``P - 1``: most switching times
of one cluster in the step). At 10^4 nodes the subsystems hold under 1 % of the rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

__all__ = ["KinkRK45", "KinkStats", "TIE_TOL", "KINK_FRACTION", "HOPS", "MAX_EVENTS"]

# ---------------------------------------------------------------- Dormand-Prince 5(4)
# Dormand & Prince (1980), the pair of scipy's "RK45": 6 stages, order 5, embedded order 4,
# first-same-as-last (the 7th evaluation, f at the new point, is the next step's first).
_C = np.array([0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0])
_A = np.zeros((6, 6))
_A[1, :1] = [1 / 5]
_A[2, :2] = [3 / 40, 9 / 40]
_A[3, :3] = [44 / 45, -56 / 15, 32 / 9]
_A[4, :4] = [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729]
_A[5, :5] = [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656]
_B = np.array([35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84])
# Embedded (order 4) minus order-5 solution per stage, the last entry for f(y_new).
_E = np.array([-71 / 57600, 0.0, 71 / 16695, -71 / 1920, 17253 / 339200, -22 / 525, 1 / 40])
_ERR_EXPONENT = -1.0 / 5.0  # step-size control: error ~ h^5

# ---------------------------------------------------------------- edge terms
# Term kinds 0..3 (the ui, li, un, ln equations). A term's value is
#   SIGMA * min_m SIGMA * (COEF[m] . v + CONST[m])
# (SIGMA = +1: min, -1: max) over three candidates m, with v its three operand values:
#   a: v = (ui_i, un_i, ui_j),  min(1 - ui_i, un_i, ui_j)
#   b: v = (li_i, ln_i, li_j),  max(0, li_j - li_i, ln_i + li_j - 1)
#   c: v = (un_i, li_j, -),     max(0, un_i + li_j - 1)            (third candidate = first)
#   d: v = (ln_i, ui_j, -),     min(ln_i, ui_j)                    (third candidate = first)
_COEF = np.array([
    [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    [[0.0, 0.0, 0.0], [-1.0, 0.0, 1.0], [0.0, 1.0, 1.0]],
    [[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]],
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]],
])
_CONST = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [0.0, 0.0, 0.0]])
_SIGMA = np.array([1.0, -1.0, -1.0, 1.0])
_SIGN = np.array([1.0, 1.0, -1.0, -1.0])  # the un and ln equations subtract their terms

#: Two candidates closer than this count as tied (the lower-numbered one is the branch).
TIE_TOL = 1e-12

#: ``max_theta |psi(theta)| / (theta (1 - theta))`` for the pair's quadrature (0.140), rounded up.
PSI_ENVELOPE = 0.16

#: A kink is resolved when its estimated error exceeds this fraction of the local tolerance.
KINK_FRACTION = 1.0

#: Dependency hops around a resolved kink's row that are re-integrated with it (the last hop as
#: an overlapping shell; one hop leaves errors ~5e-8 at 10^4 nodes, two ~1e-8).
HOPS = 2

#: Further hops around the subsystems left out of the global error estimate (0: only the
#: subsystems, which have estimates of their own).
ESTIMATE_HOPS = 0

#: A step whose cluster would hold more switching times than this is rejected and halved (a
#: safeguard: merging already keeps them below ``1 / _MERGE``).
MAX_EVENTS = 64

#: Norm of the step's error estimate: "max" (the default, see step 7 above) or "rms" (scipy's).
NORM = "max"

#: Switching times closer than this (relative to the step) share a sub-interval boundary (the
#: others' offsets are corrected for, see :meth:`_Plan.misplacement`); this also bounds the
#: sub-intervals per step to ``1 / _MERGE + 1``.
_MERGE = 5e-2

#: Switching times this close to an end of the step are left at the end.
_END = 1e-12


@dataclass
class KinkStats:
    """Work counters of one integration.

    Attributes:
        nfev: evaluations of the full right-hand side.
        nlocal: evaluations of a local subsystem's right-hand side.
        steps: accepted global steps.
        rejected: rejected global steps.
        kinks: switching times resolved.
        local_rows: summed size of the local subsystems (rows), over accepted steps.
    """

    nfev: int = 0
    nlocal: int = 0
    steps: int = 0
    rejected: int = 0
    kinks: int = 0
    local_rows: int = 0


def _comb(a: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``a @ K`` (stage combination) without BLAS: its thread pool costs far more than it saves at
    these sizes, badly so on a loaded machine."""
    return np.einsum("i,ij->j", a, K)


def _gather_csr(indptr: np.ndarray, indices: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """The column indices of the CSR rows ``nodes``, concatenated."""
    starts = indptr[nodes]
    lens = indptr[nodes + 1] - starts
    total = int(lens.sum())
    if total == 0:
        return np.zeros(0, dtype=indices.dtype)
    offsets = np.repeat(starts - np.concatenate(([0], np.cumsum(lens)[:-1])), lens) + np.arange(total)
    return indices[offsets]


def _hermite_coefs(y0, y1, m0, m1):
    """Coefficients ``(c0, c1, c2, c3)`` of the cubic with values ``y0, y1`` and slopes ``m0, m1``
    (per unit of ``tau``) at ``tau = 0, 1``."""
    d = y1 - y0
    return y0, m0, 3.0 * d - 2.0 * m0 - m1, m0 + m1 - 2.0 * d


def _poly(c, tau):
    c0, c1, c2, c3 = c
    return ((c3 * tau + c2) * tau + c1) * tau + c0


def _dpoly(c, tau):
    _, c1, c2, c3 = c
    return (3.0 * c3 * tau + 2.0 * c2) * tau + c1


class KinkRK45:
    """The integrator for one closure (edges sorted by receiver, then sender); see the module docstring.

    Args:
        n: nodes.
        rows, cols, w: edge ``e`` is the rate ``w[e]`` of ``cols[e] -> rows[e]``.
        rhs_codes: ``(y, codes=True) -> (f, codes)``: the right-hand side at ``y`` and (unless
            ``codes`` is False, then None) the ``(4, E)`` int8 branch codes of the a, b, c, d
            terms (the index of the optimal candidate above).
        rhs_codes_update: optional ``(y, f, codes, changed) -> None``: bring ``f`` and
            ``codes`` up to date in place after the entries ``changed`` of ``y`` moved (else a
            full evaluation follows every corrected step).
    """

    def __init__(self, n: int, rows: np.ndarray, cols: np.ndarray, w: np.ndarray,
                 rhs_codes: Callable[..., tuple[np.ndarray, np.ndarray | None]],
                 rhs_codes_update: Callable[..., None] | None = None):
        self.n = n
        E = rows.size
        self.E = E
        N = 4 * n
        self.N = N
        r, c = rows, cols
        self.rhs_codes = rhs_codes
        self.rhs_codes_update = rhs_codes_update
        self.kink_fraction = KINK_FRACTION
        self.hops = HOPS
        self.estimate_hops = ESTIMATE_HOPS
        self._trace = None  # a list to collect (t, y, plan) after every step (diagnostics)
        # Flat term index q = kind * E + e.
        self.trow = np.concatenate([r, n + r, 2 * n + r, 3 * n + r])
        self.tkind = np.repeat(np.arange(4), E)
        self.tcoef = np.repeat(_SIGN, E) * np.tile(w, 4)
        self.top = np.stack([np.concatenate([r, n + r, 2 * n + r, 3 * n + r]),
                             np.concatenate([2 * n + r, 3 * n + r, n + c, c]),
                             np.concatenate([c, n + c, 2 * n + r, 3 * n + r])], axis=1)
        # operand -> rows that read it (for growing the subsystem), and row -> its terms.
        dep = sp.csr_matrix((np.ones(3 * 4 * E), (self.top.ravel(), np.repeat(self.trow, 3))), shape=(N, N))
        self.dep_indptr, self.dep_indices = dep.indptr, dep.indices
        order = np.argsort(self.trow, kind="stable")
        self.row_terms = order
        self.row_indptr = np.concatenate(([0], np.cumsum(np.bincount(self.trow, minlength=N))))
        inrate = np.bincount(r, w, minlength=n) if E else np.zeros(n)
        self.lam = float(inrate.max()) if n else 0.0

    # ------------------------------------------------------------------ driver
    def integrate(self, y0: np.ndarray, t: np.ndarray, *, rtol: float, atol: float,
                  max_step: float = np.inf) -> tuple[np.ndarray, KinkStats]:
        """States at the increasing times ``t`` (``t[0] >= 0``) from ``y0`` at time 0."""
        st = KinkStats()
        Y = np.empty((t.size, y0.size))
        y = y0.copy()
        f, codes = self.rhs_codes(y)
        st.nfev += 1
        tc = 0.0
        h_cap = max_step
        h = min(h_cap, 1e-2 / self.lam if self.lam > 0 else np.inf)
        ns = _B.size
        K = np.empty((ns + 1, y.size))
        for k, target in enumerate(t):
            while tc < target:
                span = target - tc
                hh = min(h, span)
                landing = hh == span
                K[0] = f
                for i in range(1, ns):
                    K[i] = self.rhs_codes(y + hh * _comb(_A[i, :i], K[:i]), codes=False)[0]
                st.nfev += ns - 1
                y1 = y + hh * _comb(_B, K[:ns])
                f1, codes1 = self.rhs_codes(y1)
                st.nfev += 1
                K[ns] = f1
                plan = self._plan(y, y1, f, f1, codes, codes1, hh, rtol, atol)
                if plan is not None and plan.too_many:
                    st.rejected += 1
                    h = hh / 2
                    continue
                ssq, count, emax = self._error_sum(K, hh, y, y1, rtol, atol, None if plan is None else plan.shadow)
                if plan is not None:
                    delta, lsq, lcount, lmax = self._resolve(plan, y, y1, f, f1, hh, rtol, atol, st)
                    ssq += lsq
                    count += lcount
                    emax = max(emax, lmax)
                err = emax if NORM == "max" else float(np.sqrt(ssq / max(count, 1)))
                if not err <= 1.0:  # (a NaN estimate is a rejection too)
                    st.rejected += 1
                    if not hh > 1e-14 * max(1.0, tc):  # pragma: no cover - a bounded field never gets here
                        raise RuntimeError(f"moment-closure step size underflow at t = {tc:g}")
                    h = hh * (max(0.2, 0.9 * err ** _ERR_EXPONENT) if np.isfinite(err) else 0.2)
                    continue
                if plan is not None:
                    y1 = y1.copy()
                    np.add.at(y1, plan.copy_row, delta)
                    if self.rhs_codes_update is not None:
                        # f and the codes change only where the corrected rows are read
                        self.rhs_codes_update(y1, f1, codes1, np.unique(plan.copy_row))
                    else:
                        f1, codes1 = self.rhs_codes(y1)
                        st.nfev += 1
                    st.kinks += plan.q.size
                    st.local_rows += plan.copy_row.size
                st.steps += 1
                factor = 10.0 if err == 0.0 else min(10.0, max(0.2, 0.9 * err ** _ERR_EXPONENT))
                h_new = min(h_cap, hh * factor)
                # a step shortened to land on an output time does not shrink the next one
                h = max(h_new, h) if landing else h_new
                tc = target if landing else tc + hh
                y, f, codes = y1, f1, codes1
                if self._trace is not None:
                    self._trace.append((tc, y.copy(), plan))
            Y[k] = y
        return Y, st

    @staticmethod
    def _error_sum(K, h, y, y1, rtol, atol, exclude):
        """Sum of squares and count of the embedded error estimate relative to ``atol + rtol |y|``
        over the rows not in ``exclude`` (the step's error norm is the RMS over all rows, with
        the excluded ones measured by their local passes instead)."""
        scale = atol + rtol * np.maximum(np.abs(y), np.abs(y1))
        err = _comb(_E, K) * (h / scale)
        count = scale.size
        if exclude is not None:
            err[exclude] = 0.0
            count -= exclude.size
        return float(np.einsum("i,i", err, err)), count, float(np.abs(err).max(initial=0.0))

    # ------------------------------------------------------------------ kinks
    def _switch(self, q, X, Y):
        """Switching function of terms ``q`` from candidate ``X`` to ``Y``: ``(coef (Q, 3), const (Q,))``."""
        kind = self.tkind[q]
        return _COEF[kind, X] - _COEF[kind, Y], _CONST[kind, X] - _CONST[kind, Y]

    def _plan(self, y, y1, f, f1, codes0, codes1, h, rtol, atol):
        q = np.flatnonzero(codes0.ravel() != codes1.ravel())
        if q.size == 0:
            return None
        X = codes0.ravel()[q]
        Yc = codes1.ravel()[q]
        sc, sg = self._switch(q, X, Yc)
        ops = self.top[q]
        herm = _hermite_coefs(y[ops], y1[ops], h * f[ops], h * f1[ops])
        coef = tuple((sc * ci).sum(axis=1) for ci in herm)
        coef = (coef[0] + sg,) + coef[1:]
        theta = _cubic_root(coef)
        slope = np.abs(_dpoly(coef, theta))
        est = PSI_ENVELOPE * theta * (1.0 - theta) * np.abs(self.tcoef[q]) * slope * h
        tol = atol + rtol * np.abs(y1[self.trow[q]])
        keep = est > self.kink_fraction * tol
        if not keep.any():
            return None
        q, X, Yc, theta = q[keep], X[keep], Yc[keep], theta[keep]
        return _Plan.build(self, q, X, Yc, theta)

    def _resolve(self, plan, y, y1, f, f1, h, rtol, atol, st):
        """Defect correction of the step on the subsystem copies, and its local error estimate.

        Returns:
            ``(delta, ssq, count)``: the correction per copy (added to ``y1`` at
            ``plan.copy_row``), and the sum of squares and count of the resolved pass's
            embedded error estimate relative to ``atol + rtol |y|`` over the copies.
        """
        loc = plan.local(self, y, y1, f, f1, h)
        z, Zb, Gb, est = loc.run(plan.T0, plan.L, record=True)
        z = z + plan.misplacement(loc, Zb, Gb, h)
        zc, _, _, _ = loc.run(np.zeros((plan.n_clusters, 1)), np.ones((plan.n_clusters, 1)), record=False)
        st.nlocal += loc.nevals
        scale = atol + rtol * np.maximum(np.abs(loc.y0), np.abs(z))
        e = est / scale
        return z - zc, float(np.einsum("i,i", e, e)), e.size, float(np.abs(e).max(initial=0.0))


def _psi(theta: np.ndarray) -> np.ndarray:
    """The pair's quadrature error for a unit ramp ``max(0, tau - theta)`` on [0, 1] (Peano kernel)."""
    return np.maximum(0.0, _C[None, :] - theta[:, None]) @ _B - 0.5 * (1.0 - theta) ** 2


def _cubic_root(coef, iters: int = 10) -> np.ndarray:
    """A root in [0, 1] of each cubic ``c0 + c1 tau + c2 tau^2 + c3 tau^3`` (safeguarded Newton).

    Where the ends have the same sign, the end with the smaller magnitude is returned.
    """
    s0 = coef[0]
    s1 = coef[0] + coef[1] + coef[2] + coef[3]
    bracket = np.signbit(s0) != np.signbit(s1)
    lo = np.zeros_like(s0)
    hi = np.ones_like(s0)
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where(bracket, np.clip(s0 / (s0 - s1), 0.0, 1.0), 0.5)
        neg0 = np.signbit(s0)
        for _ in range(iters):
            v = _poly(coef, tau)
            left = np.signbit(v) == neg0
            lo = np.where(left, tau, lo)
            hi = np.where(left, hi, tau)
            nt = tau - v / _dpoly(coef, tau)
            # Newton inside the bracket (inclusive: at convergence nt equals an end), else bisect
            bad = ~((nt >= lo) & (nt <= hi))
            tau = np.where(v == 0.0, tau, np.where(bad, 0.5 * (lo + hi), nt))
    return np.where(bracket, tau, np.where(np.abs(s0) <= np.abs(s1), 0.0, 1.0))


def _schedule(cluster: np.ndarray, theta: np.ndarray, n_clusters: int):
    """Sub-intervals per cluster from its switching times.

    Returns:
        ``(T0, L, boundary)``: ``(C, P)`` start and length of sub-interval ``p`` of cluster
        ``c`` (zero-length padding at the end) and, per event, the index of the sub-interval
        that starts at it (0 when the event was dropped at an end of the step).
    """
    inside = (theta > _END) & (theta < 1.0 - _END)
    order = np.lexsort((theta, cluster))
    cs, ts = cluster[order], theta[order]
    ins = inside[order]
    # merge with the previous kept event of the same cluster when (nearly) equal
    keep = ins.copy()
    last_t = np.full(n_clusters, -1.0)
    boundary_sorted = np.zeros(cs.size, dtype=np.int64)
    count = np.zeros(n_clusters, dtype=np.int64)
    # events are few per step; a Python loop over them keeps the merging rule obvious
    for k in range(cs.size):
        if not ins[k]:
            continue
        c = cs[k]
        if last_t[c] >= 0.0 and ts[k] - last_t[c] <= _MERGE:
            keep[k] = False
            boundary_sorted[k] = count[c]
            continue
        count[c] += 1
        last_t[c] = ts[k]
        boundary_sorted[k] = count[c]
    P = int(count.max()) + 1 if count.size else 1
    bounds = np.ones((n_clusters, P + 1))
    bounds[:, 0] = 0.0
    kk = np.flatnonzero(keep)
    bounds[cs[kk], boundary_sorted[kk]] = ts[kk]
    boundary = np.empty(cs.size, dtype=np.int64)
    boundary[order] = boundary_sorted
    return bounds[:, :-1], np.diff(bounds, axis=1), boundary


@dataclass
class _Plan:
    """The resolved kinks of one step and their subsystems.

    Every cluster (a connected component of the rows within ``hops - 1`` hops of its kinks)
    gets a subsystem of its own: those rows and the rows one hop further, as *copies*, so
    that the outer shells of neighbouring clusters may overlap without merging their
    schedules. A copy is identified by its key ``cluster * N + row``.
    """

    q: np.ndarray            # resolved crossing terms
    X: np.ndarray            # their branch codes at the start of the step
    Y: np.ndarray            # and at the end
    keys: np.ndarray         # sorted copy keys
    copy_row: np.ndarray     # state index of every copy
    copy_cluster: np.ndarray
    terms: np.ndarray        # local terms (global term index), one per (copy, term of its row)
    term_copy: np.ndarray    # the copy whose row each local term feeds
    n_clusters: int
    ev_cluster: np.ndarray   # cluster of every resolved kink
    T0: np.ndarray
    L: np.ndarray
    boundary: np.ndarray
    theta: np.ndarray
    too_many: bool
    shadow: np.ndarray       # rows left out of the error estimate (the subsystems and around them)

    def find(self, cluster: np.ndarray, comp: np.ndarray, N: int) -> np.ndarray:
        """Copy index of state entry ``comp`` in ``cluster``'s subsystem, or -1."""
        key = cluster * N + comp
        pos = np.searchsorted(self.keys, key)
        pos = np.minimum(pos, self.keys.size - 1)
        return np.where(self.keys[pos] == key, pos, -1)

    @classmethod
    def build(cls, integ: KinkRK45, q, X, Y, theta):
        N = integ.N
        dptr, didx = integ.dep_indptr, integ.dep_indices
        mask = np.zeros(N, dtype=bool)
        mask[integ.trow[q]] = True
        frontier = np.flatnonzero(mask)
        for _ in range(integ.hops - 1):
            nxt = _gather_csr(dptr, didx, frontier)
            nxt = nxt[~mask[nxt]]
            mask[nxt] = True
            frontier = np.unique(nxt)
        core = np.flatnonzero(mask)
        # clusters: connected components of the core under "reads"
        loc = np.full(N, -1, dtype=np.int64)
        loc[core] = np.arange(core.size)
        readers = _gather_csr(dptr, didx, core)
        owner = np.repeat(np.arange(core.size), np.diff(dptr)[core])
        inside = loc[readers] >= 0
        graph = sp.csr_matrix((np.ones(int(inside.sum())), (owner[inside], loc[readers[inside]])),
                              shape=(core.size, core.size))
        n_clusters, core_cluster = connected_components(graph, directed=True, connection="weak")
        # subsystem of each cluster: its core and the rows reading it
        keys = np.unique(np.concatenate([core_cluster * N + core, core_cluster[owner] * N + readers]))
        copy_cluster = keys // N
        copy_row = keys % N
        shadow = np.zeros(N, dtype=bool)
        shadow[copy_row] = True
        frontier = np.unique(copy_row)
        for _ in range(integ.estimate_hops):
            nxt = _gather_csr(dptr, didx, frontier)
            nxt = nxt[~shadow[nxt]]
            shadow[nxt] = True
            frontier = np.unique(nxt)
        pos = _gather_range(integ.row_indptr, copy_row)
        terms = integ.row_terms[pos]
        term_copy = np.repeat(np.arange(keys.size), np.diff(integ.row_indptr)[copy_row])
        ev_cluster = core_cluster[loc[integ.trow[q]]]
        T0, L, boundary = _schedule(ev_cluster, theta, n_clusters)
        return cls(q=q, X=X, Y=Y, keys=keys, copy_row=copy_row, copy_cluster=copy_cluster, terms=terms,
                   term_copy=term_copy, n_clusters=n_clusters, ev_cluster=ev_cluster, T0=T0, L=L,
                   boundary=boundary, theta=theta, too_many=T0.shape[1] - 1 > MAX_EVENTS,
                   shadow=np.flatnonzero(shadow))

    def local(self, integ, y, y1, f, f1, h) -> "_Local":
        return _Local(integ, self, y, y1, f, f1, h)

    def misplacement(self, loc: "_Local", Zb: np.ndarray, Gb: np.ndarray, h: float) -> np.ndarray:
        """Correction of the resolved pass for switching times off their sub-interval boundary.

        The boundaries sit at the roots of the switching functions on the global step's
        Hermite interpolant, which are off by ``O(J h^2)`` near a kink. One Newton step on the
        resolved trajectory (from the state and slope at the boundary) gives the root
        ``tau*``; the kink then lies at relative position ``theta`` inside a sub-interval of
        length ``H``, where the pair's quadrature is off by ``psi(theta) H^2 ds/dt`` times the
        term's signed rate (``psi``: :func:`_psi`, ``s``: the switching function). That error
        is removed from the term's row.
        """
        corr = np.zeros(loc.m)
        b = self.boundary
        ok = b > 0
        if not ok.any():
            return corr
        q = self.q[ok]
        cl = self.ev_cluster[ok]
        bj = b[ok]
        sc, sg = loc.integ._switch(q, self.X[ok], self.Y[ok])
        tau = self.T0[cl, bj]
        ops = loc.integ.top[q]
        lop = self.find(np.broadcast_to(cl[:, None], ops.shape), ops, loc.integ.N)
        isl = lop >= 0
        v = np.empty(ops.shape)
        dv = np.empty(ops.shape)
        bb = np.broadcast_to(bj[:, None], ops.shape)
        v[isl] = Zb[bb[isl], lop[isl]]
        dv[isl] = h * Gb[bb[isl], lop[isl]]
        if (~isl).any():
            comps = ops[~isl]
            hc = _hermite_coefs(loc.y[comps], loc.y1[comps], h * loc.f[comps], h * loc.f1[comps])
            tt = np.broadcast_to(tau[:, None], ops.shape)[~isl]
            v[~isl] = _poly(hc, tt)
            dv[~isl] = _dpoly(hc, tt)
        s = (sc * v).sum(axis=1) + sg
        ds = (sc * dv).sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            star = tau - s / ds
        good = np.isfinite(star)
        star = np.clip(np.where(good, star, tau), 0.0, 1.0)
        # sub-interval holding tau*: the one starting at the boundary, or the one before it
        after = star >= tau
        p = np.where(after, bj, bj - 1)
        start = self.T0[cl, p]
        length = self.L[cl, p]
        with np.errstate(divide="ignore", invalid="ignore"):
            theta = np.where(length > 0, (star - start) / length, 0.0)
        theta = np.clip(theta, 0.0, 1.0)
        delta = loc.integ.tcoef[q] * np.where(good, ds, 0.0) * length**2 * h * _psi(theta)
        np.add.at(corr, self.find(cl, loc.integ.trow[q], loc.integ.N), delta)
        return corr


def _gather_range(indptr: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Positions ``indptr[v] .. indptr[v + 1] - 1`` for every ``v`` in ``nodes``, concatenated."""
    starts = indptr[nodes]
    lens = indptr[nodes + 1] - starts
    total = int(lens.sum())
    return np.repeat(starts - np.concatenate(([0], np.cumsum(lens)[:-1])), lens) + np.arange(total)


class _Local:
    """The subsystems of one step: their right-hand side and per-cluster passes of the pair."""

    def __init__(self, integ: KinkRK45, plan: _Plan, y, y1, f, f1, h):
        self.integ = integ
        self.plan = plan
        self.y, self.y1, self.f, self.f1, self.h = y, y1, f, f1, h
        terms = plan.terms
        m = plan.keys.size
        self.m = m
        self.lrow = plan.term_copy
        self.tcoef = integ.tcoef[terms]
        kind = integ.tkind[terms]
        T = terms.size
        ops = integ.top[terms].T          # (3, T): operand slots of every local term
        tcl = plan.copy_cluster[plan.term_copy]
        lop = plan.find(np.broadcast_to(tcl, ops.shape), ops, integ.N).ravel()
        self.isl = np.flatnonzero(lop >= 0)
        self.lop = lop[self.isl]
        self.bsl = np.flatnonzero(lop < 0)
        self.bterm = self.bsl % T
        comps = ops.ravel()[self.bsl]
        self.bcoef = _hermite_coefs(y[comps], y1[comps], h * f[comps], h * f1[comps])
        self.T = T
        self.kinds = [np.flatnonzero(kind == k) for k in range(4)]
        self.row_cluster = plan.copy_cluster
        self.term_cluster = tcl
        self.y0 = y[plan.copy_row]
        self.nevals = 0

    def rhs(self, Z: np.ndarray, tau_terms: np.ndarray) -> np.ndarray:
        V = np.empty(3 * self.T)
        V[self.isl] = Z[self.lop]
        V[self.bsl] = _poly(self.bcoef, tau_terms[self.bterm])
        np.clip(V, 0.0, 1.0, out=V)
        v0, v1, v2 = V.reshape(3, self.T)
        g = np.empty(self.T)
        a, b, c, d = self.kinds
        if a.size:
            g[a] = np.minimum(np.minimum(1.0 - v0[a], v1[a]), v2[a])
        if b.size:
            lj = v2[b]
            g[b] = np.maximum(np.maximum(0.0, lj - v0[b]), v1[b] + lj - 1.0)
        if c.size:
            g[c] = np.maximum(0.0, v0[c] + v1[c] - 1.0)
        if d.size:
            g[d] = np.minimum(v0[d], v1[d])
        self.nevals += 1
        return np.bincount(self.lrow, self.tcoef * g, minlength=self.m)

    def run(self, T0: np.ndarray, L: np.ndarray, *, record: bool):
        """The pair over every cluster's sub-intervals ``[T0[c, p], T0[c, p] + L[c, p]]``.

        Returns:
            ``(z, Zb, Gb, est)``: the state at the end; with ``record``, the state and the
            right-hand side at the start of every sub-interval (``(P, m)`` each) and the
            embedded error estimate per copy (root of the sum of squares over the
            sub-intervals), else None.
        """
        h = self.h
        z = self.y0.copy()
        P = T0.shape[1]
        ns = _B.size
        G = np.empty((ns + 1, self.m))
        Zb = np.empty((P, self.m)) if record else None
        Gb = np.empty((P, self.m)) if record else None
        est = np.zeros(self.m) if record else None
        rc, tc = self.row_cluster, self.term_cluster
        G0 = None
        for p in range(P):
            Lp = L[:, p]
            Lr = h * Lp[rc]
            Lt = Lp[tc]
            t0 = T0[:, p][tc]
            for i in range(ns):
                if i == 0 and G0 is not None:
                    G[0] = G0  # the end of the previous sub-interval (first same as last)
                    continue
                Zi = z if i == 0 else z + Lr * _comb(_A[i, :i], G[:i])
                G[i] = self.rhs(Zi, t0 + _C[i] * Lt)
            if record:
                Zb[p] = z
                Gb[p] = G[0]
            z = z + Lr * _comb(_B, G[:ns])
            if record or p < P - 1:
                G0 = self.rhs(z, t0 + Lt)
                if record:
                    G[ns] = G0
                    e = Lr * _comb(_E, G)
                    est += e * e
        if record:
            np.sqrt(est, out=est)
        return z, Zb, Gb, est
