"""Rate sensitivity of the robust-moment-closure (RMC) bound on ``Pr(X_i(dt) = 0)``.

The controller's ``rmc`` predictor (design section 4) bounds ``q_i(t_k + dt) = Pr(X_i = 0)``
from above by ``min(un_i, 1 - li_i)`` of the closure of :mod:`rhcast.comms.moment_closure`,
and sequential convex programming needs its gradient with respect to the decision rates.
:func:`q_upper_jacobian` returns both, for one horizon ``dt`` from a known 0/1 state.

**The map that is differentiated.** ``q`` is computed with a fixed-step classical RK4 on
:meth:`Closure.rhs <rhcast.comms.moment_closure.Closure.rhs>` (the right-hand side on the
stacked state ``[ui, li, un, ln]`` clipped to ``[0, 1]``), with the same stage formulas as
``moment_closure.solve(..., method="rk4")``, the final state clipped to ``[0, 1]`` and then
``q = min(un, 1 - li)``. ``J`` is the exact derivative of *that discrete map* (not of the
ODE solution): the tangent ``S = dy / dw`` (``4n`` state rows by ``E`` decision edges) is
propagated forward through every RK4 stage alongside the state.

**Tangent of one stage.** Every right-hand-side term is ``w_m * g_m(y)`` summed into the
row of the edge's receiver, with ``g_m`` a min/max of two or three state entries (one at the
receiver, one at the sender). Its tangent is

    d f / d w_e = g_e(y) [row of e]  +  sum_m w_m * dg_m/dy * S

The first (direct) part is four entries per column; the second is a sparse ``4n x 4n``
matrix, rebuilt each stage from the active branch of every min/max (a fixed sparsity
pattern, only its values change) and applied to ``S`` with one sparse-dense product.

**Kinks.** ``min``/``max`` are differentiated through the branch that is active. At an
*exact* tie (and for a state exactly on the clip boundary 0 or 1), the rule is the same
everywhere: take the branch that is active for a small *increase* of the rate being
differentiated, i.e. the elementwise min/max of the branch tangents in that column (the
clip keeps a boundary tangent that points into ``[0, 1]`` and drops one that points out; a
state strictly outside is treated as constant). Where ``q`` is differentiable this is its
derivative; at a kink ``J[i, e]`` is the exact right derivative ``d+ q_i / d w_e``. Exact
ties are not rare: nodes not yet reached at some stage sit exactly at their initial values
(``un = ln = 1``, ``ui = li = 0``), so a decision edge at rate 0 that would open a path to
them meets ties; a fixed tie rule would give them a zero (or wrong-signed) sensitivity,
whereas the right derivative is the one that matters for a rate at its lower bound 0.
Such ties are found by exact comparison and only where the tangents involved can be
nonzero, so they cost nothing when every rate is positive.

**Informed nodes** are exactly stationary under the closure (every term into them is 0),
so they are left out of the tangent: ``q = 0`` there and their rows of ``J`` are 0, and so
are the columns of decision edges into them.

**Step.** ``steps = ceil(dt / step)`` equal steps of ``dt / steps``. By default
``steps = max(4, ceil(dt * lam_max / 0.1))``, with ``lam_max = max_i sum_j W[i, j]`` over
the uninformed nodes ``i`` (the largest total in-rate), so ``step * lam_max <= 0.1``;
against the adaptive solution this gives ``q`` to ~1e-6 or better. Note that the default
step count depends on ``W``, so finite differences of ``q`` should pass ``step``
explicitly.

Cost: ``4 * steps`` stages, each O(|E|) vector work plus a sparse (~6n + 4|E| nonzeros) by
dense (``4n x E``) product; for 100 nodes, ~500 edges and 4 steps a few milliseconds.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import scipy.sparse as sp

from rhcast.comms._validate import check_rates, check_x0
from rhcast.errors import InputError

__all__ = ["DEFAULT_RATE_STEP", "MIN_STEPS", "default_steps", "q_upper_jacobian"]

#: Default target for ``step * (largest total in-rate of an uninformed node)``.
DEFAULT_RATE_STEP = 0.1

#: Fewest RK4 steps taken with the default step.
MIN_STEPS = 4


def default_steps(W, x0, dt: float) -> int:
    """Number of RK4 steps :func:`q_upper_jacobian` takes over ``dt`` when ``step`` is None.

    ``max(MIN_STEPS, ceil(dt * lam_max / DEFAULT_RATE_STEP))`` with ``lam_max`` the largest
    total in-rate ``sum_j W[i, j]`` of an uninformed node ``i``.

    Args:
        W: ``(n, n)`` rate matrix (``W[i, j]`` = rate j -> i), dense or sparse.
        x0: 0/1 vector of length ``n`` with at least one 1.
        dt: horizon, finite and >= 0.

    Returns:
        The number of steps (at least :data:`MIN_STEPS`).
    """
    Ws, n = check_rates(W, sparse=True)
    x = check_x0(x0, n)
    return _default_steps(Ws, x, _check_dt(dt))


def q_upper_jacobian(W, x0, dt: float, rows, cols, *, step: float | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """RMC upper bound on ``Pr(X_i(dt) = 0)`` and its exact Jacobian in the decision rates.

    Args:
        W: ``(n, n)`` rate matrix, ``W[i, j]`` = Poisson rate of j -> i (dense or sparse).
        x0: known 0/1 state at time 0 (1 = informed), at least one 1.
        dt: horizon, finite and >= 0.
        rows, cols: integer arrays of equal length ``E``: decision edge ``e`` is the rate
            ``W[rows[e], cols[e]]`` (sender ``cols[e]`` -> receiver ``rows[e]``). It may be 0
            in ``W`` (its derivative is still computed) and may repeat (equal columns).
        step: largest RK4 step; ``steps = ceil(dt / step)``. Default: see
            :func:`default_steps` (``step * max in-rate <= 0.1``, at least 4 steps).

    Returns:
        ``(q, J)``: ``q`` of shape ``(n,)`` with ``q_i = min(un_i, 1 - li_i)`` at ``dt`` (0 for
        informed nodes), and ``J`` of shape ``(n, E)`` with ``J[i, e] = d q_i / d W[rows[e],
        cols[e]]``, the derivative of the discrete RK4 map (at a kink, the right derivative;
        see the module docstring).

    Raises:
        InputError: bad ``W``, ``x0``, ``dt``, ``step``, ``rows`` or ``cols`` (wrong length or
            shape, non-integer, out of range, or a self-loop ``rows[e] == cols[e]``).

    Example:
        >>> import numpy as np
        >>> q, J = q_upper_jacobian(np.array([[0.0, 0.0], [2.0, 0.0]]), [1, 0], 0.5, [1], [0])
        >>> bool(abs(q[1] - np.exp(-1.0)) < 1e-6 and abs(J[1, 0] + 0.5 * np.exp(-1.0)) < 1e-6)
        True
    """
    Ws, n = check_rates(W, sparse=True)
    x = check_x0(x0, n)
    dt = _check_dt(dt)
    er, ec = _check_edges(rows, cols, n)
    if step is not None:
        step = _check_step(step)
    q = np.where(x, 0.0, 1.0)
    J = np.zeros((n, er.size))
    if dt == 0.0 or x.all():
        return q, J
    steps = _default_steps(Ws, x, dt) if step is None else max(1, int(math.ceil(dt / step - 1e-12)))
    return _Propagator(Ws, x, er, ec).run(dt, steps)


# --------------------------------------------------------------------------------------
# input checks


def _check_dt(dt) -> float:
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real):
        raise InputError(f"dt must be a real number >= 0 (the horizon); got {dt!r}")
    dt = float(dt)
    if not math.isfinite(dt) or dt < 0:
        raise InputError(f"dt must be finite and >= 0; got {dt!r}")
    return dt


def _check_step(step) -> float:
    if isinstance(step, bool) or not isinstance(step, numbers.Real) or not (math.isfinite(step) and step > 0):
        raise InputError(f"step must be a finite number > 0 (largest RK4 step) or None; got {step!r}")
    return float(step)


def _check_index_array(a, name: str, n: int) -> np.ndarray:
    try:
        arr = np.asarray(a)
    except (TypeError, ValueError) as exc:  # pragma: no cover - numpy accepts almost anything
        raise InputError(f"{name} must be a 1-D array of node indices") from exc
    if arr.ndim != 1:
        raise InputError(f"{name} must be a 1-D array of node indices; got shape {arr.shape}")
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise InputError(f"{name} must hold integer node indices; got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise InputError(f"{name} must hold integer node indices; found a non-integer value")
    idx = arr.astype(np.int64)
    bad = np.flatnonzero((idx < 0) | (idx >= n))
    if bad.size:
        k = int(bad[0])
        raise InputError(f"{name} must hold node indices in 0..{n - 1}; got {name}[{k}] = {arr[k]!r}")
    return idx


def _check_edges(rows, cols, n: int) -> tuple[np.ndarray, np.ndarray]:
    r = _check_index_array(rows, "rows", n)
    c = _check_index_array(cols, "cols", n)
    if r.size != c.size:
        raise InputError(f"cols must have the same length as rows (one entry per decision edge); "
                         f"got len(rows) = {r.size}, len(cols) = {c.size}")
    loops = np.flatnonzero(r == c)
    if loops.size:
        k = int(loops[0])
        raise InputError(f"rows/cols: decision edge {k} is a self-loop (rows[{k}] == cols[{k}] == {r[k]}); "
                         "an edge must join two different nodes")
    return r, c


def _default_steps(Ws: sp.csr_matrix, x: np.ndarray, dt: float) -> int:
    inrate = np.asarray(Ws.sum(axis=1)).ravel()[~x]
    lam = float(inrate.max()) if inrate.size else 0.0
    return max(MIN_STEPS, int(math.ceil(dt * lam / DEFAULT_RATE_STEP - 1e-12)))


# --------------------------------------------------------------------------------------
# forward-mode propagation

# Linear-part entry groups of the stage Jacobian, one entry per edge each (see _Propagator).
_A1, _A2, _A3, _B1, _B2, _BX, _C1, _C2, _D1, _D2 = range(10)
_COEF = np.array([-1.0, 1.0, 1.0, -1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0])


class _Propagator:
    """State and tangent of the RK4 map for one rate matrix, informed set and decision set.

    Tangent rows are local: row ``b * m + k`` is variable ``b`` (0 ui, 1 li, 2 un, 3 ln) of
    the ``k``-th uninformed node; one extra row ``4m`` stands for every informed node's
    variables and is always 0.
    """

    def __init__(self, Ws: sp.csr_matrix, x: np.ndarray, er: np.ndarray, ec: np.ndarray):
        n = Ws.shape[0]
        self.n = n
        self.x = x
        unin = np.flatnonzero(~x)
        m = unin.size
        self.m = m
        D = 4 * m
        self.D = D
        loc = np.full(n, -1, dtype=np.int64)
        loc[unin] = np.arange(m)

        # Edge set: positive rates of W and the decision edges, receivers uninformed only (a
        # term into an informed node is exactly 0). Sorted by (receiver, sender) like the CSR
        # order Closure uses, so the right-hand side sums in the same order.
        coo = Ws.tocoo()
        keys_w = coo.row.astype(np.int64) * n + coo.col
        keys_d = er * n + ec
        keys = np.union1d(keys_w, keys_d)
        keys = keys[~x[keys // n]]
        self.r = keys // n
        self.c = keys % n
        w = np.zeros(keys.size)
        kw = ~x[coo.row]
        w[np.searchsorted(keys, keys_w[kw])] = coo.data[kw]
        self.w = w
        M = keys.size
        self.M = M

        # Decision columns: unique decision edges into uninformed nodes.
        ud, inv = np.unique(keys_d, return_inverse=True)
        live = ~x[ud // n]
        self.ncol_unique = ud.size
        self.live_cols = np.flatnonzero(live)  # columns of ud that get a tangent
        self.col_inverse = inv.reshape(-1)
        self.col_edge = np.searchsorted(keys, ud[live])  # edge index of each tangent column
        K = self.live_cols.size
        self.K = K

        lr = loc[self.r]
        lc = loc[self.c]
        cin = lc >= 0
        self.UIr, self.LIr, self.UNr, self.LNr = lr, m + lr, 2 * m + lr, 3 * m + lr
        self.UIc = np.where(cin, lc, D)
        self.LIc = np.where(cin, m + lc, D)

        # Fixed sparsity pattern of the stage Jacobian (linear part): 10 entry groups.
        grp_rows = [self.UIr, self.UIr, self.UIr, self.LIr, self.LIr, self.LIr, self.UNr, self.UNr,
                    self.LNr, self.LNr]
        grp_cols = [self.UIr, self.UNr, self.UIc, self.LIr, self.LNr, self.LIc, self.UNr, self.LIc,
                    self.LNr, self.UIc]
        rr = np.concatenate(grp_rows)
        cc = np.concatenate(grp_cols)
        key = rr * (D + 1) + cc
        uk, slot = np.unique(key, return_inverse=True)
        self.slot = slot.reshape(-1)
        self.nnz = uk.size
        self.indices = (uk % (D + 1)).astype(np.int32)
        self.indptr = np.searchsorted(uk // (D + 1), np.arange(D + 2)).astype(np.int32)
        self.wcoef = _COEF[:, None] * w[None, :]  # (10, M)

        # Local tangent row -> index into the full stacked state [ui, li, un, ln].
        self.full_of_local = (np.arange(4)[:, None] * n + unin[None, :]).ravel()
        # Direct-term rows of each tangent column.
        ce = self.col_edge
        self.dir_rows = (self.UIr[ce], self.LIr[ce], self.UNr[ce], self.LNr[ce])
        self.dir_cols = np.arange(K)

    # ----------------------------------------------------------------------------------

    def run(self, dt: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        n, m, D, K = self.n, self.m, self.D, self.K
        xf = self.x.astype(np.float64)
        y = np.concatenate([xf, xf, 1.0 - xf, 1.0 - xf])  # Closure.initial(x)
        S = np.zeros((D + 1, K))
        nzS = np.zeros(D + 1, dtype=bool)
        hh = dt / steps
        buf = np.empty_like(S)
        for _ in range(steps):
            k1, K1, z1 = self._stage(y, S, nzS, copy=True)
            nz = nzS | z1
            np.multiply(K1, hh / 2, out=buf)
            buf += S
            k2, K2, z2 = self._stage(y + hh / 2 * k1, buf, nz, copy=False)
            nz = nzS | z2
            np.multiply(K2, hh / 2, out=buf)
            buf += S
            k3, K3, z3 = self._stage(y + hh / 2 * k2, buf, nz, copy=False)
            nz = nzS | z3
            np.multiply(K3, hh, out=buf)
            buf += S
            k4, K4, z4 = self._stage(y + hh * k3, buf, nz, copy=False)
            y = y + hh / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            # S += hh/6 (K1 + 2 K2 + 2 K3 + K4), in place
            K2 += K3
            K2 *= 2.0
            K2 += K1
            K2 += K4
            K2 *= hh / 6
            S += K2
            nzS = nzS | z1 | z2 | z3 | z4
        return self._final(y, S, nzS)

    def _clip_tangent(self, y: np.ndarray, S: np.ndarray, nz: np.ndarray, copy: bool
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Directional derivative of ``clip(y, 0, 1)`` applied to the local tangent rows."""
        yl = y[self.full_of_local]
        nzl = nz[: self.D]
        out = np.flatnonzero(((yl < 0.0) | (yl > 1.0)) & nzl)
        lo = np.flatnonzero((yl == 0.0) & nzl)
        hi = np.flatnonzero((yl == 1.0) & nzl)
        if out.size or lo.size or hi.size:
            if copy:
                S = S.copy()
            nz = nz.copy()
            if out.size:
                S[out] = 0.0
                nz[out] = False
            if lo.size:
                S[lo] = np.maximum(S[lo], 0.0)
            if hi.size:
                S[hi] = np.minimum(S[hi], 0.0)
        return S, nz

    def _stage(self, y: np.ndarray, Sin: np.ndarray, nz: np.ndarray, copy: bool
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One right-hand-side evaluation: value, tangent and (conservative) tangent support."""
        n, r, c, w, D = self.n, self.r, self.c, self.w, self.D
        yc = np.clip(y, 0.0, 1.0)
        ui, li, un, ln = yc[:n], yc[n : 2 * n], yc[2 * n : 3 * n], yc[3 * n :]

        # Values, exactly as Closure.rhs computes them; ties pick the first operand.
        a1 = (1.0 - ui)[r]
        a2 = un[r]
        a3 = ui[c]
        sel_a2 = a2 < a1
        a_in = np.minimum(a1, a2)
        sel_a3 = a3 < a_in
        ga = np.minimum(a_in, a3)
        b1 = (1.0 - li)[r]
        b2 = ln[r]
        sel_b2 = b2 > b1
        xb = np.maximum(b1, b2) + li[c] - 1.0
        act_b = xb > 0.0
        gb = np.maximum(0.0, xb)
        xc = un[r] + li[c] - 1.0
        act_c = xc > 0.0
        gc = np.maximum(0.0, xc)
        d1 = ln[r]
        d2 = ui[c]
        sel_d2 = d2 < d1
        gd = np.minimum(d1, d2)
        f = np.empty(4 * n)
        f[:n] = np.bincount(r, w * ga, minlength=n)
        f[n : 2 * n] = np.bincount(r, w * gb, minlength=n)
        f[2 * n : 3 * n] = -np.bincount(r, w * gc, minlength=n)
        f[3 * n :] = -np.bincount(r, w * gd, minlength=n)

        K = self.K
        if K == 0:
            return f, np.zeros((D + 1, 0)), np.zeros(D + 1, dtype=bool)
        Sc, nz = self._clip_tangent(y, Sin, nz, copy)

        # Linear part: active-branch masks (10, M).
        mask = np.empty((10, self.M))
        a_not3 = ~sel_a3
        mask[_A1] = a_not3 & ~sel_a2
        mask[_A2] = a_not3 & sel_a2
        mask[_A3] = sel_a3
        mask[_B1] = act_b & ~sel_b2
        mask[_B2] = act_b & sel_b2
        mask[_BX] = act_b
        mask[_C1] = act_c
        mask[_C2] = act_c
        mask[_D1] = ~sel_d2
        mask[_D2] = sel_d2

        # Exact ties whose tangents can be nonzero go to the directional part instead.
        UIr, LIr, UNr, LNr, UIc, LIc = self.UIr, self.LIr, self.UNr, self.LNr, self.UIc, self.LIc
        tie_a = ((a3 == a_in) & (nz[UIr] | nz[UNr] | nz[UIc])) | ((a1 == a2) & a_not3 & (nz[UIr] | nz[UNr]))
        tie_b = ((xb == 0.0) & (nz[LIr] | nz[LNr] | nz[LIc])) | ((b1 == b2) & act_b & (nz[LIr] | nz[LNr]))
        tie_c = (xc == 0.0) & (nz[UNr] | nz[LIc])
        tie_d = (d1 == d2) & (nz[LNr] | nz[UIc])
        ia, ib, ic, id_ = (np.flatnonzero(t) for t in (tie_a, tie_b, tie_c, tie_d))
        if ia.size:
            mask[_A1:_A3 + 1, ia] = 0.0
        if ib.size:
            mask[_B1:_BX + 1, ib] = 0.0
        if ic.size:
            mask[_C1:_C2 + 1, ic] = 0.0
        if id_.size:
            mask[_D1:_D2 + 1, id_] = 0.0

        mask *= self.wcoef
        data = np.bincount(self.slot, mask.ravel(), minlength=self.nnz)
        A = sp.csr_matrix((data, self.indices, self.indptr), shape=(D + 1, D + 1))
        Kt = A @ Sc if nz.any() else np.zeros((D + 1, K))
        nzK = np.zeros(D + 1, dtype=bool)
        if nz.any():
            Aabs = sp.csr_matrix((np.abs(data), self.indices, self.indptr), shape=(D + 1, D + 1))
            nzK |= (Aabs @ nz.astype(np.float64)) > 0.0

        # Directional part at exact ties: elementwise min/max of the branch tangents.
        if ia.size:
            T1, T2, T3 = -Sc[UIr[ia]], Sc[UNr[ia]], Sc[UIc[ia]]
            tin = np.where(sel_a2[ia, None], T2, T1)
            tie = (a1[ia] == a2[ia])[:, None]
            tin = np.where(tie, np.minimum(T1, T2), tin)
            ta = np.where(sel_a3[ia, None], T3, tin)
            ta = np.where((a3[ia] == a_in[ia])[:, None], np.minimum(tin, T3), ta)
            np.add.at(Kt, UIr[ia], w[ia, None] * ta)
            nzK[UIr[ia]] = True
        if ib.size:
            T1, T2, T3 = -Sc[LIr[ib]], Sc[LNr[ib]], Sc[LIc[ib]]
            tin = np.where(sel_b2[ib, None], T2, T1)
            tin = np.where((b1[ib] == b2[ib])[:, None], np.maximum(T1, T2), tin)
            tx = tin + T3
            tb = np.where(act_b[ib, None], tx, 0.0)
            tb = np.where((xb[ib] == 0.0)[:, None], np.maximum(tx, 0.0), tb)
            np.add.at(Kt, LIr[ib], w[ib, None] * tb)
            nzK[LIr[ib]] = True
        if ic.size:
            tc = np.maximum(Sc[UNr[ic]] + Sc[LIc[ic]], 0.0)
            np.add.at(Kt, UNr[ic], -w[ic, None] * tc)
            nzK[UNr[ic]] = True
        if id_.size:
            td = np.minimum(Sc[LNr[id_]], Sc[UIc[id_]])
            np.add.at(Kt, LNr[id_], -w[id_, None] * td)
            nzK[LNr[id_]] = True

        # Direct part: d(w_e g_e)/d w_e = g_e, four rows per column.
        ce, cols = self.col_edge, self.dir_cols
        for rows_b, g, sign in zip(self.dir_rows, (ga, gb, gc, gd), (1.0, 1.0, -1.0, -1.0)):
            ge = g[ce]
            Kt[rows_b, cols] += sign * ge
            nzK[rows_b[ge != 0.0]] = True
        nzK[D] = False
        Kt[D] = 0.0
        return f, Kt, nzK

    def _final(self, y: np.ndarray, S: np.ndarray, nz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``q = min(un, 1 - li)`` of the clipped final state, and its Jacobian."""
        n, m = self.n, self.m
        yc = np.clip(y, 0.0, 1.0)
        unin = self.full_of_local[:m]
        q = np.zeros(n)
        un = yc[2 * n + unin]
        oml = 1.0 - yc[n + unin]
        q[unin] = np.minimum(un, oml)
        Ju = np.zeros((n, self.ncol_unique))
        if self.K:
            Sc, _ = self._clip_tangent(y, S, nz, copy=True)
            Tun = Sc[2 * m : 3 * m]
            Tli = -Sc[m : 2 * m]
            T = np.where((oml < un)[:, None], Tli, Tun)
            tie = np.flatnonzero(oml == un)
            if tie.size:
                T[tie] = np.minimum(Tun[tie], Tli[tie])
            Ju[np.ix_(unin, self.live_cols)] = T
        return q, Ju[:, self.col_inverse]
