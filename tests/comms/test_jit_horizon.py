"""The rmc Jacobian's whole-horizon kernels compute the numpy passes bit for bit.

``rmc_jacobian`` (the set-up and the values, need and tangent passes over the whole
horizon in one compiled call), ``rmc_q_edges`` (``q`` from an edge list) and the per-stage
record they are built from, each against its numpy twin in ``comms/closure_sensitivity.py``
run with the kernels off. Equality is of the bits (signed zeros included), on inputs with
the ties, kinks and clip cases the tie rule exists for. The controller's side (its live
columns and rows, whole decisions) is in ``tests/control/test_jit_controller.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rhcast.comms import _jit
from rhcast.comms import closure_sensitivity as cs
from rhcast.comms._validate import check_rates
from rhcast.comms.closure_sensitivity import q_upper_jacobian, q_upper_jacobian_on_edges, q_upper_on_edges
from tests.conftest import assert_same_bits as _same_bits
from tests.conftest import on_numpy_path as _numpy
from tests.conftest import random_rates, run_in_fresh_process

pytestmark = pytest.mark.skipif(not _jit.jit_available(), reason="needs the compiled kernels")


@pytest.fixture(autouse=True)
def _kernels_on(kernels_on):
    """Every test here starts with the kernels on (``kernels_on`` in tests/conftest.py)."""


def _symmetric_case(rng, n, p, zero_frac):
    """A link-budget-like decision set: both directions of every pair of a symmetric
    pattern, rates equal per pair, a fraction of pairs at rate 0 (ties downstream)."""
    A = np.triu(rng.random((n, n)) < p, 1)
    A = A | A.T
    rows, cols = np.nonzero(A)
    W = np.zeros((n, n))
    rate = rng.uniform(0.05, 2.0, size=(n, n))
    rate = np.triu(rate, 1) + np.triu(rate, 1).T
    rate[rng.random((n, n)) < zero_frac] = 0.0
    rate = np.minimum(rate, rate.T)
    W[rows, cols] = rate[rows, cols]
    index = {(int(i), int(j)): e for e, (i, j) in enumerate(zip(rows, cols))}
    pair = np.array([index[(int(j), int(i))] for i, j in zip(rows, cols)], dtype=np.int64)
    return W, rows.astype(np.int64), cols.astype(np.int64), pair


def _cases(seed: int, trials: int):
    """``(W, x0, dt, rows, cols, kwargs)`` of every family the kernels must reproduce."""
    rng = np.random.default_rng(seed)
    for trial in range(trials):
        family = trial % 6
        n = int(rng.integers(2, 22))
        x0 = np.zeros(n, dtype=int)
        x0[rng.choice(n, int(rng.integers(1, max(2, n // 3))), replace=False)] = 1
        dt = float(rng.uniform(0.1, 2.0))
        kwargs = {}
        if family in (0, 1):
            # decision edges at rate 0 (unreached nodes sit at their initial values: ties in
            # every term downstream), decision edges into and out of informed nodes
            W = random_rates(rng, n, rng.uniform(0.1, 0.5))
            A = (rng.random((n, n)) < 0.3) | (W > 0)
            np.fill_diagonal(A, False)
            rows, cols = np.nonzero(A)
            if family == 1:
                kwargs["nodes"] = rng.choice(n, size=int(rng.integers(0, n + 1)), replace=False)
        elif family == 2:
            # a tree from node 0 (the closure is exact on it: 1 - ui = un and 1 - li = ln
            # tie all along), only part of its edges decided
            W = np.zeros((n, n))
            for i in range(1, n):
                W[i, int(rng.integers(0, i))] = rng.uniform(0.2, 2.0)
            x0[:] = 0
            x0[0] = 1
            rows, cols = np.nonzero(W)
            keep = rng.random(rows.size) < 0.7
            rows, cols = rows[keep], cols[keep]
        elif family == 3:
            # pair columns (one column per link pair, on the pair's first edge), as the
            # controller's link budgets ask for, and a subset of rows
            W, rows, cols, pair = _symmetric_case(rng, n, rng.uniform(0.2, 0.6), 0.3)
            live = rng.random(rows.size) < 0.8
            e = np.flatnonzero(live)
            rows, cols = rows[e], cols[e]
            kwargs["columns"] = np.minimum(e, pair[e])
            kwargs["nodes"] = np.flatnonzero(rng.random(n) < 0.7)
        elif family == 4:
            # arbitrary shared columns: repeated ids, ids no edge uses, a rate listed twice
            W = random_rates(rng, n, rng.uniform(0.2, 0.6))
            rows, cols = np.nonzero(W > 0)
            if rows.size:
                dup = rng.integers(0, rows.size, size=max(1, rows.size // 4))
                rows, cols = np.concatenate([rows, rows[dup]]), np.concatenate([cols, cols[dup]])
            kwargs["columns"] = rng.integers(0, max(1, rows.size // 2) + 3, size=rows.size)
        else:
            # large rates over a coarse step: RK4 overshoots out of [0, 1] (the clip cases)
            W = random_rates(rng, n, rng.uniform(0.2, 0.6), scale=30.0)
            rows, cols = np.nonzero(W > 0)
            kwargs["step"] = dt / int(rng.integers(1, 4))
        yield W, x0, dt, rows.astype(np.int64), cols.astype(np.int64), kwargs


@pytest.mark.parametrize("seed", range(4))
def test_whole_horizon_jacobian_equals_the_numpy_passes_bit_for_bit(seed):
    for W, x0, dt, rows, cols, kwargs in _cases(200 + seed, 30):
        q1, J1 = q_upper_jacobian(W, x0, dt, rows, cols, **kwargs)
        q0, J0 = _numpy(q_upper_jacobian, W, x0, dt, rows, cols, **kwargs)
        _same_bits(q1, q0)
        _same_bits(J1, J0)


def test_no_live_column_and_no_decision_edge():
    # every decision edge into an informed node (no tangent column), and none at all
    rng = np.random.default_rng(3)
    W = random_rates(rng, 8, 0.5)
    x0 = np.array([1, 1, 0, 0, 1, 0, 0, 0])
    rows = np.array([0, 1, 4], dtype=np.int64)
    cols = np.array([2, 3, 5], dtype=np.int64)
    none = np.zeros(0, dtype=np.int64)
    for r, c, kw in ((rows, cols, {}), (rows, cols, {"columns": np.array([2, 0, 2])}), (none, none, {}),
                     (none, none, {"nodes": none})):
        q1, J1 = q_upper_jacobian(W, x0, 0.7, r, c, **kw)
        q0, J0 = _numpy(q_upper_jacobian, W, x0, 0.7, r, c, **kw)
        _same_bits(q1, q0)
        _same_bits(J1, J0)
        assert not J1.any()


def _edges_of(W):
    rows, cols = np.nonzero(np.ones_like(W, dtype=bool) & ~np.eye(W.shape[0], dtype=bool))
    return rows.astype(np.int64), cols.astype(np.int64), W[rows, cols]


@pytest.mark.parametrize("seed", range(2))
def test_the_edge_list_form_equals_the_matrix_form(seed):
    # every pair listed (most at rate 0), as the controller lists its superset: the same
    # (q, J) as through the matrix, with the kernels on and off
    for W, x0, dt, rows, cols, kwargs in _cases(300 + seed, 24):
        if "step" in kwargs:
            continue
        kw = {k: np.asarray(v, dtype=np.int64) for k, v in kwargs.items()}
        x = x0.astype(bool)
        er, ec, w = _edges_of(W)
        ref = _numpy(q_upper_jacobian, W, x0, dt, rows, cols, **kwargs)
        for on in (True, False):
            _jit.use_jit(on)
            try:
                got = q_upper_jacobian_on_edges(W.shape[0], er, ec, w, x, dt, rows, cols, **kw)
            finally:
                _jit.use_jit(True)
            _same_bits(got[0], ref[0])
            _same_bits(got[1], ref[1])


def test_the_edge_list_form_at_the_ends():
    # dt = 0 and everyone informed return the initial q and a zero Jacobian of the asked shape
    er, ec, w = _edges_of(np.full((3, 3), 0.5))
    x = np.array([True, False, False])
    q, J = q_upper_jacobian_on_edges(3, er, ec, w, x, 0.0, er[:2], ec[:2], nodes=np.array([2]))
    np.testing.assert_array_equal(q, [0.0, 1.0, 1.0])
    assert J.shape == (1, 2) and not J.any()
    q, J = q_upper_jacobian_on_edges(3, er, ec, w, np.ones(3, dtype=bool), 1.0, er, ec, columns=np.array([4] * 6))
    np.testing.assert_array_equal(q, np.zeros(3))
    assert J.shape == (3, 5) and not J.any()


@pytest.mark.parametrize("seed", range(3))
def test_q_on_edges_equals_the_numpy_q(seed):
    # q from an edge list (some listed at rate 0, informed receivers) against the numpy
    # passes through the matrix; receivers with many in-edges make the step count's sums
    # numpy's pairwise sums
    rng = np.random.default_rng(400 + seed)
    none = np.zeros(0, dtype=np.int64)
    for trial in range(25):
        n = int(rng.integers(1, 30))
        p = 0.9 if trial % 5 == 0 else rng.uniform(0.05, 0.6)
        W = random_rates(rng, n, p, scale=float(rng.uniform(0.1, 10.0)))
        A = (rng.random((n, n)) < 0.2) | (W > 0)
        np.fill_diagonal(A, False)
        rows, cols = (a.astype(np.int64) for a in np.nonzero(A))
        x = rng.random(n) < 0.3
        x[rng.integers(n)] = True
        dt = [0.0, 0.05, 1.0, 3.0, 0.7][trial % 5]
        expected = _numpy(q_upper_jacobian, W, x.astype(int), dt, none, none)[0]
        got = q_upper_on_edges(n, rows, cols, W[rows, cols], x, dt)
        _same_bits(got, expected)
    assert _numpy(q_upper_on_edges, 2, np.array([1]), np.array([0]), np.ones(1), np.array([True, False]), 1.0) is None


def _reduceat_steps(r, w, dt):
    starts = np.flatnonzero(np.concatenate(([True], r[1:] != r[:-1])))
    lam = float(np.add.reduceat(w, starts).max())
    return max(cs.MIN_STEPS, int(math.ceil(dt * lam / cs.DEFAULT_RATE_STEP - 1e-12))), lam


def test_step_count_sums_a_receiver_as_reduceat():
    # the compiled step count adds a receiver's rates as np.add.reduceat (scipy's row sums)
    # does: horizons put dt * lam / 0.1 at a step boundary, where another order of the sum
    # (sequential, or numpy's pairwise sum of the whole segment) would round to the other side
    from rhcast.comms import _jit_kernels as K

    rng = np.random.default_rng(9)
    flips = 0
    for trial in range(400):
        size = int(rng.choice([3, 5, 9, 17, 40, 130, 300]))
        w = rng.uniform(0.0, 1.0, size) * 10.0 ** rng.uniform(-3, 1, size)
        r = np.zeros(size, dtype=np.int64)
        _, lam = _reduceat_steps(r, w, 1.0)
        others = [sum(w.tolist()), float(np.sum(w))]
        N = int(rng.integers(5, 60))
        dt = cs.DEFAULT_RATE_STEP * (N + 1e-12) / lam
        for _ in range(8):  # walk dt to the boundary of the reference's step count
            ref, _ = _reduceat_steps(r, w, dt)
            if any(max(cs.MIN_STEPS, int(math.ceil(dt * o / cs.DEFAULT_RATE_STEP - 1e-12))) != ref for o in others):
                flips += 1
                break
            dt = float(np.nextafter(dt, 0.0 if ref > N else np.inf))
        ref, _ = _reduceat_steps(r, w, dt)
        assert K._jf_steps(r, w, dt, cs.DEFAULT_RATE_STEP, cs.MIN_STEPS) == ref
        assert cs._edge_steps(r, w, dt) == ref
    assert flips > 10  # the boundary cases were met


def _propagator_inputs(W, x0, rows, cols, columns):
    Ws, n = check_rates(W, sparse=True)
    coo = Ws.tocoo()
    cid = None if columns is None else np.asarray(columns, dtype=np.int64)
    return (n, coo.row.astype(np.int64), coo.col.astype(np.int64), coo.data, np.asarray(x0, dtype=bool),
            np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64), cid)


def test_setup_kernel_equals_the_numpy_setup():
    from rhcast.comms import _jit_kernels as K

    names = ("unin", "m", "r", "c", "w", "K", "out_src", "dir_edge", "lr", "LIr", "UNr", "LNr", "UIc", "LIc",
             "slot", "nnz", "pat_row", "pat_col", "wcoef", "full_of_local", "dir_rows", "dir_cols")
    for W, x0, dt, rows, cols, kwargs in _cases(500, 36):
        for columns in (None, kwargs.get("columns", np.arange(rows.size) // 2)):
            n, wr, wc, wv, x, er, ec, cid = _propagator_inputs(W, x0, rows, cols, columns)
            got = K.rmc_setup(n, wr, wc, wv, x, er, ec, cs._NO_COLUMNS if cid is None else cid, cid is not None,
                              cs._COEF)
            ref = cs._setup_arrays(n, wr, wc, wv, x, er, ec, cid)
            for name, a, b in zip(names, got, ref):
                a, b = np.asarray(a), np.asarray(b)
                assert a.dtype.kind == b.dtype.kind, name
                np.testing.assert_array_equal(a, b, err_msg=name)


def _unpack(rec):
    """A packed stage record as the numpy record's fields (the layout of ``_offsets``)."""
    ints, floats, bools, counts, any_nz = rec
    nkeep, nta, ntb, na, nb, nc, nd, no, nl, nh, K = (int(v) for v in counts)
    it = iter(np.split(ints, np.cumsum([nkeep, nkeep, nta, ntb, na, na, na, nb, nb, nb, nc, nc, nd, nd, no, nl])))
    ft = iter(np.split(floats, np.cumsum([nkeep, 4 * K, nta, ntb, na, nb, nc])))
    bt = iter(np.split(bools, np.cumsum([na, na, nb])))
    krow, kcol, ta_n, tb_n = next(it), next(it), next(it), next(it)
    ea_i = (next(it), next(it), next(it))
    eb_i = (next(it), next(it), next(it))
    ec_i = (next(it), next(it))
    ed_i = (next(it), next(it))
    clip = (next(it), next(it), next(it))
    data, dvals, ta_w, tb_w, ea_w, eb_w, ec_w, ed_w = (next(ft) for _ in range(8))
    ea_b, eb_b = (next(bt), next(bt)), (next(bt), next(bt))
    return dict(krow=krow, kcol=kcol, data=data, dvals=dvals, ta_n=ta_n, ta_w=ta_w, tb_n=tb_n, tb_w=tb_w,
                ea=(*ea_i, *ea_b, ea_w), eb=(*eb_i, *eb_b, eb_w), ec=(*ec_i, ec_w), ed=(*ed_i, ed_w),
                clip_out=clip[0], clip_lo=clip[1], clip_hi=clip[2], any_nz=bool(any_nz))


