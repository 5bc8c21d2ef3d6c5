"""The SCP subproblem with ``link`` budgets: a small interior-point method, certified by its dual.

After the exact reformulations of :mod:`rhcast.control._qp` (one variable ``y_v`` per active
link pair, counted twice in the cost and in the rows; the trust region and the bounds as one
box; rows fixed by their range over the box) the subproblem is::

    minimise    F(y) = m |y|^2 + c . y + C0 + rho * sum_{r in K} max(a_r . y + o_r, 0)
    subject to  lo <= y <= hi,   sum_{v at i} y_v <= mu_i   for every node i

(``m = 2``; ``c`` and ``C0`` are the rows positive over the whole box, ``K`` the rows that
change sign in it). A pair's rate sits in the budget rows of both its ends, so the
minimiser of the Lagrangian over the box and the budget rows is no projection (as it is
for ``receiver`` / ``sender`` budgets, :mod:`rhcast.control._dual_qp`), and dualising the
budget rows too leaves a dual whose Newton steps cross the kinks of an LP-like problem one
at a time. So the primal is solved by a primal-dual interior-point method (Mehrotra's
predictor-corrector) with one slack ``t_r >= max(a_r . y + o_r, 0)`` per row of ``K``:

- Only budget rows that can bind are constraints (``sum_{v at i} hi_v > mu_i``).
- The Newton system is reduced exactly to one small dense system: the box and the ``t``
  are diagonal and are eliminated, which leaves ``H dy = r`` with
  ``H = diag(d) + C^T Omega C`` (``C`` the budget rows that can bind over the rows of
  ``K``, ``d >= 2 m``), solved through ``S = Omega^-1 + C diag(1/d) C^T`` (one row per
  binding budget row and per row of ``K``: ~17 at 15 robots), one Cholesky per step for
  both the predictor and the corrector.
- **Certificate.** Every iterate gives multipliers ``z_r in [0, rho]`` (rows of ``K``; the
  rows positive over the box have ``rho``) and ``nu_i >= 0`` (budget rows), hence the
  dual value ``D(z, nu) = min_{lo <= y <= hi} L(y, z, nu)``, separable and exact (one clip
  per variable), a lower bound on the optimum; and a point ``y'`` of the feasible set (the
  iterate clipped to the box and scaled into the budget rows), hence an upper bound
  ``F(y')``. The solve stops when ``F(y') - D <= tol (1 + |F(y')|)`` (``tol = 1e-10``, as
  the dual solver of the other budgets; Clarabel's own is ``1e-8``) and returns ``y'``:
  optimal to that tolerance whatever path led there. A solve that does not certify
  within ``MAX_ITER`` steps returns ``None`` (the caller then uses Clarabel).

**Same numbers with and without the compiled kernels.** Every sum is sequential in a fixed
order (``np.bincount`` over entries listed by variable, then row; the Cholesky
factorisation and its solves entry by entry), so the compiled kernel ``qp_link`` of
:mod:`rhcast.comms._jit_kernels` repeats the same floating-point operations in the same
order and returns the same bits (``tests/comms/test_jit_link_qp.py``).
"""

from __future__ import annotations

import numpy as np

from rhcast.comms import _jit
from rhcast.control._dual_qp import _cholesky_factor, _run_pairs, _seq_sum, _solve_factored

__all__ = ["solve_link", "TOL", "MAX_ITER"]

#: Relative duality gap at which a solve is certified optimal.
TOL = 1e-10
#: Interior-point steps before giving up (the caller then solves with Clarabel).
MAX_ITER = 40
#: Fraction of the step to the boundary taken by every step.
STEP = 0.99
#: Relative gap below which every step first tries the active set its iterate points to.
POLISH_GAP = 1e-3
#: The cost's weight of a pair's rate (its two directions).
MULT = 2.0


def _bincount(idx, w, n):
    """``out[j] = sum of w[t] with idx[t] == j``, added in the order of ``t`` (float even when empty)."""
    return np.bincount(idx, weights=w, minlength=n).astype(np.float64, copy=False)


