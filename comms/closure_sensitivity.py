"""Rate sensitivity of the robust-moment-closure (RMC) bound on ``Pr(X_i(dt) = 0)``.

The controller's ``rmc`` predictor (docs/controller.md) bounds ``q_i(t_k + dt) = Pr(X_i = 0)``
from above by ``min(un_i, 1 - li_i)`` of the closure of :mod:`rhcast.comms.moment_closure`,
and sequential convex programming needs its gradient with respect to the decision rates.
:func:`q_upper_jacobian` returns both, for one horizon ``dt`` from a known 0/1 state.

**The map that is differentiated.** ``q`` is computed with a fixed-step classical RK4 on
:meth:`Closure.rhs <rhcast.comms.moment_closure.Closure.rhs>` (the right-hand side on the
stacked state ``[ui, li, un, ln]`` clipped to ``[0, 1]``), with the very code of
``moment_closure.solve(..., method="rk4")`` (``edge_terms``, ``assemble_rhs``, ``rk4_step``
of :mod:`rhcast.comms.moment_closure`; a test pins the two bit for bit), the final state
clipped to ``[0, 1]`` and then
``q = min(un, 1 - li)``. ``J`` is the exact derivative of *that discrete map* (not of the
ODE solution): the tangent ``S = dy / dw`` (``4n`` state rows by ``E`` decision edges) is
propagated forward through every RK4 stage alongside the state.

**Tangent of one stage.** Every right-hand-side term is ``w_m * g_m(y)`` summed into the
row of the edge's receiver, with ``g_m`` a min/max of two or three state entries (one at the
receiver, one at the sender). Its tangent is

    d f / d w_e = g_e(y) [rows of e's receiver]  +  sum_m w_m * dg_m/dy * S

The first (direct) part is four entries per column; the second is a sparse ``4n x 4n``
matrix built each stage from the active branch of every min/max (a fixed sparsity pattern
of ~6n + 4|E| slots, of which only the active ones are kept) and applied to ``S`` with one
sparse-by-dense product. Informed nodes are exactly stationary under the closure (every
term into them is 0), so they have no tangent rows: ``q = 0`` there, their rows of ``J`` are
0, and so are the columns of decision edges into them.

**Kinks.** ``min``/``max`` are differentiated through the active branch. At a tie, and for a
state on the clip boundary 0 or 1, the rule is the same everywhere: take the branch that is
active for a small *increase* of the rate being differentiated, i.e. the elementwise
min/max of the branch tangents in that column; the clip keeps a boundary tangent that
points into ``[0, 1]`` and drops one that points out, and a state outside is constant.
Where ``q`` is differentiable this is its derivative; at a kink, ``J[i, e]`` is the right
derivative ``d+ q_i / d w_e``, the one that matters for a rate at its lower bound 0. Ties
are common, not accidents:

- nodes not reached yet sit exactly at their initial values (``ui = li = 0``,
  ``un = ln = 1``), so a decision edge at rate 0 that would open a path to them meets ties
  in every term downstream (a fixed tie rule gives such an edge a zero or wrong sensitivity
  beyond its own receiver);
- the closure is often locally exact, and then ``1 - ui = un`` and ``1 - li = ln`` hold
  identically (up to rounding) until a perturbation separates them.

So values closer than :data:`TIE_TOL` (1e-13, a few hundred rounding errors of a value in
[0, 1]) count as tied: ``J`` is the one-sided derivative that finite differences with steps
well above 1e-13 see, not an artefact of which side the rounding fell. Ties are only
treated this way where the tangents involved can be nonzero (a boolean support of ``S`` is
propagated with the values), so they cost little when every rate is positive.

**Passes.** (1) values: the RK4 steps, recording per stage the active branches, the ties and
the clip status; (2) need: a backward boolean sweep giving, per step, the tangent rows that
can still reach the requested ``q`` rows (``q`` reads ``un`` and ``li``, which feed on
``ui``/``ln`` only through inner ties and ``ln`` branches, so after the first steps the
tangent typically shrinks to about half); (3) tangent: forward propagation of those rows
over all decision columns.

**Step.** ``steps = ceil(dt / step)`` equal steps of ``dt / steps``. By default
``steps = max(4, ceil(dt * lam_max / 0.1))``, with ``lam_max = max_i sum_j W[i, j]`` over
the uninformed nodes ``i`` (the largest total in-rate), so ``step * lam_max <= 0.1``:
against the adaptive solution ``q`` is then good to ~1e-6 absolute (for one link, RK4 is off by
``x exp(-x) (step * lam_max)**4 / 120``, x = lam_max * dt). The default step count depends on
``W``, so finite differences of ``q`` should pass ``step`` explicitly.

**Cost.** ``4 * steps`` stages, each O(|E|) vector work plus one sparse-by-dense product with
``E`` columns (one per distinct ``columns`` id when given: a column per link pair halves
the tangent's width); forward mode, so the work grows with ``n * E``. With the compiled
kernels (:mod:`rhcast.comms._jit`) the set-up and the three passes over the whole horizon
are one call (``rmc_jacobian``; the numpy passes of :class:`_Propagator` are its twin, equal
bit for bit), and :func:`q_upper_jacobian_on_edges` / :func:`q_upper_on_edges` take the
rates as an edge list (no matrix, no validation) for the controller. Measured on recorded
co-simulation calls (docs/models.md, "Compiled kernels"): 15 robots, ~60 edges, 18 steps,
~0.35 ms; 100 robots, ~500 edges, ~260 pair columns, 20 steps, ~10 ms (the tangent's
products).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from rhcast.comms import _jit
from rhcast.comms._kernels import spmm_into
from rhcast.comms._validate import check_edges, check_index, check_positive, check_rates, check_x0
from rhcast.comms.moment_closure import Closure, assemble_rhs, edge_terms, rk4_step
from rhcast.errors import InputError

__all__ = ["DEFAULT_RATE_STEP", "MIN_STEPS", "TIE_TOL", "default_steps", "q_upper_jacobian"]

#: Default target for ``step * (largest total in-rate of an uninformed node)``.
DEFAULT_RATE_STEP = 0.1

#: Fewest RK4 steps taken with the default step.
MIN_STEPS = 4

#: Two stage values closer than this count as tied (see the module docstring on kinks).
TIE_TOL = 1e-13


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


def q_upper_jacobian(W, x0, dt: float, rows, cols, *, step: float | None = None,
                     nodes=None, columns=None) -> tuple[np.ndarray, np.ndarray]:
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
        nodes: optional node indices whose rows of ``J`` are wanted (e.g. the constraints
            still active); ``J`` then has one row per entry of ``nodes``, in that order, and
            only the tangent that can reach those rows is propagated. Default: every node.
        columns: optional ``(E,)`` non-negative integers, the tangent column of each decision
            edge. Edges sharing a column are differentiated together: column ``k`` of ``J`` is
            the derivative along the direction ``sum of e_(rows[e], cols[e])`` over the
            distinct rates listed with ``columns[e] == k`` (e.g. ``e_ij + e_ji`` for the two
            directions of a link pair, whose rate is one decision), with the kink rule applied
            to that direction (the branch active for a small increase of all its rates
            together). ``J`` then has ``columns.max() + 1`` columns (0 for an id no live edge
            uses), and the forward tangent has one column per id instead of one per edge.
            Where ``q`` is differentiable a column equals the sum of its edges' columns
            without ``columns``. Default: one column per edge, ``J[:, e]`` as described below.

    Returns:
        ``(q, J)``: ``q`` of shape ``(n,)`` with ``q_i = min(un_i, 1 - li_i)`` at ``dt`` (0 for
        informed nodes), and ``J`` of shape ``(n, E)`` (``(len(nodes), E)`` with ``nodes``)
        with ``J[i, e] = d q_i / d W[rows[e], cols[e]]``, the derivative of the discrete RK4
        map (at a kink, the right derivative; see the module docstring).

    Raises:
        InputError: bad ``W``, ``x0``, ``dt``, ``step``, ``nodes`` or ``columns``, or bad ``rows`` /
            ``cols`` (not 1-D, different lengths, non-integer, out of range, or a self-loop
            ``rows[e] == cols[e]``).

    Example:
        >>> import numpy as np
        >>> q, J = q_upper_jacobian(np.array([[0.0, 0.0], [2.0, 0.0]]), [1, 0], 0.5, [1], [0])
        >>> bool(abs(q[1] - np.exp(-1.0)) < 1e-6 and abs(J[1, 0] + 0.5 * np.exp(-1.0)) < 1e-6)
        True
    """
    Ws, n = check_rates(W, sparse=True)
    x = check_x0(x0, n)
    dt = _check_dt(dt)
    er, ec = check_edges(rows, cols, n)
    if step is not None:
        step = _check_step(step)
    out_nodes = None if nodes is None else check_index(nodes, "nodes", n)
    cid = None if columns is None else _check_columns(columns, er.size)
    ncols = er.size if cid is None else (int(cid.max()) + 1 if cid.size else 0)
    q = np.where(x, 0.0, 1.0)
    if dt == 0.0 or x.all():
        return q, np.zeros((n if out_nodes is None else out_nodes.size, ncols))
    steps = _default_steps(Ws, x, dt) if step is None else max(1, int(math.ceil(dt / step - 1e-12)))
    if er.size == 0 or (out_nodes is not None and out_nodes.size == 0):
        qc = _q_only(Ws, x, dt, steps)
        if qc is not None:
            return qc, np.zeros((n if out_nodes is None else out_nodes.size, ncols))
    coo = Ws.tocoo()
    return _jacobian(n, coo.row, coo.col, coo.data, x, dt, steps, er, ec, out_nodes, cid)