@pytest.mark.parametrize("seed", range(3))
def test_a_recorded_stage_equals_the_numpy_stage(seed):
    # the compiled stage (values, branch record, ties, clip rows, tangent support) against
    # the numpy stage, on states with ties: unreached nodes at their initial values,
    # 1 - ui = un, values on the clip boundaries and outside [0, 1]
    rng = np.random.default_rng(600 + seed)
    for W, x0, dt, rows, cols, kwargs in _cases(700 + seed, 24):
        n, wr, wc, wv, x, er, ec, cid = _propagator_inputs(W, x0, rows, cols, kwargs.get("columns"))
        P = cs._Propagator.on_edges(n, wr, wc, wv, x, er, ec, cid)
        if P.M == 0:
            continue
        kern = _jit.kernel("stage_record")
        for _ in range(4):
            y = rng.uniform(-0.05, 1.05, 4 * n)
            unin = np.flatnonzero(~x)
            pick = rng.random(unin.size)
            at0 = unin[pick < 0.3]  # unreached: ui = li = 0, un = ln = 1
            y[at0], y[n + at0], y[2 * n + at0], y[3 * n + at0] = 0.0, 0.0, 1.0, 1.0
            ex = unin[(pick >= 0.3) & (pick < 0.5)]  # locally exact: 1 - ui = un, 1 - li = ln
            y[2 * n + ex], y[3 * n + ex] = 1.0 - y[ex], 1.0 - y[n + ex]
            edge = rng.random(4 * n) < 0.05  # within the tie tolerance of 0 or 1
            y[edge] = rng.choice([0.0, 1.0, 3e-14, 1.0 - 3e-14], size=int(edge.sum()))
            inf = np.flatnonzero(x)
            y[inf], y[n + inf], y[2 * n + inf], y[3 * n + inf] = 1.0, 1.0, 0.0, 0.0
            nz = rng.random(P.D + 1) < rng.choice([0.0, 0.5, 1.0])
            nz[P.D] = False
            f0, st, z0 = P._stage(y, nz, True)
            f1 = np.empty(4 * n)
            out = kern(y, nz, n, P.m, P.r, P.c, P.w, P.lr, P.UIr, P.LIr, P.UNr, P.LNr, P.UIc, P.LIc, P.unin,
                       P.full_of_local, P.slot, P.nnz, P.pat_row, P.pat_col, P.wcoef, P.dir_edge, P.dir_rows,
                       cs.TIE_TOL, f1)
            _same_bits(f1, f0)
            np.testing.assert_array_equal(out[5], z0)
            got = _unpack(out[:5])
            for name, value in got.items():
                ref = getattr(st, name)
                if isinstance(value, tuple):
                    for a, b in zip(value, ref):
                        np.testing.assert_array_equal(a, b, err_msg=name)
                        if np.asarray(b).dtype.kind == "f":
                            _same_bits(a, b)
                elif name == "any_nz":
                    assert value == ref
                else:
                    np.testing.assert_array_equal(value, ref, err_msg=name)
                    if np.asarray(ref).dtype.kind == "f":
                        _same_bits(value, ref)