def reduce_link(act, lb, ub, center, radius, pair, rows, cols, jac, off, rho, mu):
    """The reformulated problem (module docstring) from the edge-list data of one subproblem.

    Returns:
        ``(lead, lo, hi, c, c0, kept, o_K, ent_var, ent_row, ent_val, mu_b, nbb)``: the first
        edge of each active pair, the box, the linear cost and its constant, the rows of
        ``K`` and their offsets, the entries of ``C`` (by variable, then row: the binding
        budget rows ``0 .. nbb-1`` in node order, then the rows of ``K``) and the binding
        rows' budgets.
    """
    k = jac.shape[0]
    lo_e = np.maximum(lb, center - radius)
    hi_e = np.minimum(ub, center + radius)
    lead = act[act < pair[act]]
    mate = pair[lead]
    V = lead.size
    lo = np.maximum(lo_e[lead], lo_e[mate])
    hi = np.minimum(hi_e[lead], hi_e[mate])
    Jv = jac[:, lead] + jac[:, mate]
    # every row's range over the box (sequential sums over the variables)
    pos = Jv > 0
    rr = np.repeat(np.arange(k), V)
    up = _bincount(rr, np.where(pos, Jv * hi, Jv * lo).ravel(), k)
    down = _bincount(rr, np.where(pos, Jv * lo, Jv * hi).ravel(), k)
    at_rho = off + down >= 0.0
    kept = np.flatnonzero(~at_rho & (off + up > 0.0))
    ra = np.flatnonzero(at_rho)
    # the rows positive over the box: linear cost rho * sum_r a_r (rows in order), constant
    cv = np.repeat(np.arange(V)[None, :], ra.size, axis=0).T.ravel()  # by variable, then row
    c = rho * _bincount(cv, Jv[ra].T.ravel(), V)
    c0 = rho * _seq_sum(off[ra])
    # budget rows that can bind: sum of the box's upper ends over the row above the budget
    ni, nj = rows[lead], cols[lead]
    n = mu.size
    cap = _bincount(np.stack([ni, nj], axis=1).ravel(), np.repeat(hi, 2), n)
    binding = cap > mu
    bidx = np.cumsum(binding) - 1
    nbb = int(np.count_nonzero(binding))
    mu_b = mu[binding]
    # entries of C by variable: its binding budget rows (ascending), then its rows of K
    bi = np.where(binding[ni], bidx[ni], -1)
    bj = np.where(binding[nj], bidx[nj], -1)
    b1, b2 = np.minimum(bi, bj), np.maximum(bi, bj)
    JK = Jv[kept]
    ent_var, ent_row, ent_val = [], [], []
    for v in range(V):
        for b in (b1[v], b2[v]):
            if b >= 0:
                ent_var.append(v)
                ent_row.append(b)
                ent_val.append(1.0)
        for q in np.flatnonzero(JK[:, v] != 0.0):
            ent_var.append(v)
            ent_row.append(nbb + q)
            ent_val.append(JK[q, v])
    return (lead, lo, hi, c, c0, kept, off[kept], np.array(ent_var, dtype=np.int64),
            np.array(ent_row, dtype=np.int64), np.array(ent_val, dtype=np.float64), mu_b, nbb)


