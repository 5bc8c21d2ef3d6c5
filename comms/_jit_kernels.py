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
        np.empty((2, m), dtype=np.bool_), np.empty((2, m)))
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
    # tuples, not arrays: this runs three times per stage (record, need, tangent), and three
    # small allocations each time were ~8 % of the whole Jacobian's time (15 robots)
    z = nkeep - nkeep
    i1 = nkeep
    i2 = i1 + nkeep
    i3 = i2 + nta
    i4 = i3 + ntb
    i5 = i4 + na
    i6 = i5 + na
    i7 = i6 + na
    i8 = i7 + nb
    i9 = i8 + nb
    i10 = i9 + nb
    i11 = i10 + ncc
    i12 = i11 + ncc
    i13 = i12 + nd
    i14 = i13 + nd
    i15 = i14 + no
    i16 = i15 + nl
    i17 = i16 + nh
    io = (z, i1, i2, i3, i4, i5, i6, i7, i8, i9, i10, i11, i12, i13, i14, i15, i16, i17)
    f1 = nkeep
    f2 = f1 + 4 * K
    f3 = f2 + nta
    f4 = f3 + ntb
    f5 = f4 + na
    f6 = f5 + nb
    f7 = f6 + ncc
    f8 = f7 + nd
    fo = (z, f1, f2, f3, f4, f5, f6, f7, f8)
    b1 = na
    b2 = b1 + na
    b3 = b2 + nb
    b4 = b3 + nb
    bo = (z, b1, b2, b3, b4)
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
def pairs_blocked(P, vi, vj, in_range, cand_row, cand_cx, cand_cy, cand_r2):
    """Per listed pair in range, whether a candidate tree meets its segment (``LinkLayer``'s
    test; pairs out of range are not tested and stay False)."""
    blocked = np.zeros(vi.size, dtype=np.bool_)
    for c in range(cand_row.size):
        k = cand_row[c]
        if blocked[k] or not in_range[k]:
            continue
        a = vi[k]
        b = vj[k]
        if _seg_dist2(P[a, 0], P[a, 1], P[b, 0], P[b, 1], cand_cx[c], cand_cy[c]) <= cand_r2[c]:
            blocked[k] = True
    return blocked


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
def formation_gradient_blocks(P, A, i, j, diff, d, r, w_anchor, w_link):
    """The gradient ``(2n,)`` of ``formation_targets`` at ``P``, its active links (``r > 0``,
    in pair order) and their 2 x 2 Hessian blocks ``(La, 4)`` (row-major), in the numpy
    code's operations (the per-robot sums in link order, as ``np.bincount`` adds them)."""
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
    return g, act, blk


@_njit
def formation_system(P, A, i, j, diff, d, r, w_anchor, w_link, dense):
    """The Newton system of ``formation_targets`` at ``P``: the gradient ``(2n,)`` and either
    the dense Hessian ``(2n, 2n)`` or its COO triplets (rows, cols, values, in the numpy
    code's order), summed as ``np.bincount`` does."""
    n = P.shape[0]
    m = 2 * n
    c2 = 2.0 * w_anchor
    g, act, blk = formation_gradient_blocks(P, A, i, j, diff, d, r, w_anchor, w_link)
    na = act.size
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
    E = frontier_size(x, pairs, rate)
    frontier = E >= 0
    if not frontier:
        E = 0
    snd = np.empty(E, dtype=np.int64)
    rcv = np.empty(E, dtype=np.int64)
    w = np.empty(E)
    indptr = np.zeros(n + 1, dtype=np.int32)
    if not frontier:
        return frontier, snd, rcv.astype(np.int32), w, indptr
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
    # the order of the distinct keys snd * n + rcv (np.argsort's), by a bucket sort on the
    # sender and an insertion sort on the receiver within each (few) sender's edges
    for e in range(E):
        indptr[snd[e] + 1] += 1
    for k in range(n):
        indptr[k + 1] += indptr[k]
    fill = indptr[:n].copy()
    snd_s = np.empty(E, dtype=np.int64)
    rcv_s = np.empty(E, dtype=np.int32)
    w_s = np.empty(E)
    for e in range(E):
        j = snd[e]
        p = fill[j]
        fill[j] += 1
        snd_s[p] = j  # every slot of the bucket holds sender j
        r = rcv[e]
        while p > indptr[j] and rcv_s[p - 1] > r:
            rcv_s[p] = rcv_s[p - 1]
            w_s[p] = w_s[p - 1]
            p -= 1
        rcv_s[p] = r
        w_s[p] = w[e]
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
def _link_leads(act, pair):
    """The active edges that lead their link pair (``e < pair[e]``), in ``act`` order: one
    variable per pair of a ``link`` budget."""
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
    return lead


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
        lead = _link_leads(act, pair)
        V = lead.size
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
def _chol_factor(A, n):
    """Cholesky of the ``n x n`` matrix whose upper triangle ``A`` holds (``L^T`` in place), as
    ``control._dual_qp._cholesky_factor``: right-looking, the same subtraction per entry and
    step. False if a pivot is not > 0."""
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
    return True


@_njit
def _chol_solve(A, n, b, x):
    """``x = (L L^T)^-1 b`` with ``L^T`` in the upper triangle of ``A``, by column-oriented
    solves (``control._dual_qp._solve_factored``)."""
    for i in range(n):
        x[i] = b[i]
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


@_njit
def _qp_cholesky_solve(A, n, b, x):
    """``x = A^-1 b`` for the ``n x n`` matrix whose upper triangle ``A`` holds (overwritten by
    ``L^T``), as ``control._dual_qp._cholesky_solve``. Returns False if a pivot is not > 0."""
    if not _chol_factor(A, n):
        return False
    _chol_solve(A, n, b, x)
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


# --- the separation targets (the whole Newton loop) and coverage ---
# The Newton loop of ``control.mapping.formation_targets`` solves its dense systems with
# ``np.linalg.solve`` and forms its slope with ``@``: LAPACK ``dgesv`` and CBLAS ``ddot`` of
# the library numpy is linked against, whose bits a hand-written LU or dot would not match
# (blocked updates, SIMD partial sums). So the compiled loop calls those very functions: their
# addresses are looked up through numpy's own extension modules (the dynamic linker searches
# their dependencies, i.e. the BLAS numpy loaded) and bound by name for the JIT, which keeps
# the kernel cacheable (the machine code names the symbol, not an address). A numpy linked
# otherwise (no ILP64 OpenBLAS symbols) leaves ``NUMPY_BLAS`` False and the kernel unused.


def _numpy_blas_addresses():
    """``{symbol: address}`` of numpy's ``dgesv``, ``cblas_ddot`` and ``cblas_dgemv`` (ILP64), or ``None``."""
    import ctypes
    import importlib

    found = {}
    for alias, modules, names in (
            ("rhcast_numpy_dgesv", ("numpy.linalg._umath_linalg",), ("scipy_dgesv_64_", "dgesv_64_")),
            ("rhcast_numpy_ddot", ("numpy._core._multiarray_umath", "numpy.core._multiarray_umath"),
             ("scipy_cblas_ddot64_", "cblas_ddot64_")),
            ("rhcast_numpy_dgemv", ("numpy._core._multiarray_umath", "numpy.core._multiarray_umath"),
             ("scipy_cblas_dgemv64_", "cblas_dgemv64_"))):
        for mod in modules:
            try:
                lib = ctypes.CDLL(importlib.import_module(mod).__file__)
            except (ImportError, OSError, AttributeError, TypeError):
                continue
            for name in names:
                try:
                    found[alias] = ctypes.cast(getattr(lib, name), ctypes.c_void_p).value
                    break
                except AttributeError:
                    continue
            if alias in found:
                break
    return found if len(found) == 3 else None


def _bind_numpy_blas() -> bool:
    addresses = _numpy_blas_addresses()
    if addresses is None:
        return False
    import llvmlite.binding as llb

    for alias, address in addresses.items():
        llb.add_symbol(alias, address)
    return True


#: Whether numpy's ``dgesv``, ``cblas_ddot`` and ``cblas_dgemv`` were found (``formation_newton``
#: and ``formation_bounds`` need them).
NUMPY_BLAS = _bind_numpy_blas()

_vp = numba.types.voidptr
_i64 = numba.types.int64
_numpy_dgesv = numba.types.ExternalFunction("rhcast_numpy_dgesv", numba.types.void(_vp, _vp, _vp, _vp, _vp, _vp,
                                                                                   _vp, _vp))
_numpy_ddot = numba.types.ExternalFunction("rhcast_numpy_ddot", numba.types.float64(_i64, _vp, _i64, _vp, _i64))
_i32 = numba.types.int32
_f64 = numba.types.float64
# cblas_dgemv(order, trans, M, N, alpha, A, lda, x, incx, beta, y, incy): the enums are C ints
_numpy_dgemv = numba.types.ExternalFunction("rhcast_numpy_dgemv", numba.types.void(_i32, _i32, _i64, _i64, _f64, _vp,
                                                                                   _i64, _vp, _i64, _f64, _vp, _i64))


@numba.extending.intrinsic
def _data_ptr(typingctx, arr):
    """The data pointer of a contiguous array, as ``void *`` (for the BLAS calls)."""
    def codegen(context, builder, sig, args):
        ary = context.make_array(sig.args[0])(context, builder, args[0])
        return builder.bitcast(ary.data, numba.core.cgutils.voidptr_t)
    return _vp(arr), codegen


@_njit
def numpy_ddot(x, y):
    """``x @ y`` of two contiguous float vectors as numpy forms it (``0.0 + cblas_ddot``)."""
    return 0.0 + _numpy_ddot(x.size, _data_ptr(x), 1, _data_ptr(y), 1)


@_njit
def _dgesv_colmajor(a, m, b):
    """numpy's ``dgesv`` on the column-major ``m x m`` matrix ``a`` (overwritten by its LU
    factors) and a copy of ``b``: ``(x, info)``."""
    x = b.copy()
    ints = np.empty(3, dtype=np.int64)
    ints[0] = m
    ints[1] = 1
    ints[2] = 0
    piv = np.empty(m, dtype=np.int64)
    nn = ints[0:1]
    _numpy_dgesv(_data_ptr(nn), _data_ptr(ints[1:2]), _data_ptr(a), _data_ptr(nn), _data_ptr(piv), _data_ptr(x),
                 _data_ptr(nn), _data_ptr(ints[2:3]))
    return x, ints[2]


@_njit
def numpy_solve(H, b):
    """``np.linalg.solve(H, b)`` for a C-ordered square ``H`` and a vector ``b``: numpy's
    ``dgesv`` on the column-major copy of ``H``. Returns ``(x, info)`` (``info != 0``: singular,
    where numpy raises)."""
    m = H.shape[0]
    a = np.empty(m * m)
    for c in range(m):
        for r in range(m):
            a[c * m + r] = H[r, c]
    return _dgesv_colmajor(a, m, b)


@_njit
def _dense_hessian_colmajor(n, i, j, act, blk, c2):
    """The dense Hessian of ``formation_system`` (its triplets summed in their order: the
    diagonal, then the (i, i), (j, j), (i, j) and (j, i) blocks of every active link),
    written column-major for ``dgesv``."""
    m = 2 * n
    a = np.zeros(m * m)
    for k in range(m):
        a[k * m + k] += c2
    for grp in range(4):
        sg = 1.0 if grp < 2 else -1.0
        for t in range(act.size):
            q = act[t]
            ra = 2 * (i[q] if (grp == 0 or grp == 2) else j[q])
            cb = 2 * (i[q] if (grp == 0 or grp == 3) else j[q])
            a[cb * m + ra] += sg * blk[t, 0]
            a[(cb + 1) * m + ra] += sg * blk[t, 1]
            a[cb * m + ra + 1] += sg * blk[t, 2]
            a[(cb + 1) * m + ra + 1] += sg * blk[t, 3]
    return a


@_njit
def _absmax(x):
    """``np.max(np.abs(x))`` of a non-empty array (NaN if any entry is NaN, as numpy)."""
    v = x.ravel()
    mx = abs(v[0])
    for k in range(1, v.size):
        a = abs(v[k])
        if a > mx or a != a:
            mx = a
        if mx != mx:
            return mx
    return mx


@_njit
def block_elimination(n, i, j):
    """``control.mapping._block_elimination``: a minimum-degree order of the robots for the
    block Cholesky factor of the sparse Newton system, and the factor's block pattern.

    Returns ``(order, pos, colptr, rowpos, link_slot)``: ``order[k]`` the robot eliminated
    k-th and ``pos`` its inverse; the block column ``k`` of the factor holds the rows
    ``rowpos[colptr[k]:colptr[k + 1]]`` (positions, ascending); ``link_slot[q]`` is the
    block of pair ``q`` (-1 for a pair of a robot with itself).
    """
    linked = np.zeros(n, dtype=np.bool_)
    for q in range(i.size):
        if i[q] != j[q]:
            linked[i[q]] = True
            linked[j[q]] = True
    # robots without a link have degree 0 throughout: the order takes them first, by index,
    # so the search runs over the linked ones only (local indices, ascending robot index)
    order = np.empty(n, dtype=np.int64)
    pos = np.empty(n, dtype=np.int64)
    loc = np.full(n, -1, dtype=np.int64)
    k = 0
    nl = 0
    for u in range(n):
        if linked[u]:
            loc[u] = nl
            nl += 1
        else:
            order[k] = u
            pos[u] = k
            k += 1
    glob = np.empty(nl, dtype=np.int64)
    for u in range(n):
        if loc[u] >= 0:
            glob[loc[u]] = u
    k0 = k
    adj = np.zeros((nl, nl), dtype=np.bool_)
    deg = np.zeros(nl, dtype=np.int64)
    for q in range(i.size):
        a = loc[i[q]]
        b = loc[j[q]]
        if a != b and not adj[a, b]:
            adj[a, b] = True
            adj[b, a] = True
            deg[a] += 1
            deg[b] += 1
    alive = np.ones(nl, dtype=np.bool_)
    colptr = np.zeros(n + 1, dtype=np.int64)
    struct = np.empty(4 * nl + 16, dtype=np.int64)  # grown as needed (local indices)
    nb = np.empty(nl, dtype=np.int64)
    for step in range(nl):
        v = -1
        for u in range(nl):  # smallest degree, lowest index on ties
            if alive[u] and (v < 0 or deg[u] < deg[v]):
                v = u
        k = k0 + step
        order[k] = glob[v]
        pos[glob[v]] = k
        alive[v] = False
        c = 0
        for u in range(nl):
            if adj[v, u]:
                nb[c] = u
                c += 1
        if colptr[k] + c > struct.size:
            bigger = np.empty(2 * struct.size + c, dtype=np.int64)
            bigger[:colptr[k]] = struct[:colptr[k]]
            struct = bigger
        for t in range(c):
            struct[colptr[k] + t] = nb[t]
        colptr[k + 1] = colptr[k] + c
        for t in range(c):  # the neighbours become a clique
            a = nb[t]
            for s in range(t + 1, c):
                b = nb[s]
                if not adj[a, b]:
                    adj[a, b] = True
                    adj[b, a] = True
                    deg[a] += 1
                    deg[b] += 1
        for t in range(c):
            a = nb[t]
            adj[a, v] = False
            adj[v, a] = False
            deg[a] -= 1
    for k in range(k0):
        colptr[k + 1] = colptr[k]
    rowpos = np.empty(colptr[n], dtype=np.int64)
    for k in range(n):
        lo = colptr[k]
        hi = colptr[k + 1]
        for t in range(lo, hi):
            rowpos[t] = pos[glob[struct[t]]]
        for t in range(lo + 1, hi):  # insertion sort: the columns are short
            x = rowpos[t]
            s = t - 1
            while s >= lo and rowpos[s] > x:
                rowpos[s + 1] = rowpos[s]
                s -= 1
            rowpos[s + 1] = x
    link_slot = np.full(i.size, -1, dtype=np.int64)
    for q in range(i.size):
        pa = pos[i[q]]
        pb = pos[j[q]]
        if pa == pb:
            continue
        col = pa if pa < pb else pb
        row = pb if pa < pb else pa
        for t in range(colptr[col], colptr[col + 1]):
            if rowpos[t] == row:
                link_slot[q] = t
                break
    return order, pos, colptr, rowpos, link_slot


