"""The SCP subproblem of the default cost with ``receiver`` / ``sender`` budgets, solved through its dual.

After the exact reformulations of :mod:`rhcast.control._qp` (one variable per active edge;
the trust region and the bounds as one box) the subproblem is::

    minimise    F(y) = |y|^2 + rho * sum_r max(a_r . y + o_r, 0)
    subject to  lo <= y <= hi,   sum_{e in g} y_e = T_g  for every budget row g

Clarabel solves it as a conic QP with one slack per row; its set-up and solve cost about a
millisecond at 15 nodes and three at 100, most of an SCP step at the heavily infeasible
first steps of a broadcast. Here the problem is solved through its dual, which is small:

- ``max(s, 0) = max_{0 <= l <= 1} l s``, so with one multiplier ``z_r in [0, rho]`` per row::

      D(z) = min_{y in Y} |y|^2 + z . (A y + o)   <=   F(y')   for every y' in Y,

  ``Y`` the box with the budget rows. The minimiser is a projection onto ``Y``,
  ``y(z) = P_Y(-A^T z / 2)``: ``clip(u_e - tau_g, lo_e, hi_e)`` with one level ``tau_g``
  per budget row, found exactly by sorting the breakpoints of each row's piecewise-linear
  sum (:func:`levels`). ``D`` is concave and differentiable with ``grad D = A y(z) + o``;
  its generalised Hessian is ``-A Pi A^T / 2``, ``Pi`` the projection's Jacobian (the free
  variables, less each budget row's mean over its free variables).
- A row whose value is ``>= 0`` everywhere in the box has ``z_r = rho`` at the optimum (its
  hinge is linear there), one whose value is ``<= 0`` everywhere has ``z_r = 0``: they are
  fixed, as the conic assembly turns them into a linear cost or drops them.
- The other multipliers are found by Bertsekas' projected Newton method: multipliers at a
  bound whose gradient points out of the box are held, the others take the step
  ``(M_FF + delta I) d = 2 g_F`` (``M = A Pi A^T``, a dense Cholesky of at most one row per
  linearised row), then an Armijo search along the projected arc ``P(z + a d)``.
  ``delta = 1e-4 |P(z + g) - z|`` (a Levenberg-Marquardt term that vanishes at the
  solution) keeps the steps of multipliers whose rows have no free variable finite;
  without it such a step is clipped to a bound and the arc search halves every other
  component with it.
- **Certificate.** Every iterate's ``y(z)`` is a point of ``Y``, so ``F(y(z)) - D(z)``
  bounds its distance to the optimum. The solve stops when that gap is at most
  ``tol (1 + |F|)`` (``tol = 1e-10``; Clarabel's own is ``1e-8``): the returned point is
  optimal to that tolerance whatever path led there. A solve that does not certify within
  ``MAX_ITER`` Newton steps returns ``None``, and the caller solves the QP with Clarabel.

**Same numbers with and without the compiled kernels.** Every sum here is sequential, in a
fixed order (``np.bincount``, whose accumulation is a loop over its entries, and
elementwise updates, including the Cholesky factorisation and its triangular solves), so
the compiled kernel ``qp_dual`` of :mod:`rhcast.comms._jit_kernels` repeats the same
floating-point operations in the same order and returns the same bits
(``tests/comms/test_jit.py``).
"""

from __future__ import annotations

import numpy as np

from rhcast.comms import _jit
from rhcast.errors import InputError

__all__ = ["solve_groups", "levels", "TOL", "MAX_ITER"]

#: Relative duality gap at which a solve is certified optimal.
TOL = 1e-10
#: Newton steps before giving up (the caller then solves with Clarabel).
MAX_ITER = 60
#: Armijo constant, and the most halvings of one arc search.
ARMIJO = 1e-4
HALVINGS = 40
#: Levenberg-Marquardt weight ``delta = REG |P(z + g) - z|`` (see the module docstring).
REG = 1e-4


def _seq_sum(x: np.ndarray) -> float:
    """``x[0] + x[1] + ...`` in that order (``np.bincount`` adds its weights one by one)."""
    if x.size == 0:
        return 0.0
    return float(np.bincount(np.zeros(x.size, dtype=np.int64), weights=x, minlength=1)[0])