class _Link:
    """One reduced problem and the structured operations of its interior-point method."""

    def __init__(self, lo, hi, c, c0, o_K, ent_var, ent_row, ent_val, mu_b, nbb, rho):
        self.lo, self.hi, self.c, self.c0, self.o, self.mu_b, self.rho = lo, hi, c, c0, o_K, mu_b, rho
        self.ev, self.er, self.ex = ent_var, ent_row, ent_val
        self.V, self.K, self.nbb = lo.size, o_K.size, nbb
        self.R = nbb + o_K.size
        # pairs (p <= q) of every variable's entries, by variable then p then q: the upper
        # triangle of C diag(.) C^T in a fixed order
        pa, pb = _run_pairs(ent_var)
        self.p_flat = ent_row[pa] * self.R + ent_row[pb]
        self.p_w = ent_val[pa] * ent_val[pb]
        self.p_v = ent_var[pa]

    def C(self, x):
        """``C x`` (``(R,)``)."""
        return _bincount(self.er, self.ex * x[self.ev], self.R)

    def CT(self, u):
        """``C^T u`` (``(V,)``)."""
        return _bincount(self.ev, self.ex * u[self.er], self.V)

    def certificate(self, y, lam_b, lam_a):
        """``(F, D, y')``: the cost of the feasible point ``y'`` made from ``y`` and the dual
        value of the multipliers ``nu = max(lam_b, 0)``, ``z = clip(lam_a, 0, rho)``."""
        V, nbb, rho, m = self.V, self.nbb, self.rho, MULT
        lo, hi = self.lo, self.hi
        yp = np.minimum(np.maximum(y, lo), hi)
        # scale the excess over lo of every over-budget row down to its room
        if nbb:
            bm = self.er < nbb
            ev, er = self.ev[bm], self.er[bm]
            ex = yp - lo
            tot = _bincount(er, ex[ev], nbb)
            room = self.mu_b - _bincount(er, lo[ev], nbb)
            f = np.where(tot > room, np.maximum(room, 0.0) / np.maximum(tot, 1e-300), 1.0)
            sc = np.ones(V)
            np.minimum.at(sc, ev, f[er])
            yp = np.minimum(np.maximum(lo + ex * sc, lo), hi)
        g = self.C(yp)[nbb:] + self.o
        F = (m * _seq_sum(yp * yp) + _seq_sum(self.c * yp)) + self.c0 + rho * _seq_sum(np.maximum(g, 0.0))
        nu = np.maximum(lam_b, 0.0)
        z = np.minimum(np.maximum(lam_a, 0.0), rho)
        u = self.c + self.CT(np.concatenate([nu, z]))
        ys = np.minimum(np.maximum(u * (-0.5 / m), lo), hi)
        D = ((_seq_sum((m * ys + u) * ys) + _seq_sum(z * self.o)) + self.c0) - _seq_sum(nu * self.mu_b)
        return F, D, yp


def _polish(pb, s, lam):
    """The point and multipliers of the active set the iterate points to (module docstring).

    A constraint whose multiplier exceeds its slack is taken as active; the equality-constrained
    QP of that guess (free variables, active budget rows and rows of ``K`` at their kink; the
    rows of ``K`` whose slack ``t`` is active costed linearly) has a closed-form solution
    through one small Cholesky. Returns ``(y, lam_b, lam_a)`` or None (a singular system).
    """
    V, K, nbb, R, rho, m = pb.V, pb.K, pb.nbb, pb.R, pb.rho, MULT
    iu, il, ib, ia, it_ = 0, V, 2 * V, 2 * V + nbb, 2 * V + nbb + K
    up = lam[iu:il] > s[iu:il]
    down = (lam[il:ib] > s[il:ib]) & ~up
    free = ~(up | down)
    on_a = lam[ia:it_] > s[ia:it_]
    kink = on_a & (lam[it_:] > s[it_:])
    plus = on_a & ~kink
    arow = np.concatenate([lam[ib:ia] > s[ib:ia], kink])
    fw = free.astype(np.float64)
    g = pb.c + pb.CT(np.concatenate([np.zeros(nbb), np.where(plus, rho, 0.0)]))
    yfix = np.where(up, pb.hi, np.where(down, pb.lo, 0.0))
    rhs = -pb.C(fw * g) - (2.0 * m) * (np.concatenate([pb.mu_b, -pb.o]) - pb.C(yfix))
    S = _bincount(pb.p_flat, pb.p_w * fw[pb.p_v], R * R).reshape(R, R)
    off = ~arow
    S[off, :] = 0.0
    S[:, off] = 0.0
    S[off, off] = 1.0
    rhs[off] = 0.0
    S = np.triu(S) + np.triu(S, 1).T
    if not _cholesky_factor(S):
        return None
    nu = _solve_factored(S, rhs)
    y = np.where(free, (-(g + pb.CT(nu))) / (2.0 * m), yfix)
    return y, nu[:nbb], np.where(kink, nu[nbb:], np.where(plus, rho, 0.0))


def _max_step(s, ds, lam, dl) -> float:
    """The largest ``a <= 1`` with ``s + a ds >= 0`` and ``lam + a dl >= 0``."""
    a = 1.0
    neg = ds < 0.0
    if neg.any():
        a = min(a, float(np.min(-s[neg] / ds[neg])))
    neg = dl < 0.0
    if neg.any():
        a = min(a, float(np.min(-lam[neg] / dl[neg])))
    return a