def test_work_arrays_too_small_are_replaced():
    # the tangent's work arrays come from the caller; short ones are not written past
    kern = _jit.kernel("rmc_jacobian")
    for W, x0, dt, rows, cols, kwargs in _cases(800, 12):
        n, wr, wc, wv, x, er, ec, cid = _propagator_inputs(W, x0, rows, cols, kwargs.get("columns"))
        nodes = np.asarray(kwargs.get("nodes", np.arange(n)), dtype=np.int64)
        steps = cs._default_steps(check_rates(W, sparse=True)[0], x, dt) if "step" not in kwargs else 3
        args = (n, wr, wc, wv, x, er, ec, cs._NO_COLUMNS if cid is None else cid, cid is not None, cs._COEF, nodes,
                dt, steps, cs.TIE_TOL)
        m = int((~x).sum())
        big = [np.full((4 * m + 1) * max(er.size, 1), np.nan) for _ in range(5)]
        small = [np.full(1, np.nan) for _ in range(5)]
        q0, J0 = kern(*args, *big, cs.DEFAULT_RATE_STEP, cs.MIN_STEPS)
        q1, J1 = kern(*args, *small, cs.DEFAULT_RATE_STEP, cs.MIN_STEPS)
        _same_bits(q1, q0)
        _same_bits(J1, J0)
        assert all(np.isnan(s).all() for s in small)