@_njit
def block_cholesky_solve(n, order, pos, colptr, rowpos, link_slot, i, j, active, blk, c2, rhs):
    """``control.mapping._block_cholesky_solve``: the sparse Newton system (diagonal ``c2``
    per coordinate plus the 2 x 2 blocks ``blk`` of the ``active`` links) factored as
    ``L L^T`` by 2 x 2 blocks in the elimination order, and solved for ``rhs`` ``(2n,)``.

    Returns ``(x, ok)``; ``ok`` is False when a pivot is not positive (the numpy code raises).
    """
    D = np.empty((n, 3))
    for k in range(n):
        D[k, 0] = c2
        D[k, 1] = 0.0
        D[k, 2] = c2
    S = np.zeros((rowpos.size, 4))
    for t in range(active.size):
        q = active[t]
        b00 = blk[t, 0]
        b01 = blk[t, 1]
        b10 = blk[t, 2]
        b11 = blk[t, 3]
        for p in (pos[i[q]], pos[j[q]]):
            D[p, 0] += b00
            D[p, 1] += b10
            D[p, 2] += b11
        s = link_slot[q]
        if s >= 0:
            S[s, 0] -= b00
            S[s, 1] -= b01
            S[s, 2] -= b10
            S[s, 3] -= b11
    mark = np.full(n, -1, dtype=np.int64)
    for k in range(n):
        d0 = D[k, 0]
        if not d0 > 0.0:
            return rhs.copy(), False
        a = math.sqrt(d0)
        bq = D[k, 1] / a
        e = D[k, 2] - bq * bq
        if not e > 0.0:
            return rhs.copy(), False
        c = math.sqrt(e)
        D[k, 0] = a
        D[k, 1] = bq
        D[k, 2] = c
        lo = colptr[k]
        hi = colptr[k + 1]
        for s in range(lo, hi):
            l00 = S[s, 0] / a
            l01 = (S[s, 1] - l00 * bq) / c
            l10 = S[s, 2] / a
            l11 = (S[s, 3] - l10 * bq) / c
            S[s, 0] = l00
            S[s, 1] = l01
            S[s, 2] = l10
            S[s, 3] = l11
        for s2 in range(lo, hi):
            jj = rowpos[s2]
            for t in range(colptr[jj], colptr[jj + 1]):
                mark[rowpos[t]] = t
            m00 = S[s2, 0]
            m01 = S[s2, 1]
            m10 = S[s2, 2]
            m11 = S[s2, 3]
            D[jj, 0] -= m00 * m00 + m01 * m01
            D[jj, 1] -= m10 * m00 + m11 * m01
            D[jj, 2] -= m10 * m10 + m11 * m11
            for s1 in range(s2 + 1, hi):
                tt = mark[rowpos[s1]]
                S[tt, 0] -= S[s1, 0] * m00 + S[s1, 1] * m01
                S[tt, 1] -= S[s1, 0] * m10 + S[s1, 1] * m11
                S[tt, 2] -= S[s1, 2] * m00 + S[s1, 3] * m01
                S[tt, 3] -= S[s1, 2] * m10 + S[s1, 3] * m11
    y = np.empty((n, 2))
    for k in range(n):
        y[k, 0] = rhs[2 * order[k]]
        y[k, 1] = rhs[2 * order[k] + 1]
    for k in range(n):
        y0 = y[k, 0] / D[k, 0]
        y1 = (y[k, 1] - D[k, 1] * y0) / D[k, 2]
        y[k, 0] = y0
        y[k, 1] = y1
        for s in range(colptr[k], colptr[k + 1]):
            r = rowpos[s]
            y[r, 0] -= S[s, 0] * y0 + S[s, 1] * y1
            y[r, 1] -= S[s, 2] * y0 + S[s, 3] * y1
    x = np.empty(2 * n)
    for k in range(n - 1, -1, -1):
        z0 = y[k, 0]
        z1 = y[k, 1]
        for s in range(colptr[k], colptr[k + 1]):
            r = rowpos[s]
            z0 -= S[s, 0] * y[r, 0] + S[s, 2] * y[r, 1]
            z1 -= S[s, 1] * y[r, 0] + S[s, 3] * y[r, 1]
        x1 = z1 / D[k, 2]
        x0 = (z0 - D[k, 1] * x1) / D[k, 0]
        y[k, 0] = x0  # the rows below k are solved: y holds x there
        y[k, 1] = x1
        x[2 * order[k]] = x0
        x[2 * order[k] + 1] = x1
    return x, True


@_njit
def formation_newton(P0, A, i, j, ds, w_anchor, w_link, max_iter, gtol, dense):
    """The whole Newton loop of ``control.mapping.formation_targets`` (objective, gradient,
    Hessian, solve, Armijo backtracking, stopping tests) in its operations and order: the
    dense system through numpy's ``dgesv``, the sparse one by the block Cholesky factor.

    Returns ``(P, ok)``; ``ok`` is False where the numpy code raises (a singular system).
    """
    n = P0.shape[0]
    m = 2 * n
    c2 = 2.0 * w_anchor
    P = P0.copy()
    thr = 1e-10 * (1.0 + _absmax(A))
    if not dense:
        order, pos, colptr, rowpos, link_slot = block_elimination(n, i, j)
    F, diff, d, r = formation_parts(P, A, i, j, ds, w_anchor, w_link)
    for _ in range(max_iter):
        g, act, blk = formation_gradient_blocks(P, A, i, j, diff, d, r, w_anchor, w_link)
        if _absmax(g) <= gtol * (1.0 + w_anchor):
            break
        rhs = -g
        if dense:
            step, info = _dgesv_colmajor(_dense_hessian_colmajor(n, i, j, act, blk, c2), m, rhs)
            if info != 0:
                return P, False
        else:
            step, ok = block_cholesky_solve(n, order, pos, colptr, rowpos, link_slot, i, j, act, blk, c2, rhs)
            if not ok:
                return P, False
        slope = numpy_ddot(g, step)
        s = 1.0
        while True:
            trial = P + (s * step).reshape((n, 2))
            Fn, diffn, dn, rn = formation_parts(trial, A, i, j, ds, w_anchor, w_link)
            if Fn <= F + 1e-4 * s * slope or s < 1e-8:
                break
            s *= 0.5
        moved = s * _absmax(step)
        P = trial
        F, diff, d, r = Fn, diffn, dn, rn
        if moved <= thr:
            break
    return P, True


@_njit
def pair_max(inv, w, L):
    """``rate = zeros(L); np.maximum.at(rate, inv, w)`` (numpy's ``maximum``: the first operand
    unless the second is larger, NaN propagated)."""
    rate = np.zeros(L)
    for e in range(inv.size):
        k = inv[e]
        a = rate[k]
        b = w[e]
        rate[k] = a if (a >= b or a != a) else b
    return rate


@_njit
def feedback_gains(g, dsum, rsum, eps, k_tau, g_max):
    """``control.mapping._feedback_gains``: ``min(g_max, max(0, g - k_tau min(1, max(-1,
    log((r + eps) / (d + eps))))))`` per pair, with Python's ``min``/``max`` (the first
    argument unless the second is strictly smaller/larger) and the C library's ``log``.
    Returns ``(gains, ok)``; ``ok`` is False for a ratio out of the log's domain."""
    out = np.empty(g.size)
    for k in range(g.size):
        x = (rsum[k] + eps) / (dsum[k] + eps)
        if not x > 0.0:
            return out, False
        lg = math.log(x)
        e = lg if lg > -1.0 else -1.0
        e = e if e < 1.0 else 1.0
        v = g[k] - k_tau * e
        v = v if v > 0.0 else 0.0
        out[k] = v if v < g_max else g_max
    return out, True


@_njit
def _cover_test(dx2, iy, cy, y, rr):
    """Whether cell row ``iy`` of a column at squared offset ``dx2`` is covered (numpy's test)."""
    dy = (iy + 0.5) * cy - y
    return dx2 + dy * dy <= rr


@_njit
def _cover_g(dx2, iy, cy, y):
    dy = (iy + 0.5) * cy - y
    return dx2 + dy * dy


@_njit
def _column_run(dx2, y, cy, rr, lb, ub):
    """The covered cell rows ``[lo, hi]`` of one column within ``[lb, ub]`` (``lo > hi``: none).

    Along a column the centre offset ``dy`` grows with the row (rounding is monotone), so the
    test ``dx2 + dy^2 <= rr`` holds on one run of rows around the row nearest ``y``: find that
    row, then the run's ends from the circle's estimate, corrected by the exact test."""
    q = int(np.floor(y / cy))
    if not ((q - 1 + 0.5) * cy - y <= 0.0 and (q + 1 + 0.5) * cy - y >= 0.0):
        lo = lb  # the row estimate is off (huge coordinates): scan the column
        while lo <= ub and not _cover_test(dx2, lo, cy, y, rr):
            lo += 1
        hi = lo - 1
        while hi + 1 <= ub and _cover_test(dx2, hi + 1, cy, y, rr):
            hi += 1
        return lo, hi
    c = -1
    gc = 0.0
    for t in (q - 1, q, q + 1):  # the rows beyond these are farther from y
        u = t if t > lb else lb
        u = u if u < ub else ub
        gu = _cover_g(dx2, u, cy, y)
        if c < 0 or gu < gc:
            c = u
            gc = gu
    if not gc <= rr:
        return 1, 0
    h = math.sqrt(rr - dx2) if rr > dx2 else 0.0
    lo = int(math.ceil((y - h) / cy - 0.5))
    lo = lo if lo > lb else lb
    lo = lo if lo < c else c
    if _cover_test(dx2, lo, cy, y, rr):
        while lo - 1 >= lb and _cover_test(dx2, lo - 1, cy, y, rr):
            lo -= 1
    else:
        while not _cover_test(dx2, lo, cy, y, rr):
            lo += 1
    hi = int(math.floor((y + h) / cy - 0.5))
    hi = hi if hi < ub else ub
    hi = hi if hi > c else c
    if _cover_test(dx2, hi, cy, y, rr):
        while hi + 1 <= ub and _cover_test(dx2, hi + 1, cy, y, rr):
            hi += 1
    else:
        while not _cover_test(dx2, hi, cy, y, rr):
            hi -= 1
    return lo, hi


@_njit
def coverage_count(P, radius, nx, ny, cx, cy, kx, ky):
    """``control.mapping.coverage_fraction``'s grid: the number of cells whose centre is
    within ``radius`` of a robot, each robot testing the ``kx x ky`` window of cells from
    ``floor((p - radius) / c)`` with the numpy code's arithmetic. Per robot and column the
    covered cells are one run of rows (:func:`_column_run`); the runs of each column are
    merged, so the count costs no pass over the cells."""
    n = P.shape[0]
    rr = radius * radius
    cap = n * kx
    run_col = np.empty(cap, dtype=np.int64)
    run_lo = np.empty(cap, dtype=np.int64)
    run_hi = np.empty(cap, dtype=np.int64)
    nr = 0
    for k in range(n):
        x = P[k, 0]
        y = P[k, 1]
        ix0 = int(np.floor((x - radius) / cx))
        iy0 = int(np.floor((y - radius) / cy))
        lb = iy0 if iy0 > 0 else 0
        ub = iy0 + ky - 1
        ub = ub if ub < ny - 1 else ny - 1
        if lb > ub:
            continue
        for a in range(kx):
            ix = ix0 + a
            if ix < 0 or ix >= nx:
                continue
            dx = (ix + 0.5) * cx - x
            dx2 = dx * dx
            if dx2 > rr:  # then dx2 + dy^2 > rr for every cell of the column
                continue
            lo, hi = _column_run(dx2, y, cy, rr, lb, ub)
            if lo <= hi:
                run_col[nr] = ix
                run_lo[nr] = lo
                run_hi[nr] = hi
                nr += 1
    # the runs by column (counting sort), each column's by start, merged
    ptr = np.zeros(nx + 1, dtype=np.int64)
    for t in range(nr):
        ptr[run_col[t] + 1] += 1
    for c in range(nx):
        ptr[c + 1] += ptr[c]
    fill = ptr[:nx].copy()
    slo = np.empty(nr, dtype=np.int64)
    shi = np.empty(nr, dtype=np.int64)
    for t in range(nr):
        c = run_col[t]
        slo[fill[c]] = run_lo[t]
        shi[fill[c]] = run_hi[t]
        fill[c] += 1
    count = 0
    for c in range(nx):
        a0 = ptr[c]
        a1 = ptr[c + 1]
        for t in range(a0 + 1, a1):  # insertion sort by start: few runs per column
            vl = slo[t]
            vh = shi[t]
            u = t - 1
            while u >= a0 and slo[u] > vl:
                slo[u + 1] = slo[u]
                shi[u + 1] = shi[u]
                u -= 1
            slo[u + 1] = vl
            shi[u + 1] = vh
        end = -1
        for t in range(a0, a1):
            lo = slo[t] if slo[t] > end + 1 else end + 1
            if shi[t] >= lo:
                count += shi[t] - lo + 1
                end = shi[t]
    return count


@_njit
def _np_clip(x, lo, hi):
    """``np.clip`` of a float: ``min(max(x, lo), hi)`` as numpy's clip loop (NaN kept)."""
    if x != x:
        return x
    v = x if x > lo else lo
    return v if v < hi else hi


@_njit
def table_separations(w, tw, td, rate_at_R, rate_max, d_min, R):
    """``control.mapping.FormationMapping.separations`` with the inverse table: ``R`` where
    the rate is at most ``rate_at_R``, ``d_min`` where it is at least ``rate_max``, else the
    last table point whose rate is at least ``w`` (``searchsorted`` of the negated table),
    refined by linear interpolation towards the next, in the numpy code's operations."""
    out = np.empty(w.size)
    size = tw.size
    for e in range(w.size):
        x = w[e]
        if not x > rate_at_R:
            out[e] = R
            continue
        if x >= rate_max:
            out[e] = d_min
            continue
        lo = 0
        hi = size
        nx = -x
        while lo < hi:  # searchsorted(-tw, -x, side="right")
            mid = (lo + hi) // 2
            if -tw[mid] <= nx:
                lo = mid + 1
            else:
                hi = mid
        k = lo - 1
        k = k if k > 0 else 0
        k = k if k < size - 2 else size - 2
        w0 = tw[k]
        w1 = tw[k + 1]
        frac = (w0 - x) / (w0 - w1) if w0 > w1 else 0.0
        d = td[k] + _np_clip(frac, 0.0, 1.0) * (td[k + 1] - td[k])
        out[e] = _np_clip(d, d_min, R)
    return out