def levels(u, lo, hi, grp, totals):
    """Levels ``tau_g`` with ``sum_{e in g} clip(u_e - tau_g, lo_e, hi_e) = T_g`` for every group.

    With ``a = u - lo`` and ``s = hi - lo`` a variable contributes ``clip(a - tau, 0, s)``:
    ``s`` up to ``tau = a - s``, then ``a - tau`` up to ``tau = a``, then 0. A group's sum is
    piecewise linear and decreasing; it is evaluated at every breakpoint (sorted within the
    group), the piece holding ``T_g - sum lo`` is found, and the level is then recomputed
    from the variables free on that piece, ``tau = (sum_free u - (T - sum_fixed y)) / n_free``.
    ``T_g`` must lie in ``[sum lo, sum hi]``.

    Returns:
        ``(tau, y, free)``: the levels, the projection ``clip(u - tau[grp], lo, hi)`` and its
        free variables (strictly inside their bounds).
    """
    ng = totals.size
    s = hi - lo
    a = u - lo
    on = np.flatnonzero(s > 0)
    need = totals - np.bincount(grp, weights=lo, minlength=ng)
    span = np.bincount(grp, weights=s, minlength=ng)
    ev_t = np.concatenate([a[on] - s[on], a[on]])
    ev_g = np.concatenate([grp[on], grp[on]])
    ev_d = np.concatenate([np.ones(on.size), -np.ones(on.size)])
    order = np.lexsort((ev_t, ev_g))
    t, eg, dn = ev_t[order], ev_g[order], ev_d[order]
    nev = t.size
    tau = np.zeros(ng)
    if nev:
        nfree = np.cumsum(dn)  # free variables just after each event (each group sums to 0)
        first = np.ones(nev, dtype=bool)
        first[1:] = eg[1:] != eg[:-1]
        lost = np.zeros(nev)
        lost[1:] = nfree[:-1] * (t[1:] - t[:-1])
        lost[first] = 0.0
        # the group's sum at each event: its span less what it lost since its first event
        start = np.flatnonzero(first)
        cum = np.cumsum(lost)
        val = span[eg] - (cum - np.repeat(cum[start], np.diff(np.append(start, nev))))
        hit = np.flatnonzero(val <= need[eg])
        idx = np.full(ng, nev)
        np.minimum.at(idx, eg[hit], hit)
        last = np.full(ng, np.nan)
        last[eg] = t  # each group's last event (eg is sorted)
        has = np.zeros(ng, dtype=bool)
        has[eg] = True
        none = has & (idx == nev)  # every value above the need (the last is 0 to rounding): all at lo
        tau[none] = last[none]
        at = np.flatnonzero(has & (idx < nev))
        p = idx[at]
        q = np.maximum(p - 1, 0)
        # on the piece (t[p-1], t[p]) the sum falls with slope -nfree[p-1]; at a group's
        # first event every variable is at hi
        tau[at] = np.where(first[p], t[p], t[q] + (val[q] - need[at]) / np.maximum(nfree[q], 1.0))
    v = u - tau[grp]
    free = (v > lo) & (v < hi)
    y = np.minimum(np.maximum(v, lo), hi)
    nf = np.bincount(grp, weights=free.astype(np.float64), minlength=ng)
    fixed = np.bincount(grp, weights=np.where(free, 0.0, y), minlength=ng)
    fu = np.bincount(grp, weights=np.where(free, u, 0.0), minlength=ng)
    ok = nf > 0
    tau = np.where(ok, (fu - (totals - fixed)) / np.maximum(nf, 1.0), tau)
    # the new level moves a free variable by rounding only, but keep it inside its box
    v = u - tau[grp]
    y = np.minimum(np.maximum(np.where(free, v, y), lo), hi)
    return tau, y, free