def test_after_the_other_sorting_kernels_in_a_fresh_process():
    # numba's cached sorts of np.sort and np.argsort clashed once both were loaded in one
    # process (the set-up's keys came out wrong after transmit_edges had run): the set-up
    # sorts with its own merge sort, and a fresh process that ran the link layer's
    # transmissions first still gets the numpy numbers
    code = (
        "import numpy as np\n"
        "from rhcast.comms import _jit\n"
        "from rhcast.comms.channel import transmit\n"
        "from rhcast.comms.closure_sensitivity import q_upper_jacobian\n"
        "transmit([True, False, False], [[0, 1], [1, 2]], [1e3, 2.0], 1.0, rng=0)\n"
        "rng = np.random.default_rng(0)\n"
        "ok = True\n"
        "for _ in range(10):\n"
        "    n = int(rng.integers(5, 30))\n"
        "    W = (rng.random((n, n)) < 0.3) * rng.uniform(0.1, 2.0, (n, n))\n"
        "    np.fill_diagonal(W, 0.0)\n"
        "    x = np.zeros(n, dtype=int)\n"
        "    x[rng.integers(n)] = 1\n"
        "    r, c = np.nonzero(W)\n"
        "    a = q_upper_jacobian(W, x, 0.5, r, c, columns=np.arange(r.size) // 2)\n"
        "    _jit.use_jit(False)\n"
        "    b = q_upper_jacobian(W, x, 0.5, r, c, columns=np.arange(r.size) // 2)\n"
        "    _jit.use_jit(True)\n"
        "    ok = ok and all(np.array_equal(u.view(np.int64), v.view(np.int64)) for u, v in zip(a, b))\n"
        "print(_jit.jit_active(), ok)\n"
    )
    assert run_in_fresh_process(code) == ["True", "True"]