def solve_reduced_numpy(lo, hi, c, c0, o_K, ent_var, ent_row, ent_val, mu_b, nbb, rho, *,
                        tol: float = TOL, max_iter: int = MAX_ITER):
    """The interior-point method on a reduced problem (:func:`reduce_link`), in numpy.

    Returns:
        ``(y, iterations)``; ``y`` (the certified feasible point) is None when the gap did
        not close within ``max_iter`` steps or a factorisation failed.
    """
    pb = _Link(lo, hi, c, c0, o_K, ent_var, ent_row, ent_val, mu_b, nbb, float(rho))
    V, K, R, rho, m = pb.V, pb.K, pb.R, pb.rho, MULT
    mc = 2 * V + nbb + 2 * K
    iu, il, ib, ia, it_ = 0, V, 2 * V, 2 * V + nbb, 2 * V + nbb + K  # constraint groups
    # start: the box's midpoint, hinge slacks above the rows by half their range, multipliers
    # that make the stationarity of y and t exact
    y = 0.5 * (lo + hi)
    wid = 0.5 * (hi - lo)
    cy = pb.C(y)
    aw = _bincount(ent_row, np.abs(ent_val) * wid[ent_var], R)[nbb:]  # half of each row's range
    gK = cy[nbb:] + o_K
    t = np.maximum(gK, 0.0) + aw
    s = np.concatenate([wid, wid, np.maximum(mu_b - cy[:nbb], 0.5 * _bincount(ent_row, wid[ent_var], R)[:nbb]),
                        t - gK, t])
    mu0 = 0.5 * rho * (_seq_sum(aw) / K) if K else 1.0
    lam_b = mu0 / s[ib:ia]
    lam_a = np.full(K, 0.5 * rho)
    gy = (2.0 * m * y + c) + pb.CT(np.concatenate([lam_b, lam_a]))
    lam = np.concatenate([np.maximum(-gy, 0.0) + mu0 / wid, np.maximum(gy, 0.0) + mu0 / wid, lam_b,
                          lam_a, np.full(K, 0.5 * rho)])
    # the primal residual G x + s - h: 0 but in the budget rows by construction, and carried
    # by its recursion r <- (1 - a) r (computed afresh it is rounding noise ~1e-16, which the
    # weights lam / s of the active constraints amplify without bound)
    rp = np.zeros(mc)
    rp[ib:ia] = (cy[:nbb] + s[ib:ia]) - mu_b
    for it in range(max_iter + 1):
        F, D, yp = pb.certificate(y, lam[ib:ia], lam[ia:it_])
        if F - D <= tol * (1.0 + abs(F)):
            return yp, it
        if it == max_iter:
            break
        if F - D <= POLISH_GAP * (1.0 + abs(F)):
            pol = _polish(pb, s, lam)
            if pol is not None:
                F, D, yp = pb.certificate(*pol)
                if F - D <= tol * (1.0 + abs(F)):
                    return yp, it
        rd_y = (2.0 * m * y + c) + ((lam[iu:il] - lam[il:ib]) + pb.CT(lam[ib:it_]))
        rd_t = (rho - lam[ia:it_]) - lam[it_:]
        mu = _seq_sum(s * lam) / mc
        if not np.isfinite(mu):
            break
        w = lam / s
        d = (2.0 * m + w[iu:il]) + w[il:ib]
        dinv = 1.0 / d
        ob = s[ib:ia] / lam[ib:ia]
        oa = s[ia:it_] / lam[ia:it_]
        ot = s[it_:] / lam[it_:]
        S = _bincount(pb.p_flat, pb.p_w * dinv[pb.p_v], R * R).reshape(R, R)
        S[np.diag_indices(R)] += np.concatenate([ob, oa + ot])
        S = np.triu(S) + np.triu(S, 1).T
        if not _cholesky_factor(S):
            break

        def direction(rc):
            # the Newton system with the bounds' and the t's multipliers eliminated: solved
            # for the multipliers of C (then y's and t's stationarity hold to rounding)
            zeta = (lam * rp - rc) / s
            gy = (-rd_y - zeta[iu:il]) + zeta[il:ib]
            zt = zeta[it_:] - rd_t
            e = np.concatenate([-(zeta[ib:ia] * ob), zt * ot - zeta[ia:it_] * oa])
            dlc = _solve_factored(S, pb.C(dinv * gy) - e)
            dy = dinv * (gy - pb.CT(dlc))
            dla = dlc[nbb:]
            dt = (zt + dla) * ot
            cdy = pb.C(dy)
            ds = np.concatenate([-rp[iu:il] - dy, dy - rp[il:ib], -rp[ib:ia] - cdy[:nbb],
                                 -rp[ia:it_] - (cdy[nbb:] - dt), dt - rp[it_:]])
            dl = np.concatenate([w[iu:il] * dy + zeta[iu:il], zeta[il:ib] - w[il:ib] * dy, dlc[:nbb], dla,
                                 rd_t - dla])
            return dy, dt, ds, dl

        sl = s * lam
        dy, dt, ds, dl = direction(sl)
        a = _max_step(s, ds, lam, dl)
        mu_aff = _seq_sum((s + a * ds) * (lam + a * dl)) / mc
        ratio = mu_aff / mu
        sigma = min(1.0, (ratio * ratio) * ratio)
        dy, dt, ds, dl = direction((sl + ds * dl) - sigma * mu)
        a = STEP * _max_step(s, ds, lam, dl)
        y = y + a * dy
        s = s + a * ds
        lam = lam + a * dl
        rp = (1.0 - a) * rp
    return None, it