def _q_only(Ws: sp.csr_matrix, x: np.ndarray, dt: float, steps: int) -> np.ndarray | None:
    """``q`` without the Jacobian by the compiled RK4 (:mod:`rhcast.comms._jit`), or None.

    The edges and rates are those :class:`_Propagator` integrates (every stored entry of
    ``Ws`` into an uninformed node, in CSR order), so ``q`` is the one ``run`` computes, bit
    for bit.
    """
    if not Ws.has_canonical_format:  # pragma: no cover - check_rates sorts; duplicates are rare
        return None
    coo = Ws.tocoo()
    keep = ~x[coo.row]
    return _compiled_q(Ws.shape[0], coo.row[keep], coo.col[keep], coo.data[keep], x, dt, steps)


def _compiled_q(n: int, r: np.ndarray, c: np.ndarray, w: np.ndarray, x: np.ndarray, dt: float,
                steps: int) -> np.ndarray | None:
    """``q = min(un, 1 - li)`` after ``steps`` compiled RK4 steps over ``dt`` on the edges
    ``c -> r`` with rates ``w`` (into uninformed nodes, CSR order), or None without kernels."""
    y = _jit.closure_rk4(Closure.initial(x.astype(np.float64)), n, r, c, w, dt / steps, steps)
    if y is None:
        return None
    yc = np.clip(y, 0.0, 1.0)
    q = np.zeros(n)
    unin = np.flatnonzero(~x)
    q[unin] = np.minimum(yc[2 * n + unin], 1.0 - yc[n + unin])
    return q


