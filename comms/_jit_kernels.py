"""The numba kernels behind :mod:`rhcast.comms._jit` (imported only when first needed).

Module-level functions so that numba can cache their machine code on disk (``cache=True``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_njit = numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")


@_njit
def _clip_state(y, yc):
    """``yc = clip(y, 0, 1)``."""
    for i in range(y.size):
        v = y[i]
        yc[i] = 0.0 if v < 0.0 else (1.0 if v > 1.0 else v)


@_njit
def _edge_terms(yc, n, i, j):
    """The edge terms of ``comms.moment_closure.edge_terms`` for the edge ``j -> i`` of the
    clipped state ``yc``, in its operations: ``(omu, un_i, a_in, a3, ga, oml, ln_i, lic, xb,
    gb, xc, gc, gd)``."""
    omu = 1.0 - yc[i]
    un_i = yc[2 * n + i]
    a_in = omu if omu < un_i else un_i
    a3 = yc[j]
    ga = a_in if a_in < a3 else a3
    oml = 1.0 - yc[n + i]
    ln_i = yc[3 * n + i]
    lic = yc[n + j]
    xb = (oml if oml > ln_i else ln_i) + lic - 1.0
    gb = xb if xb > 0.0 else 0.0
    xc = un_i + lic - 1.0
    gc = xc if xc > 0.0 else 0.0
    gd = ln_i if ln_i < a3 else a3
    return omu, un_i, a_in, a3, ga, oml, ln_i, lic, xb, gb, xc, gc, gd


@_njit
def _rhs_core(y, n, rows, cols, w, tol, want_codes, yc, f, codes):
    """``f = Closure.rhs(y)`` (``edge_terms`` and ``assemble_rhs``: per-receiver sums in edge
    order, the ``un``/``ln`` rows negated after summing) and, if ``want_codes``, the branch
    codes of ``moment_closure._branch_codes`` into ``codes``."""
    _clip_state(y, yc)
    for i in range(4 * n):
        f[i] = 0.0
    for e in range(rows.size):
        i = rows[e]
        omu, un_i, a_in, a3, ga, oml, ln_i, lic, xb, gb, xc, gc, gd = _edge_terms(yc, n, i, cols[e])
        we = w[e]
        f[i] += we * ga
        f[n + i] += we * gb
        f[2 * n + i] += we * gc
        f[3 * n + i] += we * gd
        if want_codes:
            lim = ga + tol
            codes[0, e] = (2 if un_i > lim else 1) if omu > lim else 0
            codes[1, e] = (2 if lic - yc[n + i] < gb - tol else 1) if gb > tol else 0
            codes[2, e] = 1 if gc > tol else 0
            codes[3, e] = 1 if ln_i > gd + tol else 0
    for i in range(2 * n, 4 * n):
        f[i] = -f[i]


@_njit
def closure_rhs(y, n, rows, cols, w, yc, f):
    """``f = Closure.rhs(y)`` into ``f`` (``yc``: a work array of the state's size)."""
    _rhs_core(y, n, rows, cols, w, 0.0, False, yc, f, np.empty((4, 0), dtype=np.int8))


@_njit
def closure_rk4(y0, n, rows, cols, w, hh, steps):
    """``steps`` RK4 steps of length ``hh`` from ``y0`` (the map of ``rk4_step``)."""
    D = 4 * n
    y = y0.copy()
    k1 = np.empty(D)
    k2 = np.empty(D)
    k3 = np.empty(D)
    k4 = np.empty(D)
    tmp = np.empty(D)
    yc = np.empty(D)
    half = hh / 2
    sixth = hh / 6
    for _ in range(steps):
        closure_rhs(y, n, rows, cols, w, yc, k1)
        for i in range(D):
            tmp[i] = y[i] + half * k1[i]
        closure_rhs(tmp, n, rows, cols, w, yc, k2)
        for i in range(D):
            tmp[i] = y[i] + half * k2[i]
        closure_rhs(tmp, n, rows, cols, w, yc, k3)
        for i in range(D):
            tmp[i] = y[i] + hh * k3[i]
        closure_rhs(tmp, n, rows, cols, w, yc, k4)
        for i in range(D):
            y[i] = y[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    return y


@_njit
def stage_record(y, nz_in, n, m, r, c, w, lr, UIr, LIr, UNr, LNr, UIc, LIc, unin, full_of_local, slot, nnz,
                 pat_row, pat_col, wcoef, col_edge, dir_rows, tol, f):
    """One recorded stage of :meth:`rhcast.comms.closure_sensitivity._Propagator._stage`.

    Writes ``f(y)`` into ``f`` and returns the arrays of the stage's record and the support
    of its tangent, computed with the numpy code's operations in its order (equal bit for
    bit; the tests compare both). The edges are sorted by receiver (as the propagator's
    are). A stage of :func:`rmc_run` without its work arrays (:func:`_jf_stage`).
    """
    M = r.size
    seg = _jf_segments(lr, m)
    nzK = np.empty(4 * m + 1, dtype=np.bool_)
    ints, floats, bools, counts, any_nz = _jf_stage(
        y, nz_in, n, m, r, c, w, lr, UIr, LIr, UNr, LNr, UIc, LIc, unin, full_of_local, slot, nnz, pat_row,
        pat_col, wcoef, col_edge, dir_rows, tol, seg, f, nzK, np.empty(4 * n), np.empty((7, M)), np.empty(nnz),
        np.empty((5, m)), np.empty(4 * M + 3 * 4 * m, dtype=np.int64), np.empty(4 * m + 1, dtype=np.bool_),
        np.empty((2, m), dtype=np.bool_))
    return ints, floats, bools, counts, any_nz, nzK


@_njit
def _offsets(counts):
    """Segment starts of a packed record: ``(ints, floats, bools)`` offsets, each with its end.

    ints: krow, kcol, ta_n, tb_n, ea rows / r2 / r3, eb rows / r2 / r3, ec rows / r2, ed rows /
    r2, clip out / lo / hi; floats: data, dvals (4K), ta_w, tb_w, ea_w, eb_w, ec_w, ed_w;
    bools: ea sel2 / ntie, eb sel2 / ntie.
    """
    nkeep, nta, ntb, na, nb, ncc, nd = counts[0], counts[1], counts[2], counts[3], counts[4], counts[5], counts[6]
    no, nl, nh, K = counts[7], counts[8], counts[9], counts[10]
    il = (nkeep, nkeep, nta, ntb, na, na, na, nb, nb, nb, ncc, ncc, nd, nd, no, nl, nh)
    fl = (nkeep, 4 * K, nta, ntb, na, nb, ncc, nd)
    bl = (na, na, nb, nb)
    io = np.zeros(18, dtype=np.int64)
    for k in range(17):
        io[k + 1] = io[k] + il[k]
    fo = np.zeros(9, dtype=np.int64)
    for k in range(8):
        fo[k + 1] = fo[k] + fl[k]
    bo = np.zeros(5, dtype=np.int64)
    for k in range(4):
        bo[k + 1] = bo[k] + bl[k]
    return io, fo, bo


@_njit
def _clip_tangent(ints, io, Sin, pos, scratch, inplace):
    """The clipped input tangent (``_Propagator._clip_tangent``): ``Sin`` itself, or ``scratch``."""
    dummy = Sin.shape[0] - 1
    K = Sin.shape[1]
    change = False
    for q in range(io[14], io[15]):
        if pos[ints[q]] != dummy:
            change = True
            break
    if not change:
        for q in range(io[15], io[16]):
            p = pos[ints[q]]
            if p != dummy:
                for k in range(K):
                    if Sin[p, k] < 0.0:
                        change = True
                        break
            if change:
                break
    if not change:
        for q in range(io[16], io[17]):
            p = pos[ints[q]]
            if p != dummy:
                for k in range(K):
                    if Sin[p, k] > 0.0:
                        change = True
                        break
            if change:
                break
    if not change:
        return Sin
    S = Sin
    if not inplace:
        for p in range(Sin.shape[0]):
            for k in range(K):
                scratch[p, k] = Sin[p, k]
        S = scratch
    for q in range(io[14], io[15]):
        p = pos[ints[q]]
        if p != dummy:
            for k in range(K):
                S[p, k] = 0.0
    for q in range(io[15], io[16]):
        p = pos[ints[q]]
        if p != dummy:
            for k in range(K):
                if S[p, k] < 0.0:
                    S[p, k] = 0.0
    for q in range(io[16], io[17]):
        p = pos[ints[q]]
        if p != dummy:
            for k in range(K):
                if S[p, k] > 0.0:
                    S[p, k] = 0.0
    return S


@_njit
def _inner_ties(ints, floats, i0, i1, f0, row_off, pair_off, lower, Sc, pos, scale, Kt):
    """The inner-tie corrections of :func:`packed_tangent` for the nodes ``ints[i0:i1]``: the
    row ``row_off + node`` gets ``c (S[pair_off + node] + S[row])`` kept ``<= 0`` (``lower``,
    the u rows) or ``>= 0`` (the l rows)."""
    dummy = Sc.shape[0] - 1
    K = Sc.shape[1]
    for q in range(i1 - i0):
        node = ints[i0 + q]
        pr = pos[row_off + node]
        if pr != dummy:
            pn = pos[pair_off + node]
            c = floats[f0 + q] * scale
            for k in range(K):
                v = Sc[pn, k] + Sc[pr, k]
                if lower:
                    if not (v <= 0.0):
                        v = 0.0
                elif not (v >= 0.0):
                    v = 0.0
                Kt[pr, k] += v * c


@_njit
def _edge_ties(ints, floats, bools, i0, i1, i2, b0, b1, f0, lower, Sc, pos, scale, Kt):
    """The edge-tie corrections of :func:`packed_tangent`: rows ``ints[i0:i1]``, inner
    operands ``ints[i1:i2]`` and sender rows ``ints[i2:]``; the inner operand is the selected
    one, or at a tie the smaller (``lower``: the a terms, then ``min`` with the sender's row)
    or the larger (the b terms, then the hinge of the sum with the sender's row)."""
    dummy = Sc.shape[0] - 1
    K = Sc.shape[1]
    for q in range(i1 - i0):
        o = pos[ints[i0 + q]]
        if o != dummy:
            p2 = pos[ints[i1 + q]]
            p3 = pos[ints[i2 + q]]
            sel2 = bools[b0 + q]
            ntie = bools[b1 + q]
            c = floats[f0 + q] * scale
            for k in range(K):
                t1 = -Sc[o, k]
                t2 = Sc[p2, k]
                tin = t2 if sel2 else t1
                if lower:
                    if ntie:
                        tin = t1 if t1 <= t2 else t2
                    t3 = Sc[p3, k]
                    v = tin if tin <= t3 else t3
                else:
                    if ntie:
                        tin = t1 if t1 >= t2 else t2
                    v = tin + Sc[p3, k]
                    if not (v >= 0.0):
                        v = 0.0
                Kt[o, k] += v * c


@_njit
def packed_tangent(ints, floats, bools, counts, any_nz, Sin, pos, dsel, flat, scale, Kt, scratch, inplace, m):
    """``Kt = scale * (tangent of one right-hand-side evaluation)`` (``_Propagator._stage_tangent``)
    from a packed record of :func:`stage_record`.

    The operations of the numpy code in its order: the linear part row by row in entry
    order (as scipy's ``csr_matvecs``), then the inner-tie, edge-tie and direct corrections.
    """
    io, fo, bo = _offsets(counts)
    dummy = Sin.shape[0] - 1
    K = Sin.shape[1]
    Sc = _clip_tangent(ints, io, Sin, pos, scratch, inplace)
    for p in range(Kt.shape[0]):
        for k in range(K):
            Kt[p, k] = 0.0
    if any_nz:
        for p in range(io[1] - io[0]):
            pr = pos[ints[io[0] + p]]
            pc = pos[ints[io[1] + p]]
            if pr != dummy and pc != dummy:
                a = floats[fo[0] + p] * scale
                for k in range(K):
                    Kt[pr, k] += a * Sc[pc, k]
        # inner ties: the u rows (kept <= 0) at offset 2m, then the l rows (kept >= 0) at 3m
        _inner_ties(ints, floats, io[2], io[3], fo[2], 0, 2 * m, True, Sc, pos, scale, Kt)
        _inner_ties(ints, floats, io[3], io[4], fo[3], m, 3 * m, False, Sc, pos, scale, Kt)
        # edge ties: the a terms (min of the inner operand and the sender's row), then the
        # b terms (hinge of their sum)
        _edge_ties(ints, floats, bools, io[4], io[5], io[6], bo[0], bo[1], fo[4], True, Sc, pos, scale, Kt)
        _edge_ties(ints, floats, bools, io[7], io[8], io[9], bo[2], bo[3], fo[5], False, Sc, pos, scale, Kt)
        for q in range(io[11] - io[10]):
            o = pos[ints[io[10] + q]]
            if o != dummy:
                p2 = pos[ints[io[11] + q]]
                c = -floats[fo[6] + q] * scale
                for k in range(K):
                    tc = Sc[o, k] + Sc[p2, k]
                    if not (tc >= 0.0):
                        tc = 0.0
                    Kt[o, k] += tc * c
        for q in range(io[13] - io[12]):
            o = pos[ints[io[12] + q]]
            if o != dummy:
                p2 = pos[ints[io[13] + q]]
                c = -floats[fo[7] + q] * scale
                for k in range(K):
                    t1 = Sc[o, k]
                    t2 = Sc[p2, k]
                    td = t1 if t1 <= t2 else t2
                    Kt[o, k] += td * c
    # the direct part: distinct entries, flat index into Kt
    for q in range(dsel.size):
        f = flat[q]
        Kt[f // K, f % K] += floats[fo[1] + dsel[q]] * scale


@_njit
def packed_dep(ints, floats, bools, counts, need, m):
    """Rows of a stage input that the tangent rows ``need`` of its output depend on
    (``_Propagator._dep``), from a packed record of :func:`stage_record`."""
    io, fo, bo = _offsets(counts)
    D = 4 * m
    out = np.zeros(D + 1, dtype=np.bool_)
    for p in range(io[1] - io[0]):
        if need[ints[io[0] + p]]:
            out[ints[io[1] + p]] = True
    for q in range(io[2], io[3]):
        k = ints[q]
        if need[k]:
            out[k] = True
            out[2 * m + k] = True
    for q in range(io[3], io[4]):
        k = ints[q]
        if need[m + k]:
            out[m + k] = True
            out[3 * m + k] = True
    for g in range(2):  # the a and b edge ties
        r0 = io[4] if g == 0 else io[7]
        cnt = (io[5] - io[4]) if g == 0 else (io[8] - io[7])
        b0 = bo[0] if g == 0 else bo[2]
        for q in range(cnt):
            row = ints[r0 + q]
            if need[row]:
                sel2 = bools[b0 + q]
                ntie = bools[b0 + cnt + q]
                if (not sel2) or ntie:
                    out[row] = True
                if sel2 or ntie:
                    out[ints[r0 + cnt + q]] = True
                out[ints[r0 + 2 * cnt + q]] = True
    for g in range(2):  # the c and d edge ties
        r0 = io[10] if g == 0 else io[12]
        cnt = (io[11] - io[10]) if g == 0 else (io[13] - io[12])
        for q in range(cnt):
            row = ints[r0 + q]
            if need[row]:
                out[row] = True
                out[ints[r0 + cnt + q]] = True
    out[D] = False
    return out


@_njit
def moved_beyond(P, ref, m2):
    """Whether some robot moved at least ``sqrt(m2)`` from ``ref`` (``LinkLayer``'s rebuild test)."""
    for k in range(P.shape[0]):
        dx = P[k, 0] - ref[k, 0]
        dy = P[k, 1] - ref[k, 1]
        if dx ** 2 + dy ** 2 >= m2:
            return True
    return False


@_njit
def _seg_dist2(ax, ay, bx, by, cx, cy):
    abx = bx - ax
    aby = by - ay
    acx = cx - ax
    acy = cy - ay
    L2 = abx * abx + aby * aby
    t = (acx * abx + acy * aby) / (L2 if L2 > 0 else 1.0)
    t = t if t >= 0.0 else 0.0
    t = t if t <= 1.0 else 1.0
    ex = acx - t * abx
    ey = acy - t * aby
    return ex * ex + ey * ey


@_njit
def pairs_blocked(P, vi, vj, cand_row, cand_cx, cand_cy, cand_r2):
    """Per listed pair, whether a candidate tree meets its segment (``LinkLayer``'s test)."""
    blocked = np.zeros(vi.size, dtype=np.bool_)
    for c in range(cand_row.size):
        k = cand_row[c]
        if blocked[k]:
            continue
        a = vi[k]
        b = vj[k]
        if _seg_dist2(P[a, 0], P[a, 1], P[b, 0], P[b, 1], cand_cx[c], cand_cy[c]) <= cand_r2[c]:
            blocked[k] = True
    return blocked


@_njit
def pair_state(P, vi, vj, anc, has, cand_row, cand_cx, cand_cy, cand_r2, R, planning_range, m2):
    """Distances, range flags and refresh needs of the listed pairs, and (when nothing
    needs a refresh) which are blocked: ``LinkLayer._update``'s arithmetic in its order.

    Returns ``(d, in_range, need, any_need, blocked, out, n_in)``; ``blocked`` is only
    meaningful when ``any_need`` is False (otherwise the caller refreshes the candidates
    and calls :func:`pairs_blocked`).
    """
    V = vi.size
    d = np.empty(V)
    in_range = np.empty(V, dtype=np.bool_)
    need = np.zeros(V, dtype=np.bool_)
    drift = np.empty(V)
    any_need = False
    n_in = 0
    n_out = 0
    for k in range(V):
        ax = P[vi[k], 0]
        ay = P[vi[k], 1]
        bx = P[vj[k], 0]
        by = P[vj[k], 1]
        d[k] = math.hypot(bx - ax, by - ay)
        ir = d[k] <= R
        in_range[k] = ir
        if ir:
            n_in += 1
        if d[k] <= planning_range:
            n_out += 1
        d1 = (ax - anc[k, 0]) ** 2 + (ay - anc[k, 1]) ** 2
        d2 = (bx - anc[k, 2]) ** 2 + (by - anc[k, 3]) ** 2
        drift[k] = d1 if d1 >= d2 else d2
        if ir and ((not has[k]) or drift[k] >= m2):
            need[k] = True
            any_need = True
    if any_need:  # batch: pairs half-way to a refresh are refreshed with it
        q = 0.25 * m2
        for k in range(V):
            if in_range[k] and drift[k] >= q:
                need[k] = True
        blocked = np.zeros(0, dtype=np.bool_)
    else:
        blocked = pairs_blocked(P, vi, vj, cand_row, cand_cx, cand_cy, cand_r2)
    out = np.empty(n_out, dtype=np.int64)
    p = 0
    for k in range(V):
        if d[k] <= planning_range:
            out[p] = k
            p += 1
    return d, in_range, need, any_need, blocked, out, n_in


@_njit
def min_disc_gap(points, table, inv, nx, ny, cx, cy, rr):
    """Per point, the smallest ``hypot(p - c_t) - rr_t`` over the grid candidates ``t`` of its
    cell (``sim.forest.NeighbourGrid.candidates``; the robots' smallest gap to a tree)."""
    n = points.shape[0]
    out = np.empty(n)
    K = table.shape[1]
    for k in range(n):
        px = points[k, 0]
        py = points[k, 1]
        a = np.int64(px * inv)
        b = np.int64(py * inv)
        a = a if a >= 0 else 0
        a = a if a <= nx - 1 else nx - 1
        b = b if b >= 0 else 0
        b = b if b <= ny - 1 else ny - 1
        row = a * ny + b
        g = np.inf
        for s in range(K):
            t = table[row, s]
            v = math.hypot(px - cx[t], py - cy[t]) - rr[t]
            if v < g:
                g = v
        out[k] = g
    return out


@_njit
def arrival_velocity(p, goal, beyond, vd0, v, a, h, dv_max):
    """The per-step velocity update of ``sim.robots.RobotTeam.step`` (its operations in order).

    Returns the new velocities: the held command ``vd0`` capped by the braking profile to
    the goal (distance ``|goal - p| + beyond``), reached from ``v`` with at most ``dv_max``.
    """
    n = p.shape[0]
    ah2 = 0.5 * a * h
    out = np.empty((n, 2))
    for k in range(n):
        d = math.hypot(goal[k, 0] - p[k, 0], goal[k, 1] - p[k, 1]) + beyond[k]
        c1 = math.sqrt(ah2 * ah2 + 2.0 * a * d) - ah2
        c2 = d / h
        cap = c1 if c1 <= c2 else c2
        vx = vd0[k, 0]
        vy = vd0[k, 1]
        s = math.hypot(vx, vy)
        if s > cap:
            f = cap / s
            vx *= f
            vy *= f
        dx = vx - v[k, 0]
        dy = vy - v[k, 1]
        s = math.hypot(dx, dy)
        if s > dv_max[k]:
            f = dv_max[k] / s
            dx *= f
            dy *= f
        out[k, 0] = v[k, 0] + dx
        out[k, 1] = v[k, 1] + dy
    return out


@_njit
def closure_rhs_codes(y, n, rows, cols, w, tol, want_codes, f, codes):
    """``Closure.rhs_codes``: ``f(y)`` into ``f`` and, if ``want_codes``, the branch code of
    every edge term into ``codes`` (``(4, E)`` int8), with the numpy code's operations."""
    _rhs_core(y, n, rows, cols, w, tol, want_codes, np.empty(4 * n), f, codes)


@_njit
def _pairwise_leaf(a, lo, n):
    """numpy's pairwise summation of a block of at most 128 values (8 partial sums)."""
    if n < 8:
        res = 0.0
        for k in range(n):
            res += a[lo + k]
        return res
    r0 = a[lo]
    r1 = a[lo + 1]
    r2 = a[lo + 2]
    r3 = a[lo + 3]
    r4 = a[lo + 4]
    r5 = a[lo + 5]
    r6 = a[lo + 6]
    r7 = a[lo + 7]
    k = 8
    while k < n - (n % 8):
        r0 += a[lo + k]
        r1 += a[lo + k + 1]
        r2 += a[lo + k + 2]
        r3 += a[lo + k + 3]
        r4 += a[lo + k + 4]
        r5 += a[lo + k + 5]
        r6 += a[lo + k + 6]
        r7 += a[lo + k + 7]
        k += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while k < n:
        res += a[lo + k]
        k += 1
    return res


@_njit
def _pairwise_sum(a, lo, n):
    """numpy's pairwise summation of ``a[lo:lo + n]`` (``np.sum`` of a contiguous float array):
    blocks of at most 128 summed with 8 partial sums, longer runs split in halves (rounded
    down to a multiple of 8) and the halves added, so the same bits as numpy. Iterative (an
    explicit stack): numba does not cache recursive functions safely."""
    if n <= 128:
        return _pairwise_leaf(a, lo, n)
    st_lo = np.empty(96, dtype=np.int64)
    st_n = np.empty(96, dtype=np.int64)
    st_join = np.empty(96, dtype=np.bool_)
    vals = np.empty(96)
    sp = 0
    vp = 0
    st_lo[0] = lo
    st_n[0] = n
    st_join[0] = False
    sp = 1
    while sp > 0:
        sp -= 1
        l0 = st_lo[sp]
        m = st_n[sp]
        if st_join[sp]:
            right = vals[vp - 1]
            left = vals[vp - 2]
            vp -= 2
            vals[vp] = left + right
            vp += 1
        elif m <= 128:
            vals[vp] = _pairwise_leaf(a, l0, m)
            vp += 1
        else:
            m2 = m // 2
            m2 -= m2 % 8
            st_lo[sp] = l0  # combine after both halves
            st_n[sp] = m
            st_join[sp] = True
            st_lo[sp + 1] = l0 + m2  # the right half, summed second
            st_n[sp + 1] = m - m2
            st_join[sp + 1] = False
            st_lo[sp + 2] = l0  # the left half, summed first
            st_n[sp + 2] = m2
            st_join[sp + 2] = False
            sp += 3
    return vals[0]


@_njit
def formation_parts(P, A, i, j, ds, w_anchor, w_link):
    """``control.mapping.formation_targets``'s objective parts at ``P``: ``(F, diff, d, r)``."""
    n = P.shape[0]
    L = i.size
    sq = np.empty(2 * n)
    for k in range(n):
        a = P[k, 0] - A[k, 0]
        b = P[k, 1] - A[k, 1]
        sq[2 * k] = a * a
        sq[2 * k + 1] = b * b
    diff = np.empty((L, 2))
    d = np.empty(L)
    r = np.empty(L)
    rr = np.empty(L)
    for q in range(L):
        dx = P[i[q], 0] - P[j[q], 0]
        dy = P[i[q], 1] - P[j[q], 1]
        diff[q, 0] = dx
        diff[q, 1] = dy
        d[q] = math.sqrt(dx * dx + dy * dy)
        x = d[q] - ds[q]
        r[q] = x if x > 0.0 else 0.0
        rr[q] = r[q] * r[q]
    F = w_anchor * _pairwise_sum(sq, 0, 2 * n) + w_link * _pairwise_sum(rr, 0, L)
    return F, diff, d, r


@_njit
def formation_system(P, A, i, j, diff, d, r, w_anchor, w_link, dense):
    """The Newton system of ``formation_targets`` at ``P``: the gradient ``(2n,)`` and either
    the dense Hessian ``(2n, 2n)`` or its COO triplets (rows, cols, values, in the numpy
    code's order), summed as ``np.bincount`` does."""
    n = P.shape[0]
    m = 2 * n
    g = np.empty(m)
    c2 = 2.0 * w_anchor
    for k in range(n):
        g[2 * k] = c2 * (P[k, 0] - A[k, 0])
        g[2 * k + 1] = c2 * (P[k, 1] - A[k, 1])
    L = i.size
    na = 0
    for q in range(L):
        if r[q] > 0:
            na += 1
    act = np.empty(na, dtype=np.int64)
    p = 0
    for q in range(L):
        if r[q] > 0:
            act[p] = q
            p += 1
    bi0 = np.zeros(n)
    bi1 = np.zeros(n)
    bj0 = np.zeros(n)
    bj1 = np.zeros(n)
    blk = np.empty((na, 4))
    cl = 2.0 * w_link
    for t in range(na):
        q = act[t]
        dm = d[q] if d[q] > 1e-12 else 1e-12
        u0 = diff[q, 0] / dm
        u1 = diff[q, 1] / dm
        s = cl * r[q]
        gl0 = s * u0
        gl1 = s * u1
        bi0[i[q]] += gl0
        bi1[i[q]] += gl1
        bj0[j[q]] += gl0
        bj1[j[q]] += gl1
        c = r[q] / dm
        oc = 1.0 - c
        blk[t, 0] = cl * (oc * (u0 * u0) + c * 1.0)
        blk[t, 1] = cl * (oc * (u0 * u1) + c * 0.0)
        blk[t, 2] = cl * (oc * (u1 * u0) + c * 0.0)
        blk[t, 3] = cl * (oc * (u1 * u1) + c * 1.0)
    if na:
        for k in range(n):
            g[2 * k] += bi0[k] - bj0[k]
            g[2 * k + 1] += bi1[k] - bj1[k]
    T = m + 16 * na
    rows = np.empty(T, dtype=np.int64)
    cols = np.empty(T, dtype=np.int64)
    vals = np.empty(T)
    for k in range(m):
        rows[k] = k
        cols[k] = k
        vals[k] = c2
    pq_r = (0, 0, 1, 1)
    pq_c = (0, 1, 0, 1)
    o = m
    for grp in range(4):
        sg = 1.0 if grp < 2 else -1.0
        for t in range(na):
            q = act[t]
            a = i[q] if (grp == 0 or grp == 2) else j[q]
            b = i[q] if (grp == 0 or grp == 3) else j[q]
            for e in range(4):
                rows[o] = 2 * a + pq_r[e]
                cols[o] = 2 * b + pq_c[e]
                vals[o] = sg * blk[t, e]
                o += 1
    if dense:
        H = np.zeros((m, m))
        for k in range(T):
            H[rows[k], cols[k]] += vals[k]
        return g, H, rows[:0], cols[:0], vals[:0]
    return g, np.zeros((0, 0)), rows, cols, vals


@_njit
def transmit_edges(x, pairs, rate):
    """The edges ``channel._transmit`` draws: every up link's direction into an uninformed
    node, in CSR order of the transposed rate matrix (by sender, then receiver).

    Returns ``(frontier, snd, rcv, w, indptr)``; ``frontier`` is False when no up link joins
    an informed and an uninformed node (nothing can happen), and the arrays are then empty.
    """
    n = x.size
    L = rate.size
    frontier = False
    E = 0
    for q in range(L):
        if rate[q] > 0:
            xi = x[pairs[q, 0]]
            xj = x[pairs[q, 1]]
            if xi != xj:
                frontier = True
            if not xi:
                E += 1
            if not xj:
                E += 1
    if not frontier:
        E = 0
    snd = np.empty(E, dtype=np.int64)
    rcv = np.empty(E, dtype=np.int64)
    w = np.empty(E)
    indptr = np.zeros(n + 1, dtype=np.int32)
    if not frontier:
        return frontier, snd, rcv.astype(np.int32), w, indptr
    key = np.empty(E, dtype=np.int64)
    e = 0
    for q in range(L):  # the numpy code's order: j -> i edges first, then i -> j
        if rate[q] > 0 and not x[pairs[q, 0]]:
            snd[e] = pairs[q, 1]
            rcv[e] = pairs[q, 0]
            w[e] = rate[q]
            e += 1
    for q in range(L):
        if rate[q] > 0 and not x[pairs[q, 1]]:
            snd[e] = pairs[q, 0]
            rcv[e] = pairs[q, 1]
            w[e] = rate[q]
            e += 1
    for e in range(E):
        key[e] = snd[e] * n + rcv[e]
    order = np.argsort(key)  # distinct keys: the one sorted order
    snd_s = np.empty(E, dtype=np.int64)
    rcv_s = np.empty(E, dtype=np.int32)
    w_s = np.empty(E)
    for e in range(E):
        o = order[e]
        snd_s[e] = snd[o]
        rcv_s[e] = rcv[o]
        w_s[e] = w[o]
        indptr[snd[o] + 1] += 1
    for k in range(n):
        indptr[k + 1] += indptr[k]
    return frontier, snd_s, rcv_s, w_s, indptr


@_njit
def settle_begin(raw, vel, v, prev, budget, vmax):
    """The start of ``sim.robots.RobotTeam._settle`` after pymunk's step, in its order.

    Marks the robots whose velocity pymunk changed (a robot-robot contact) and, if any did,
    caps every row of ``vel`` at ``vmax`` in place; spends the distance moved from each
    robot's clearance ``budget`` (in place). Returns ``(bumped, any_bumped, check)`` with
    ``check`` the robots whose budget is used up.
    """
    n = raw.shape[0]
    bumped = np.empty(n, dtype=np.bool_)
    anyb = False
    for k in range(n):
        b = vel[k, 0] != v[k, 0] or vel[k, 1] != v[k, 1]
        bumped[k] = b
        if b:
            anyb = True
    if anyb:
        for k in range(n):
            s = math.hypot(vel[k, 0], vel[k, 1])
            if s > vmax:
                f = vmax / s
                vel[k, 0] *= f
                vel[k, 1] *= f
    nc = 0
    for k in range(n):
        budget[k] = budget[k] - math.hypot(raw[k, 0] - prev[k, 0], raw[k, 1] - prev[k, 1])
        if budget[k] <= 0:
            nc += 1
    check = np.empty(nc, dtype=np.int64)
    c = 0
    for k in range(n):
        if budget[k] <= 0:
            check[c] = k
            c += 1
    return bumped, anyb, check


@_njit
def project_first(p, lo, hi, table, inv, nx, ny, cx, cy, rr, reach):
    """The first step of ``sim.robots.RobotTeam._project_out``: discs clipped into the box,
    which moved, their smallest tree gap (capped at ``reach``), and whether any overlaps."""
    k = p.shape[0]
    q = np.empty((k, 2))
    moved = np.empty(k, dtype=np.bool_)
    for a in range(k):
        for c in range(2):
            v = p[a, c]
            v = v if v >= lo[c] else lo[c]
            v = v if v <= hi[c] else hi[c]
            q[a, c] = v
        moved[a] = q[a, 0] != p[a, 0] or q[a, 1] != p[a, 1]
    g = min_disc_gap(q, table, inv, nx, ny, cx, cy, rr)
    overlap = False
    for a in range(k):
        g[a] = g[a] if g[a] <= reach else reach
        if g[a] < 0:
            overlap = True
    return q, moved, g, overlap


@_njit
def _bucket_ptr(keys, m, n):
    """``(n + 1,)`` start of every bucket ``0 .. n-1`` among the first ``m`` keys (as a CSR/CSC
    pointer): the count of each key, then their running sum."""
    ptr = np.zeros(n + 1, dtype=np.int64)
    for t in range(m):
        ptr[keys[t] + 1] += 1
    for b in range(n):
        ptr[b + 1] += ptr[b]
    return ptr


@_njit
def qp_assemble(act, lb, ub, center, radius, link, pair, jac, off, slack_weight, g, tot):
    """The QP of ``control._qp.solve_qp`` (its variables, rows and classification, in its
    operations and order) as canonical CSC arrays.

    Returns ``(ok, A_data, A_indices, A_indptr, rhs, qv, V, ks, n_eq, vact)``; ``ok`` is
    False if two entries of A would share a position (scipy would sum them; the caller then
    assembles with numpy).
    """
    E = lb.size
    k = jac.shape[0]
    lo = np.empty(E)
    hi = np.empty(E)
    for e in range(E):
        a = center[e] - radius
        lo[e] = lb[e] if lb[e] >= a else a
        b = center[e] + radius
        hi[e] = ub[e] if ub[e] <= b else b
    var_of = np.full(E, -1, dtype=np.int64)
    if link:
        V = 0
        for t in range(act.size):
            if act[t] < pair[act[t]]:
                V += 1
        lead = np.empty(V, dtype=np.int64)
        v = 0
        for t in range(act.size):
            if act[t] < pair[act[t]]:
                lead[v] = act[t]
                v += 1
        lo_v = np.empty(V)
        hi_v = np.empty(V)
        Jv = np.empty((k, V))
        for v in range(V):
            e1 = lead[v]
            e2 = pair[e1]
            var_of[e1] = v
            var_of[e2] = v
            lo_v[v] = lo[e1] if lo[e1] >= lo[e2] else lo[e2]
            hi_v[v] = hi[e1] if hi[e1] <= hi[e2] else hi[e2]
            for r in range(k):
                Jv[r, v] = jac[r, e1] + jac[r, e2]
        mult = 2.0
    else:
        V = act.size
        lo_v = np.empty(V)
        hi_v = np.empty(V)
        Jv = np.empty((k, V))
        for v in range(V):
            e1 = act[v]
            var_of[e1] = v
            lo_v[v] = lo[e1]
            hi_v[v] = hi[e1]
            for r in range(k):
                Jv[r, v] = jac[r, e1]
        mult = 1.0
    # rows by the range of their value over the box (np.where(...).sum(axis=1): pairwise)
    tmp_up = np.empty(V)
    tmp_dn = np.empty(V)
    always = np.empty(k, dtype=np.bool_)
    keep = np.empty(k, dtype=np.int64)
    ks = 0
    for r in range(k):
        for v in range(V):
            x = Jv[r, v]
            if x > 0:
                tmp_up[v] = x * hi_v[v]
                tmp_dn[v] = x * lo_v[v]
            else:
                tmp_up[v] = x * lo_v[v]
                tmp_dn[v] = x * hi_v[v]
        up = _pairwise_sum(tmp_up, 0, V)
        down = _pairwise_sum(tmp_dn, 0, V)
        always[r] = off[r] + down >= 0.0
        if (not always[r]) and off[r] + up > 0.0:
            keep[ks] = r
            ks += 1
    # linear cost of the always-positive rows (a column sum over rows, in row order)
    c = np.zeros(V)
    first = True
    for r in range(k):
        if always[r]:
            if first:
                for v in range(V):
                    c[v] = Jv[r, v]
                first = False
            else:
                for v in range(V):
                    c[v] = c[v] + Jv[r, v]
    for v in range(V):
        c[v] = slack_weight * c[v]
    # budget groups: np.unique(g[act], return_inverse=True)
    na = act.size
    ga = np.empty(na, dtype=np.int64)
    for t in range(na):
        ga[t] = g[act[t]]
    order = np.argsort(ga, kind="mergesort")
    grp = np.empty(na, dtype=np.int64)
    nodes = np.empty(na, dtype=np.int64)
    nb = 0
    for p in range(na):
        t = order[p]
        if nb == 0 or ga[t] != nodes[nb - 1]:
            nodes[nb] = ga[t]
            nb += 1
        grp[t] = nb - 1
    vact = np.empty(na, dtype=np.int64)
    for t in range(na):
        vact[t] = var_of[act[t]]
    b_budget = np.empty(nb)
    for q in range(nb):
        b_budget[q] = tot[nodes[q]]
    sums = np.zeros(nb)
    for t in range(na):
        sums[grp[t]] += lo_v[vact[t]]
    room = np.empty(nb)
    for q in range(nb):
        room[q] = b_budget[q] - sums[q]
    implied = np.full(V, np.inf)
    for t in range(na):
        val = room[grp[t]] + lo_v[vact[t]]
        if val < implied[vact[t]]:
            implied[vact[t]] = val
    nu = 0
    for v in range(V):
        if hi_v[v] < implied[v]:
            nu += 1
    upper = np.empty(nu, dtype=np.int64)
    u = 0
    for v in range(V):
        if hi_v[v] < implied[v]:
            upper[u] = v
            u += 1
    n_eq = 0 if link else nb
    r_up = n_eq
    r_lo = r_up + nu
    r_lin = r_lo + V
    r_pos = r_lin + ks
    r_link = r_pos + ks
    n_rows = r_link + (nb if link else 0)
    ncols = V + ks
    # the COO entries of the numpy code, then a counting sort by column and rows sorted
    # within each column: scipy's canonical CSC
    nlin = 0
    for q in range(ks):
        for v in range(V):
            if Jv[keep[q], v] != 0.0:
                nlin += 1
    T = na + nu + V + nlin + 2 * ks
    er = np.empty(T, dtype=np.int64)
    ec = np.empty(T, dtype=np.int64)
    ev = np.empty(T)
    o = 0
    for t in range(na):
        er[o] = (r_link + grp[t]) if link else grp[t]
        ec[o] = vact[t]
        ev[o] = 1.0
        o += 1
    for q in range(nu):
        er[o] = r_up + q
        ec[o] = upper[q]
        ev[o] = 1.0
        o += 1
    for v in range(V):
        er[o] = r_lo + v
        ec[o] = v
        ev[o] = -1.0
        o += 1
    for q in range(ks):
        for v in range(V):
            x = Jv[keep[q], v]
            if x != 0.0:
                er[o] = r_lin + q
                ec[o] = v
                ev[o] = x
                o += 1
    for q in range(ks):
        er[o] = r_lin + q
        ec[o] = V + q
        ev[o] = -1.0
        o += 1
    for q in range(ks):
        er[o] = r_pos + q
        ec[o] = V + q
        ev[o] = -1.0
        o += 1
    indptr = _bucket_ptr(ec, T, ncols).astype(np.int32)
    fill = np.empty(ncols, dtype=np.int64)
    for col in range(ncols):
        fill[col] = indptr[col]
    rows_s = np.empty(T, dtype=np.int64)
    vals_s = np.empty(T)
    for t in range(T):
        p = fill[ec[t]]
        rows_s[p] = er[t]
        vals_s[p] = ev[t]
        fill[ec[t]] += 1
    ok = True
    for col in range(ncols):  # insertion sort of the (few) rows of each column
        a0 = indptr[col]
        a1 = indptr[col + 1]
        for p in range(a0 + 1, a1):
            rr = rows_s[p]
            vv = vals_s[p]
            q = p - 1
            while q >= a0 and rows_s[q] > rr:
                rows_s[q + 1] = rows_s[q]
                vals_s[q + 1] = vals_s[q]
                q -= 1
            rows_s[q + 1] = rr
            vals_s[q + 1] = vv
        for p in range(a0 + 1, a1):
            if rows_s[p] == rows_s[p - 1]:
                ok = False
    indices = np.empty(T, dtype=np.int32)
    for t in range(T):
        indices[t] = rows_s[t]
    # right-hand side and linear cost
    rhs = np.empty(n_rows)
    o = 0
    if not link:
        for q in range(nb):
            rhs[o] = b_budget[q]
            o += 1
    for q in range(nu):
        rhs[o] = hi_v[upper[q]]
        o += 1
    for v in range(V):
        rhs[o] = -lo_v[v]
        o += 1
    for q in range(ks):
        rhs[o] = -off[keep[q]]
        o += 1
    for q in range(ks):
        rhs[o] = 0.0
        o += 1
    if link:
        for q in range(nb):
            rhs[o] = b_budget[q]
            o += 1
    qv = np.empty(ncols)
    for v in range(V):
        qv[v] = c[v]
    for q in range(ks):
        qv[V + q] = slack_weight
    return ok, vals_s, indices, indptr, rhs, qv, V, ks, n_eq, vact, mult


@_njit
def rk4_tangent_step(r1, f1, b1, c1, z1, r2, f2, b2, c2, z2, r3, f3, b3, c3, z3, r4, f4, b4, c4, z4,
                     S, pos, dsel, flat, hh, acc, buf, P, S_alt, m):
    """One RK4 step of the forward tangent (``_Propagator._tangent``'s loop body) from the
    packed records of its four stages: ``S += (P1 + 2 P2 + 2 P3) / 3 + P4`` with
    ``P_i = c_i K_i``, elementwise in the numpy code's order (fewer passes over memory)."""
    R = S.shape[0]
    K = S.shape[1]
    packed_tangent(r1, f1, b1, c1, z1, S, pos, dsel, flat, hh / 2, acc, S_alt, False, m)
    for p in range(R):
        for k in range(K):
            buf[p, k] = S[p, k] + acc[p, k]
    packed_tangent(r2, f2, b2, c2, z2, buf, pos, dsel, flat, hh / 2, P, buf, True, m)
    for p in range(R):
        for k in range(K):
            acc[p, k] += P[p, k]
            acc[p, k] += P[p, k]
            buf[p, k] = S[p, k] + P[p, k]
    packed_tangent(r3, f3, b3, c3, z3, buf, pos, dsel, flat, hh, P, buf, True, m)
    for p in range(R):
        for k in range(K):
            acc[p, k] += P[p, k]
            buf[p, k] = S[p, k] + P[p, k]
    packed_tangent(r4, f4, b4, c4, z4, buf, pos, dsel, flat, hh / 6, P, buf, True, m)
    third = 1.0 / 3.0
    for p in range(R):
        for k in range(K):
            acc[p, k] *= third
            acc[p, k] += P[p, k]
            S[p, k] += acc[p, k]


@_njit
def jac_accumulate(U, rows, Z, tbits, G, H0):
    """Terms ``a = rows[0], rows[1], ...`` of the exact Jacobian's contraction, in this order
    (``comms.sensitivity._accumulate``): with ``u = U[rows[r]]`` and ``z = Z[r]``,
    ``H0 += u * z`` and, for every target bit ``t = tbits[j]``, ``G[j, c(s)] += u(s) z(s + 2^t)``
    over the states ``s`` with bit ``t`` clear (``c(s)``: their rank), in its operations.

    States with ``u(s) = 0`` are skipped: their terms are ``+0`` added to sums of
    non-negative terms, which leaves them as they are.
    """
    N = Z.shape[1]
    k = Z.shape[2]
    nt = tbits.shape[0]
    nr = rows.shape[0]
    for j in range(nt):  # target by target: rows of G and Z in increasing order
        t = tbits[j]
        B = 1 << t
        for x in range(N >> (t + 1)):
            for b in range(B):
                s = x * 2 * B + b
                c = x * B + b
                for r in range(nr):
                    w = U[rows[r], s]
                    if w == 0.0:
                        continue
                    for i in range(k):
                        G[j, c, i] += w * Z[r, s + B, i]
    for s in range(N):
        for r in range(nr):
            w = U[rows[r], s]
            if w == 0.0:
                continue
            for i in range(k):
                H0[s, i] += w * Z[r, s, i]


@_njit
def _qp_before(t, a, b):
    """Event ``a`` sorts before event ``b``: by time, ties by position (``np.lexsort`` is
    stable and the positions are the numpy code's event order)."""
    return t[a] < t[b] or (t[a] == t[b] and a < b)


@_njit
def _qp_sort_group(t, perm, tmp, lo, hi):
    """Sort ``perm[lo:hi]`` by :func:`_qp_before`: one group's events in the order of
    ``np.lexsort((t, group))``.

    The order is total, so the result does not depend on where ``perm`` starts: it starts
    from the previous evaluation's order, which is nearly sorted after a short step, and an
    insertion sort finishes it in a few moves. A start far from sorted (more than a few moves
    per event) is finished by a bottom-up merge sort instead.
    """
    n = hi - lo
    budget = 4 * n + 16
    moves = 0
    for i in range(lo + 1, hi):
        e = perm[i]
        j = i - 1
        while j >= lo and _qp_before(t, e, perm[j]):
            perm[j + 1] = perm[j]
            j -= 1
            moves += 1
        perm[j + 1] = e
        if moves > budget:
            break
    if moves <= budget:
        return
    width = 1
    in_tmp = False
    while width < n:
        src = tmp if in_tmp else perm
        dst = perm if in_tmp else tmp
        for s0 in range(lo, hi, 2 * width):
            mid = s0 + width if s0 + width < hi else hi
            s1 = s0 + 2 * width if s0 + 2 * width < hi else hi
            i = s0
            j = mid
            o = s0
            while i < mid and j < s1:
                if _qp_before(t, src[j], src[i]):
                    dst[o] = src[j]
                    j += 1
                else:
                    dst[o] = src[i]
                    i += 1
                o += 1
            while i < mid:
                dst[o] = src[i]
                i += 1
                o += 1
            while j < s1:
                dst[o] = src[j]
                j += 1
                o += 1
        in_tmp = not in_tmp
        width *= 2
    if in_tmp:
        for i in range(lo, hi):
            perm[i] = tmp[i]


@_njit
def _qp_evaluate(z, V, ng, rptr, rv, rx, off, rho, lo, hi, s, grp, gvptr, gvar, totals,
                 need, span, gon_ptr, on_var, ev_t, perm, tmp, u, tau, y, free, g):
    """``_Problem.evaluate`` of ``control._dual_qp`` at ``z`` with ``levels`` inlined: fills
    ``u``, ``tau``, ``y``, ``free``, ``g`` and returns ``(D, F)``, in the numpy code's order."""
    k = z.size
    # u = -A^T z / 2: each variable's sum runs over its entries in row order, as the rows
    # come; a row at z = 0 adds signed zeros to sums that start at +0 (a no-op): skipped
    for v in range(V):
        u[v] = 0.0
    for r in range(k):
        zr = z[r]
        if zr == 0.0:
            continue
        for p in range(rptr[r], rptr[r + 1]):
            u[rv[p]] += rx[p] * zr
    for v in range(V):
        u[v] = u[v] * -0.5
    # levels: every group's events (enter at a - s, leave at a; those of the variables with
    # s > 0, enters then leaves, each in variable order) sorted by time, stably; nfree counts
    # from 0 in each group (each group's +-1 sum to 0), but lost/cum run over all groups
    cum = 0.0
    for gi in range(ng):
        m = gon_ptr[gi + 1] - gon_ptr[gi]
        base = 2 * gon_ptr[gi]
        tau[gi] = 0.0
        if m == 0:
            continue
        for i in range(m):
            w = on_var[gon_ptr[gi] + i]
            av = u[w] - lo[w]
            ev_t[base + i] = av - s[w]
            ev_t[base + m + i] = av
        _qp_sort_group(ev_t, perm, tmp, base, base + 2 * m)
        nd = need[gi]
        sp = span[gi]
        nfree = 0.0
        cum_start = 0.0
        t_prev = 0.0
        val_prev = 0.0
        nfree_prev = 0.0
        found = False
        for j in range(2 * m):
            e = perm[base + j]
            te = ev_t[e]
            if j == 0:
                cum = cum + 0.0
                cum_start = cum
            else:
                cum = cum + nfree * (te - t_prev)
            nfree_prev = nfree
            nfree = nfree + (1.0 if e - base < m else -1.0)
            val = sp - (cum - cum_start)
            if not found and val <= nd:
                found = True
                if j == 0:
                    tau[gi] = te
                else:
                    tau[gi] = t_prev + (val_prev - nd) / (nfree_prev if nfree_prev > 1.0 else 1.0)
            t_prev = te
            val_prev = val
        if not found:
            tau[gi] = t_prev  # every value above the need: the group's last event
    # the projection, then the exact level from the free variables (sums in variable order)
    for v in range(V):
        x = u[v] - tau[grp[v]]
        free[v] = x > lo[v] and x < hi[v]
        x = x if x > lo[v] else lo[v]
        y[v] = x if x < hi[v] else hi[v]
    for gi in range(ng):
        nf = 0.0
        fixed = 0.0
        fu = 0.0
        for q in range(gvptr[gi], gvptr[gi + 1]):
            v = gvar[q]
            if free[v]:
                nf += 1.0
                fu += u[v]
            else:
                fixed += y[v]
        if nf > 0:
            tau[gi] = (fu - (totals[gi] - fixed)) / (nf if nf > 1.0 else 1.0)
    for v in range(V):  # the new level moves a free variable by rounding only: clip again
        x = u[v] - tau[grp[v]] if free[v] else y[v]
        x = x if x > lo[v] else lo[v]
        y[v] = x if x < hi[v] else hi[v]
    # g = A y + o: each row's entries in variable order
    for r in range(k):
        acc = 0.0
        for p in range(rptr[r], rptr[r + 1]):
            acc += rx[p] * y[rv[p]]
        g[r] = acc + off[r]
    yy = 0.0
    for v in range(V):
        yy += y[v] * y[v]
    zg = 0.0
    gp = 0.0
    for r in range(k):
        zg += z[r] * g[r]
        gp += g[r] if g[r] > 0.0 else 0.0
    return yy + zg, yy + rho * gp


@_njit
def _qp_newton_matrix(free, pos, nfr, V, ng, vptr, er, ex, grp, slot, sup_ptr, sup_row, S, cnt, lst, M1, M2, A):
    """The free block of ``_Problem.hessian`` (``M1 - M2`` at the rows ``r`` with
    ``pos[r] >= 0``) into the upper triangle of ``A[:nfr, :nfr]``; returns the largest
    absolute diagonal entry.

    ``M1`` adds ``ex_a ex_b`` over free variables in ascending order, ``M2`` adds
    ``S[g, r1] S[g, r2] / max(cnt_g, 1)`` over groups in ascending order: the terms numpy adds
    for non-free variables, zero sums ``S`` or groups without free variables are signed
    zeros, which leave a sum unchanged, so they are skipped.
    """
    for i in range(nfr):
        for j in range(i, nfr):
            M1[i, j] = 0.0
            M2[i, j] = 0.0
    for q in range(sup_ptr[ng]):
        S[q] = 0.0
    for gi in range(ng):
        cnt[gi] = 0.0
    for v in range(V):
        if not free[v]:
            continue
        cnt[grp[v]] += 1.0
        p0 = vptr[v]
        p1 = vptr[v + 1]
        for a in range(p0, p1):
            ia = pos[er[a]]
            if ia < 0:
                continue
            S[slot[a]] += ex[a]
            xa = ex[a]
            for b in range(a, p1):
                ib = pos[er[b]]
                if ib >= 0:
                    M1[ia, ib] += xa * ex[b]
    for gi in range(ng):
        c = cnt[gi]
        if c == 0.0:
            continue
        c = c if c > 1.0 else 1.0
        nl = 0
        for q in range(sup_ptr[gi], sup_ptr[gi + 1]):
            if pos[sup_row[q]] >= 0 and S[q] != 0.0:
                lst[nl] = q
                nl += 1
        for i in range(nl):
            qa = lst[i]
            ia = pos[sup_row[qa]]
            sa = S[qa]
            for j in range(i, nl):
                qb = lst[j]
                M2[ia, pos[sup_row[qb]]] += (sa * S[qb]) / c
    dmax = 0.0
    for i in range(nfr):
        for j in range(i, nfr):
            A[i, j] = M1[i, j] - M2[i, j]
        dd = abs(A[i, i])
        if dd > dmax:
            dmax = dd
    return dmax


@_njit
def _qp_cholesky_solve(A, n, b, x):
    """``x = A^-1 b`` for the ``n x n`` matrix whose upper triangle ``A`` holds (overwritten by
    ``L^T``), as ``control._dual_qp._cholesky_solve``: right-looking, the same subtraction per
    entry and step, column-oriented solves. Returns False if a pivot is not > 0."""
    for i in range(n):
        x[i] = b[i]
    for j in range(n):
        piv = A[j, j]
        if not piv > 0.0:
            return False
        d = math.sqrt(piv)
        A[j, j] = d
        for a in range(j + 1, n):
            A[j, a] = A[j, a] / d
        for c in range(j + 1, n):
            lc = A[j, c]
            for a in range(c, n):
                A[c, a] = A[c, a] - A[j, a] * lc
    for j in range(n):  # L w = b
        x[j] = x[j] / A[j, j]
        xj = x[j]
        for a in range(j + 1, n):
            x[a] = x[a] - A[j, a] * xj
    for j in range(n - 1, -1, -1):  # L^T x = w
        x[j] = x[j] / A[j, j]
        xj = x[j]
        for i in range(j):
            x[i] = x[i] - A[i, j] * xj
    return True


@_njit
def _qp_setup(Jv, off, rho, lo, hi, grp, totals):
    """``_Problem.__init__`` of ``control._dual_qp`` without the Hessian's pair lists (see
    :func:`_qp_hessian_setup`): the entries of A by row, the fixed rows and the starting
    multipliers, the groups' variables and events and their box sums."""
    k = Jv.shape[0]
    V = Jv.shape[1]
    ng = totals.size
    # the entries of A by row (variables ascending): a vectorised count, then a branch-free
    # compaction of the positions
    rptr = np.zeros(k + 1, dtype=np.int64)
    for r in range(k):
        c = 0
        for v in range(V):
            c += Jv[r, v] != 0.0
        rptr[r + 1] = rptr[r] + c
    nnz = rptr[k]
    rv = np.empty(nnz + 1, dtype=np.int64)
    o = 0
    for r in range(k):
        for v in range(V):
            rv[o] = v
            o += Jv[r, v] != 0.0
    rv = rv[:nnz]
    rx = np.empty(nnz)
    for r in range(k):
        for p in range(rptr[r], rptr[r + 1]):
            rx[p] = Jv[r, rv[p]]
    # rows fixed by their range over the box
    fixed = np.empty(k, dtype=np.bool_)
    z = np.empty(k)
    for r in range(k):
        up = 0.0
        down = 0.0
        for p in range(rptr[r], rptr[r + 1]):
            v = rv[p]
            x = rx[p]
            if x > 0:
                up += x * hi[v]
                down += x * lo[v]
            else:
                up += x * lo[v]
                down += x * hi[v]
        at_rho = off[r] + down >= 0.0
        fixed[r] = at_rho or off[r] + up <= 0.0
        z[r] = rho if at_rho else 0.0
    # groups: their variables, those with room (s > 0), the box sums
    s = np.empty(V)
    gvptr = np.zeros(ng + 1, dtype=np.int64)
    gon_ptr = np.zeros(ng + 1, dtype=np.int64)
    for v in range(V):
        s[v] = hi[v] - lo[v]
        gvptr[grp[v] + 1] += 1
        if s[v] > 0:
            gon_ptr[grp[v] + 1] += 1
    for gi in range(ng):
        gvptr[gi + 1] += gvptr[gi]
        gon_ptr[gi + 1] += gon_ptr[gi]
    gvar = np.empty(V, dtype=np.int64)
    on_var = np.empty(gon_ptr[ng], dtype=np.int64)
    gfill = gvptr[:ng].copy()
    ofill = gon_ptr[:ng].copy()
    for v in range(V):
        gvar[gfill[grp[v]]] = v
        gfill[grp[v]] += 1
        if s[v] > 0:
            on_var[ofill[grp[v]]] = v
            ofill[grp[v]] += 1
    need = np.zeros(ng)  # the sum of lo first
    span = np.zeros(ng)
    for v in range(V):
        need[grp[v]] += lo[v]
        span[grp[v]] += s[v]
    for gi in range(ng):
        need[gi] = totals[gi] - need[gi]
    return rptr, rv, rx, fixed, z, s, gvptr, gvar, gon_ptr, on_var, need, span


@_njit
def _qp_hessian_setup(V, ng, rptr, rv, rx, grp):
    """The rest of ``_Problem.__init__``, built at the first Newton step (many solves certify
    their starting point): the entries by variable (rows ascending), each group's support
    (the rows its variables touch, ascending) and the slot of every entry in it."""
    k = rptr.size - 1
    nnz = rptr[k]
    vptr = _bucket_ptr(rv, nnz, V)
    er = np.empty(nnz, dtype=np.int64)
    ex = np.empty(nnz)
    col_of = np.empty(nnz, dtype=np.int64)  # row-ordered entry -> variable-ordered entry
    fill = vptr[:V].copy()
    for r in range(k):
        for p in range(rptr[r], rptr[r + 1]):
            v = rv[p]
            q = fill[v]
            er[q] = r
            ex[q] = rx[p]
            col_of[p] = q
            fill[v] += 1
    # supports: the rows come in ascending order, so each group's list is sorted as it fills
    last = np.full(ng, -1, dtype=np.int64)
    sup_ptr = np.zeros(ng + 1, dtype=np.int64)
    for r in range(k):
        for p in range(rptr[r], rptr[r + 1]):
            gi = grp[rv[p]]
            if last[gi] != r:
                last[gi] = r
                sup_ptr[gi + 1] += 1
    for gi in range(ng):
        sup_ptr[gi + 1] += sup_ptr[gi]
    sup_row = np.empty(sup_ptr[ng], dtype=np.int64)
    slot = np.empty(nnz, dtype=np.int64)
    cur = sup_ptr[:ng].copy()
    last[:] = -1
    for r in range(k):
        for p in range(rptr[r], rptr[r + 1]):
            gi = grp[rv[p]]
            if last[gi] != r:
                last[gi] = r
                sup_row[cur[gi]] = r
                cur[gi] += 1
            slot[col_of[p]] = cur[gi] - 1
    return vptr, er, ex, sup_ptr, sup_row, slot


@_njit
def qp_dual(Jv, off, rho, lo, hi, grp, totals, tol, max_iter, reg, armijo, halvings):
    """``control._dual_qp.solve_groups`` (set-up, projected Newton and arc search) in its
    operations and order.

    Returns ``(ok, y, iterations)``: ``ok`` False where the numpy code returns ``None``.
    """
    k = Jv.shape[0]
    V = Jv.shape[1]
    ng = totals.size
    rptr, rv, rx, fixed, z, s, gvptr, gvar, gon_ptr, on_var, need, span = _qp_setup(Jv, off, rho, lo, hi, grp,
                                                                                      totals)
    # work arrays (two evaluation states: the iterate and the trial point)
    nev = 2 * gon_ptr[ng]
    ev_t = np.empty(nev)
    perm = np.arange(nev)  # any start: the sort's order is total (see _qp_sort_group)
    tmp = np.empty(nev, dtype=np.int64)
    u = np.empty(V)
    tau = np.empty(ng)
    y = np.empty(V)
    free = np.empty(V, dtype=np.bool_)
    g = np.empty(k)
    yn = np.empty(V)
    fn = np.empty(V, dtype=np.bool_)
    gn = np.empty(k)
    zn = np.empty(k)
    d = np.empty(k)
    pos = np.empty(k, dtype=np.int64)
    fr = np.empty(k, dtype=np.int64)
    rhs = np.empty(k)
    sol = np.empty(k)
    cnt = np.empty(ng)
    lst = np.empty(k, dtype=np.int64)
    # the Hessian's structures and work arrays, made at the first Newton step
    hess = False
    vptr = np.empty(0, dtype=np.int64)
    er = np.empty(0, dtype=np.int64)
    ex = np.empty(0)
    sup_ptr = np.empty(0, dtype=np.int64)
    sup_row = np.empty(0, dtype=np.int64)
    slot = np.empty(0, dtype=np.int64)
    S = np.empty(0)
    M1 = np.empty((0, 0))
    M2 = np.empty((0, 0))
    A = np.empty((0, 0))

    D, F = _qp_evaluate(z, V, ng, rptr, rv, rx, off, rho, lo, hi, s, grp, gvptr, gvar, totals,
                        need, span, gon_ptr, on_var, ev_t, perm, tmp, u, tau, y, free, g)
    it = 0
    while True:
        if F - D <= tol * (1.0 + abs(F)):
            return True, y.copy(), it
        if it == max_iter:
            break
        ss = 0.0
        for r in range(k):
            x = z[r] + g[r]
            x = x if x > 0.0 else 0.0
            x = x if x < rho else rho
            st = 0.0 if fixed[r] else x - z[r]
            ss += st * st
        res = math.sqrt(ss)
        e1 = 1e-9 * rho
        eps = res if res < e1 else e1
        nfr = 0
        for r in range(k):
            h = fixed[r] or (z[r] <= eps and g[r] < 0.0) or (z[r] >= rho - eps and g[r] > 0.0)
            d[r] = g[r] if (h and not fixed[r]) else 0.0
            if h:
                pos[r] = -1
            else:
                pos[r] = nfr
                fr[nfr] = r
                nfr += 1
        if nfr > 0:
            if not hess:
                hess = True
                vptr, er, ex, sup_ptr, sup_row, slot = _qp_hessian_setup(V, ng, rptr, rv, rx, grp)
                S = np.empty(sup_ptr[ng])
                M1 = np.empty((k, k))
                M2 = np.empty((k, k))
                A = np.empty((k, k))
            dmax = _qp_newton_matrix(free, pos, nfr, V, ng, vptr, er, ex, grp, slot, sup_ptr, sup_row, S, cnt,
                                     lst, M1, M2, A)
            r1 = 1e-12 * (1.0 + dmax)
            r2 = reg * res
            lm = r2 if r2 > r1 else r1
            for i in range(nfr):
                A[i, i] += lm
                rhs[i] = g[fr[i]]
            if _qp_cholesky_solve(A, nfr, rhs, sol):
                for i in range(nfr):
                    d[fr[i]] = 2.0 * sol[i]
            else:
                for i in range(nfr):
                    d[fr[i]] = g[fr[i]]
        a = 1.0
        accepted = False
        for _ in range(halvings):
            for r in range(k):
                x = z[r] + a * d[r]
                x = x if x > 0.0 else 0.0
                zn[r] = x if x < rho else rho
            Dn, Fn = _qp_evaluate(zn, V, ng, rptr, rv, rx, off, rho, lo, hi, s, grp, gvptr, gvar,
                                  totals, need, span, gon_ptr, on_var, ev_t, perm, tmp, u, tau, yn, fn, gn)
            if Fn - Dn <= tol * (1.0 + abs(Fn)):  # a trial point that certifies itself
                return True, yn.copy(), it + 1
            ascent = 0.0
            for r in range(k):
                ascent += g[r] * (zn[r] - z[r])
            if Dn >= D + armijo * ascent:
                accepted = True
                break
            a *= 0.5
        if not accepted:
            break  # no ascent along the arc
        z, zn = zn, z
        y, yn = yn, y
        free, fn = fn, free
        g, gn = gn, g
        D = Dn
        F = Fn
        it += 1
    return False, y.copy(), it


# --- jacfuse: the rmc Jacobian's set-up and its three passes over the whole horizon, q on edges ---


@_njit
def _jf_sort(a):
    """A sorted copy of a 1-D integer array (bottom-up merge sort).

    Written out rather than ``np.sort``: with ``np.sort`` here, the set-up was once seen to
    return wrong keys, then crash, in a process where ``transmit_edges`` (numba's cached
    ``np.argsort`` on the same dtype) had run first, both loaded from numba's cache; it did
    not happen again after a recompile, and a sort of our own cannot meet it.
    """
    n = a.size
    src = a.copy()
    dst = np.empty(n, dtype=a.dtype)
    width = 1
    while width < n:
        for lo in range(0, n, 2 * width):
            mid = min(lo + width, n)
            hi = min(lo + 2 * width, n)
            i, j, k = lo, mid, lo
            while i < mid and j < hi:
                if src[j] < src[i]:
                    dst[k] = src[j]
                    j += 1
                else:
                    dst[k] = src[i]
                    i += 1
                k += 1
            while i < mid:
                dst[k] = src[i]
                i += 1
                k += 1
            while j < hi:
                dst[k] = src[j]
                j += 1
                k += 1
        src, dst = dst, src
        width *= 2
    return src


@_njit
def _jf_unique(a):
    """``np.unique(a)`` of a 1-D integer array: its distinct values, sorted."""
    b = _jf_sort(a)
    k = 0
    for i in range(b.size):
        if i == 0 or b[i] != b[i - 1]:
            b[k] = b[i]
            k += 1
    return b[:k].copy()


@_njit
def _jf_unique_inverse(a):
    """``np.unique(a, return_inverse=True)`` of an integer array (sorted distinct values and
    the position of every entry among them)."""
    u = _jf_unique(a)
    return u, np.searchsorted(u, a)


@_njit
def _jf_pattern(key_rows, key_cols, D):
    """``np.unique(key_rows * (D + 1) + key_cols, return_inverse=True)`` for rows in
    ``[0, D)`` and columns in ``[0, D]``, by rows (a counting pass) and, per row, its few
    distinct columns sorted: ``(pat_row, pat_col, slot)``."""
    P = key_rows.size
    cnt = np.zeros(D + 1, dtype=np.int64)
    for q in range(P):
        cnt[key_rows[q] + 1] += 1
    for r in range(D):
        cnt[r + 1] += cnt[r]
    order = np.empty(P, dtype=np.int64)  # entries by row, stable
    fill = cnt[:D].copy()
    for q in range(P):
        r = key_rows[q]
        order[fill[r]] = q
        fill[r] += 1
    mark = np.full(D + 1, -1, dtype=np.int64)  # column -> its slot, for the current row
    cols = np.empty(D + 1, dtype=np.int64)
    pat_row = np.empty(P, dtype=np.int64)
    pat_col = np.empty(P, dtype=np.int64)
    slot = np.empty(P, dtype=np.int64)
    nnz = 0
    for r in range(D):
        nc = 0
        for t in range(cnt[r], cnt[r + 1]):
            col = key_cols[order[t]]
            if mark[col] < 0:
                mark[col] = 0
                cols[nc] = col
                nc += 1
        for a in range(1, nc):  # insertion sort of the row's few columns
            v = cols[a]
            b = a - 1
            while b >= 0 and cols[b] > v:
                cols[b + 1] = cols[b]
                b -= 1
            cols[b + 1] = v
        for a in range(nc):
            mark[cols[a]] = nnz + a
            pat_row[nnz + a] = r
            pat_col[nnz + a] = cols[a]
        for t in range(cnt[r], cnt[r + 1]):
            q = order[t]
            slot[q] = mark[key_cols[q]]
        for a in range(nc):
            mark[cols[a]] = -1
        nnz += nc
    return pat_row[:nnz].copy(), pat_col[:nnz].copy(), slot


@_njit
def rmc_setup(n, wr, wc, wv, x, er, ec, columns, shared, coef):
    """The arrays of ``closure_sensitivity._Propagator.__init__`` (integer index work and the
    products ``coef[g] * w[e]``, so the same values as the numpy set-up).

    ``wr, wc, wv``: the stored entries of ``W`` in CSR order; ``er, ec``: the decision edges;
    ``columns`` (used when ``shared``): their tangent column ids.
    """
    m = 0
    for i in range(n):
        if not x[i]:
            m += 1
    D = 4 * m
    unin = np.empty(m, dtype=np.int64)
    loc = np.full(n, -1, dtype=np.int64)
    k = 0
    for i in range(n):
        if not x[i]:
            unin[k] = i
            loc[i] = k
            k += 1

    # edges: W's and the decision edges, receivers uninformed, sorted by (receiver, sender)
    nw = wr.size
    nd = er.size
    both = np.empty(nw + nd, dtype=np.int64)
    for e in range(nw):
        both[e] = wr[e] * n + wc[e]
    keys_d = np.empty(nd, dtype=np.int64)
    for e in range(nd):
        keys_d[e] = er[e] * n + ec[e]
        both[nw + e] = keys_d[e]
    allk = _jf_unique(both)
    M = 0
    for q in range(allk.size):
        if not x[allk[q] // n]:
            M += 1
    keys = np.empty(M, dtype=np.int64)
    M = 0
    for q in range(allk.size):
        if not x[allk[q] // n]:
            keys[M] = allk[q]
            M += 1
    r = np.empty(M, dtype=np.int64)
    c = np.empty(M, dtype=np.int64)
    for e in range(M):
        r[e] = keys[e] // n
        c[e] = keys[e] % n
    w = np.zeros(M)
    for e in range(nw):
        if not x[wr[e]]:
            w[np.searchsorted(keys, both[e])] = wv[e]

    if not shared:
        ud, inv = _jf_unique_inverse(keys_d)
        K = 0
        for q in range(ud.size):
            if not x[ud[q] // n]:
                K += 1
        live_pos = np.full(ud.size, -1, dtype=np.int64)
        dir_edge = np.empty(K, dtype=np.int64)
        dir_col = np.empty(K, dtype=np.int64)
        p = 0
        for q in range(ud.size):
            if not x[ud[q] // n]:
                live_pos[q] = p
                dir_edge[p] = np.searchsorted(keys, ud[q])
                dir_col[p] = p
                p += 1
        out_src = np.empty(nd, dtype=np.int64)
        for e in range(nd):
            out_src[e] = live_pos[inv[e]]
    else:
        C = 0
        for e in range(nd):
            if columns[e] + 1 > C:
                C = columns[e] + 1
        Cm = C if C > 1 else 1
        pk_all = np.empty(nd, dtype=np.int64)
        for e in range(nd):
            pk_all[e] = keys_d[e] * Cm + columns[e]
        pk = _jf_unique(pk_all)
        nl = 0
        for q in range(pk.size):
            if not x[(pk[q] // Cm) // n]:
                nl += 1
        pkey = np.empty(nl, dtype=np.int64)
        pcol = np.empty(nl, dtype=np.int64)
        p = 0
        for q in range(pk.size):
            if not x[(pk[q] // Cm) // n]:
                pkey[p] = pk[q] // Cm
                pcol[p] = pk[q] % Cm
                p += 1
        tcols = _jf_unique(pcol)
        K = tcols.size
        out_src = np.full(C, -1, dtype=np.int64)
        for q in range(K):
            out_src[tcols[q]] = q
        dir_edge = np.empty(nl, dtype=np.int64)
        dir_col = np.empty(nl, dtype=np.int64)
        for q in range(nl):
            dir_edge[q] = np.searchsorted(keys, pkey[q])
            dir_col[q] = np.searchsorted(tcols, pcol[q])

    lr = np.empty(M, dtype=np.int64)
    UIc = np.empty(M, dtype=np.int64)
    LIc = np.empty(M, dtype=np.int64)
    for e in range(M):
        lr[e] = loc[r[e]]
        lc = loc[c[e]]
        UIc[e] = lc if lc >= 0 else D
        LIc[e] = m + lc if lc >= 0 else D
    LIr = lr + m
    UNr = lr + 2 * m
    LNr = lr + 3 * m

    # the stage Jacobian's fixed pattern: 10 entry groups of one entry per edge
    key_rows = np.empty(10 * M, dtype=np.int64)
    key_cols = np.empty(10 * M, dtype=np.int64)
    for e in range(M):  # rows: ui ui ui li li li un un ln ln; columns: ui un ui_j li ln li_j un li_j ln ui_j
        for g in range(3):
            key_rows[g * M + e] = lr[e]
            key_rows[(3 + g) * M + e] = LIr[e]
        key_rows[6 * M + e] = UNr[e]
        key_rows[7 * M + e] = UNr[e]
        key_rows[8 * M + e] = LNr[e]
        key_rows[9 * M + e] = LNr[e]
        key_cols[e] = lr[e]
        key_cols[M + e] = UNr[e]
        key_cols[2 * M + e] = UIc[e]
        key_cols[3 * M + e] = LIr[e]
        key_cols[4 * M + e] = LNr[e]
        key_cols[5 * M + e] = LIc[e]
        key_cols[6 * M + e] = UNr[e]
        key_cols[7 * M + e] = LIc[e]
        key_cols[8 * M + e] = LNr[e]
        key_cols[9 * M + e] = UIc[e]
    pat_row, pat_col, slot = _jf_pattern(key_rows, key_cols, D)
    nnz = pat_row.size
    wcoef = np.empty((10, M))
    for g in range(10):
        for e in range(M):
            wcoef[g, e] = coef[g] * w[e]

    full_of_local = np.empty(D, dtype=np.int64)
    for b in range(4):
        for q in range(m):
            full_of_local[b * m + q] = b * n + unin[q]
    nde = dir_edge.size
    dir_rows = np.empty(4 * nde, dtype=np.int64)
    dir_cols = np.empty(4 * nde, dtype=np.int64)
    for q in range(nde):
        de = dir_edge[q]
        dir_rows[q] = lr[de]
        dir_rows[nde + q] = LIr[de]
        dir_rows[2 * nde + q] = UNr[de]
        dir_rows[3 * nde + q] = LNr[de]
        for b in range(4):
            dir_cols[b * nde + q] = dir_col[q]
    flat = np.empty(4 * nde, dtype=np.int64)
    Kf = K if K > 1 else 1
    for q in range(4 * nde):
        flat[q] = dir_rows[q] * Kf + dir_cols[q]
    repeats = _jf_unique(flat).size < flat.size
    return (unin, m, r, c, w, K, out_src, dir_edge, lr, LIr, UNr, LNr, UIc, LIc, slot, nnz, pat_row, pat_col,
            wcoef, full_of_local, dir_rows, dir_cols, repeats)


@_njit
def _jf_or(a, b):
    out = np.empty(a.size, dtype=np.bool_)
    for i in range(a.size):
        out[i] = a[i] or b[i]
    return out


@_njit
def rmc_run(n, m, r, c, w, lr, UIr, LIr, UNr, LNr, UIc, LIc, unin, full_of_local, slot, nnz, pat_row, pat_col,
            wcoef, dir_edge, dir_rows, dir_cols, K, out_src, x, nodes, dt, steps, tol, p0, p1, p2, p3, p4):
    """``(q, J)`` of ``closure_sensitivity._Propagator.run`` from the arrays of
    :func:`rmc_setup`: the values pass (:func:`_jf_stage` per stage), the need pass
    (``packed_dep``) and the tangent pass (``rk4_tangent_step`` per step) over the whole
    horizon, then the final clip and ``min(un, 1 - li)``, with the numpy code's operations in
    its order.

    ``p0 .. p4``: flat work arrays for the tangent, kept by the caller between calls (fresh
    ones are used if any holds fewer than ``(rows + 1) * K`` elements, ``rows`` the tangent
    rows of the first step).
    """
    D = 4 * m
    hh = dt / steps
    y = np.empty(4 * n)
    for i in range(n):
        v = 1.0 if x[i] else 0.0
        y[i] = v
        y[n + i] = v
        y[2 * n + i] = 1.0 - v
        y[3 * n + i] = 1.0 - v
    locn = np.full(n, -1, dtype=np.int64)
    for k in range(m):
        locn[unin[k]] = k
    nw = 0
    for i in range(nodes.size):
        if locn[nodes[i]] >= 0:
            nw += 1
    want = np.empty(nw, dtype=np.int64)  # positions in nodes
    kw = np.empty(nw, dtype=np.int64)  # their local node
    p = 0
    for i in range(nodes.size):
        if locn[nodes[i]] >= 0:
            want[p] = i
            kw[p] = locn[nodes[i]]
            p += 1
    record = K > 0 and nw > 0

    # pass 1: values (recording every stage when a tangent is wanted)
    recs = []
    seg = _jf_segments(lr, m)
    if not record:
        y = _jf_rk4(y, n, c, w, hh, steps, unin, seg)
    else:
        half = hh / 2
        sixth = hh / 6
        M = r.size
        fk = np.empty((4, 4 * n))
        zk = np.empty((4, D + 1), dtype=np.bool_)
        nz_in = np.empty(D + 1, dtype=np.bool_)
        tmp = np.empty(4 * n)
        nzS = np.zeros(D + 1, dtype=np.bool_)
        yc = np.empty(4 * n)
        ev = np.empty((7, M))
        accs = np.empty(nnz)
        nodev = np.empty((5, m))
        ties = np.empty(4 * M + 3 * D, dtype=np.int64)
        nzw = np.empty(D + 1, dtype=np.bool_)
        tnode = np.empty((2, m), dtype=np.bool_)
        coef = (half, half, hh)
        for _ in range(steps):
            # stage i's input is y + c_i k_(i-1), its tangent support the step's plus stage i-1's
            for st in range(4):
                if st == 0:
                    src = y
                    for i in range(D + 1):
                        nz_in[i] = nzS[i]
                else:
                    cst = coef[st - 1]
                    for i in range(4 * n):
                        tmp[i] = y[i] + cst * fk[st - 1, i]
                    src = tmp
                    for i in range(D + 1):
                        nz_in[i] = nzS[i] or zk[st - 1, i]
                recs.append(_jf_stage(src, nz_in, n, m, r, c, w, lr, UIr, LIr, UNr, LNr, UIc, LIc, unin,
                                      full_of_local, slot, nnz, pat_row, pat_col, wcoef, dir_edge, dir_rows, tol,
                                      seg, fk[st], zk[st], yc, ev, accs, nodev, ties, nzw, tnode))
            for i in range(4 * n):
                y[i] = y[i] + sixth * (fk[0, i] + 2.0 * fk[1, i] + 2.0 * fk[2, i] + fk[3, i])
            for i in range(D + 1):
                nzS[i] = nzS[i] or zk[0, i] or zk[1, i] or zk[2, i] or zk[3, i]

    q = np.zeros(n)
    un_f = np.empty(m)
    oml_f = np.empty(m)
    for k in range(m):
        u = unin[k]
        yu = y[2 * n + u]
        yl = y[n + u]
        un_f[k] = 0.0 if yu < 0.0 else (1.0 if yu > 1.0 else yu)
        oml_f[k] = 1.0 - (0.0 if yl < 0.0 else (1.0 if yl > 1.0 else yl))
        q[u] = un_f[k] if un_f[k] < oml_f[k] else oml_f[k]  # np.minimum: the second at equality
    J = np.zeros((nodes.size, out_src.size))
    if not record:
        return q, J

    # pass 2: need, backwards
    keep = np.zeros((steps, D + 1), dtype=np.bool_)
    N = np.zeros(D + 1, dtype=np.bool_)
    for k in range(nw):
        N[2 * m + kw[k]] = True
        N[m + kw[k]] = True
    for s in range(steps - 1, -1, -1):
        r1 = recs[4 * s]
        r2 = recs[4 * s + 1]
        r3 = recs[4 * s + 2]
        r4 = recs[4 * s + 3]
        in4 = packed_dep(r4[0], r4[1], r4[2], r4[3], N, m)
        in3 = packed_dep(r3[0], r3[1], r3[2], r3[3], _jf_or(N, in4), m)
        in2 = packed_dep(r2[0], r2[1], r2[2], r2[3], _jf_or(N, in3), m)
        in1 = packed_dep(r1[0], r1[1], r1[2], r1[3], _jf_or(N, in2), m)
        for i in range(D + 1):
            N[i] = N[i] or in1[i] or in2[i] or in3[i] or in4[i]
            keep[s, i] = N[i]

    # pass 3: the forward tangent, rows only ever dropping out
    size0 = 0
    for i in range(D):
        if keep[0, i]:
            size0 += 1
    size0 = (size0 + 1) * K
    if p0.size < size0 or p1.size < size0 or p2.size < size0 or p3.size < size0 or p4.size < size0:
        p0, p1, p2, p3, p4 = np.empty(size0), np.empty(size0), np.empty(size0), np.empty(size0), np.empty(size0)
    bufs = [p0, p1, p2, p3, p4]
    pos = np.empty(D + 1, dtype=np.int32)
    pos_prev = np.empty(D + 1, dtype=np.int32)
    S = p0[:K].reshape(1, K)
    R = 0
    for s in range(steps):
        dummy = 0
        for i in range(D):
            if keep[s, i]:
                dummy += 1
        for i in range(D + 1):
            pos[i] = dummy
        idx = np.empty(dummy, dtype=np.int64)
        p = 0
        for i in range(D):
            if keep[s, i]:
                pos[i] = p
                idx[p] = i
                p += 1
        nd = 0
        for q_ in range(dir_rows.size):
            if pos[dir_rows[q_]] != dummy:
                nd += 1
        dsel = np.empty(nd, dtype=np.int64)
        flat = np.empty(nd, dtype=np.int64)
        p = 0
        for q_ in range(dir_rows.size):
            pd = pos[dir_rows[q_]]
            if pd != dummy:
                dsel[p] = q_
                flat[p] = np.int64(pd) * K + dir_cols[q_]
                p += 1
        size = (dummy + 1) * K
        if s == 0:
            S = bufs[0][:size].reshape(dummy + 1, K)
            S[:, :] = 0.0
        elif dummy + 1 != R:
            S_new = bufs[1][:size].reshape(dummy + 1, K)
            for i in range(dummy):
                src = pos_prev[idx[i]]
                for j in range(K):
                    S_new[i, j] = S[src, j]
            src = pos_prev[D]
            for j in range(K):
                S_new[dummy, j] = S[src, j]
            t = bufs[0]
            bufs[0] = bufs[1]
            bufs[1] = t
            S = S_new
        R = dummy + 1
        S_alt = bufs[1][:size].reshape(dummy + 1, K)
        buf = bufs[2][:size].reshape(dummy + 1, K)
        acc = bufs[3][:size].reshape(dummy + 1, K)
        P = bufs[4][:size].reshape(dummy + 1, K)
        for i in range(D + 1):
            pos_prev[i] = pos[i]
        r1 = recs[4 * s]
        r2 = recs[4 * s + 1]
        r3 = recs[4 * s + 2]
        r4 = recs[4 * s + 3]
        rk4_tangent_step(r1[0], r1[1], r1[2], r1[3], r1[4], r2[0], r2[1], r2[2], r2[3], r2[4],
                         r3[0], r3[1], r3[2], r3[3], r3[4], r4[0], r4[1], r4[2], r4[3], r4[4],
                         S, pos, dsel, flat, hh, acc, buf, P, S_alt, m)

    # the final clip (directional, in place) and min(un, 1 - li), ties by the smaller tangent
    dummy = R - 1
    for k in range(D):
        pr = pos[k]
        if pr == dummy:
            continue
        v = y[full_of_local[k]]
        if v < -tol or v > 1.0 + tol:
            for j in range(K):
                S[pr, j] = 0.0
        elif abs(v) <= tol:  # rows with a tangent out of [0, 1] get np.maximum(S, 0.0)
            out = False
            for j in range(K):
                if S[pr, j] < 0.0:
                    out = True
            if out:
                for j in range(K):
                    t = S[pr, j]
                    S[pr, j] = t if (t > 0.0 or t != t) else 0.0
        elif abs(v - 1.0) <= tol:  # and np.minimum(S, 0.0)
            out = False
            for j in range(K):
                if S[pr, j] > 0.0:
                    out = True
            if out:
                for j in range(K):
                    t = S[pr, j]
                    S[pr, j] = t if (t < 0.0 or t != t) else 0.0
    for i in range(nw):
        k = kw[i]
        pu = pos[2 * m + k]
        pl = pos[m + k]
        diff = oml_f[k] - un_f[k]
        for e in range(out_src.size):
            j = out_src[e]
            if j < 0:
                continue
            tun = S[pu, j]
            tli = S[pl, j] * -1.0
            if diff < -tol:
                t = tli
            elif abs(diff) <= tol:
                t = tun if (tun < tli or tun != tun) else tli  # np.minimum
            else:
                t = tun
            J[want[i], e] = t
    return q, J


@_njit
def _jf_steps(r, w, dt, rate_step, min_steps):
    """``closure_sensitivity._edge_steps``: ``max(min_steps, ceil(dt * lam / rate_step))`` with
    ``lam`` the largest total rate into a receiver (``r`` sorted), each total summed as
    ``np.add.reduceat`` sums a segment (its first value plus numpy's pairwise sum of the rest)."""
    M = r.size
    lam = 0.0
    lo = 0
    while lo < M:
        hi = lo + 1
        while hi < M and r[hi] == r[lo]:
            hi += 1
        tot = w[lo] + _pairwise_sum(w, lo + 1, hi - lo - 1) if hi - lo > 1 else w[lo]
        if tot > lam:
            lam = tot
        lo = hi
    steps = int(math.ceil(dt * lam / rate_step - 1e-12))
    return steps if steps > min_steps else min_steps


@_njit
def rmc_jacobian(n, wr, wc, wv, x, er, ec, columns, shared, coef, nodes, dt, steps, tol, p0, p1, p2, p3, p4,
                 rate_step, min_steps):
    """``(q, J)`` of ``closure_sensitivity.q_upper_jacobian`` in one call: :func:`rmc_setup`
    then :func:`rmc_run` (no arrays cross into Python between them). ``p0 .. p4``: the
    tangent's work arrays (:func:`rmc_run`; ``(4 m + 1) * er.size`` elements always suffice,
    ``m`` uninformed nodes). ``steps <= 0``: the default step count from the stored entries
    (:func:`_jf_steps` on those into uninformed nodes)."""
    if steps <= 0:
        M = 0
        for e in range(wr.size):
            if not x[wr[e]]:
                M += 1
        r_in = np.empty(M, dtype=np.int64)
        w_in = np.empty(M)
        p = 0
        for e in range(wr.size):
            if not x[wr[e]]:
                r_in[p] = wr[e]
                w_in[p] = wv[e]
                p += 1
        steps = _jf_steps(r_in, w_in, dt, rate_step, min_steps)
    (unin, m, r, c, w, K, out_src, dir_edge, lr, LIr, UNr, LNr, UIc, LIc, slot, nnz, pat_row, pat_col, wcoef,
     full_of_local, dir_rows, dir_cols, _) = rmc_setup(n, wr, wc, wv, x, er, ec, columns, shared, coef)
    return rmc_run(n, m, r, c, w, lr, lr, LIr, UNr, LNr, UIc, LIc, unin, full_of_local, slot, nnz, pat_row,
                   pat_col, wcoef, dir_edge, dir_rows, dir_cols, K, out_src, x, nodes, dt, steps, tol,
                   p0, p1, p2, p3, p4)


@_njit
def rmc_q_edges(n, rows, cols, w, x, dt, rate_step, min_steps):
    """``closure_sensitivity.q_upper_on_edges`` in one call: the edges of non-zero rate into
    uninformed nodes, the default step count from their receivers' total rates (summed as
    ``np.add.reduceat`` sums a segment: its first value plus numpy's pairwise sum of the
    rest), the RK4 steps of ``closure_rk4`` and ``min(un, 1 - li)`` of the clipped state."""
    q = np.zeros(n)
    all_in = True
    for i in range(n):
        if not x[i]:
            all_in = False
            q[i] = 1.0
    if dt == 0.0 or all_in:
        return q
    M = 0
    for e in range(rows.size):
        if w[e] != 0.0 and not x[rows[e]]:
            M += 1
    r = np.empty(M, dtype=np.int64)
    c = np.empty(M, dtype=np.int64)
    wk = np.empty(M)
    p = 0
    for e in range(rows.size):
        if w[e] != 0.0 and not x[rows[e]]:
            r[p] = rows[e]
            c[p] = cols[e]
            wk[p] = w[e]
            p += 1
    steps = _jf_steps(r, wk, dt, rate_step, min_steps)
    y = np.empty(4 * n)
    for i in range(n):
        v = 1.0 if x[i] else 0.0
        y[i] = v
        y[n + i] = v
        y[2 * n + i] = 1.0 - v
        y[3 * n + i] = 1.0 - v
    # receivers in sorted order: their edge segments
    nseg = 0
    for e in range(M):
        if e == 0 or r[e] != r[e - 1]:
            nseg += 1
    node = np.empty(nseg, dtype=np.int64)
    seg = np.empty(nseg + 1, dtype=np.int64)
    p = 0
    for e in range(M):
        if e == 0 or r[e] != r[e - 1]:
            node[p] = r[e]
            seg[p] = e
            p += 1
    seg[nseg] = M
    y = _jf_rk4(y, n, c, wk, dt / steps, steps, node, seg)
    for i in range(n):
        if not x[i]:
            yu = y[2 * n + i]
            yl = y[n + i]
            un = 0.0 if yu < 0.0 else (1.0 if yu > 1.0 else yu)
            oml = 1.0 - (0.0 if yl < 0.0 else (1.0 if yl > 1.0 else yl))
            q[i] = un if un < oml else oml
    return q


@_njit
def _jf_segments(lr, m):
    """``seg`` with the edges into local node ``k`` at ``seg[k]:seg[k + 1]`` (``lr`` sorted)."""
    seg = np.zeros(m + 1, dtype=np.int64)
    for e in range(lr.size):
        seg[lr[e] + 1] += 1
    for k in range(m):
        seg[k + 1] += seg[k]
    return seg


@_njit
def _jf_stage(y, nz_in, n, m, r, c, w, lr, UIr, LIr, UNr, LNr, UIc, LIc, unin, full_of_local, slot, nnz, pat_row,
              pat_col, wcoef, col_edge, dir_rows, tol, seg, f, nzK, yc, ev, acc, nodev, ties, nz, tnode):
    """One recorded stage (``_Propagator._stage``): ``f(y)`` into ``f``, the tangent's support
    into ``nzK``, and the packed record ``(ints, floats, bools, counts, any_nz)``.

    The numpy code's operations in its order, arranged per receiver (the edges into local
    node ``k`` are ``seg[k]:seg[k + 1]``, sorted as the propagator sorts them): a receiver's
    sums run in edge order from 0.0 as ``np.bincount`` adds them, and the linear part's
    entries are summed per pattern slot in edge order, as ``np.bincount`` over the
    ``(10, M)`` masks sums them (each slot belongs to one of the ten groups, and adding a
    zero term to a sum that starts at 0.0 changes nothing, so zero terms are skipped). Work
    arrays: ``yc`` (4n), ``ev`` (7, M), ``acc`` (nnz), ``nodev`` (5, m), ``ties``
    (4M + 3 * 4m, int), ``nz`` (4m + 1, bool), ``tnode`` (2, m, bool).
    """
    D = 4 * m
    M = r.size
    _clip_state(y, yc)
    for i in range(4 * n):
        f[i] = 0.0
    # values: node terms, edge terms (ev: a3, ga, xb, gb, xc, gc, gd) and the receivers' sums
    for k in range(m):
        i = unin[k]
        omu = 1.0 - yc[i]
        un_i = yc[2 * n + i]
        oml = 1.0 - yc[n + i]
        ln_i = yc[3 * n + i]
        a_in = omu if omu < un_i else un_i
        bmax = oml if oml > ln_i else ln_i
        nodev[0, k] = omu
        nodev[1, k] = un_i
        nodev[2, k] = oml
        nodev[3, k] = ln_i
        nodev[4, k] = a_in
        sa = 0.0
        sb = 0.0
        sc = 0.0
        sd = 0.0
        for e in range(seg[k], seg[k + 1]):
            j = c[e]
            a3 = yc[j]
            ga = a_in if a_in < a3 else a3
            lic = yc[n + j]
            xb = bmax + lic - 1.0
            gb = xb if xb > 0.0 else 0.0
            xc = un_i + lic - 1.0
            gc = xc if xc > 0.0 else 0.0
            gd = ln_i if ln_i < a3 else a3
            ev[0, e] = a3
            ev[1, e] = ga
            ev[2, e] = xb
            ev[3, e] = gb
            ev[4, e] = xc
            ev[5, e] = gc
            ev[6, e] = gd
            we = w[e]
            sa += we * ga
            sb += we * gb
            sc += we * gc
            sd += we * gd
        f[i] = sa
        f[n + i] = sb
        f[2 * n + i] = sc
        f[3 * n + i] = sd
    for i in range(2 * n, 4 * n):
        f[i] = -f[i]

    # clip status of the local rows (unclipped y), restricted to the input support
    ia0, ib0, ic0, id0, co0, cl0, ch0 = 0, M, 2 * M, 3 * M, 4 * M, 4 * M + D, 4 * M + 2 * D
    no = nl = nh = 0
    for k in range(D + 1):
        nz[k] = nz_in[k]
    for k in range(D):
        if not nz_in[k]:
            continue
        v = y[full_of_local[k]]
        if v < -tol or v > 1.0 + tol:
            ties[co0 + no] = k
            no += 1
            nz[k] = False
        if abs(v) <= tol:
            ties[cl0 + nl] = k
            nl += 1
        if abs(v - 1.0) <= tol:
            ties[ch0 + nh] = k
            nh += 1

    # inner ties per receiver node
    nta = ntb = 0
    for k in range(m):
        ta = abs(nodev[0, k] - nodev[1, k]) <= tol and (nz[k] or nz[2 * m + k])
        tb = abs(nodev[2, k] - nodev[3, k]) <= tol and (nz[m + k] or nz[3 * m + k])
        tnode[0, k] = ta
        tnode[1, k] = tb
        nta += ta
        ntb += tb

    # branch selections, edge-level ties, and the linear part's entries per pattern slot
    for s in range(nnz):
        acc[s] = 0.0
    ta_n = np.empty(nta, dtype=np.int64)
    ta_w = np.empty(nta)
    tb_n = np.empty(ntb, dtype=np.int64)
    tb_w = np.empty(ntb)
    pa = pb = 0
    na = nb = ncc = nd = 0
    for k in range(m):
        ta = tnode[0, k]
        tb = tnode[1, k]
        s_a2 = (nodev[1, k] < nodev[0, k]) and not ta
        s_b2 = (nodev[3, k] > nodev[2, k]) and not tb
        nz_ui = nz[k]
        nz_li = nz[m + k]
        nz_un = nz[2 * m + k]
        nz_ln = nz[3 * m + k]
        a_nz = (nz_un if s_a2 else nz_ui) or (ta and nz_un)
        b_nz = (nz_ln if s_b2 else nz_li) or (tb and nz_ln)
        a_in = nodev[4, k]
        d1 = nodev[3, k]
        suma = 0.0
        sumb = 0.0
        for e in range(seg[k], seg[k + 1]):
            a3 = ev[0, e]
            xb = ev[2, e]
            xc = ev[4, e]
            tie_a = abs(a3 - a_in) <= tol and (a_nz or nz[UIc[e]])
            tie_b = abs(xb) <= tol and (b_nz or nz[LIc[e]])
            tie_c = abs(xc) <= tol and (nz_un or nz[LIc[e]])
            tie_d = abs(d1 - a3) <= tol and (nz_ln or nz[UIc[e]])
            if tie_a:
                ties[ia0 + na] = e
                na += 1
            elif a3 < a_in:
                acc[slot[2 * M + e]] += wcoef[2, e]
            elif s_a2:
                acc[slot[M + e]] += wcoef[1, e]
            else:
                acc[slot[e]] += wcoef[0, e]
                suma += wcoef[0, e]
            if tie_b:
                ties[ib0 + nb] = e
                nb += 1
            elif xb > 0.0:
                if s_b2:
                    acc[slot[4 * M + e]] += wcoef[4, e]
                else:
                    acc[slot[3 * M + e]] += wcoef[3, e]
                    sumb += wcoef[3, e]
                acc[slot[5 * M + e]] += wcoef[5, e]
            if tie_c:
                ties[ic0 + ncc] = e
                ncc += 1
            elif xc > 0.0:
                acc[slot[6 * M + e]] += wcoef[6, e]
                acc[slot[7 * M + e]] += wcoef[7, e]
            if tie_d:
                ties[id0 + nd] = e
                nd += 1
            elif a3 < d1:
                acc[slot[9 * M + e]] += wcoef[9, e]
            else:
                acc[slot[8 * M + e]] += wcoef[8, e]
        if ta:
            ta_n[pa] = k
            ta_w[pa] = -suma
            pa += 1
        if tb:
            tb_n[pb] = k
            tb_w[pb] = -sumb
            pb += 1
    nkeep = 0
    for s in range(nnz):
        if acc[s] != 0.0:
            nkeep += 1

    K = col_edge.size
    counts = np.empty(11, dtype=np.int64)
    counts[0] = nkeep
    counts[1] = nta
    counts[2] = ntb
    counts[3] = na
    counts[4] = nb
    counts[5] = ncc
    counts[6] = nd
    counts[7] = no
    counts[8] = nl
    counts[9] = nh
    counts[10] = K
    io, fo, bo = _offsets(counts)
    ints = np.empty(io[17], dtype=np.int64)
    floats = np.empty(fo[8])
    bools = np.empty(bo[4], dtype=np.bool_)

    # the packed record (segments in the order of _offsets) and the support of the tangent
    for k in range(D + 1):
        nzK[k] = False
    p = 0
    for s in range(nnz):
        if acc[s] != 0.0:
            ints[io[0] + p] = pat_row[s]
            ints[io[1] + p] = pat_col[s]
            floats[fo[0] + p] = acc[s]
            if nz[pat_col[s]]:
                nzK[pat_row[s]] = True
            p += 1
    for q in range(K):
        e = col_edge[q]
        ga = ev[1, e]
        gb = ev[3, e]
        gc = ev[5, e]
        gd = ev[6, e]
        if ga != 0.0:
            nzK[dir_rows[q]] = True
        if gb != 0.0:
            nzK[dir_rows[K + q]] = True
        if -gc != 0.0:
            nzK[dir_rows[2 * K + q]] = True
        if -gd != 0.0:
            nzK[dir_rows[3 * K + q]] = True
        floats[fo[1] + q] = ga
        floats[fo[1] + K + q] = gb
        floats[fo[1] + 2 * K + q] = -gc
        floats[fo[1] + 3 * K + q] = -gd
    for q in range(nta):
        ints[io[2] + q] = ta_n[q]
        floats[fo[2] + q] = ta_w[q]
        nzK[ta_n[q]] = True
    for q in range(ntb):
        ints[io[3] + q] = tb_n[q]
        floats[fo[3] + q] = tb_w[q]
        nzK[m + tb_n[q]] = True
    for q in range(na):
        e = ties[ia0 + q]
        k = lr[e]
        ints[io[4] + q] = UIr[e]
        ints[io[5] + q] = UNr[e]
        ints[io[6] + q] = UIc[e]
        floats[fo[4] + q] = w[e]
        bools[bo[0] + q] = (nodev[1, k] < nodev[0, k]) and not tnode[0, k]
        bools[bo[1] + q] = tnode[0, k]
        nzK[UIr[e]] = True
    for q in range(nb):
        e = ties[ib0 + q]
        k = lr[e]
        ints[io[7] + q] = LIr[e]
        ints[io[8] + q] = LNr[e]
        ints[io[9] + q] = LIc[e]
        floats[fo[5] + q] = w[e]
        bools[bo[2] + q] = (nodev[3, k] > nodev[2, k]) and not tnode[1, k]
        bools[bo[3] + q] = tnode[1, k]
        nzK[LIr[e]] = True
    for q in range(ncc):
        e = ties[ic0 + q]
        ints[io[10] + q] = UNr[e]
        ints[io[11] + q] = LIc[e]
        floats[fo[6] + q] = w[e]
        nzK[UNr[e]] = True
    for q in range(nd):
        e = ties[id0 + q]
        ints[io[12] + q] = LNr[e]
        ints[io[13] + q] = UIc[e]
        floats[fo[7] + q] = w[e]
        nzK[LNr[e]] = True
    for q in range(no):
        ints[io[14] + q] = ties[co0 + q]
    for q in range(nl):
        ints[io[15] + q] = ties[cl0 + q]
    for q in range(nh):
        ints[io[16] + q] = ties[ch0 + q]
    nzK[D] = False
    any_nz = False
    for k in range(D + 1):
        if nz[k]:
            any_nz = True
            break
    return ints, floats, bools, counts, any_nz


@_njit
def _jf_rhs(y, n, c, w, node, seg, yc, f):
    """``closure_rhs`` on edges grouped by receiver (the edges into ``node[k]`` are
    ``seg[k]:seg[k + 1]``, senders ``c``, rates ``w``): the same terms, each receiver's sums in
    edge order from 0.0 (as ``np.bincount`` adds them), the ``un``/``ln`` rows negated after."""
    _clip_state(y, yc)
    for i in range(4 * n):
        f[i] = 0.0
    for k in range(node.size):
        i = node[k]
        omu = 1.0 - yc[i]
        un_i = yc[2 * n + i]
        oml = 1.0 - yc[n + i]
        ln_i = yc[3 * n + i]
        a_in = omu if omu < un_i else un_i
        bmax = oml if oml > ln_i else ln_i
        sa = 0.0
        sb = 0.0
        sc = 0.0
        sd = 0.0
        for e in range(seg[k], seg[k + 1]):
            j = c[e]
            a3 = yc[j]
            ga = a_in if a_in < a3 else a3
            lic = yc[n + j]
            xb = bmax + lic - 1.0
            gb = xb if xb > 0.0 else 0.0
            xc = un_i + lic - 1.0
            gc = xc if xc > 0.0 else 0.0
            gd = ln_i if ln_i < a3 else a3
            we = w[e]
            sa += we * ga
            sb += we * gb
            sc += we * gc
            sd += we * gd
        f[i] = sa
        f[n + i] = sb
        f[2 * n + i] = sc
        f[3 * n + i] = sd
    for i in range(2 * n, 4 * n):
        f[i] = -f[i]


@_njit
def _jf_rk4(y0, n, c, w, hh, steps, node, seg):
    """``closure_rk4`` on edges grouped by receiver (:func:`_jf_rhs`): the same map, bit for bit."""
    D = 4 * n
    y = y0.copy()
    k1 = np.empty(D)
    k2 = np.empty(D)
    k3 = np.empty(D)
    k4 = np.empty(D)
    tmp = np.empty(D)
    yc = np.empty(D)
    half = hh / 2
    sixth = hh / 6
    for _ in range(steps):
        _jf_rhs(y, n, c, w, node, seg, yc, k1)
        for i in range(D):
            tmp[i] = y[i] + half * k1[i]
        _jf_rhs(tmp, n, c, w, node, seg, yc, k2)
        for i in range(D):
            tmp[i] = y[i] + half * k2[i]
        _jf_rhs(tmp, n, c, w, node, seg, yc, k3)
        for i in range(D):
            tmp[i] = y[i] + hh * k3[i]
        _jf_rhs(tmp, n, c, w, node, seg, yc, k4)
        for i in range(D):
            y[i] = y[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    return y


@_njit
def rmc_live(rows, cols, omega, active, x):
    """``control._program._Base._live``: the edges with a nonzero Jacobian column (active,
    sender reachable from the informed nodes along positive rates, receiver uninformed) and
    the uninformed nodes reachable from their receivers along positive rates (the rows),
    both as sorted indices."""
    n = x.size
    E = rows.size
    reach = x.copy()
    changed = True
    while changed:
        changed = False
        for e in range(E):
            if omega[e] > 0 and reach[cols[e]] and not reach[rows[e]]:
                reach[rows[e]] = True
                changed = True
    nc = 0
    for e in range(E):
        if active[e] and reach[cols[e]] and not x[rows[e]]:
            nc += 1
    live = np.empty(nc, dtype=np.int64)
    seed = np.zeros(n, dtype=np.bool_)
    p = 0
    for e in range(E):
        if active[e] and reach[cols[e]] and not x[rows[e]]:
            live[p] = e
            seed[rows[e]] = True
            p += 1
    changed = True
    while changed:
        changed = False
        for e in range(E):
            if omega[e] > 0 and seed[cols[e]] and not seed[rows[e]]:
                seed[rows[e]] = True
                changed = True
    nr = 0
    for i in range(n):
        if seed[i] and not x[i]:
            nr += 1
    out = np.empty(nr, dtype=np.int64)
    p = 0
    for i in range(n):
        if seed[i] and not x[i]:
            out[p] = i
            p += 1
    return live, out