@_njit
def pair_index(E, n):
    """``control.mapping._pair_index``: the sorted unordered pairs ``(L, 2)`` of the directed
    edges ``E`` (the unique keys ``min n + max``, as ``np.unique``) and the pair of every edge."""
    m = E.shape[0]
    key = np.empty(m, dtype=np.int64)
    for e in range(m):
        a = E[e, 0]
        b = E[e, 1]
        key[e] = a * n + b if a <= b else b * n + a
    order = np.argsort(key)
    inv = np.empty(m, dtype=np.int64)
    uniq = np.empty(m, dtype=np.int64)
    L = 0
    for t in range(m):
        e = order[t]
        if L == 0 or key[e] != uniq[L - 1]:
            uniq[L] = key[e]
            L += 1
        inv[e] = L - 1
    pairs = np.empty((L, 2), dtype=np.int64)
    for k in range(L):
        pairs[k, 0] = uniq[k] // n
        pairs[k, 1] = uniq[k] % n
    return pairs, inv


@_njit
def numpy_matvec(w, x):
    """``w @ x`` of a C-ordered ``(L, k)`` matrix and a vector as numpy forms it: ``cblas_dgemv``
    (column-major, transposed) for ``L >= 2``, a dot for one row."""
    L = w.shape[0]
    k = w.shape[1]
    y = np.zeros(L)
    if L == 1:
        y[0] = 0.0 + _numpy_ddot(k, _data_ptr(w), 1, _data_ptr(x), 1)
    elif L > 1:
        _numpy_dgemv(np.int32(102), np.int32(112), k, L, 1.0, _data_ptr(w), k, _data_ptr(x), 1, 0.0, _data_ptr(y), 1)
    return y


@_njit
def np_interp(x, xp, fp, per_step):
    """``np.interp(x, xp, fp)`` of a finite ``x`` on a strictly increasing table (numpy's
    ``arr_interp``: the interval ``xp[j] <= x < xp[j + 1]``, then ``slope (x - xp[j]) +
    fp[j]``). The interval is found from the guess ``(x - xp[0]) per_step`` (exact for an
    even table) and corrected by comparisons, so it is the one numpy's search finds."""
    n = xp.size
    if x > xp[n - 1]:
        return fp[n - 1]
    if x < xp[0]:
        return fp[0]
    g = (x - xp[0]) * per_step
    j = int(g) if g < n - 1 else n - 1
    while j > 0 and xp[j] > x:
        j -= 1
    while j < n - 1 and xp[j + 1] <= x:
        j += 1
    if j == n - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    r = slope * (x - xp[j]) + fp[j]
    if r != r:
        r = slope * (x - xp[j + 1]) + fp[j + 1]
        if r != r and fp[j] == fp[j + 1]:
            r = fp[j]
    return r


@_njit
def formation_bounds(P, pairs, closing, d_min, R, td, tw, gl_w, average):
    """``control.mapping.FormationMapping.candidates`` after the pair search: the distance of
    every pair (``np.linalg.norm``) and its bound, the table rate at ``max(d - closing[0],
    d_min)`` (endpoint) or ``0.5 (rates along max(d - closing[k], d_min)) @ gl_w`` (average),
    in the numpy code's operations."""
    L = pairs.shape[0]
    K = closing.size
    w = np.empty((L, K))
    per_step = (td.size - 1) / (td[td.size - 1] - td[0])
    for q in range(L):
        dx = P[pairs[q, 0], 0] - P[pairs[q, 1], 0]
        dy = P[pairs[q, 0], 1] - P[pairs[q, 1], 1]
        d = math.sqrt(dx * dx + dy * dy)
        for k in range(K):
            x = d - closing[k]
            x = x if (x >= d_min or x != x) else d_min
            w[q, k] = np_interp(x, td, tw, per_step) if x <= R else 0.0
    if not average:
        return w[:, 0].copy()
    y = numpy_matvec(w, gl_w)
    for q in range(L):
        y[q] = 0.5 * y[q]
    return y


@_njit
def observe_sums(inv, desired, realised, L, floor_tau):
    """The start of ``control.mapping.FormationMapping.observe``: the pair maxima of the
    desired and realised integrals (``pair_max``) and the pairs asked for at least
    ``floor_tau``. Returns ``(active, desired_sum[active], realised_sum[active])``."""
    dsum = pair_max(inv, desired, L)
    rsum = pair_max(inv, realised, L)
    na = 0
    for k in range(L):
        if dsum[k] >= floor_tau:
            na += 1
    act = np.empty(na, dtype=np.int64)
    da = np.empty(na)
    ra = np.empty(na)
    t = 0
    for k in range(L):
        if dsum[k] >= floor_tau:
            act[t] = k
            da[t] = dsum[k]
            ra[t] = rsum[k]
            t += 1
    return act, da, ra



# --- the SCP subproblem with link budgets (interior point, control/_link_qp.py) ---


@_njit
def _ld_C(R, ev, er, ex, x, out):
    """``out = C x``: ``np.bincount(er, ex * x[ev], R)``, entries in their order."""
    for p in range(R):
        out[p] = 0.0
    for a in range(ev.size):
        out[er[a]] += ex[a] * x[ev[a]]


@_njit
def _ld_CT(V, ev, er, ex, u, out):
    """``out = C^T u``: ``np.bincount(ev, ex * u[er], V)``."""
    for v in range(V):
        out[v] = 0.0
    for a in range(ev.size):
        out[ev[a]] += ex[a] * u[er[a]]


@_njit
def _ld_certificate(V, K, nbb, R, lo, hi, c, c0, o, mu_b, rho, m, ev, er, ex, y, lam_b, lam_a,
                    yp, sc, tot, room, cy, uu, u, ys, tmp):
    """``_Link.certificate``: ``(F, D)`` and the feasible point ``yp``."""
    for v in range(V):
        x = y[v] if y[v] >= lo[v] else lo[v]
        yp[v] = x if x <= hi[v] else hi[v]
    if nbb > 0:
        for b in range(nbb):
            tot[b] = 0.0
            room[b] = 0.0
        for a in range(ev.size):
            if er[a] < nbb:
                tot[er[a]] += yp[ev[a]] - lo[ev[a]]
        for a in range(ev.size):
            if er[a] < nbb:
                room[er[a]] += lo[ev[a]]
        for b in range(nbb):
            rm = mu_b[b] - room[b]
            if tot[b] > rm:
                num = rm if rm >= 0.0 else 0.0
                den = tot[b] if tot[b] >= 1e-300 else 1e-300
                room[b] = num / den  # the row's factor
            else:
                room[b] = 1.0
        for v in range(V):
            sc[v] = 1.0
        for a in range(ev.size):
            if er[a] < nbb:
                f = room[er[a]]
                if f < sc[ev[a]]:
                    sc[ev[a]] = f
        for v in range(V):
            x = lo[v] + (yp[v] - lo[v]) * sc[v]
            x = x if x >= lo[v] else lo[v]
            yp[v] = x if x <= hi[v] else hi[v]
    _ld_C(R, ev, er, ex, yp, cy)
    a1 = 0.0
    a2 = 0.0
    for v in range(V):
        a1 += yp[v] * yp[v]
    for v in range(V):
        a2 += c[v] * yp[v]
    a3 = 0.0
    for q in range(K):
        g = cy[nbb + q] + o[q]
        a3 += g if g >= 0.0 else 0.0
    F = ((m * a1 + a2) + c0) + rho * a3
    for b in range(nbb):
        uu[b] = lam_b[b] if lam_b[b] >= 0.0 else 0.0
    for q in range(K):
        x = lam_a[q] if lam_a[q] >= 0.0 else 0.0
        uu[nbb + q] = x if x <= rho else rho
    _ld_CT(V, ev, er, ex, uu, u)
    h = -0.5 / m
    for v in range(V):
        u[v] = c[v] + u[v]
        x = u[v] * h
        x = x if x >= lo[v] else lo[v]
        ys[v] = x if x <= hi[v] else hi[v]
    d1 = 0.0
    for v in range(V):
        d1 += (m * ys[v] + u[v]) * ys[v]
    d2 = 0.0
    for q in range(K):
        d2 += uu[nbb + q] * o[q]
    d3 = 0.0
    for b in range(nbb):
        d3 += uu[b] * mu_b[b]
    D = ((d1 + d2) + c0) - d3
    return F, D


@_njit
def _ld_direction(V, K, nbb, R, mc, ev, er, ex, lam, s, rp, rc, w, rd_y, rd_t, dinv, ob, oa, ot, S,
                  zeta, gy, zt, rhs, dlc, tmpV, tmpR, cdy, dy, dt, ds, dl):
    """One Newton direction of ``solve_reduced_numpy`` (its ``direction``)."""
    iu = 0
    il = V
    ib = 2 * V
    ia = ib + nbb
    it_ = ia + K
    for i in range(mc):
        zeta[i] = (lam[i] * rp[i] - rc[i]) / s[i]
    for v in range(V):
        gy[v] = (-rd_y[v] - zeta[iu + v]) + zeta[il + v]
    for q in range(K):
        zt[q] = zeta[it_ + q] - rd_t[q]
    for v in range(V):
        tmpV[v] = dinv[v] * gy[v]
    _ld_C(R, ev, er, ex, tmpV, rhs)
    for b in range(nbb):
        rhs[b] = rhs[b] - (-(zeta[ib + b] * ob[b]))
    for q in range(K):
        rhs[nbb + q] = rhs[nbb + q] - (zt[q] * ot[q] - zeta[ia + q] * oa[q])
    _chol_solve(S, R, rhs, dlc)
    _ld_CT(V, ev, er, ex, dlc, tmpV)
    for v in range(V):
        dy[v] = dinv[v] * (gy[v] - tmpV[v])
    for q in range(K):
        dt[q] = (zt[q] + dlc[nbb + q]) * ot[q]
    _ld_C(R, ev, er, ex, dy, cdy)
    for v in range(V):
        ds[iu + v] = -rp[iu + v] - dy[v]
        ds[il + v] = dy[v] - rp[il + v]
        dl[iu + v] = w[iu + v] * dy[v] + zeta[iu + v]
        dl[il + v] = zeta[il + v] - w[il + v] * dy[v]
    for b in range(nbb):
        ds[ib + b] = -rp[ib + b] - cdy[b]
        dl[ib + b] = dlc[b]
    for q in range(K):
        ds[ia + q] = -rp[ia + q] - (cdy[nbb + q] - dt[q])
        ds[it_ + q] = dt[q] - rp[it_ + q]
        dl[ia + q] = dlc[nbb + q]
        dl[it_ + q] = rd_t[q] - dlc[nbb + q]


@_njit
def _ld_max_step(mc, s, ds, lam, dl):
    a = 1.0
    for i in range(mc):
        if ds[i] < 0.0:
            x = -s[i] / ds[i]
            if x < a:
                a = x
    for i in range(mc):
        if dl[i] < 0.0:
            x = -lam[i] / dl[i]
            if x < a:
                a = x
    return a


@_njit
def _ld_polish(V, K, nbb, R, rho, m, lo, hi, c, o, mu_b, ev, er, ex, npair, p_r, p_c, p_w, p_v, s, lam,
               S, yv, free, up, down, kink, plus, fw, uu, g, tmpV, cg, cf, rhs, nu, lb_out, la_out):
    """``_link_qp._polish``: the point ``yv`` and multipliers ``lb_out``, ``la_out`` of the
    iterate's active set; False for a singular system."""
    ib = 2 * V
    ia = ib + nbb
    it_ = ia + K
    for v in range(V):
        up[v] = lam[v] > s[v]
        down[v] = (lam[V + v] > s[V + v]) and not up[v]
        free[v] = not (up[v] or down[v])
        fw[v] = 1.0 if free[v] else 0.0
    for q in range(K):
        on_a = lam[ia + q] > s[ia + q]
        kink[q] = on_a and (lam[it_ + q] > s[it_ + q])
        plus[q] = on_a and not kink[q]
    for b in range(nbb):
        uu[b] = 0.0
    for q in range(K):
        uu[nbb + q] = rho if plus[q] else 0.0
    _ld_CT(V, ev, er, ex, uu, tmpV)
    for v in range(V):
        g[v] = c[v] + tmpV[v]
    for v in range(V):
        tmpV[v] = fw[v] * g[v]
    _ld_C(R, ev, er, ex, tmpV, cg)
    for v in range(V):
        tmpV[v] = hi[v] if up[v] else (lo[v] if down[v] else 0.0)
    _ld_C(R, ev, er, ex, tmpV, cf)
    for b in range(nbb):
        rhs[b] = (-cg[b]) - (2.0 * m) * (mu_b[b] - cf[b])
    for q in range(K):
        rhs[nbb + q] = (-cg[nbb + q]) - (2.0 * m) * ((-o[q]) - cf[nbb + q])
    for p in range(R):
        for q in range(R):
            S[p, q] = 0.0
    for t in range(npair):
        S[p_r[t], p_c[t]] += p_w[t] * fw[p_v[t]]
    for p in range(R):
        act = (lam[ib + p] > s[ib + p]) if p < nbb else kink[p - nbb]
        if not act:
            for q in range(R):
                S[p, q] = 0.0
                S[q, p] = 0.0
            S[p, p] = 1.0
            rhs[p] = 0.0
    if not _chol_factor(S, R):
        return False
    _chol_solve(S, R, rhs, nu)
    _ld_CT(V, ev, er, ex, nu, tmpV)
    for v in range(V):
        yv[v] = (-(g[v] + tmpV[v])) / (2.0 * m) if free[v] else (hi[v] if up[v] else (lo[v] if down[v] else 0.0))
    for b in range(nbb):
        lb_out[b] = nu[b]
    for q in range(K):
        la_out[q] = nu[nbb + q] if kink[q] else (rho if plus[q] else 0.0)
    return True