def q_upper_on_edges(n: int, rows: np.ndarray, cols: np.ndarray, w: np.ndarray, x: np.ndarray,
                     dt: float) -> np.ndarray | None:
    """``q`` of :func:`q_upper_jacobian` (no Jacobian, default step) from an edge list, or None.

    For callers that hold the rates as edges (the controller): ``rows``/``cols`` int64, sorted
    by ``(row, col)`` without repeats or self-loops, ``w >= 0`` float64, ``x`` boolean,
    ``dt >= 0``, all trusted (not validated). The result equals
    ``q_upper_jacobian(W, x, dt, [], [])[0]`` for the matrix ``W`` of these edges bit for bit:
    the same edges (non-zero rates into uninformed nodes, in CSR order), the same row sums for
    the step count (as scipy's ``csr_matrix.sum(axis=1)`` forms them: ``np.add.reduceat``) and
    the same RK4, all in one compiled call (``rmc_q_edges``). ``None`` when the compiled
    kernels are off or unavailable (use :func:`q_upper_jacobian`).
    """
    kern = _jit.kernel("rmc_q_edges")
    if kern is None:
        return None
    return kern(n, rows, cols, w, x, float(dt), DEFAULT_RATE_STEP, MIN_STEPS)


def q_upper_jacobian_on_edges(n: int, rows: np.ndarray, cols: np.ndarray, w: np.ndarray, x: np.ndarray,
                              dt: float, er: np.ndarray, ec: np.ndarray, *, nodes: np.ndarray | None = None,
                              columns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(q, J)`` of :func:`q_upper_jacobian` (default step) from an edge list, bit for bit.

    For callers that hold the rates as edges (the controller's Jacobian at every decision):
    no dense ``W``, no scipy matrix, no validation. ``rows``/``cols``/``w`` as in
    :func:`q_upper_on_edges` (int64 sorted by ``(row, col)``, float64 rates >= 0); ``er``/``ec``
    int64 decision edges (receiver, sender) without self-loops; ``nodes`` int64 node indices
    or None; ``columns`` non-negative int64 column ids (one per decision edge) or None;
    ``x`` boolean with at least one True, ``dt >= 0``. Equals
    ``q_upper_jacobian(W, x, dt, er, ec, nodes=nodes, columns=columns)`` for the matrix ``W``
    of these edges: the same stored entries (the non-zero rates, in CSR order), the same step
    count (the row sums of :func:`q_upper_on_edges`) and the same passes.
    """
    ncols = er.size if columns is None else (int(columns.max()) + 1 if columns.size else 0)
    nrows = n if nodes is None else nodes.size
    if dt == 0.0 or x.all():
        return np.where(x, 0.0, 1.0), np.zeros((nrows, ncols))
    stored = w != 0.0
    wr, wc, wv = rows[stored], cols[stored], w[stored]
    if er.size == 0 or nrows == 0:
        q = q_upper_on_edges(n, wr, wc, wv, x, dt)
        if q is not None:
            return q, np.zeros((nrows, ncols))
    return _jacobian(n, wr, wc, wv, x, dt, None, er, ec, nodes, columns)


def _jacobian(n: int, wr: np.ndarray, wc: np.ndarray, wv: np.ndarray, x: np.ndarray, dt: float,
              steps: int | None, er: np.ndarray, ec: np.ndarray, nodes: np.ndarray | None,
              columns: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``(q, J)`` for the matrix with the stored entries ``wv`` at ``(wr, wc)`` (CSR order):
    one call of the compiled ``rmc_jacobian`` (set-up and the three passes), or the numpy
    passes of :class:`_Propagator` (its twin) when the kernels are off. ``steps=None``: the
    default step count from these entries (:func:`_edge_steps`; the kernel counts them itself)."""
    kern = _jit.kernel("rmc_jacobian")
    if kern is None:
        if steps is None:
            into = ~x[wr]
            steps = _edge_steps(wr[into], wv[into], float(dt))
        return _Propagator.on_edges(n, wr, wc, wv, x, er, ec, columns).run(dt, steps, nodes)
    m = n - int(np.count_nonzero(x))
    pool = _workspace(5, (4 * m + 1) * max(er.size, 1))  # K <= er.size tangent columns
    return kern(n, np.asarray(wr, dtype=np.int64), np.asarray(wc, dtype=np.int64), wv, x, er, ec,
                _NO_COLUMNS if columns is None else columns, columns is not None, _COEF,
                np.arange(n) if nodes is None else nodes, float(dt), 0 if steps is None else int(steps), TIE_TOL,
                *pool, DEFAULT_RATE_STEP, MIN_STEPS)


def _edge_steps(r: np.ndarray, w: np.ndarray, dt: float) -> int:
    """:func:`default_steps` from the edges into uninformed nodes (receivers ``r`` sorted, rates
    ``w``): their receivers' totals as ``np.add.reduceat`` (scipy's row sums) forms them."""
    if r.size:
        starts = np.flatnonzero(np.concatenate(([True], r[1:] != r[:-1])))
        lam = float(np.add.reduceat(w, starts).max())
    else:
        lam = 0.0
    return max(MIN_STEPS, int(math.ceil(dt * lam / DEFAULT_RATE_STEP - 1e-12)))


# --------------------------------------------------------------------------------------
# input checks


def _check_dt(dt) -> float:
    return check_positive(dt, "dt", allow_zero=True)


def _check_step(step) -> float:
    return check_positive(step, "step")


def _check_columns(columns, E: int) -> np.ndarray:
    arr = np.asarray(columns)
    if arr.ndim != 1 or arr.size != E:
        raise InputError(f"columns must be a 1-D integer array with one entry per decision edge ({E}); "
                         f"got shape {arr.shape}")
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"columns must hold integer column ids; got dtype {arr.dtype}")
    if arr.min() < 0:
        raise InputError(f"columns must hold column ids >= 0; got minimum {arr.min()}")
    return arr.astype(np.int64)


def _default_steps(Ws: sp.csr_matrix, x: np.ndarray, dt: float) -> int:
    inrate = np.asarray(Ws.sum(axis=1)).ravel()[~x]
    lam = float(inrate.max()) if inrate.size else 0.0
    return max(MIN_STEPS, int(math.ceil(dt * lam / DEFAULT_RATE_STEP - 1e-12)))


# --------------------------------------------------------------------------------------
# forward-mode propagation

# Linear-part entry groups of the stage Jacobian, one entry per edge each (see _Propagator).
_A1, _A2, _A3, _B1, _B2, _BX, _C1, _C2, _D1, _D2 = range(10)
_COEF = np.array([-1.0, 1.0, 1.0, -1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0])


#: Largest total size (bytes) of the tangent work buffers kept between calls, per thread.
_WORKSPACE_CACHE_BYTES = 64 * 2**20
_WORKSPACE = threading.local()


def _workspace(count: int, size: int) -> list[np.ndarray]:
    """``count`` flat float arrays of at least ``size`` elements, reused between calls.

    Fresh ~MB arrays cost page faults on first touch, comparable to the arithmetic here, so
    small workspaces (up to :data:`_WORKSPACE_CACHE_BYTES`) are kept per thread.
    """
    if count * size * 8 > _WORKSPACE_CACHE_BYTES:
        return [np.empty(size) for _ in range(count)]
    bufs = getattr(_WORKSPACE, "bufs", None)
    if bufs is None or len(bufs) < count or bufs[0].size < size:
        bufs = [np.empty(size) for _ in range(count)]
        _WORKSPACE.bufs = bufs
    return bufs[:count]


@dataclass
class _Stage:
    """What the tangent of one right-hand-side evaluation needs (local tangent rows).

    Attributes:
        krow, kcol, data: active entries of the linear part ``sum_m w_m dg_m/dy`` (unscaled).
        dvals: direct part ``+-g_e`` at the ``4K`` entries ``_Propagator.dir_rows``.
        ta_n, ta_w, tb_n, tb_w: nodes whose inner ``min(1 - ui, un)`` (``max(1 - li, ln)``) is
            tied, and the total rate of the edges into each that use the inner value.
        ea, eb, ec, ed: edge-level ties of the ``a``, ``b``, ``c``, ``d`` terms (output row,
            operand rows, inner-branch and inner-tie flags, rate).
        clip_out, clip_lo, clip_hi: rows with a state outside [0, 1], at 0, at 1.
        any_nz: whether the input tangent can be nonzero at all (else only the direct part).
    """

    krow: np.ndarray
    kcol: np.ndarray
    data: np.ndarray
    dvals: np.ndarray
    ta_n: np.ndarray
    ta_w: np.ndarray
    tb_n: np.ndarray
    tb_w: np.ndarray
    ea: tuple
    eb: tuple
    ec: tuple
    ed: tuple
    clip_out: np.ndarray
    clip_lo: np.ndarray
    clip_hi: np.ndarray
    any_nz: bool


_NO_COLUMNS = np.zeros(0, dtype=np.int64)


def _setup_arrays(n: int, wr: np.ndarray, wc: np.ndarray, wv: np.ndarray, x: np.ndarray, er: np.ndarray,
                  ec: np.ndarray, columns: np.ndarray | None) -> tuple:
    """The index arrays of :class:`_Propagator` (numpy; the compiled ``rmc_setup`` is its twin).

    Returns ``(unin, m, r, c, w, K, out_src, dir_edge, lr, LIr, UNr, LNr, UIc, LIc, slot, nnz,
    pat_row, pat_col, wcoef, full_of_local, dir_rows, dir_cols, dir_repeats)``.
    """
    unin = np.flatnonzero(~x)
    m = unin.size
    D = 4 * m
    loc = np.full(n, -1, dtype=np.int64)
    loc[unin] = np.arange(m)

    # Edge set: positive rates of W and the decision edges, receivers uninformed only (a
    # term into an informed node is exactly 0). Sorted by (receiver, sender) like the CSR
    # order Closure uses, so the right-hand side sums in the same order.
    keys_w = wr * n + wc
    keys_d = er * n + ec
    keys = np.union1d(keys_w, keys_d)
    keys = keys[~x[keys // n]]
    r = keys // n
    c = keys % n
    w = np.zeros(keys.size)
    kw = ~x[wr]
    w[np.searchsorted(keys, keys_w[kw])] = wv[kw]

    if columns is None:
        # Decision columns: unique decision edges into uninformed nodes.
        ud, inv = np.unique(keys_d, return_inverse=True)
        live = ~x[ud // n]
        live_cols = np.flatnonzero(live)  # columns of ud that get a tangent
        K = live_cols.size
        # Output column e is tangent column out_src[e] (-1: edge into an informed node,
        # derivative 0).
        live_pos = np.full(ud.size, -1, dtype=np.int64)
        live_pos[live_cols] = np.arange(K)
        out_src = live_pos[inv.reshape(-1)]
        # one direct entry per tangent column: its edge
        dir_edge = np.searchsorted(keys, ud[live])
        dir_col = np.arange(K)
    else:
        # Shared columns: the tangent of column k is seeded with the sum of e_(r, c) over
        # the distinct rates W[r, c] listed with column k (a rate listed twice in one
        # column counts once), so a column has one direct entry per such rate.
        C = int(columns.max()) + 1 if columns.size else 0
        pk = np.unique(keys_d * max(C, 1) + columns)
        pkey, pcol = pk // max(C, 1), pk % max(C, 1)
        live = ~x[pkey // n]
        pkey, pcol = pkey[live], pcol[live]
        tcols = np.unique(pcol)  # column ids with a live entry get a tangent
        K = tcols.size
        out_src = np.full(C, -1, dtype=np.int64)
        out_src[tcols] = np.arange(K)
        dir_edge = np.searchsorted(keys, pkey)
        dir_col = np.searchsorted(tcols, pcol)

    lr = loc[r]
    lc = loc[c]
    cin = lc >= 0
    UIr, LIr, UNr, LNr = lr, m + lr, 2 * m + lr, 3 * m + lr
    UIc = np.where(cin, lc, D)
    LIc = np.where(cin, m + lc, D)

    # Fixed sparsity pattern of the stage Jacobian (linear part): 10 entry groups.
    grp_rows = [UIr, UIr, UIr, LIr, LIr, LIr, UNr, UNr, LNr, LNr]
    grp_cols = [UIr, UNr, UIc, LIr, LNr, LIc, UNr, LIc, LNr, UIc]
    key = np.concatenate(grp_rows) * (D + 1) + np.concatenate(grp_cols)
    uk, slot = np.unique(key, return_inverse=True)
    wcoef = _COEF[:, None] * w[None, :]  # (10, M)

    # Local tangent row -> index into the full stacked state [ui, li, un, ln].
    full_of_local = (np.arange(4)[:, None] * n + unin[None, :]).ravel()
    # Direct-part entries: the receiver's ui, li, un, ln rows of every column.
    de = dir_edge
    dir_rows = np.concatenate([UIr[de], LIr[de], UNr[de], LNr[de]])
    dir_cols = np.tile(dir_col, 4)
    # two edges of one column into the same receiver put two direct entries on one slot
    flat = dir_rows.astype(np.int64) * max(K, 1) + dir_cols
    dir_repeats = np.unique(flat).size < flat.size
    return (unin, m, r, c, w, K, out_src, dir_edge, lr, LIr, UNr, LNr, UIc, LIc, slot.reshape(-1), uk.size,
            uk // (D + 1), uk % (D + 1), wcoef, full_of_local, dir_rows, dir_cols, dir_repeats)


class _Propagator:
    """State and tangent of the RK4 map for one rate matrix, informed set and decision set.

    Tangent rows are local: row ``b * m + k`` is variable ``b`` (0 ui, 1 li, 2 un, 3 ln) of
    the ``k``-th uninformed node; row ``D = 4m`` stands for every informed node's variables
    (constant, so always 0). The computation has three passes:

    1. values (:meth:`_values`): the RK4 steps, recording per stage the active branches,
       the ties whose tangents can be nonzero (a boolean support of the tangent is
       propagated alongside) and the clip status;
    2. need (:meth:`_need`): a backward boolean sweep giving, per step, the tangent rows that
       can influence the requested outputs;
    3. tangent (:meth:`_tangent`): forward propagation of those rows over all ``K``
       decision columns.
    """

    def __init__(self, Ws: sp.csr_matrix, x: np.ndarray, er: np.ndarray, ec: np.ndarray,
                 columns: np.ndarray | None = None):
        coo = Ws.tocoo()
        self._build(Ws.shape[0], coo.row, coo.col, coo.data, x, er, ec, columns)

    @classmethod
    def on_edges(cls, n: int, wr: np.ndarray, wc: np.ndarray, wv: np.ndarray, x: np.ndarray, er: np.ndarray,
                 ec: np.ndarray, columns: np.ndarray | None = None) -> "_Propagator":
        """The propagator of the matrix whose stored entries are ``wv`` at ``(wr, wc)`` (CSR order)."""
        self = cls.__new__(cls)
        self._build(n, wr, wc, wv, x, er, ec, columns)
        return self

    def _build(self, n: int, wr: np.ndarray, wc: np.ndarray, wv: np.ndarray, x: np.ndarray, er: np.ndarray,
               ec: np.ndarray, columns: np.ndarray | None) -> None:
        self.n = n
        self.x = x
        out = _setup_arrays(n, np.asarray(wr, dtype=np.int64), np.asarray(wc, dtype=np.int64), wv, x, er, ec, columns)
        (self.unin, self.m, self.r, self.c, self.w, self.K, self.out_src, self.dir_edge, self.lr, self.LIr,
         self.UNr, self.LNr, self.UIc, self.LIc, self.slot, self.nnz, self.pat_row, self.pat_col, self.wcoef,
         self.full_of_local, self.dir_rows, self.dir_cols, self.dir_repeats) = out
        self.UIr = self.lr
        self.D = 4 * self.m
        self.M = self.r.size

    # ----------------------------------------------------------------------------------

    def run(self, dt: float, steps: int, out_nodes: np.ndarray | None
            ) -> tuple[np.ndarray, np.ndarray]:
        """``q`` for every node and ``J`` for the rows ``out_nodes`` (all nodes if None)."""
        n, m, D = self.n, self.m, self.D
        record = self.K > 0
        stages, y = self._values(dt, steps, record)
        yc = np.clip(y, 0.0, 1.0)
        q = np.zeros(n)
        un_f = yc[2 * n + self.unin]
        oml_f = 1.0 - yc[n + self.unin]
        q[self.unin] = np.minimum(un_f, oml_f)
        nodes = np.arange(n) if out_nodes is None else out_nodes
        J = np.zeros((nodes.size, self.out_src.size))
        loc = np.full(n, -1, dtype=np.int64)
        loc[self.unin] = np.arange(m)
        kn = loc[nodes]
        want = np.flatnonzero(kn >= 0)
        if record and want.size:
            kw = kn[want]
            need = np.zeros(D + 1, dtype=bool)
            need[2 * m + kw] = True
            need[m + kw] = True
            keep = self._need(stages, need)
            S, pos = self._tangent(stages, keep, dt / steps)
            # Final clip (directional) and min(un, 1 - li), ties by the smaller tangent.
            Sc = self._clip_tangent(self._clip_rows(y, np.ones(D + 1, dtype=bool)), S, pos, None)
            Tun = Sc[pos[2 * m + kw]]
            Tli = Sc[pos[m + kw]]
            Tli *= -1.0
            diff = oml_f[kw] - un_f[kw]
            use_li = np.flatnonzero(diff < -TIE_TOL)
            if use_li.size:
                Tun[use_li] = Tli[use_li]
            tie = np.abs(diff) <= TIE_TOL
            if tie.any():  # (in place: these arrays are large)
                np.minimum(Tun, Tli, out=Tun, where=tie[:, None])
            T = Tun
            src = self.out_src
            e_live = np.flatnonzero(src >= 0)
            if e_live.size == J.shape[1] and want.size == J.shape[0]:
                J[:] = T[:, src]
            else:
                J[np.ix_(want, e_live)] = T[:, src[e_live]]
        return q, J

    # ---------------------------------------------------------------- pass 1: values

    def _values(self, dt: float, steps: int, record: bool) -> tuple[list, np.ndarray]:
        """The RK4 steps (:func:`~rhcast.comms.moment_closure.rk4_step`, the map of
        ``moment_closure.solve(..., method="rk4")``), recording every stage if ``record``."""
        xf = self.x.astype(np.float64)
        y = Closure.initial(xf)
        hh = dt / steps
        stages = []
        if not record:
            f = lambda yy: self._stage(yy, None, False)[0]  # noqa: E731
            for _ in range(steps):
                y = rk4_step(f, y, hh)
            return stages, y
        nzS = np.zeros(self.D + 1, dtype=bool)
        for _ in range(steps):
            # each stage's tangent support is the step's plus that of the stage before it
            recs, supports = [], []

            def f(yy, recs=recs, supports=supports, base=nzS):
                k, s_, z = self._stage(yy, base | supports[-1] if supports else base, True)
                recs.append(s_)
                supports.append(z)
                return k

            y = rk4_step(f, y, hh)
            for z in supports:
                nzS = nzS | z
            stages.append(tuple(recs))
        return stages, y

    def _clip_rows(self, y: np.ndarray, nz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        yl = y[self.full_of_local]
        nzl = nz[: self.D]
        return (np.flatnonzero(((yl < -TIE_TOL) | (yl > 1.0 + TIE_TOL)) & nzl),
                np.flatnonzero((np.abs(yl) <= TIE_TOL) & nzl),
                np.flatnonzero((np.abs(yl - 1.0) <= TIE_TOL) & nzl))

    def _stage(self, y: np.ndarray, nz: np.ndarray, record: bool):
        """One right-hand-side evaluation ``f(y)``, the record its tangent needs, and the
        (conservative) support of that tangent given the support ``nz`` of the input's."""
        n, m, r, c, w, D = self.n, self.m, self.r, self.c, self.w, self.D
        yc = np.clip(y, 0.0, 1.0)
        un, ln = yc[2 * n : 3 * n], yc[3 * n :]

        # Values: the closure's one implementation of the right-hand side.
        T = edge_terms(yc, n, r, c)
        f = assemble_rhs(n, r, w, T)
        if not record:
            return f, None, None
        omu, oml, a_in, a3, ga, xb, gb, xc, gc, d1, gd = (T.omu, T.oml, T.a_in, T.a3, T.ga, T.xb, T.gb, T.xc,
                                                          T.gc, T.d1, T.gd)
        a1 = omu[r]
        a2 = un[r]
        b1 = oml[r]
        b2 = ln[r]
        d2 = a3

        clip_out, clip_lo, clip_hi = self._clip_rows(y, nz)
        if clip_out.size:
            nz = nz.copy()
            nz[clip_out] = False
        UIr, LIr, UNr, LNr, UIc, LIc, lr = self.UIr, self.LIr, self.UNr, self.LNr, self.UIc, self.LIc, self.lr
        nz_ui, nz_li, nz_un, nz_ln = nz[:m], nz[m : 2 * m], nz[2 * m : 3 * m], nz[3 * m : D]
        nzc_ui, nzc_li = nz[UIc], nz[LIc]
        # Inner min(1 - ui, un) and max(1 - li, ln) are per receiver node. A tie whose
        # operands may have nonzero tangents is taken as 1 - ui (1 - li) in the linear part
        # and corrected to the directional value per column (_stage_tangent).
        uni = self.unin
        ta_node = (np.abs(omu[uni] - un[uni]) <= TIE_TOL) & (nz_ui | nz_un)
        tb_node = (np.abs(oml[uni] - ln[uni]) <= TIE_TOL) & (nz_li | nz_ln)
        sel_a2 = (a2 < a1) & ~ta_node[lr]
        sel_b2 = (b2 > b1) & ~tb_node[lr]
        sel_a3 = a3 < a_in
        act_b = xb > 0.0
        act_c = xc > 0.0
        sel_d2 = d2 < d1
        a_not3 = ~sel_a3

        # Edge-level ties (outer min of a, the max(0, .) of b and c, the min of d) whose
        # operands may have nonzero tangents: differentiated directionally, per column.
        a_nz = np.where(sel_a2, nz_un[lr], nz_ui[lr]) | (ta_node[lr] & nz_un[lr])
        b_nz = np.where(sel_b2, nz_ln[lr], nz_li[lr]) | (tb_node[lr] & nz_ln[lr])
        ia = np.flatnonzero((np.abs(a3 - a_in) <= TIE_TOL) & (a_nz | nzc_ui))
        ib = np.flatnonzero((np.abs(xb) <= TIE_TOL) & (b_nz | nzc_li))
        ic = np.flatnonzero((np.abs(xc) <= TIE_TOL) & (nz_un[lr] | nzc_li))
        id_ = np.flatnonzero((np.abs(d1 - d2) <= TIE_TOL) & (nz_ln[lr] | nzc_ui))

        # Linear part: active-branch masks (10, M), times the signed rates.
        mask = np.empty((10, self.M))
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
        if ia.size:
            mask[_A1 : _A3 + 1, ia] = 0.0
        if ib.size:
            mask[_B1 : _BX + 1, ib] = 0.0
        if ic.size:
            mask[_C1 : _C2 + 1, ic] = 0.0
        if id_.size:
            mask[_D1 : _D2 + 1, id_] = 0.0
        mask *= self.wcoef
        data = np.bincount(self.slot, mask.ravel(), minlength=self.nnz)
        keep = np.flatnonzero(data)
        krow, kcol, data = self.pat_row[keep], self.pat_col[keep], data[keep]

        ta_n = np.flatnonzero(ta_node)
        tb_n = np.flatnonzero(tb_node)
        ta_w = -np.bincount(lr, mask[_A1], minlength=m)[ta_n]  # mask[_A1] holds -w
        tb_w = -np.bincount(lr, mask[_B1], minlength=m)[tb_n]
        ea = (UIr[ia], UNr[ia], UIc[ia], sel_a2[ia], ta_node[lr[ia]], w[ia])
        eb = (LIr[ib], LNr[ib], LIc[ib], sel_b2[ib], tb_node[lr[ib]], w[ib])
        ec = (UNr[ic], LIc[ic], w[ic])
        ed = (LNr[id_], UIc[id_], w[id_])

        de = self.dir_edge
        dvals = np.concatenate([ga[de], gb[de], -gc[de], -gd[de]])

        # Support of the tangent of f.
        nzK = np.zeros(D + 1, dtype=bool)
        nzK[krow[nz[kcol]]] = True
        nzK[self.dir_rows[dvals != 0.0]] = True
        nzK[ta_n] = True
        nzK[m + tb_n] = True
        nzK[ea[0]] = True
        nzK[eb[0]] = True
        nzK[ec[0]] = True
        nzK[ed[0]] = True
        nzK[D] = False
        rec = _Stage(krow, kcol, data, dvals, ta_n, ta_w, tb_n, tb_w, ea, eb, ec, ed,
                     clip_out, clip_lo, clip_hi, bool(nz.any()))
        return f, rec, nzK

    # ---------------------------------------------------------------- pass 2: need

    def _dep(self, st: _Stage, need: np.ndarray) -> np.ndarray:
        """Rows of a stage input that the tangent rows ``need`` of its output depend on."""
        m, D = self.m, self.D
        out = np.zeros(D + 1, dtype=bool)
        out[st.kcol[need[st.krow]]] = True
        # Inner ties: both operands (ui and un, li and ln rows of the node).
        k = st.ta_n[need[st.ta_n]]
        out[k] = True
        out[2 * m + k] = True
        k = st.tb_n[need[m + st.tb_n]]
        out[m + k] = True
        out[3 * m + k] = True
        # Edge ties: the inner operand(s) that can be selected, and the sender's row.
        for rows, r2, r3, sel2, ntie, _ in (st.ea, st.eb):
            sel = need[rows]
            out[rows[sel & (~sel2 | ntie)]] = True
            out[r2[sel & (sel2 | ntie)]] = True
            out[r3[sel]] = True
        for rows, r2 in (st.ec[:2], st.ed[:2]):
            sel = need[rows]
            out[rows[sel]] = True
            out[r2[sel]] = True
        out[D] = False
        return out

    def _need(self, stages: list, need_final: np.ndarray) -> list:
        """Per step, the tangent rows that can influence the rows ``need_final`` at the end."""
        N = need_final.copy()
        keep = [None] * len(stages)
        for k in range(len(stages) - 1, -1, -1):
            s1, s2, s3, s4 = stages[k]
            in4 = self._dep(s4, N)
            in3 = self._dep(s3, N | in4)
            in2 = self._dep(s2, N | in3)
            in1 = self._dep(s1, N | in2)
            N = N | in1 | in2 | in3 | in4
            keep[k] = N
        return keep

    # ---------------------------------------------------------------- pass 3: tangent

    def _tangent(self, stages: list, keep: list, hh: float) -> tuple[np.ndarray, np.ndarray]:
        """Forward tangent over all steps; returns ``S`` on the last row set and its ``pos``."""
        D, K = self.D, self.K
        rows0 = int(keep[0][:D].sum()) + 1
        pool = _workspace(5, rows0 * K)  # S, S_alt, stage input, accumulator, stage output
        S = None
        pos_prev = None
        for k, (s1, s2, s3, s4) in enumerate(stages):
            idx = np.flatnonzero(keep[k][:D])
            dummy = idx.size
            pos = np.full(D + 1, dummy, dtype=np.int32)
            pos[idx] = np.arange(dummy, dtype=np.int32)
            # Direct-part entries on the kept rows (flat indices into a stage output).
            pd = pos[self.dir_rows]
            dsel = np.flatnonzero(pd != dummy)
            direct = (dsel, pd[dsel].astype(np.int64) * K + self.dir_cols[dsel], self.dir_repeats)
            size = (dummy + 1) * K
            if S is None:
                S = pool[0][:size].reshape(dummy + 1, K)
                S.fill(0.0)
            elif dummy + 1 != S.shape[0]:  # rows only ever drop out
                S_new = pool[1][:size].reshape(dummy + 1, K)
                np.take(S, np.append(pos_prev[idx], pos_prev[D]), axis=0, out=S_new)
                pool[0], pool[1] = pool[1], pool[0]
                S = S_new
            S_alt, buf, acc, P = (b[:size].reshape(dummy + 1, K) for b in pool[1:])
            pos_prev = pos
            # Stage i gives P_i = c_i K_i (c = h/2, h/2, h, h/6): stage inputs are S + P_i and
            # S_next = S + (P1 + 2 P2 + P3) / 3 + P4.
            self._stage_tangent(s1, S, pos, direct, hh / 2, acc, S_alt)
            np.add(S, acc, out=buf)
            self._stage_tangent(s2, buf, pos, direct, hh / 2, P, buf)
            acc += P
            acc += P
            np.add(S, P, out=buf)
            self._stage_tangent(s3, buf, pos, direct, hh, P, buf)
            acc += P
            np.add(S, P, out=buf)
            self._stage_tangent(s4, buf, pos, direct, hh / 6, P, buf)
            acc *= 1.0 / 3.0
            acc += P
            S += acc
        return S, pos_prev  # S is a workspace view: use it before the next call

    @staticmethod
    def _clip_tangent(clip: tuple, S: np.ndarray, pos: np.ndarray, scratch: np.ndarray | None) -> np.ndarray:
        """Directional derivative of ``clip(y, 0, 1)`` applied to the tangent rows, given the
        rows ``clip = (out, lo, hi)`` with a state outside [0, 1], at 0 and at 1.

        ``S`` is left alone if ``scratch`` is given (the result is written there when rows
        change), else it is modified in place; the result is returned either way.
        """
        dummy = S.shape[0] - 1
        out = pos[clip[0]]
        out = out[out != dummy]
        lo = pos[clip[1]]
        lo = lo[lo != dummy]
        if lo.size:
            lo = lo[(S[lo] < 0.0).any(axis=1)]  # only tangents pointing out need a change
        hi = pos[clip[2]]
        hi = hi[hi != dummy]
        if hi.size:
            hi = hi[(S[hi] > 0.0).any(axis=1)]
        if out.size or lo.size or hi.size:
            if scratch is not None and scratch is not S:
                np.copyto(scratch, S)
                S = scratch
            S[out] = 0.0
            if lo.size:
                S[lo] = np.maximum(S[lo], 0.0)
            if hi.size:
                S[hi] = np.minimum(S[hi], 0.0)
        return S

    def _stage_tangent(self, st: _Stage, Sin: np.ndarray, pos: np.ndarray, direct: tuple,
                       scale: float, Kt: np.ndarray, scratch: np.ndarray) -> None:
        """Write ``scale`` times the tangent of one right-hand-side evaluation into ``Kt``.

        ``Sin`` is the tangent of the stage input on the kept rows (``pos`` maps a local row
        to its position, dropped rows to the zero row at the end); ``direct`` holds the kept
        direct-part entries; ``scratch`` (which may be ``Sin`` itself) receives the clipped
        input when that differs.
        """
        m = self.m
        dummy = Sin.shape[0] - 1
        Sc = self._clip_tangent((st.clip_out, st.clip_lo, st.clip_hi), Sin, pos, scratch)

        # Linear part on the kept rows (an entry from a kept row to a dropped one only feeds
        # rows nothing needed depends on, see _need).
        if not st.any_nz:  # zero input tangent (the first stage): only the direct part
            Kt.fill(0.0)
            self._add_direct(st, direct, scale, Kt)
            return
        pr, pc = pos[st.krow], pos[st.kcol]
        sel = np.flatnonzero((pr != dummy) & (pc != dummy))
        indptr = np.zeros(dummy + 2, dtype=np.int32)
        np.cumsum(np.bincount(pr[sel], minlength=dummy + 1), out=indptr[1:])
        spmm_into(indptr, pc[sel], st.data[sel] * scale, Sc.shape[0], Sc, Kt)

        # Inner ties at a node: the linear part used 1 - ui (1 - li); the directional value is
        # min(-S_ui, S_un) = -S_ui + min(0, S_un + S_ui) (resp. -S_li + max(0, S_ln + S_li)),
        # shared by every edge into the node whose term uses the inner value.
        if st.ta_n.size:
            pu, pn = pos[st.ta_n], pos[2 * m + st.ta_n]
            ok = pu != dummy
            if ok.any():
                corr = Sc[pn[ok]] + Sc[pu[ok]]
                np.minimum(corr, 0.0, out=corr)
                corr *= (st.ta_w[ok] * scale)[:, None]
                Kt[pu[ok]] += corr
        if st.tb_n.size:
            pl, pn = pos[m + st.tb_n], pos[3 * m + st.tb_n]
            ok = pl != dummy
            if ok.any():
                corr = Sc[pn[ok]] + Sc[pl[ok]]
                np.maximum(corr, 0.0, out=corr)
                corr *= (st.tb_w[ok] * scale)[:, None]
                Kt[pl[ok]] += corr

        # Edge-level ties: elementwise min/max of the branch tangents (right derivative).
        rows, r2, r3, sel2, ntie, w = st.ea
        if rows.size:
            o = pos[rows]
            ok = o != dummy
            if ok.any():
                T1, T2 = -Sc[o[ok]], Sc[pos[r2[ok]]]
                tin = np.where(sel2[ok, None], T2, T1)
                tin = np.where(ntie[ok, None], np.minimum(T1, T2), tin)
                ta = np.minimum(tin, Sc[pos[r3[ok]]])
                ta *= (w[ok] * scale)[:, None]
                np.add.at(Kt, o[ok], ta)
        rows, r2, r3, sel2, ntie, w = st.eb
        if rows.size:
            o = pos[rows]
            ok = o != dummy
            if ok.any():
                T1, T2 = -Sc[o[ok]], Sc[pos[r2[ok]]]
                tin = np.where(sel2[ok, None], T2, T1)
                tin = np.where(ntie[ok, None], np.maximum(T1, T2), tin)
                tb = np.maximum(tin + Sc[pos[r3[ok]]], 0.0)
                tb *= (w[ok] * scale)[:, None]
                np.add.at(Kt, o[ok], tb)
        rows, r2, w = st.ec
        if rows.size:
            o = pos[rows]
            ok = o != dummy
            if ok.any():
                tc = np.maximum(Sc[o[ok]] + Sc[pos[r2[ok]]], 0.0)
                tc *= (-w[ok] * scale)[:, None]
                np.add.at(Kt, o[ok], tc)
        rows, r2, w = st.ed
        if rows.size:
            o = pos[rows]
            ok = o != dummy
            if ok.any():
                td = np.minimum(Sc[o[ok]], Sc[pos[r2[ok]]])
                td *= (-w[ok] * scale)[:, None]
                np.add.at(Kt, o[ok], td)

        self._add_direct(st, direct, scale, Kt)

    @staticmethod
    def _add_direct(st: _Stage, direct: tuple, scale: float, Kt: np.ndarray) -> None:
        """Direct part d(w_e g_e)/d w_e = g_e at the receiver's four rows of e's column."""
        dsel, flat, repeats = direct
        if repeats:  # in entry order, as the compiled kernel adds them
            np.add.at(Kt.reshape(-1), flat, st.dvals[dsel] * scale)
        else:
            Kt.reshape(-1)[flat] += st.dvals[dsel] * scale  # distinct entries