def _run_pairs(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every pair of positions ``(a, b)``, ``a <= b``, inside each run of equal values of the
    sorted ``keys``, by run, then ``a``, then ``b``."""
    L = np.searchsorted(keys, keys, side="right") - np.arange(keys.size)
    ia = np.repeat(np.arange(keys.size), L)
    return ia, ia + (np.arange(ia.size) - np.repeat(np.cumsum(L) - L, L))


class _Problem:
    """The arrays of one solve (sparse entries of ``A``; the Hessian's pair lists, made at the
    first Newton step, as many solves certify their starting point)."""

    def __init__(self, Jv, off, rho, lo, hi, grp, totals):
        self.k, self.V = Jv.shape
        self.off, self.rho, self.lo, self.hi, self.grp, self.totals = off, rho, lo, hi, grp, totals
        self.ng = totals.size
        ev, er = np.nonzero(Jv.T)  # entries by variable, then row
        self.ev, self.er, self.ex = ev, er, Jv[er, ev]
        # rows fixed by their range over the box
        pos = self.ex > 0
        up = np.bincount(er, weights=np.where(pos, self.ex * hi[ev], self.ex * lo[ev]), minlength=self.k)
        down = np.bincount(er, weights=np.where(pos, self.ex * lo[ev], self.ex * hi[ev]), minlength=self.k)
        self.at_rho = off + down >= 0.0
        self.at_zero = ~self.at_rho & (off + up <= 0.0)
        self._pairs = None

    def _hessian_pairs(self):
        """For every variable, the pairs (r1 <= r2) of its entries; for every group, the pairs
        of the rows its variables touch."""
        k, ev, er = self.k, self.ev, self.er
        ia, ib = _run_pairs(ev)
        ge = self.grp[ev] * k + er
        sup = np.unique(ge)  # sorted by group, then row
        sg, sr = sup // k, sup % k
        ja, jb = _run_pairs(sg)
        # (flat M1 index, weight, variable), the flat S of (group, row) of every entry, and
        # (flat M2 index, S index of (group, r1), of (group, r2), group)
        self._pairs = (er[ia] * k + er[ib], self.ex[ia] * self.ex[ib], ev[ia], ge,
                       sr[ja] * k + sr[jb], sup[ja], sup[jb], sg[ja])
        return self._pairs

    def evaluate(self, z):
        """``(D, F, g, y, free)`` at ``z``."""
        u = np.bincount(self.ev, weights=self.ex * z[self.er], minlength=self.V) * -0.5
        _, y, free = levels(u, self.lo, self.hi, self.grp, self.totals)
        g = np.bincount(self.er, weights=self.ex * y[self.ev], minlength=self.k) + self.off
        yy = _seq_sum(y * y)
        D = yy + _seq_sum(z * g)
        F = yy + self.rho * _seq_sum(np.maximum(g, 0.0))
        return D, F, g, y, free

    def hessian(self, free):
        """The upper triangle (with the diagonal) of ``A Pi A^T`` as a ``(k, k)`` array."""
        k = self.k
        p_flat, p_w, p_v, s_flat, g_flat, g_a, g_b, g_g = self._pairs or self._hessian_pairs()
        fw = free.astype(np.float64)
        M1 = np.bincount(p_flat, weights=p_w * fw[p_v], minlength=k * k)
        S = np.bincount(s_flat, weights=self.ex * fw[self.ev], minlength=self.ng * k)
        cnt = np.bincount(self.grp, weights=fw, minlength=self.ng)
        M2 = np.bincount(g_flat, weights=(S[g_a] * S[g_b]) / np.maximum(cnt[g_g], 1.0), minlength=k * k)
        return (M1 - M2).reshape(k, k)


def _cholesky_factor(A: np.ndarray) -> bool:
    """Right-looking Cholesky of the symmetric positive definite ``A`` in place (lower
    triangle: ``L``), every entry updated by one subtraction per step in a fixed order; False
    if a pivot is not > 0."""
    n = A.shape[0]
    for j in range(n):
        piv = A[j, j]
        if not piv > 0.0:
            return False
        d = np.sqrt(piv)
        A[j, j] = d
        A[j + 1:, j] = A[j + 1:, j] / d
        col = A[j + 1:, j]
        A[j + 1:, j + 1:] -= np.outer(col, col)
    return True


def _solve_factored(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(L L^T)^-1 b`` for the factor of :func:`_cholesky_factor`, by column-oriented
    triangular solves."""
    n = b.size
    x = b.copy()
    for j in range(n):  # L w = b
        x[j] = x[j] / L[j, j]
        x[j + 1:] -= L[j + 1:, j] * x[j]
    for j in range(n - 1, -1, -1):  # L^T x = w
        x[j] = x[j] / L[j, j]
        x[:j] -= L[j, :j] * x[j]
    return x


def _cholesky_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """``A^-1 b`` for symmetric positive definite ``A`` (overwritten), or None if a pivot is not > 0."""
    return _solve_factored(A, b) if _cholesky_factor(A) else None


def _check_shapes(Jv, off, lo, hi, grp, totals) -> None:
    """The shapes :func:`solve_groups` needs (the compiled kernel does not check its indices)."""
    if Jv.ndim != 2:
        raise InputError(f"Jv must be a (k, V) array; got shape {Jv.shape}")
    k, V = Jv.shape
    for name, arr, n in (("off", off, k), ("lo", lo, V), ("hi", hi, V), ("grp", grp, V)):
        if arr.shape != (n,):
            raise InputError(f"{name} must have shape ({n},) to match Jv {Jv.shape}; got {arr.shape}")
    if totals.ndim != 1:
        raise InputError(f"totals must be a 1-d array, one entry per budget row; got shape {totals.shape}")
    if V and (grp.min() < 0 or grp.max() >= totals.size):
        raise InputError(f"grp must hold budget rows 0 .. {totals.size - 1}; got values in "
                         f"[{grp.min()}, {grp.max()}]")


def solve_groups(Jv, off, rho, lo, hi, grp, totals, *, tol: float = TOL, max_iter: int = MAX_ITER):
    """Solve one subproblem (module docstring) in the variables ``y``.

    Runs the compiled kernel ``qp_dual`` when the kernels are on (the same numbers, see the
    module docstring), else :func:`_solve_groups_numpy`.

    Args:
        Jv: ``(k, V)`` linearised rows; ``off``: ``(k,)`` their offsets.
        rho: price of a unit of slack (> 0).
        lo, hi: ``(V,)`` the box (``lo <= hi``).
        grp: ``(V,)`` budget row of each variable (``0 .. ng-1``, each row used).
        totals: ``(ng,)`` right-hand sides, each within its row's box sums.
        tol, max_iter: certificate tolerance and Newton steps.

    Returns:
        ``(y, iterations)``; ``y`` is None when the gap did not close within ``max_iter``.
    """
    Jv = np.ascontiguousarray(Jv, dtype=np.float64)
    off = np.ascontiguousarray(off, dtype=np.float64)
    lo = np.ascontiguousarray(lo, dtype=np.float64)
    hi = np.ascontiguousarray(hi, dtype=np.float64)
    grp = np.ascontiguousarray(grp, dtype=np.int64)
    totals = np.ascontiguousarray(totals, dtype=np.float64)
    _check_shapes(Jv, off, lo, hi, grp, totals)
    kern = _jit.kernel("qp_dual")
    if kern is not None:
        ok, y, it = kern(Jv, off, float(rho), lo, hi, grp, totals, float(tol), int(max_iter), float(REG),
                         float(ARMIJO), int(HALVINGS))
        return (y if ok else None), int(it)
    return _solve_groups_numpy(Jv, off, rho, lo, hi, grp, totals, tol=tol, max_iter=max_iter)


def _solve_groups_numpy(Jv, off, rho, lo, hi, grp, totals, *, tol: float = TOL, max_iter: int = MAX_ITER):
    """:func:`solve_groups` in numpy: the reference of the compiled kernel and its fallback
    (the arrays as :func:`solve_groups` converted and checked them)."""
    rho = float(rho)
    pb = _Problem(Jv, off, rho, lo, hi, grp, totals)
    fixed = pb.at_rho | pb.at_zero
    z = np.where(pb.at_rho, rho, 0.0)
    D, F, g, y, free = pb.evaluate(z)
    for it in range(max_iter + 1):
        if F - D <= tol * (1.0 + abs(F)):
            return y, it
        if it == max_iter:
            break
        step = np.minimum(np.maximum(z + g, 0.0), rho) - z
        step[fixed] = 0.0
        res = np.sqrt(_seq_sum(step * step))
        eps = min(1e-9 * rho, res)
        held = fixed | ((z <= eps) & (g < 0.0)) | ((z >= rho - eps) & (g > 0.0))
        fr = np.flatnonzero(~held)
        d = np.where(held & ~fixed, g, 0.0)
        if fr.size:
            U = pb.hessian(free)
            Mf = U[np.ix_(fr, fr)]
            Mf = np.triu(Mf) + np.triu(Mf, 1).T
            reg = max(1e-12 * (1.0 + float(np.max(np.abs(np.diag(Mf))))), REG * res)
            Mf[np.diag_indices(fr.size)] += reg
            sol = _cholesky_solve(Mf, g[fr])
            d[fr] = g[fr] if sol is None else 2.0 * sol
        a = 1.0
        for _ in range(HALVINGS):
            zn = np.minimum(np.maximum(z + a * d, 0.0), rho)
            Dn, Fn, gn, yn, fn = pb.evaluate(zn)
            if Fn - Dn <= tol * (1.0 + abs(Fn)):  # a trial point that certifies itself
                return yn, it + 1
            if Dn >= D + ARMIJO * _seq_sum(g * (zn - z)):
                break
            a *= 0.5
        else:
            break  # no ascent along the arc: the gap is at rounding level or the model is degenerate
        z, D, F, g, y, free = zn, Dn, Fn, gn, yn, fn
    return None, it