@_njit
def qp_link(act, lb, ub, center, radius, pair, rows, cols, jac, off, rho, mu, tol, max_iter, step, polish_gap):
    """``control._link_qp.solve_link`` (reduction, interior-point method and certificate) in
    its operations and order.

    Returns ``(ok, w, iterations)``: ``ok`` False where the numpy code returns ``None``.
    """
    m = 2.0
    E = lb.size
    k = jac.shape[0]
    n = mu.size
    # --- reduce_link
    lead = _link_leads(act, pair)
    V = lead.size
    lo = np.empty(V)
    hi = np.empty(V)
    Jv = np.empty((k, V))
    for v in range(V):
        e1 = lead[v]
        e2 = pair[e1]
        a1 = center[e1] - radius
        l1 = lb[e1] if lb[e1] >= a1 else a1
        a2 = center[e2] - radius
        l2 = lb[e2] if lb[e2] >= a2 else a2
        lo[v] = l1 if l1 >= l2 else l2
        b1 = center[e1] + radius
        h1 = ub[e1] if ub[e1] <= b1 else b1
        b2 = center[e2] + radius
        h2 = ub[e2] if ub[e2] <= b2 else b2
        hi[v] = h1 if h1 <= h2 else h2
        for r in range(k):
            Jv[r, v] = jac[r, e1] + jac[r, e2]
    w_out = np.zeros(E)
    for v in range(V):
        if not hi[v] > lo[v]:
            return False, w_out, 0
    at_rho = np.empty(k, dtype=np.bool_)
    kept = np.empty(k, dtype=np.int64)
    K = 0
    for r in range(k):
        up = 0.0
        down = 0.0
        for v in range(V):
            x = Jv[r, v]
            up += x * hi[v] if x > 0 else x * lo[v]
        for v in range(V):
            x = Jv[r, v]
            down += x * lo[v] if x > 0 else x * hi[v]
        at_rho[r] = off[r] + down >= 0.0
        if (not at_rho[r]) and off[r] + up > 0.0:
            kept[K] = r
            K += 1
    c = np.empty(V)
    for v in range(V):
        acc = 0.0
        for r in range(k):
            if at_rho[r]:
                acc += Jv[r, v]
        c[v] = rho * acc
    acc = 0.0
    for r in range(k):
        if at_rho[r]:
            acc += off[r]
    c0 = rho * acc
    o = np.empty(K)
    for q in range(K):
        o[q] = off[kept[q]]
    cap = np.zeros(n)
    for v in range(V):
        cap[rows[lead[v]]] += hi[v]
        cap[cols[lead[v]]] += hi[v]
    bidx = np.full(n, -1, dtype=np.int64)
    nbb = 0
    for i in range(n):
        if cap[i] > mu[i]:
            bidx[i] = nbb
            nbb += 1
    mu_b = np.empty(nbb)
    for i in range(n):
        if bidx[i] >= 0:
            mu_b[bidx[i]] = mu[i]
    R = nbb + K
    nent = 0
    for v in range(V):
        if bidx[rows[lead[v]]] >= 0:
            nent += 1
        if bidx[cols[lead[v]]] >= 0:
            nent += 1
        for q in range(K):
            if Jv[kept[q], v] != 0.0:
                nent += 1
    ev = np.empty(nent, dtype=np.int64)
    er = np.empty(nent, dtype=np.int64)
    ex = np.empty(nent)
    vstart = np.empty(V + 1, dtype=np.int64)
    a = 0
    for v in range(V):
        vstart[v] = a
        bi = bidx[rows[lead[v]]]
        bj = bidx[cols[lead[v]]]
        bl = bi if bi <= bj else bj
        bh = bi if bi >= bj else bj
        if bl >= 0:
            ev[a] = v
            er[a] = bl
            ex[a] = 1.0
            a += 1
        if bh >= 0:
            ev[a] = v
            er[a] = bh
            ex[a] = 1.0
            a += 1
        for q in range(K):
            x = Jv[kept[q], v]
            if x != 0.0:
                ev[a] = v
                er[a] = nbb + q
                ex[a] = x
                a += 1
    vstart[V] = a
    # pairs (p <= q) of every variable's entries: the upper triangle of C diag(.) C^T
    npair = 0
    for v in range(V):
        L = vstart[v + 1] - vstart[v]
        npair += L * (L + 1) // 2
    p_r = np.empty(npair, dtype=np.int64)
    p_c = np.empty(npair, dtype=np.int64)
    p_w = np.empty(npair)
    p_v = np.empty(npair, dtype=np.int64)
    t = 0
    for v in range(V):
        for a1 in range(vstart[v], vstart[v + 1]):
            for a2 in range(a1, vstart[v + 1]):
                p_r[t] = er[a1]
                p_c[t] = er[a2]
                p_w[t] = ex[a1] * ex[a2]
                p_v[t] = v
                t += 1
    # --- the interior-point method
    mc = 2 * V + nbb + 2 * K
    ib = 2 * V
    ia = ib + nbb
    it_ = ia + K
    y = np.empty(V)
    tt = np.empty(K)
    s = np.empty(mc)
    lam = np.empty(mc)
    rp = np.zeros(mc)
    wid = np.empty(V)
    cy = np.empty(R)
    tmpR = np.empty(R)
    tmpV = np.empty(V)
    for v in range(V):
        y[v] = 0.5 * (lo[v] + hi[v])
        wid[v] = 0.5 * (hi[v] - lo[v])
    _ld_C(R, ev, er, ex, y, cy)
    for p in range(R):
        tmpR[p] = 0.0
    for a in range(nent):
        tmpR[er[a]] += abs(ex[a]) * wid[ev[a]]
    aws = 0.0
    for q in range(K):
        aws += tmpR[nbb + q]
    for q in range(K):
        g = cy[nbb + q] + o[q]
        tt[q] = (g if g >= 0.0 else 0.0) + tmpR[nbb + q]
        s[ia + q] = tt[q] - g
        s[it_ + q] = tt[q]
    for p in range(R):
        tmpR[p] = 0.0
    for a in range(nent):
        tmpR[er[a]] += wid[ev[a]]
    for b in range(nbb):
        x = mu_b[b] - cy[b]
        f = 0.5 * tmpR[b]
        s[ib + b] = x if x >= f else f
    for v in range(V):
        s[v] = wid[v]
        s[V + v] = wid[v]
    mu0 = (0.5 * rho) * (aws / K) if K > 0 else 1.0
    for b in range(nbb):
        lam[ib + b] = mu0 / s[ib + b]
    for q in range(K):
        lam[ia + q] = 0.5 * rho
        lam[it_ + q] = 0.5 * rho
    _ld_CT(V, ev, er, ex, lam[ib:it_], tmpV)
    for v in range(V):
        gyv = ((2.0 * m) * y[v] + c[v]) + tmpV[v]
        ng = -gyv
        lam[v] = (ng if ng >= 0.0 else 0.0) + mu0 / wid[v]
        lam[V + v] = (gyv if gyv >= 0.0 else 0.0) + mu0 / wid[v]
    for b in range(nbb):
        rp[ib + b] = (cy[b] + s[ib + b]) - mu_b[b]
    # work arrays
    yp = np.empty(V)
    sc = np.empty(V)
    tot = np.empty(nbb)
    room = np.empty(nbb)
    uu = np.empty(R)
    u = np.empty(V)
    ys = np.empty(V)
    rd_y = np.empty(V)
    rd_t = np.empty(K)
    w = np.empty(mc)
    dinv = np.empty(V)
    ob = np.empty(nbb)
    oa = np.empty(K)
    ot = np.empty(K)
    S = np.empty((R, R))
    zeta = np.empty(mc)
    gy = np.empty(V)
    zt = np.empty(K)
    rhs = np.empty(R)
    dlc = np.empty(R)
    cdy = np.empty(R)
    dy = np.empty(V)
    dt = np.empty(K)
    ds = np.empty(mc)
    dl = np.empty(mc)
    sl = np.empty(mc)
    rc = np.empty(mc)
    py = np.empty(V)
    pfree = np.empty(V, dtype=np.bool_)
    pup = np.empty(V, dtype=np.bool_)
    pdown = np.empty(V, dtype=np.bool_)
    pkink = np.empty(K, dtype=np.bool_)
    pplus = np.empty(K, dtype=np.bool_)
    pfw = np.empty(V)
    pg = np.empty(V)
    pcg = np.empty(R)
    pcf = np.empty(R)
    prhs = np.empty(R)
    pnu = np.empty(R)
    plb = np.empty(nbb)
    pla = np.empty(K)
    it = 0
    while True:
        F, D = _ld_certificate(V, K, nbb, R, lo, hi, c, c0, o, mu_b, rho, m, ev, er, ex, y, lam[ib:ia],
                               lam[ia:it_], yp, sc, tot, room, cy, uu, u, ys, tmpV)
        if F - D <= tol * (1.0 + abs(F)):
            for v in range(V):
                w_out[lead[v]] = yp[v]
                w_out[pair[lead[v]]] = yp[v]
            return True, w_out, it
        if it == max_iter:
            break
        if F - D <= polish_gap * (1.0 + abs(F)):
            if _ld_polish(V, K, nbb, R, rho, m, lo, hi, c, o, mu_b, ev, er, ex, npair, p_r, p_c, p_w, p_v, s, lam,
                          S, py, pfree, pup, pdown, pkink, pplus, pfw, uu, pg, tmpV, pcg, pcf, prhs, pnu, plb, pla):
                F, D = _ld_certificate(V, K, nbb, R, lo, hi, c, c0, o, mu_b, rho, m, ev, er, ex, py, plb, pla,
                                       yp, sc, tot, room, cy, uu, u, ys, tmpV)
                if F - D <= tol * (1.0 + abs(F)):
                    for v in range(V):
                        w_out[lead[v]] = yp[v]
                        w_out[pair[lead[v]]] = yp[v]
                    return True, w_out, it
        _ld_CT(V, ev, er, ex, lam[ib:it_], tmpV)
        for v in range(V):
            rd_y[v] = ((2.0 * m) * y[v] + c[v]) + ((lam[v] - lam[V + v]) + tmpV[v])
        for q in range(K):
            rd_t[q] = (rho - lam[ia + q]) - lam[it_ + q]
        acc = 0.0
        for i in range(mc):
            acc += s[i] * lam[i]
        mu_c = acc / mc
        if not math.isfinite(mu_c):
            break
        for i in range(mc):
            w[i] = lam[i] / s[i]
        for v in range(V):
            dinv[v] = 1.0 / ((2.0 * m + w[v]) + w[V + v])
        for b in range(nbb):
            ob[b] = s[ib + b] / lam[ib + b]
        for q in range(K):
            oa[q] = s[ia + q] / lam[ia + q]
            ot[q] = s[it_ + q] / lam[it_ + q]
        for p in range(R):
            for q in range(R):
                S[p, q] = 0.0
        for t in range(npair):
            S[p_r[t], p_c[t]] += p_w[t] * dinv[p_v[t]]
        for b in range(nbb):
            S[b, b] += ob[b]
        for q in range(K):
            S[nbb + q, nbb + q] += oa[q] + ot[q]
        if not _chol_factor(S, R):
            break
        for i in range(mc):
            sl[i] = s[i] * lam[i]
        _ld_direction(V, K, nbb, R, mc, ev, er, ex, lam, s, rp, sl, w, rd_y, rd_t, dinv, ob, oa, ot, S,
                      zeta, gy, zt, rhs, dlc, tmpV, tmpR, cdy, dy, dt, ds, dl)
        al = _ld_max_step(mc, s, ds, lam, dl)
        acc = 0.0
        for i in range(mc):
            acc += (s[i] + al * ds[i]) * (lam[i] + al * dl[i])
        mu_aff = acc / mc
        ratio = mu_aff / mu_c
        sg = (ratio * ratio) * ratio
        sigma = sg if sg <= 1.0 else 1.0
        for i in range(mc):
            rc[i] = (sl[i] + ds[i] * dl[i]) - sigma * mu_c
        _ld_direction(V, K, nbb, R, mc, ev, er, ex, lam, s, rp, rc, w, rd_y, rd_t, dinv, ob, oa, ot, S,
                      zeta, gy, zt, rhs, dlc, tmpV, tmpR, cdy, dy, dt, ds, dl)
        al = step * _ld_max_step(mc, s, ds, lam, dl)
        for v in range(V):
            y[v] = y[v] + al * dy[v]
        for i in range(mc):
            s[i] = s[i] + al * ds[i]
            lam[i] = lam[i] + al * dl[i]
            rp[i] = (1.0 - al) * rp[i]
        it += 1
    return False, w_out, it



# --- the robots' motion controller and physics step ---
#
# Twins of ``sim.robots.RobotTeam``'s numpy code (``_control`` with ``_tree_push``,
# ``_robot_push``, ``_brake``; ``step`` and ``_settle``). Two conventions of numpy's that the
# results depend on, down to the sign of a zero: ``np.minimum(a, b)`` is ``a < b ? a : b`` and
# ``np.maximum(a, b)`` is ``a > b ? a : b`` (ties give ``b``), and ``np.bincount`` adds its
# weights into zeros in index order (so a bin's total is never ``-0.0``, and adding it to a
# ``-0.0`` gives ``+0.0``).


@_njit
def _mn(a, b):
    """``np.minimum(a, b)`` for two floats (ties, signed zeros included, give ``b``)."""
    return a if a < b else b


@_njit
def _mx(a, b):
    """``np.maximum(a, b)`` for two floats (ties give ``b``)."""
    return a if a > b else b


@_njit
def _grid_row(px, py, inv, nx, ny):
    """The row of ``NeighbourGrid._table`` of the cell holding ``(px, py)`` (``candidates``)."""
    a = np.int64(px * inv)
    b = np.int64(py * inv)
    a = a if a >= 0 else 0
    a = a if a <= nx - 1 else nx - 1
    b = b if b >= 0 else 0
    b = b if b <= ny - 1 else ny - 1
    return a * ny + b


@_njit
def _goal_and_watchdog(p, goal, beyond, par, best, stuck_for, stalls, vg, d, s_goal):
    """``RobotTeam._control``'s goal velocity (into ``vg``, ``d``, ``s_goal``) and the arithmetic
    of ``_watch_progress`` (``best``, ``stuck_for``, ``stalls`` in place). Returns the robots
    that stalled now, in index order."""
    n = p.shape[0]
    vmax, a, T = par[0], par[1], par[2]
    progress, patience0, arrived = par[11], par[12], par[13]
    aT2 = 0.5 * a * T
    ab = 2.0 * a
    nst = 0
    stuck = np.empty(n, dtype=np.int64)
    for r in range(n):
        ex = goal[r, 0] - p[r, 0]
        ey = goal[r, 1] - p[r, 1]
        dg = math.hypot(ex, ey)
        dr = dg + beyond[r]
        s = _mn(_mn(vmax, math.sqrt(aT2 * aT2 + ab * dr) - aT2), dr / T)
        k = s / dg if dg > 0 else 0.0
        vg[r, 0] = ex * k
        vg[r, 1] = ey * k
        d[r] = dr
        s_goal[r] = s
        b = best[r]
        if dr < b - _mn(progress, 0.5 * b):
            best[r] = dr
            stuck_for[r] = 0.0
            stalls[r] = 0
        else:
            stuck_for[r] = stuck_for[r] + T
        st = stalls[r] if stalls[r] < 3 else 3
        if stuck_for[r] > patience0 * float(1 << st) and dr > arrived:
            stuck[nst] = r
            nst += 1
    for c in range(nst):
        stuck_for[stuck[c]] = 0.0
        stalls[stuck[c]] += 1
    return stuck[:nst]