def _as_i8(a) -> np.ndarray:
    if type(a) is np.ndarray and a.dtype == np.int64 and a.flags.c_contiguous:
        return a
    return np.ascontiguousarray(a, dtype=np.int64)


def _as_f8(a) -> np.ndarray:
    if type(a) is np.ndarray and a.dtype == np.float64 and a.flags.c_contiguous:
        return a
    return np.ascontiguousarray(a, dtype=np.float64)


def solve_link(act, lb, ub, center, radius, pair, rows, cols, jac, off, rho, mu, *,
               tol: float = TOL, max_iter: int = MAX_ITER):
    """Solve one ``link`` subproblem (module docstring) from its edge-list data.

    Args:
        act: active edges (ascending); lb, ub, center: ``(E,)``; radius: trust radius.
        pair, rows, cols: the budget's reverse edge, receiver and sender of every edge.
        jac: ``(k, E)`` linearised rows; off: ``(k,)`` their offsets; rho: slack price.
        mu: ``(n,)`` the nodes' budgets.
        tol, max_iter: certificate tolerance and interior-point steps.

    Returns:
        ``(w, iterations)``: ``(E,)`` edge rates (both directions of a pair equal, 0 off the
        active pairs), or None when the solve did not certify.
    """
    kern = _jit.kernel("qp_link")
    if kern is not None:
        # one argument layout (C-ordered int64 / float64, writable): one compiled specialization
        i8, f8 = _as_i8, _as_f8
        ok, w, it = kern(i8(act), f8(lb), f8(ub), f8(center), float(radius), i8(pair), i8(rows), i8(cols), f8(jac),
                         f8(off), float(rho), f8(mu), float(tol), int(max_iter), float(STEP), float(POLISH_GAP))
        return (w if ok else None), int(it)
    return _solve_link_numpy(act, lb, ub, center, radius, pair, rows, cols, jac, off, rho, mu, tol=tol,
                             max_iter=max_iter)


def _solve_link_numpy(act, lb, ub, center, radius, pair, rows, cols, jac, off, rho, mu, *, tol, max_iter):
    """:func:`solve_link` in numpy: the reference of the compiled kernel and its fallback."""
    lead, lo, hi, c, c0, kept, o_K, ev, er, ex, mu_b, nbb = reduce_link(act, lb, ub, center, radius, pair, rows,
                                                                       cols, jac, off, rho, mu)
    if np.any(hi <= lo):  # a pair whose box is a point: no interior (Clarabel takes it)
        return None, 0
    with np.errstate(all="ignore"):  # a failing solve may overflow on its way to None
        y, it = solve_reduced_numpy(lo, hi, c, c0, o_K, ev, er, ex, mu_b, nbb, rho, tol=tol, max_iter=max_iter)
    if y is None:
        return None, it
    w = np.zeros(lb.size)
    w[lead] = y
    w[pair[lead]] = y
    return w, it