@_njit
def _tree_push_entries(p, goal, vg, d, s_goal, vd, commit_label, commit_side, stalls, on_path, any_path,
                       e_row, e_tree, e_dist, e_gap, e_nx, e_ny, E, cx, cy, rr, labels, n_labels, par):
    """``RobotTeam._tree_push`` on the near entries ``e_*[:E]`` (robot-major, slot order):
    the avoidance term added to ``vd``, the speed cap lowered in ``s_goal``, the cluster
    commitments updated in place."""
    n = p.shape[0]
    A, amax, local_range = par[3], par[1], par[14]
    # the approaching entries, in entry order
    app = np.empty(E, dtype=np.int64)
    vn = np.empty(E)
    m = 0
    for e in range(E):
        r = e_row[e]
        x = vg[r, 0] * e_nx[e] + vg[r, 1] * e_ny[e]
        if x < 0:
            app[m] = e
            vn[m] = x
            m += 1
    if m == 0:
        return
    w = np.empty(m)
    lo_e = np.empty(m)
    hi_e = np.empty(m)
    vt = np.empty(m)
    key = np.empty(m, dtype=np.int64)
    for k in range(m):
        e = app[k]
        r = e_row[e]
        wk = 1.0 - _mx(e_gap[e], 0.0) / A
        w[k] = wk * wk
        vx = vg[r, 0]
        vy = vg[r, 1]
        vt[k] = vy * e_nx[e] - vx * e_ny[e]
        phi = math.atan2(vt[k], -vn[k])
        alpha = math.asin(_mn(rr[e_tree[e]] / e_dist[e], 1.0))
        lo_e[k] = phi - alpha
        hi_e[k] = phi + alpha
        key[k] = r * n_labels + labels[e_tree[e]]
    # np.argsort(key, kind="stable"): the keys are sorted by robot already; an insertion
    # sort within each robot's run by label keeps the entry order of equal keys
    order = np.arange(m)
    for k in range(1, m):
        o = order[k]
        j = k - 1
        while j >= 0 and key[order[j]] > key[o]:
            order[j + 1] = order[j]
            j -= 1
        order[j + 1] = o
    # the (robot, cluster) groups in key order: extent [lo, hi], smallest gap, side
    grp = np.empty(m, dtype=np.int64)  # group of each approaching entry
    g_robot = np.empty(m, dtype=np.int64)
    g_label = np.empty(m, dtype=np.int64)
    g_lo = np.empty(m)
    g_hi = np.empty(m)
    g_gmin = np.empty(m)
    G = 0
    for k in range(m):
        o = order[k]
        if k == 0 or key[o] != key[order[k - 1]]:
            g_robot[G] = key[o] // n_labels
            g_label[G] = key[o] % n_labels
            g_lo[G] = lo_e[o]
            g_hi[G] = hi_e[o]
            g_gmin[G] = e_gap[app[o]]
            G += 1
        else:
            g = G - 1
            g_lo[g] = _mn(g_lo[g], lo_e[o])
            g_hi[g] = _mx(g_hi[g], hi_e[o])
            g_gmin[g] = _mn(g_gmin[g], e_gap[app[o]])
        grp[o] = G - 1
    g_side = np.empty(G)
    committed = np.empty(G, dtype=np.bool_)
    any_blocked = False
    for g in range(G):
        g_side[g] = -1.0 if g_hi[g] < -g_lo[g] else 1.0
        committed[g] = commit_label[g_robot[g]] == g_label[g]
        if g_lo[g] < 0.0 and g_hi[g] > 0.0 and not committed[g]:
            any_blocked = True
    if any_blocked:
        # a robot whose committed cluster is out of view commits to its nearest blocking one
        seen = np.zeros(n, dtype=np.bool_)
        for g in range(G):
            if committed[g]:
                seen[g_robot[g]] = True
        g = 0
        while g < G:
            r = g_robot[g]
            pick = -1
            while g < G and g_robot[g] == r:
                if g_lo[g] < 0.0 and g_hi[g] > 0.0 and not committed[g] and not seen[r]:
                    if pick < 0 or g_gmin[g] < g_gmin[pick]:
                        pick = g
                g += 1
            if pick >= 0:
                commit_label[r] = g_label[pick]
                commit_side[r] = g_side[pick]
        for g in range(G):
            committed[g] = commit_label[g_robot[g]] == g_label[g]
    side = np.empty(m)
    for k in range(m):
        g = grp[k]
        side[k] = commit_side[g_robot[g]] if committed[g] else g_side[g]
    # near its goal, or on a path, a robot that has not stalled slides toward its goal
    any_local = any_path
    if not any_local:
        for r in range(n):
            if d[r] < local_range and stalls[r] == 0:
                any_local = True
                break
    if any_local:
        for k in range(m):
            r = e_row[app[k]]
            if (d[r] < local_range and stalls[r] == 0) or on_path[r]:
                side[k] = 1.0 if vt[k] >= 0 else -1.0
    # within avoidance range of its goal with a clear straight line: straight there
    any_close = False
    for r in range(n):
        if d[r] <= A:
            any_close = True
            break
    if any_close:
        direct = np.empty(n, dtype=np.bool_)
        for r in range(n):
            direct[r] = d[r] <= A
        for k in range(m):
            e = app[k]
            r = e_row[e]
            if d[r] <= A:
                ex = goal[r, 0] - p[r, 0]
                ey = goal[r, 1] - p[r, 1]
                cxr = -e_nx[e] * e_dist[e]
                cyr = -e_ny[e] * e_dist[e]
                tt = (cxr * ex + cyr * ey) / _mx(ex * ex + ey * ey, 1e-300)
                tt = 0.0 if tt < 0.0 else (1.0 if tt > 1.0 else tt)
                if math.hypot(cxr - tt * ex, cyr - tt * ey) < rr[e_tree[e]]:
                    direct[r] = False
        for k in range(m):
            if direct[e_row[app[k]]]:
                w[k] = 0.0
    acc0 = np.zeros(n)
    acc1 = np.zeros(n)
    for k in range(m):
        e = app[k]
        r = e_row[e]
        push = -w[k] * vn[k]
        acc0[r] += push * (e_nx[e] - side[k] * e_ny[e])
        acc1[r] += push * (e_ny[e] + side[k] * e_nx[e])
    for r in range(n):
        vd[r, 0] = vd[r, 0] + acc0[r]
        vd[r, 1] = vd[r, 1] + acc1[r]
    # sliding closely around a tree: centripetal acceleration within a_max
    half = 0.5 * A
    for k in range(m):
        e = app[k]
        if e_gap[e] < half:
            r = e_row[e]
            s_goal[r] = _mn(s_goal[r], math.sqrt(amax * rr[e_tree[e]]))


@_njit
def _robot_push_pairs(p, vd, pairs, brute, reach, radius, Ar):
    """``RobotTeam._robot_push`` for the velocities ``vd`` (a copy is read, ``vd`` is added
    to): the pairs closer than ``reach`` by brute force (``brute``, in ``np.triu_indices``
    order), else the given ``pairs`` (the k-d tree's, in its order)."""
    n = p.shape[0]
    if brute:
        np_ = 0
        pi = np.empty(n * (n - 1) // 2, dtype=np.int64)
        pj = np.empty(n * (n - 1) // 2, dtype=np.int64)
        rr2 = reach * reach
        for i in range(n):
            for j in range(i + 1, n):
                dx = p[i, 0] - p[j, 0]
                dy = p[i, 1] - p[j, 1]
                if dx * dx + dy * dy < rr2:
                    pi[np_] = i
                    pj[np_] = j
                    np_ += 1
    else:
        np_ = pairs.shape[0]
        pi = pairs[:, 0].copy()
        pj = pairs[:, 1].copy()
    if np_ == 0:
        return
    v = vd.copy()
    acc0 = np.zeros(n)
    acc1 = np.zeros(n)
    two_r = 2.0 * radius
    # the directed pairs (i, j) then (j, i), each adding to its first robot, in that order
    for half in range(2):
        for e in range(np_):
            i = pi[e] if half == 0 else pj[e]
            j = pj[e] if half == 0 else pi[e]
            dx = p[i, 0] - p[j, 0]
            dy = p[i, 1] - p[j, 1]
            dist = _mx(math.hypot(dx, dy), 1e-12)
            nx = dx / dist
            ny = dy / dist
            w = _mn(1.0, 1.0 - (dist - two_r) / Ar)
            w *= w
            push = w * _mx(-(v[i, 0] * nx + v[i, 1] * ny), 0.0)
            acc0[i] += push * (nx - ny)
            acc1[i] += push * (ny + nx)
    for r in range(n):
        vd[r, 0] = vd[r, 0] + acc0[r]
        vd[r, 1] = vd[r, 1] + acc1[r]


@_njit
def _brake_entries(vd, e_row, e_gap, e_nx, e_ny, E, amax):
    """``RobotTeam._brake``: the approach speed to each near tree at most ``sqrt(a_max gap)``
    (one binding tree: removed along its normal; several: three Gauss-Seidel sweeps)."""
    lim = np.empty(E)
    x = np.empty(E)
    e = 0
    while e < E:
        r = e_row[e]
        e1 = e
        while e1 < E and e_row[e1] == r:
            e1 += 1
        nact = 0
        last = -1
        for k in range(e, e1):
            lim[k] = math.sqrt(amax * _mx(e_gap[k], 0.0))
            vn = vd[r, 0] * e_nx[k] + vd[r, 1] * e_ny[k]
            x[k] = -vn - lim[k]
            if x[k] > 0:
                nact += 1
                last = k
        if nact == 1:
            vd[r, 0] += x[last] * e_nx[last]
            vd[r, 1] += x[last] * e_ny[last]
        elif nact > 1:
            v0 = vd[r, 0]
            v1 = vd[r, 1]
            for _ in range(3):
                for k in range(e, e1):
                    xk = -(v0 * e_nx[k] + v1 * e_ny[k]) - lim[k]
                    if xk > 0:
                        v0 += xk * e_nx[k]
                        v1 += xk * e_ny[k]
            vd[r, 0] = v0
            vd[r, 1] = v1
        e = e1


@_njit
def motion_control(phase, p, goal, beyond, par, best, stuck_for, stalls, commit_label, commit_side, on_path,
                   any_path, vg, d, s_goal, table, inv, nx, ny, cx, cy, rr, labels, n_labels, has_trees, pairs,
                   brute):
    """The motion controller of ``sim.robots.RobotTeam._control``, in its operations.

    ``phase`` 0 computes the goal velocity (into ``vg``, ``d``, ``s_goal``) and the
    progress watchdog's arithmetic (``best``, ``stuck_for``, ``stalls`` in place); if a robot
    stalled and may plan (``par[3] > 0`` and trees), it returns ``(1, stuck, ...)`` for the
    caller's planning, which then calls phase 1 to go on from ``vg``, ``d``, ``s_goal``. The
    rest: the trees near each robot (``NeighbourGrid``), the clearance budget, the tree
    avoidance with the cluster commitments (``commit_label``, ``commit_side`` in place), the
    robot avoidance (``pairs`` from the k-d tree, or brute force when ``brute``), the
    braking limits toward trees and box edges and the speed cap.

    ``par``: ``v_max, a_max, T, A, A_robots, r_b, A_reach, lo_x, lo_y, hi_x, hi_y,
    PROGRESS_STEP, NO_PROGRESS_TIME, ARRIVED, LOCAL_RANGE``.

    Returns:
        ``(status, stuck, vd, budget)``: ``status`` 1 with the stalled robots (``vd``,
        ``budget`` empty), or 0 with the held command and the clearance budget.
    """
    n = p.shape[0]
    A, Ar, radius, A_reach = par[3], par[4], par[5], par[6]
    if phase == 0:
        stuck = _goal_and_watchdog(p, goal, beyond, par, best, stuck_for, stalls, vg, d, s_goal)
        if stuck.size and A > 0 and has_trees:
            return 1, stuck, np.empty((0, 2)), np.empty(0)
    else:
        stuck = np.empty(0, dtype=np.int64)
    vd = vg.copy()
    budget = np.empty(n)
    K = table.shape[1]
    do_tree = has_trees and A > 0
    cap_e = n * K if do_tree else 0
    e_row = np.empty(cap_e, dtype=np.int64)
    e_tree = np.empty(cap_e, dtype=np.int64)
    e_dist = np.empty(cap_e)
    e_gap = np.empty(cap_e)
    e_nx = np.empty(cap_e)
    e_ny = np.empty(cap_e)
    E = 0
    for r in range(n):
        px = p[r, 0]
        py = p[r, 1]
        box = _mn(_mn(px - par[7], py - par[8]), _mn(par[9] - px, par[10] - py))
        if not has_trees:
            budget[r] = box
            continue
        row = _grid_row(px, py, inv, nx, ny)
        g = np.inf
        for s in range(K):
            t = table[row, s]
            dx = px - cx[t]
            dy = py - cy[t]
            dist = math.hypot(dx, dy)
            gap = dist - rr[t]
            g = _mn(g, gap)
            if do_tree and gap < A:
                dc = _mx(dist, 1e-12)
                e_row[E] = r
                e_tree[E] = t
                e_dist[E] = dc
                e_gap[E] = gap
                e_nx[E] = dx / dc
                e_ny[E] = dy / dc
                E += 1
        budget[r] = _mn(_mn(g, A_reach), box)
    if E:
        _tree_push_entries(p, goal, vg, d, s_goal, vd, commit_label, commit_side, stalls, on_path, any_path,
                           e_row, e_tree, e_dist, e_gap, e_nx, e_ny, E, cx, cy, rr, labels, n_labels, par)
    if Ar > 0 and n > 1:
        _robot_push_pairs(p, vd, pairs, brute, 2.0 * radius + Ar, radius, Ar)
    if E:
        _brake_entries(vd, e_row, e_gap, e_nx, e_ny, E, par[1])
    a = par[1]
    for r in range(n):
        for c in range(2):
            sq = math.sqrt(a * _mx(p[r, c] - par[7 + c], 0.0))
            vd[r, c] = _mx(vd[r, c], -sq)
        for c in range(2):
            sq = math.sqrt(a * _mx(par[9 + c] - p[r, c], 0.0))
            vd[r, c] = _mn(vd[r, c], sq)
        s = math.hypot(vd[r, 0], vd[r, 1])
        if s > s_goal[r]:
            f = s_goal[r] / s
            vd[r, 0] *= f
            vd[r, 1] *= f
    return 0, stuck, vd, budget


@_njit
def project_attempts(q, moved, gmin, lo, hi, table, inv, nx, ny, cx, cy, rr, reach, margin):
    """The two projection attempts of ``sim.robots.RobotTeam._project_out`` after
    :func:`project_first`, in place on ``q``, ``moved``, ``gmin``: each disc that overlaps a
    tree goes out of its deepest one along the normal, to ``rr + margin`` from its centre;
    a disc that still overlaps goes to the intersection of the touching circles of its two
    deepest trees nearer to it (when they intersect). Returns the discs still overlapping
    (for the exact nearest free point).

    The deepest and second deepest trees are the first two of a stable sort of the gaps;
    numpy's ``argsort`` leaves the order of equal gaps open, and only the sentinel (never
    a deepest tree) repeats a gap.
    """
    k = q.shape[0]
    K = table.shape[1]
    rows = np.empty(k, dtype=np.int64)
    nr = 0
    for a in range(k):
        if gmin[a] < 0:
            rows[nr] = a
            nr += 1
    one = np.empty((1, 2))
    for attempt in range(2):
        if nr == 0:
            return rows[:0].copy()
        keep = 0
        for c in range(nr):
            a = rows[c]
            moved[a] = True
            px = q[a, 0]
            py = q[a, 1]
            row = _grid_row(px, py, inv, nx, ny)
            s1 = -1
            s2 = -1
            g1 = np.inf
            g2 = np.inf
            for s in range(K):
                t = table[row, s]
                g = math.hypot(px - cx[t], py - cy[t]) - rr[t]
                if s1 < 0 or g < g1:
                    s2, g2 = s1, g1
                    s1, g1 = s, g
                elif s2 < 0 or g < g2:
                    s2, g2 = s, g
            t = table[row, s1]
            dx = px - cx[t]
            dy = py - cy[t]
            scale = (rr[t] + margin) / _mx(math.hypot(dx, dy), 1e-12)
            qx = cx[t] + dx * scale
            qy = cy[t] + dy * scale
            if attempt == 1 and K > 1:
                t2 = table[row, s2]
                R1 = rr[t] + margin
                R2 = rr[t2] + margin
                ex = cx[t2] - cx[t]
                ey = cy[t2] - cy[t]
                L = _mx(math.hypot(ex, ey), 1e-12)
                if L < R1 + R2 and L > abs(R1 - R2):
                    aa = (R1 * R1 - R2 * R2 + L * L) / (2 * L)
                    hh = math.sqrt(_mx(R1 * R1 - aa * aa, 0.0))
                    ux = ex / L
                    uy = ey / L
                    bx = cx[t] + ux * aa
                    by = cy[t] + uy * aa
                    ppx = -uy * hh
                    ppy = ux * hh
                    cax, cay = bx + ppx, by + ppy
                    cbx, cby = bx - ppx, by - ppy
                    if math.hypot(cax - px, cay - py) <= math.hypot(cbx - px, cby - py):
                        qx, qy = cax, cay
                    else:
                        qx, qy = cbx, cby
            qx = _mn(_mx(qx, lo[0]), hi[0])
            qy = _mn(_mx(qy, lo[1]), hi[1])
            q[a, 0] = qx
            q[a, 1] = qy
            one[0, 0] = qx
            one[0, 1] = qy
            gmin[a] = _mn(min_disc_gap(one, table, inv, nx, ny, cx, cy, rr)[0], reach)
            if gmin[a] < 0:
                rows[keep] = a
                keep += 1
        nr = keep
    return rows[:nr].copy()


@_njit
def project_discs(p, lo, hi, table, inv, nx, ny, cx, cy, rr, reach, margin):
    """:func:`project_first` and :func:`project_attempts`: ``(q, moved, gmin, rest)`` with
    ``rest`` the discs that still overlap a tree."""
    q, moved, gmin, overlap = project_first(p, lo, hi, table, inv, nx, ny, cx, cy, rr, reach)
    if not overlap:
        return q, moved, gmin, np.empty(0, dtype=np.int64)
    rest = project_attempts(q, moved, gmin, lo, hi, table, inv, nx, ny, cx, cy, rr, reach, margin)
    return q, moved, gmin, rest


@_njit
def motion_push(p, goal, beyond, vd, v, a, h, dv_max, vel_rec, rows):
    """``RobotTeam.step``'s velocity update (:func:`arrival_velocity`), also written into the
    rows ``rows`` of pymunk's batch velocity records ``vel_rec``. Returns the new velocities."""
    out = arrival_velocity(p, goal, beyond, vd, v, a, h, dv_max)
    for k in range(out.shape[0]):
        vel_rec[rows[k], 0] = out[k, 0]
        vel_rec[rows[k], 1] = out[k, 1]
    return out


@_njit
def motion_settle(rec, rows, v, vd, prev, budget, vmax, lo, hi, table, inv, nx, ny, cx, cy, rr, reach,
                  has_trees, margin):
    """``RobotTeam._settle`` after pymunk's step when no checked robot overlaps a tree.

    Reads positions and velocities from pymunk's batch records ``rec`` (flat, 4 per body:
    position, velocity) at ``rows``; :func:`settle_begin` (``v`` takes pymunk's velocities
    in place if any robot was bumped; ``budget`` spent in place); the robots whose budget is
    used up are clipped into the box and projected out of trees (:func:`project_discs`). If
    one of them is still inside a tree (wedged between three obstacles), returns status 1
    with the raw positions, the bumped flags and the checked robots, for the caller's full
    projection. Otherwise finishes: positions, budget, the contact update of ``v`` and ``vd``
    (in place), and status 0.

    Returns:
        ``(status, p, flags, check, idx, n_bumped, still)``: the new positions (status 1:
        the raw ones); the contact flags (status 1: the bumped flags); the robots whose
        budget was used up; the robots moved by the check (their pymunk bodies need the new
        position); the number bumped; whether nothing moved or is commanded to.
    """
    n = rows.size
    raw = np.empty((n, 2))
    vel = np.empty((n, 2))
    for k in range(n):
        b = 4 * rows[k]
        raw[k, 0] = rec[b]
        raw[k, 1] = rec[b + 1]
        vel[k, 0] = rec[b + 2]
        vel[k, 1] = rec[b + 3]
    bumped, any_bumped, check = settle_begin(raw, vel, v, prev, budget, vmax)
    if any_bumped:
        for k in range(n):
            v[k, 0] = vel[k, 0]
            v[k, 1] = vel[k, 1]
    nb = 0
    for k in range(n):
        if bumped[k]:
            nb += 1
    nc = check.size
    q = np.empty((0, 2))
    moved = np.empty(0, dtype=np.bool_)
    gmin = np.empty(0)
    if nc:
        sub = np.empty((nc, 2))
        for c in range(nc):
            sub[c, 0] = raw[check[c], 0]
            sub[c, 1] = raw[check[c], 1]
        if has_trees:
            q, moved, gmin, rest = project_discs(sub, lo, hi, table, inv, nx, ny, cx, cy, rr, reach, margin)
            if rest.size:
                return 1, raw, bumped, check, np.empty(0, dtype=np.int64), nb, False
        else:
            q = np.empty((nc, 2))
            moved = np.empty(nc, dtype=np.bool_)
            gmin = np.full(nc, reach)
            for a in range(nc):
                for c in range(2):
                    x = sub[a, c]
                    x = x if x >= lo[c] else lo[c]
                    x = x if x <= hi[c] else hi[c]
                    q[a, c] = x
                moved[a] = q[a, 0] != sub[a, 0] or q[a, 1] != sub[a, 1]
    p = raw.copy()
    nm = 0
    for c in range(nc):
        k = check[c]
        p[k, 0] = q[c, 0]
        p[k, 1] = q[c, 1]
        box = _mn(_mn(q[c, 0] - lo[0], q[c, 1] - lo[1]), _mn(hi[0] - q[c, 0], hi[1] - q[c, 1]))
        budget[k] = _mn(gmin[c], box)
        if moved[c]:
            nm += 1
    idx = np.empty(nm, dtype=np.int64)
    flags = bumped.copy()
    j = 0
    for c in range(nc):
        if moved[c]:
            k = check[c]
            idx[j] = k
            j += 1
            flags[k] = True
            c0 = p[k, 0] - raw[k, 0]
            c1 = p[k, 1] - raw[k, 1]
            nrm = _mx(math.hypot(c0, c1), 1e-300)
            u0 = c0 / nrm
            u1 = c1 / nrm
            vn = _mn(0.0 + v[k, 0] * u0 + v[k, 1] * u1, 0.0)
            v[k, 0] -= vn * u0
            v[k, 1] -= vn * u1
            vn = _mn(0.0 + vd[k, 0] * u0 + vd[k, 1] * u1, 0.0)
            vd[k, 0] -= vn * u0
            vd[k, 1] -= vn * u1
    still = True
    for k in range(n):
        if (v[k, 0] != 0.0 or v[k, 1] != 0.0 or vd[k, 0] != 0.0 or vd[k, 1] != 0.0 or flags[k]
                or p[k, 0] != prev[k, 0] or p[k, 1] != prev[k, 1]):
            still = False
            break
    return 0, p, flags, check, idx, nb, still


# --- the link layer, transmissions and first passage per physics step ---

@_njit
def _pair_scan(P, vi, vj, anc, has, R, planning_range, m2):
    """``LinkLayer._update``'s per-pair scan (distances, range flags, refresh needs with the
    half-margin batch, the reported rows) of :func:`link_update`:
    ``(d, in_range, need, any_need, out, n_in)``."""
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
    out = np.empty(n_out, dtype=np.int64)
    p = 0
    for k in range(V):
        if d[k] <= planning_range:
            out[p] = k
            p += 1
    return d, in_range, need, any_need, out, n_in


@_njit
def link_update(P, last_p, has_last, ref, m2, stage, vi, vj, anc, has, cand_row, cand_cx, cand_cy, cand_r2,
                R, planning_range, prev_pairs, prev_d, prev_ir, prev_los, beta_code, beta0, beta_len, need, pairs):
    """One ``LinkLayer`` update in one call: ``_update``'s tests and per-pair arithmetic in
    its order, and the reported state (the caller has found that some robot moved since
    ``last_p``, the positions of the last update if ``has_last``).

    ``stage`` 0 runs every test; 1 (after a rebuild) skips the rebuild test; 2 (after a
    refresh of the candidates) also the refresh test. ``need`` and ``pairs`` are work arrays
    of the caller, ``(V,)`` bool and ``(V, 2)`` int64 for the ``V`` listed pairs (written,
    not returned: fewer arrays to hand back to Python). Returns ``(code, n_in, d, in_range,
    los, rate)`` with ``code``:

    - 1: some robot moved ``sqrt(m2)`` from ``ref`` (rebuild the pair list, then stage 1);
    - 2: some in-range pair needs its candidates (in ``need``; refresh, then stage 2);
    - 3: a new state (``d``, ``in_range``, ``los``, ``rate`` of the reported pairs, which
      are ``pairs[:L]``), on other pairs than ``prev_pairs``;
    - 4: a new state on the same pairs as ``prev_pairs``;
    - 5: the same state as ``prev_*`` (no arrays returned).

    ``rate`` is ``beta(d)`` on up links for ``beta_code`` 0 (constant ``beta0``) and 1
    (``beta0 / (1 + (d / beta_len)^2)``), the operations of ``ConstantBeta`` and
    ``InverseSquareBeta``; for other codes it is left 0 (the caller evaluates its model).
    With codes 3-5, ``P`` is copied into ``last_p``.
    """
    n = P.shape[0]
    e_f = np.zeros(0)
    e_b = np.zeros(0, dtype=np.bool_)
    if stage == 0 and moved_beyond(P, ref, m2):
        return 1, 0, e_f, e_b, e_b, e_f
    d, in_range, nd, any_need, out, n_in = _pair_scan(P, vi, vj, anc, has, R, planning_range, m2)
    if any_need and stage < 2:
        need[:] = nd
        return 2, n_in, e_f, e_b, e_b, e_f
    blocked = pairs_blocked(P, vi, vj, in_range, cand_row, cand_cx, cand_cy, cand_r2)
    L = out.size
    dd = np.empty(L)
    ir = np.empty(L, dtype=np.bool_)
    los = np.empty(L, dtype=np.bool_)
    same_pairs = prev_pairs.shape[0] == L
    same_state = same_pairs and has_last and prev_d.size == L
    for q in range(L):
        k = out[q]
        a = vi[k]
        b = vj[k]
        pairs[q, 0] = a
        pairs[q, 1] = b
        dd[q] = d[k]
        ir[q] = in_range[k]
        los[q] = in_range[k] and not blocked[k]
        if same_pairs and (prev_pairs[q, 0] != a or prev_pairs[q, 1] != b):
            same_pairs = False
            same_state = False
        if same_state and (prev_d[q] != dd[q] or prev_ir[q] != ir[q] or prev_los[q] != los[q]):
            same_state = False
    for k in range(n):
        last_p[k, 0] = P[k, 0]
        last_p[k, 1] = P[k, 1]
    if same_state:
        return 5, n_in, e_f, e_b, e_b, e_f
    rate = np.zeros(L)
    for q in range(L):
        if ir[q] and los[q]:
            if beta_code == 0:
                rate[q] = beta0
            elif beta_code == 1:
                u = dd[q] / beta_len
                rate[q] = beta0 / (1.0 + u * u)
    return 4 if same_pairs else 3, n_in, dd, ir, los, rate


@_njit
def rebuild_pairs(P, r, old_codes, old_has, old_anc, cand_row, cand_tree, tcx, tcy, r2):
    """``LinkLayer._rebuild``: the pairs ``i < j`` with ``hypot(p_j - p_i) <= r`` (the same
    distance as ``_candidate_pairs``), sorted, found with a grid of the robots (cells of
    side a hair above ``r``: a pair within ``r`` lies in neighbouring cells) instead of a
    kd-tree, and the caches of the pairs that stay listed carried over in their order.

    Returns ``(vi, vj, codes, has, anc, cand_row, cand_tree, cand_cx, cand_cy, cand_r2)``.
    """
    n = P.shape[0]
    # the grid: cells of about r, at most ~4 n of them (robots spread far apart)
    x0 = np.inf
    y0 = np.inf
    x1 = -np.inf
    y1 = -np.inf
    for i in range(n):
        x0 = min(x0, P[i, 0])
        y0 = min(y0, P[i, 1])
        x1 = max(x1, P[i, 0])
        y1 = max(y1, P[i, 1])
    cell = r * (1.0 + 1e-9) + 1e-12
    if n:
        cell = max(cell, max(x1 - x0, y1 - y0) / (2.0 * math.sqrt(n) + 1.0))
    nx = int((x1 - x0) // cell) + 1 if n else 1
    ny = int((y1 - y0) // cell) + 1 if n else 1
    cx = np.empty(n, dtype=np.int64)
    cy = np.empty(n, dtype=np.int64)
    ptr = np.zeros(nx * ny + 1, dtype=np.int64)
    for i in range(n):
        cx[i] = _cell_index(P[i, 0], x0, cell, nx)
        cy[i] = _cell_index(P[i, 1], y0, cell, ny)
        ptr[cy[i] * nx + cx[i] + 1] += 1
    for c in range(nx * ny):
        ptr[c + 1] += ptr[c]
    fill = ptr[:-1].copy()
    members = np.empty(n, dtype=np.int64)
    for i in range(n):  # robots in index order within a cell
        c = cy[i] * nx + cx[i]
        members[fill[c]] = i
        fill[c] += 1
    cap = 4 * n + 16
    vi = np.empty(cap, dtype=np.int64)
    vj = np.empty(cap, dtype=np.int64)
    V = 0
    for i in range(n):
        start = V
        for gy in range(max(cy[i] - 1, 0), min(cy[i] + 1, ny - 1) + 1):
            for gx in range(max(cx[i] - 1, 0), min(cx[i] + 1, nx - 1) + 1):
                c = gy * nx + gx
                for s in range(ptr[c], ptr[c + 1]):
                    j = members[s]
                    if j <= i or math.hypot(P[j, 0] - P[i, 0], P[j, 1] - P[i, 1]) > r:
                        continue
                    if V == cap:  # grow the buffers
                        cap *= 2
                        vi2 = np.empty(cap, dtype=np.int64)
                        vj2 = np.empty(cap, dtype=np.int64)
                        vi2[:V] = vi[:V]
                        vj2[:V] = vj[:V]
                        vi = vi2
                        vj = vj2
                    q = V  # insertion in ascending j
                    while q > start and vj[q - 1] > j:
                        vj[q] = vj[q - 1]
                        q -= 1
                    vj[q] = j
                    vi[V] = i
                    V += 1
    vi = vi[:V].copy()
    vj = vj[:V].copy()
    codes = vi * n + vj
    # carry the caches of pairs listed before (both code lists are sorted)
    K = old_codes.size
    has = np.zeros(V, dtype=np.bool_)
    anc = np.zeros((V, 4))
    old_to_new = np.full(K, -1, dtype=np.int64)
    o = 0
    for k in range(V):
        while o < K and old_codes[o] < codes[k]:
            o += 1
        if o < K and old_codes[o] == codes[k]:
            has[k] = old_has[o]
            for t in range(4):
                anc[k, t] = old_anc[o, t]
            old_to_new[o] = k
    C = 0
    for c in range(cand_row.size):
        if old_to_new[cand_row[c]] >= 0:
            C += 1
    rows = np.empty(C, dtype=np.int64)
    trees = np.empty(C, dtype=np.int64)
    ccx = np.empty(C)
    ccy = np.empty(C)
    cr2 = np.empty(C)
    p = 0
    for c in range(cand_row.size):
        k = old_to_new[cand_row[c]]
        if k >= 0:
            t = cand_tree[c]
            rows[p] = k
            trees[p] = t
            ccx[p] = tcx[t]
            ccy[p] = tcy[t]
            cr2[p] = r2[t]
            p += 1
    return vi, vj, codes, has, anc, rows, trees, ccx, ccy, cr2


@_njit
def gather_refresh(P, vi, vj, need, anc, has, cand_row, cand_tree, cell_ptr, cell_tree, x0, y0, cell, nx, ny,
                   tcx, tcy, radii, r2, reach, rmax):
    """``LinkLayer``'s refresh of the candidate trees of the pairs ``need``, with a grid of
    the trees (``cell_ptr``/``cell_tree``: CSR of the trees by cell ``iy * nx + ix`` of side
    ``cell`` from ``(x0, y0)``) instead of the kd-tree.

    The candidates of a refreshed pair are the trees whose disc grown by ``reach`` meets its
    segment (``_segment_point_dist2 <= (radius + reach)^2``, the numpy path's test on the
    same numbers), in ascending tree order; the grid cells searched cover the segment's box
    grown by ``rmax + reach`` (and a hair), a superset of them, as the kd-tree's ball is.
    Kept candidates come first, then the new ones by pair; the anchors and ``has`` of the
    refreshed pairs are set in place.

    Returns ``(cand_row, cand_tree, cand_cx, cand_cy, cand_r2, n_fresh)``.
    """
    V = vi.size
    C = cand_row.size
    n_keep = 0
    for c in range(C):
        if not need[cand_row[c]]:
            n_keep += 1
    ext = (rmax + reach) * (1.0 + 1e-9) + 1e-9
    # first pass: an upper bound on the new candidates (the trees of the searched cells)
    bound = 0
    n_fresh = 0
    for k in range(V):
        if not need[k]:
            continue
        n_fresh += 1
        ax = P[vi[k], 0]
        ay = P[vi[k], 1]
        bx = P[vj[k], 0]
        by = P[vj[k], 1]
        ix0, ix1, iy0, iy1 = _cells(ax, ay, bx, by, ext, x0, y0, cell, nx, ny)
        for iy in range(iy0, iy1 + 1):
            bound += cell_ptr[iy * nx + ix1 + 1] - cell_ptr[iy * nx + ix0]
    rows = np.empty(n_keep + bound, dtype=np.int64)
    trees = np.empty(n_keep + bound, dtype=np.int64)
    p = 0
    for c in range(C):
        if not need[cand_row[c]]:
            rows[p] = cand_row[c]
            trees[p] = cand_tree[c]
            p += 1
    for k in range(V):
        if not need[k]:
            continue
        ax = P[vi[k], 0]
        ay = P[vi[k], 1]
        bx = P[vj[k], 0]
        by = P[vj[k], 1]
        ix0, ix1, iy0, iy1 = _cells(ax, ay, bx, by, ext, x0, y0, cell, nx, ny)
        start = p
        for iy in range(iy0, iy1 + 1):
            for s in range(cell_ptr[iy * nx + ix0], cell_ptr[iy * nx + ix1 + 1]):
                t = cell_tree[s]
                g = radii[t] + reach
                if _seg_dist2(ax, ay, bx, by, tcx[t], tcy[t]) <= g ** 2:
                    # insertion in ascending tree order (a few candidates per pair)
                    q = p
                    while q > start and trees[q - 1] > t:
                        trees[q] = trees[q - 1]
                        q -= 1
                    trees[q] = t
                    rows[p] = k
                    p += 1
        anc[k, 0] = ax
        anc[k, 1] = ay
        anc[k, 2] = bx
        anc[k, 3] = by
        has[k] = True
    rows = rows[:p].copy()
    trees = trees[:p].copy()
    cx = np.empty(p)
    cy = np.empty(p)
    cr2 = np.empty(p)
    for c in range(p):
        t = trees[c]
        cx[c] = tcx[t]
        cy[c] = tcy[t]
        cr2[c] = r2[t]
    return rows, trees, cx, cy, cr2, n_fresh


@_njit
def _cells(ax, ay, bx, by, ext, x0, y0, cell, nx, ny):
    """Grid cells ``ix0..ix1``, ``iy0..iy1`` (clipped) of the box of ``[a, b]`` grown by ``ext``."""
    lox = (ax if ax < bx else bx) - ext
    hix = (ax if ax > bx else bx) + ext
    loy = (ay if ay < by else by) - ext
    hiy = (ay if ay > by else by) + ext
    return (_cell_index(lox, x0, cell, nx), _cell_index(hix, x0, cell, nx),
            _cell_index(loy, y0, cell, ny), _cell_index(hiy, y0, cell, ny))


@_njit
def _cell_index(v, v0, cell, m):
    """``clip(floor((v - v0) / cell), 0, m - 1)``: monotone in ``v`` (every operation is)."""
    f = np.floor((v - v0) / cell)
    if f < 0.0:
        return 0
    if f > m - 1:
        return m - 1
    return int(f)


@_njit
def _delays(e, data):
    """``max(e / data, tiny)``: ``_first_passage``'s edge delays."""
    tiny = np.finfo(np.float64).tiny
    delay = np.empty(data.size)
    for q in range(data.size):
        v = e[q] / data[q]
        delay[q] = v if v > tiny else tiny
    return delay


@_njit
def _fires_from(delay, indptr, rows, limit):
    """Whether an edge out of one of ``rows`` (CSR arrays by sender) has ``delay <= limit``."""
    for s in range(rows.size):
        r = rows[s]
        for q in range(indptr[r], indptr[r + 1]):
            if delay[q] <= limit:
                return True
    return False


@_njit
def fp_delays(e, data, indptr, src, limit):
    """``_first_passage``'s delays ``max(e / data, tiny)`` and its quick test: whether some
    edge out of a source (rows ``src`` of the CSR arrays) fires within ``limit``.

    Returns ``(delay, fires)``.
    """
    delay = _delays(e, data)
    return delay, _fires_from(delay, indptr, src, limit)


@_njit
def _heap_push(hk, hv, size, key, v):
    """Push ``(key, v)`` on the binary min-heap ``hk``/``hv`` of ``size`` entries."""
    i = size
    while i > 0:
        parent = (i - 1) // 2
        if hk[parent] <= key:
            break
        hk[i] = hk[parent]
        hv[i] = hv[parent]
        i = parent
    hk[i] = key
    hv[i] = v
    return size + 1


@_njit
def _heap_pop(hk, hv, size):
    """Remove the root of the binary min-heap (the caller has read it); the new size."""
    size -= 1
    key = hk[size]
    v = hv[size]
    i = 0
    while True:
        c = 2 * i + 1
        if c >= size:
            break
        if c + 1 < size and hk[c + 1] < hk[c]:
            c += 1
        if key <= hk[c]:
            break
        hk[i] = hk[c]
        hv[i] = hv[c]
        i = c
    if size > 0:
        hk[i] = key
        hv[i] = v
    return size


@_njit
def fp_search(indptr, indices, delay, n, src, limit):
    """``_first_passage``'s search: csgraph's multi-source Dijkstra (``min_only``, ``limit``)
    on the CSR arrays with weights ``delay``, with a binary heap.

    The sources are settled at 0 first; a node is labelled ``dist[v] + w`` from the node ``v``
    being settled when that is ``<= limit`` and less than its label (csgraph's rules, the
    same additions), so the distances are csgraph's, and so is every predecessor unless two
    relaxations of a node give exactly the same value: then the predecessor depends on the
    order in which nodes of equal distance leave the heap, which differs between heaps, and
    ``tie`` is returned True (the caller asks csgraph).

    Returns ``(dist, pred, tie)``: ``inf`` and ``-1`` for nodes not reached within the limit.
    """
    dist = np.full(n, np.inf)
    pred = np.full(n, -1, dtype=np.int64)
    state = np.zeros(n, dtype=np.int8)  # 0 unlabelled, 1 labelled, 2 settled (sources from the start)
    cap = delay.size + src.size + 1
    hk = np.empty(cap)
    hv = np.empty(cap, dtype=np.int64)
    size = 0
    for s in range(src.size):
        v = src[s]
        if state[v] != 2:
            state[v] = 2
            dist[v] = 0.0
            size = _heap_push(hk, hv, size, 0.0, v)
    tie = False
    while size > 0:
        key = hk[0]
        v = hv[0]
        size = _heap_pop(hk, hv, size)
        if key > dist[v]:
            continue  # an older label of v
        state[v] = 2
        for q in range(indptr[v], indptr[v + 1]):
            u = indices[q]
            if state[u] == 2:
                continue
            nxt = key + delay[q]
            if nxt <= limit:
                if state[u] == 0 or nxt < dist[u]:
                    state[u] = 1
                    dist[u] = nxt
                    pred[u] = v
                    size = _heap_push(hk, hv, size, nxt, u)
                elif nxt == dist[u]:
                    tie = True
    return dist, pred, tie


@_njit
def frontier_size(x, pairs, rate):
    """The number of edges ``channel._transmit`` draws (an up link's direction into an
    uninformed node), or -1 when no up link joins an informed and an uninformed node
    (nothing is drawn); also ``transmit_edges``'s first pass."""
    frontier = False
    E = 0
    for q in range(rate.size):
        if rate[q] > 0:
            xi = x[pairs[q, 0]]
            xj = x[pairs[q, 1]]
            if xi != xj:
                frontier = True
            if not xi:
                E += 1
            if not xj:
                E += 1
    return E if frontier else -1


@_njit
def frontier_fires(x, pairs, rate, e, limit):
    """Whether ``_first_passage`` on the edges of :func:`transmit_edges` with the standard
    exponentials ``e`` (one per edge, in their order) has an edge out of an informed node
    that fires within ``limit``: its quick test (:func:`fp_delays`), without handing the
    edges back (when it is False, as at most physics steps, nothing is reached)."""
    frontier, snd, rcv, w, indptr = transmit_edges(x, pairs, rate)
    delay = _delays(e, w)
    return _fires_from(delay, indptr, np.flatnonzero(x), limit)


@_njit
def ledger_add(realised, rate, pos, hit, h):
    """The co-simulation's rate ledger over one physics step, in place:
    ``realised += where(hit, rate[pos], 0) * h`` (the numpy loop's operations)."""
    for e in range(realised.size):
        v = rate[pos[e]] if hit[e] else 0.0
        realised[e] = realised[e] + v * h


@_njit
def points_equal(a, b):
    """``np.array_equal`` of two 2-D float arrays."""
    if a.shape[0] != b.shape[0] or a.shape[1] != b.shape[1]:
        return False
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if a[i, j] != b[i, j]:
                return False
    return True


# --- the rmc Jacobian's set-up and its three passes over the whole horizon, q on edges ---


@_njit
def _jf_sort(a):
    """A sorted copy of a 1-D integer array, by the QP's own sort (``_qp_sort_group`` on the
    positions, keyed by the values).

    Written out rather than ``np.sort``: with ``np.sort`` here, the set-up was once seen to
    return wrong keys, then crash, in a process where ``transmit_edges`` (numba's cached
    ``np.argsort`` on the same dtype) had run first, both loaded from numba's cache; it did
    not happen again after a recompile, and a sort of our own cannot meet it.
    """
    n = a.size
    perm = np.arange(n)
    _qp_sort_group(a, perm, np.empty(n, dtype=np.int64), 0, n)
    out = np.empty(n, dtype=a.dtype)
    for i in range(n):
        out[i] = a[perm[i]]
    return out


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
    return (unin, m, r, c, w, K, out_src, dir_edge, lr, LIr, UNr, LNr, UIc, LIc, slot, nnz, pat_row, pat_col,
            wcoef, full_of_local, dir_rows, dir_cols)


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
        nodew = np.empty((2, m))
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
                                      seg, fk[st], zk[st], yc, ev, accs, nodev, ties, nzw, tnode, nodew))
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
     full_of_local, dir_rows, dir_cols) = rmc_setup(n, wr, wc, wv, x, er, ec, columns, shared, coef)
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
              pat_col, wcoef, col_edge, dir_rows, tol, seg, f, nzK, yc, ev, acc, nodev, ties, nz, tnode, nodew):
    """One recorded stage (``_Propagator._stage``): ``f(y)`` into ``f``, the tangent's support
    into ``nzK``, and the packed record ``(ints, floats, bools, counts, any_nz)``.

    The numpy code's operations in its order, arranged per receiver (the edges into local
    node ``k`` are ``seg[k]:seg[k + 1]``, sorted as the propagator sorts them): a receiver's
    sums run in edge order from 0.0 as ``np.bincount`` adds them, and the linear part's
    entries are summed per pattern slot in edge order, as ``np.bincount`` over the
    ``(10, M)`` masks sums them (each slot belongs to one of the ten groups, and adding a
    zero term to a sum that starts at 0.0 changes nothing, so zero terms are skipped). Work
    arrays: ``yc`` (4n), ``ev`` (7, M), ``acc`` (nnz), ``nodev`` (5, m), ``ties``
    (4M + 3 * 4m, int), ``nz`` (4m + 1, bool), ``tnode`` (2, m, bool), ``nodew`` (2, m: the
    inner ties' weights, by node).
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
            nodew[0, k] = -suma
        if tb:
            nodew[1, k] = -sumb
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
    qa = 0
    qb = 0
    for k in range(m):  # the tied nodes in increasing order, as they were found
        if tnode[0, k]:
            ints[io[2] + qa] = k
            floats[fo[2] + qa] = nodew[0, k]
            nzK[k] = True
            qa += 1
        if tnode[1, k]:
            ints[io[3] + qb] = k
            floats[fo[3] + qb] = nodew[1, k]
            nzK[m + k] = True
            qb += 1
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


# --- the physics step's glue: one call per part, long-lived arguments packed ---
# The world calls these once per physics step. They run the kernels above (the same
# operations in the same order, so the same numbers), but take the long-lived arrays packed
# by kind (a numba call costs ~0.1 us per argument and ~0.3 us per new array handed back)
# and write what the caller only sometimes needs into its work buffers.


@_njit
def settle_step(rec, rows, v, vd, prev, budget, par, box, table, trees, check_buf, idx_buf):
    """:func:`motion_settle` with packed arguments and fewer returned arrays.

    ``par`` is ``(vmax, reach, margin, has_trees, inv, nx, ny)`` (the grid's ``inv``, ``nx``,
    ``ny``; flags and counts as floats), ``box`` the rows ``lo``, ``hi``, ``trees`` the rows
    ``cx``, ``cy``, ``rr``. The robots whose budget was used up are written to
    ``check_buf[:n_check]``, those moved by the check to ``idx_buf[:n_idx]``.

    Returns:
        ``(status, p, flags, n_check, n_idx, n_bumped, still)`` as :func:`motion_settle`'s
        ``(status, p, flags, check, idx, n_bumped, still)``.
    """
    status, p, flags, check, idx, nb, still = motion_settle(
        rec, rows, v, vd, prev, budget, par[0], box[0], box[1], table, par[4], int(par[5]), int(par[6]),
        trees[0], trees[1], trees[2], par[1], par[3] != 0.0, par[2])
    for c in range(check.size):
        check_buf[c] = check[c]
    for c in range(idx.size):
        idx_buf[c] = idx[c]
    return status, p, flags, check.size, idx.size, nb, still


@_njit
def link_step(P, last_p, has_last, ref, stage, par, vij, anc, has, cand_row, cand_c, need, pairs, prev_pairs,
              prev_fl, prev_bl, stats):
    """One ``LinkLayer`` update: ``points_equal(P, last_p)`` (when ``has_last`` and ``stage``
    is 0), then :func:`link_update`, with packed arguments and two arrays handed back.

    ``par`` is ``(m2, R, planning_range, beta_code, beta0, beta_len)``; ``vij`` the rows
    ``vi``, ``vj``; ``cand_c`` the rows ``cand_cx``, ``cand_cy``, ``cand_r2``; ``prev_fl`` the
    rows distance, rate and ``prev_bl`` the rows in_range, los of the previous state.
    ``stats`` (int64) counts as ``LinkLayer._stats``: updates, rebuilds, LOS pairs,
    refreshes, candidates, and (slots 5, 6) the last update's LOS pairs and candidates; the
    counts of updates that end (codes 3-6) are added here.

    Returns:
        ``(code, fl, bl)``: ``code`` 1-5 of :func:`link_update`, or 6 when nobody moved since
        ``last_p`` (the previous state again); for codes 3 and 4 the new state's rows
        distance, rate (``fl``) and in_range, los (``bl``), on the pairs ``pairs[:L]``.
    """
    e_f = np.zeros((2, 0))
    e_b = np.zeros((2, 0), dtype=np.bool_)
    if has_last and stage == 0 and points_equal(P, last_p):
        stats[0] += 1
        stats[2] += stats[5]
        stats[4] += stats[6]
        return 6, e_f, e_b
    code, n_in, d, ir, los, rate = link_update(
        P, last_p, has_last, ref, par[0], stage, vij[0], vij[1], anc, has, cand_row, cand_c[0], cand_c[1],
        cand_c[2], par[1], par[2], prev_pairs, prev_fl[0], prev_bl[0], prev_bl[1], int(par[3]), par[4], par[5],
        need, pairs)
    if code <= 2:
        return code, e_f, e_b
    stats[0] += 1
    stats[2] += n_in
    stats[4] += cand_row.size
    stats[5] = n_in
    stats[6] = cand_row.size
    if code == 5:
        return code, e_f, e_b
    L = d.size
    fl = np.empty((2, L))
    bl = np.empty((2, L), dtype=np.bool_)
    for q in range(L):
        fl[0, q] = d[q]
        fl[1, q] = rate[q]
        bl[0, q] = ir[q]
        bl[1, q] = los[q]
    return code, fl, bl


# --- mapping glue: candidate pairs, the topology's arrays, feedback gains, re-plan solves ---


@_njit
def pairs_within(P, r):
    """The pairs ``i < j`` of the points ``P`` with ``dx^2 + dy^2 <= r^2`` (the test
    ``cKDTree.query_pairs(r)`` makes at its leaves), sorted by ``(i, j)``: one pass over all
    pairs (``control.mapping._pairs_within_numpy`` is its twin)."""
    n = P.shape[0]
    r2 = r * r
    cnt = 0
    for a in range(n):
        for b in range(a + 1, n):
            dx = P[a, 0] - P[b, 0]
            dy = P[a, 1] - P[b, 1]
            if dx * dx + dy * dy <= r2:
                cnt += 1
    out = np.empty((cnt, 2), dtype=np.int64)
    t = 0
    for a in range(n):
        for b in range(a + 1, n):
            dx = P[a, 0] - P[b, 0]
            dy = P[a, 1] - P[b, 1]
            if dx * dx + dy * dy <= r2:
                out[t, 0] = a
                out[t, 1] = b
                t += 1
    return out


@_njit
def topology_arrays(P, near, pairs, wmax, n):
    """The co-simulation's per-sample topology: the candidate ``pairs`` (bounds ``wmax``)
    followed by the pairs within ``near`` that are not candidates (bound 0, in ``(i, j)``
    order; ``near < 0``: none), as the directed edges of both directions. Returns ``(rows,
    cols, ub, edges, edge_code)``: ``rows = [i, j]``, ``cols = [j, i]``, ``ub = [w, w]``,
    ``edges = [rows, cols]`` column-wise and ``edge_code = min n + max`` of every edge
    (the numpy branch of ``sim.cosim._topology_arrays`` is its twin)."""
    L0 = pairs.shape[0]
    extra = np.zeros((0, 2), dtype=np.int64)
    if near >= 0.0:
        far = pairs_within(P, near)
        mark = np.zeros(n * n, dtype=np.bool_)
        for q in range(L0):
            mark[pairs[q, 0] * n + pairs[q, 1]] = True
        keep = 0
        for q in range(far.shape[0]):
            if not mark[far[q, 0] * n + far[q, 1]]:
                keep += 1
        extra = np.empty((keep, 2), dtype=np.int64)
        t = 0
        for q in range(far.shape[0]):
            if not mark[far[q, 0] * n + far[q, 1]]:
                extra[t, 0] = far[q, 0]
                extra[t, 1] = far[q, 1]
                t += 1
    L = L0 + extra.shape[0]
    rows = np.empty(2 * L, dtype=np.int64)
    cols = np.empty(2 * L, dtype=np.int64)
    ub = np.empty(2 * L)
    for q in range(L):
        if q < L0:
            a, b, w = pairs[q, 0], pairs[q, 1], wmax[q]
        else:
            a, b, w = extra[q - L0, 0], extra[q - L0, 1], 0.0
        rows[q] = a
        cols[q] = b
        rows[L + q] = b
        cols[L + q] = a
        ub[q] = w
        ub[L + q] = w
    edges = np.empty((2 * L, 2), dtype=np.int64)
    code = np.empty(2 * L, dtype=np.int64)
    for e in range(2 * L):
        a = rows[e]
        b = cols[e]
        edges[e, 0] = a
        edges[e, 1] = b
        code[e] = a * n + b if a <= b else b * n + a
    return rows, cols, ub, edges, code


@_njit
def observe_feedback(inv, desired, realised, codes, L, floor_tau, eps, k_tau, g_max, gain, present):
    """``control.mapping.FormationMapping.observe`` after its argument checks, on the gains
    held densely (``gain[c]``, ``present[c]`` for the pair code ``c = i n + j``; an absent
    pair's gain is 0), in place: the pair maxima (``observe_sums``), one ``feedback_gains``
    step of the pairs asked for at least ``floor_tau``, every other present gain halved and
    dropped below 1e-3. Returns False, before changing anything, where ``feedback_gains``
    does (a ratio out of the log's domain)."""
    act, da, ra = observe_sums(inv, desired, realised, L, floor_tau)
    old = np.empty(act.size)
    for t in range(act.size):
        old[t] = gain[codes[act[t]]]
    new, ok = feedback_gains(old, da, ra, eps, k_tau, g_max)
    if not ok:
        return False
    for c in range(gain.size):
        if present[c]:
            v = gain[c] * 0.5
            if v < 1e-3:
                present[c] = False
                gain[c] = 0.0
            else:
                gain[c] = v
    for t in range(act.size):  # the asked-for pairs were not halved: their new gain overwrites
        c = codes[act[t]]
        gain[c] = new[t]
        present[c] = True
    return True


@_njit
def separation_solve(asked, tw, td, rate_at_R, rate_max, d_min, R, d_old, start, A, i, j, w_anchor, w_link,
                     max_iter, gtol, dense):
    """A re-plan of ``control.mapping.FormationMapping``: the table separations of the asked
    rates (``table_separations``), and unless they equal ``d_old`` (``np.array_equal``) the
    Newton solve from ``start`` (``formation_newton``). Returns ``(d_star, P, status)``:
    status 0 unchanged (``P`` is ``start``), 1 solved, 2 the solve failed (a singular system,
    where the numpy loop raises)."""
    d = table_separations(asked, tw, td, rate_at_R, rate_max, d_min, R)
    if d.size == d_old.size:
        same = True
        for k in range(d.size):
            if d[k] != d_old[k]:
                same = False
                break
        if same:
            return d, start, 0
    P, ok = formation_newton(start, A, i, j, d, w_anchor, w_link, max_iter, gtol, dense)
    return d, P, 1 if ok else 2


@_njit
def team_targets(t, lo, hi, table, inv, nx, ny, cx, cy, rr, reach, margin, old, step, commit_label, stalls, best,
                 stuck_for):
    """``sim.robots.RobotTeam.set_targets`` after its shape check: the finiteness check, the
    projection out of the box and the trees (``project_discs``), and unless a disc still
    overlaps a tree, the robots whose target moves by more than ``step``
    (``np.hypot(...) > step``, the C library's ``hypot``) get their commitment, stall
    count, best distance and stuck time reset in place. Returns ``(q, rest, status,
    moved)``: status 0 non-finite targets (nothing done), 1 done, 2 ``rest`` (the discs that
    still overlap) needs the caller's exact search (no reset done)."""
    n = t.shape[0]
    moved = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        if not (math.isfinite(t[k, 0]) and math.isfinite(t[k, 1])):
            return t, np.empty(0, dtype=np.int64), 0, moved
    q, _, _, rest = project_discs(t, lo, hi, table, inv, nx, ny, cx, cy, rr, reach, margin)
    if rest.size:
        return q, rest, 2, moved
    for k in range(n):
        if math.hypot(q[k, 0] - old[k, 0], q[k, 1] - old[k, 1]) > step:
            moved[k] = True
            commit_label[k] = -1
            stalls[k] = 0
            best[k] = np.inf
            stuck_for[k] = 0.0
    return q, rest, 1, moved


# --- the controller's per-decision glue (capped link budgets, repair, reachability) ---


@_njit
def _np_min(a, b):
    """``np.minimum`` of two floats: NaN propagates, the second operand at a tie (so the
    sign of a zero is numpy's)."""
    return a if (a < b or a != a) else b


@_njit
def _np_max(a, b):
    """``np.maximum`` of two floats: NaN propagates, the second operand at a tie."""
    return a if (a > b or a != a) else b


@_njit
def link_caps(index, trows, tcols, tub, n, pair, rows, cols, mu, omega_max, omega_min):
    """``Budget.capped(topology_caps(budget, topology), omega_min)`` of a ``link`` budget in one
    call: ``(lower, upper, outside)``, ``outside`` True when a candidate with a positive bound
    is not on the budget's list.

    ``index[i * n + j]``: the budget's edge ``(i, j)``, or -1. The caps are the smallest bound
    of each listed edge (``np.minimum.at`` in the topology's order), 0 off the list; then the
    numpy code's operations: ``ub = min(min(c, omega_max), ub[pair])``, the degrees counted
    as ``np.bincount`` sums the 0/1 weights, ``share = mu / max(deg, 1)`` and
    ``lb = min(min(omega_min, ub), min(share_i, share_j))`` on the edges with ``ub > 0``.
    """
    E = rows.size
    caps = np.full(E, np.inf)
    outside = False
    for t in range(trows.size):
        e = index[trows[t] * n + tcols[t]]
        if e >= 0:
            caps[e] = _np_min(caps[e], tub[t])
        elif tub[t] > 0:
            outside = True
    ub0 = np.empty(E)
    for e in range(E):
        c = caps[e]
        c = 0.0 if c == np.inf else c
        ub0[e] = _np_min(c, omega_max)
    ub = np.empty(E)
    deg = np.zeros(n)
    for e in range(E):
        ub[e] = _np_min(ub0[e], ub0[pair[e]])
        deg[rows[e]] += 1.0 if ub[e] > 0 else 0.0
    share = np.empty(n)
    for i in range(n):
        share[i] = mu[i] / _np_max(deg[i], 1.0)
    lb = np.empty(E)
    for e in range(E):
        if ub[e] > 0:
            lb[e] = _np_min(_np_min(omega_min, ub[e]), _np_min(share[rows[e]], share[cols[e]]))
        else:
            lb[e] = 0.0
    return lb, ub, outside


@_njit
def repair_link_capped(w, lb, ub, pair, rows, cols, mu):
    """``Budget._repair_capped`` of a ``link`` budget: clip, symmetrise, and shrink the excess
    over the lower bounds of every row over budget, in the numpy code's operations (the row
    sums in edge order from 0.0, as ``np.bincount`` adds them)."""
    E = w.size
    n = mu.size
    v = np.empty(E)
    for e in range(E):
        v[e] = _np_clip(w[e], lb[e], ub[e])
    tot = np.zeros(n)
    low = np.zeros(n)
    excess = np.empty(E)
    for e in range(E):
        s = 0.5 * (v[e] + v[pair[e]])
        excess[e] = s - lb[e]
        tot[rows[e]] += excess[e]
        low[rows[e]] += lb[e]
    f = np.empty(n)
    for i in range(n):
        room = mu[i] - low[i]
        if tot[i] > room:
            f[i] = _np_max(room, 0.0) / _np_max(tot[i], 1e-300)
        else:
            f[i] = 1.0
    out = np.empty(E)
    for e in range(E):
        out[e] = _np_clip(lb[e] + excess[e] * _np_min(f[rows[e]], f[cols[e]]), lb[e], ub[e])
    return out


@_njit
def unreached(rows, cols, active, x):
    """``control._validate.unreachable(rows[active], cols[active], x)`` as an array: the
    uninformed nodes with no path from the informed ones along the active edges (sorted)."""
    reach = x.copy()
    changed = True
    while changed:
        changed = False
        for e in range(rows.size):
            if active[e] and reach[cols[e]] and not reach[rows[e]]:
                reach[rows[e]] = True
                changed = True
    k = 0
    for i in range(x.size):
        if not reach[i]:
            k += 1
    out = np.empty(k, dtype=np.int64)
    k = 0
    for i in range(x.size):
        if not reach[i]:
            out[k] = i
            k += 1
    return out


@_njit
def broyden_pattern(Jm, s, norm2, resid, pr, pc, flat):
    """The end of ``RecedingHorizonController._broyden`` on a pattern: the rows' scales
    ``resid / norm2`` (0 where ``norm2 > 0`` fails) and ``Jm`` with ``scale[pr] * s[pc]``
    added at the pattern's flat positions (a new array; every other entry as in ``Jm``)."""
    k = norm2.size
    scale = np.empty(k)
    for i in range(k):
        scale[i] = resid[i] / norm2[i] if norm2[i] > 0 else 0.0
    out = Jm.copy()
    o = out.reshape(-1)
    J = Jm.reshape(-1)
    for q in range(flat.size):
        o[flat[q]] = J[flat[q]] + scale[pr[q]] * s[pc[q]]
    return out


@_njit
def model_merit(jac, offset, w):
    """``(model violation, cost)`` of an SCP candidate ``w``: ``np.maximum(jac @ w + offset,
    0.0).sum()`` (``jac @ w`` by numpy's BLAS, :func:`numpy_matvec`; numpy's pairwise sum) and
    ``np.dot(w, w)`` (:func:`numpy_ddot`). Needs ``NUMPY_BLAS``; ``jac`` C-ordered."""
    v = numpy_matvec(jac, w)
    k = v.size
    for r in range(k):
        v[r] = _np_max(v[r] + offset[r], 0.0)
    return _pairwise_sum(v, 0, k), numpy_ddot(w, w)


@_njit
def rmc_q_violation(n, rows, cols, w, x, dt, rate_step, min_steps, b):
    """``q`` of :func:`rmc_q_edges` with whether it is finite everywhere and, if so, the
    per-node violation ``np.maximum(q - b, 0.0).sum()`` (numpy's pairwise sum; 0.0 otherwise)."""
    q = rmc_q_edges(n, rows, cols, w, x, dt, rate_step, min_steps)
    for i in range(n):
        if not np.isfinite(q[i]):
            return q, False, 0.0
    d = np.empty(n)
    for i in range(n):
        d[i] = _np_max(q[i] - b[i], 0.0)
    return q, True, _pairwise_sum(d, 0, n)


@_njit
def water_levels(groups, caps, totals, n):
    """``control.budget._levels``: each group's edges sorted by cap (ties in edge order, as
    ``np.lexsort`` orders them), then the level that spends the group's total, in the numpy
    code's operations."""
    E = groups.size
    cnt = np.zeros(n + 1, dtype=np.int64)
    for e in range(E):
        cnt[groups[e] + 1] += 1
    for v in range(n):
        cnt[v + 1] += cnt[v]
    fill = cnt[:n].copy()
    c = np.empty(E)
    for e in range(E):  # by group, in edge order
        v = groups[e]
        c[fill[v]] = caps[e]
        fill[v] += 1
    lam = np.zeros(n)
    for v in range(n):
        lo = cnt[v]
        hi = cnt[v + 1]
        for a in range(lo + 1, hi):  # stable insertion sort of the group's caps
            t = c[a]
            b = a - 1
            while b >= lo and c[b] > t:
                c[b + 1] = c[b]
                b -= 1
            c[b + 1] = t
        if hi > lo and totals[v] > 0:
            k = hi - lo
            below = 0.0
            lam[v] = c[hi - 1]
            for m in range(k):
                level = (totals[v] - below) / (k - m)
                if level <= c[lo + m]:
                    lam[v] = level
                    break
                below += c[lo + m]
    return lam


@_njit
def state_i8(x):
    """``control._validate.check_state`` of an int64 vector: ``(code, x != 0)`` with ``code`` 0
    (valid), 1 (an entry other than 0 and 1) or 2 (no 1)."""
    out = np.empty(x.size, dtype=np.bool_)
    code = 2
    for i in range(x.size):
        v = x[i]
        if v != 0 and v != 1:
            return 1, out
        out[i] = v == 1
        if v == 1:
            code = 0
    return code, out
