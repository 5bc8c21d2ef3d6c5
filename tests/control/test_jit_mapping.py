"""The mapping's compiled kernels against their numpy twins, bit for bit, and the sparse
separation-target solve against an independent dense solve of the same Newton system.

Every kernel here has a numpy (or plain Python) twin in ``control/mapping.py`` that performs
the same floating-point operations in the same order; ``_jit.use_jit(False)`` runs the twin.
The dense Newton solve calls numpy's own LAPACK ``dgesv`` and CBLAS ``ddot`` from the
compiled loop, so those bindings are checked against ``np.linalg.solve`` and ``@`` first.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from rhcast.comms import _jit
from rhcast.control import mapping as M
from rhcast.control.mapping import FormationMapping, coverage_fraction, formation_objective, formation_targets
from tests.conftest import on_numpy_path


@pytest.fixture(autouse=True)
def _kernels_on(kernels_on):
    """Every test here starts with the kernels on (``kernels_on`` in tests/conftest.py)."""


def _both(f, *args, **kwargs):
    """``f(*args, **kwargs)`` with the kernels on, then with the numpy path."""
    return f(*args, **kwargs), on_numpy_path(f, *args, **kwargs)


def _kernels():
    from rhcast.comms import _jit_kernels as K

    assert _jit.jit_available()
    return K


needs_blas = pytest.mark.skipif(not _kernels().NUMPY_BLAS,
                                reason="numpy is not linked against an ILP64 OpenBLAS: the loop kernel is off")


# ------------------------------------------------------------------------- numpy's BLAS
@needs_blas
def test_numpy_blas_is_bound_on_this_machine():
    # numpy's wheels link scipy-openblas64: the fast path must be the one users get
    assert _jit.kernel("formation_newton") is not None


@needs_blas
@pytest.mark.parametrize("m", [1, 2, 3, 7, 16, 30, 41, 80])
def test_the_bound_dgesv_is_np_linalg_solve(m):
    K = _kernels()
    rng = np.random.default_rng(m)
    for trial in range(40):
        X = rng.normal(size=(m, m)) * 10.0 ** rng.uniform(-3, 3)
        H = X @ X.T + m * np.eye(m) if trial % 2 else X + 0.1 * np.eye(m)  # SPD, and not symmetric
        b = rng.normal(size=m)
        x, info = K.numpy_solve(H, b)
        assert info == 0
        np.testing.assert_array_equal(x, np.linalg.solve(H, b))
    _, info = K.numpy_solve(np.zeros((m, m)), np.ones(m))
    assert info != 0  # singular: where numpy raises


@needs_blas
def test_the_bound_ddot_is_the_matmul_of_two_vectors():
    K = _kernels()
    rng = np.random.default_rng(3)
    for m in list(range(1, 70)) + [200, 513]:
        x = rng.normal(size=m) * 10.0 ** rng.uniform(-5, 5, m)
        y = rng.normal(size=m)
        assert K.numpy_ddot(x, y) == x @ y  # SIMD partial sums: not the sequential sum


# ------------------------------------------------------------------------- instances
def _geometric(rng, n, reach, box):
    A = rng.uniform(0.0, box, (n, 2))
    pairs = np.array([(a, b) for a in range(n) for b in range(a + 1, n) if np.linalg.norm(A[a] - A[b]) < reach],
                     dtype=np.int64).reshape(-1, 2)
    return A, pairs


def _instances():
    """Dense (n <= 40) and sparse sizes; geometric pair graphs as in the scenarios, dense
    random graphs with fill, duplicate and self pairs, isolated robots, pairs already closer
    than their target, and a cold and a warm start."""
    out = []
    for seed, n, reach, box in ((0, 2, 30.0, 20.0), (1, 5, 15.0, 30.0), (2, 15, 20.0, 60.0), (3, 40, 14.0, 80.0),
                                (4, 41, 14.0, 80.0), (5, 60, 12.0, 90.0), (6, 100, 10.0, 100.0),
                                (7, 150, 9.0, 120.0)):
        rng = np.random.default_rng(seed)
        A, pairs = _geometric(rng, n, reach, box)
        if pairs.shape[0] == 0:
            pairs = np.array([[0, 1]])
        ds = rng.uniform(0.5, 8.0, pairs.shape[0])
        out.append((A, pairs, ds, None, 1.0, 100.0))
        out.append((A, pairs, ds, A + rng.normal(0.0, 1.5, A.shape), 2.5, 40.0))
    rng = np.random.default_rng(11)
    for n in (12, 55):  # dense random graphs: the elimination fills in
        A = rng.uniform(0.0, 50.0, (n, 2))
        pairs = np.array([(a, b) for a in range(n) for b in range(a + 1, n) if rng.random() < 0.25])
        extra = np.array([[pairs[0, 1], pairs[0, 0]], pairs[1], [3, 3]])  # reversed, duplicate, self pair
        pairs = np.concatenate([pairs, extra])
        out.append((A, pairs, rng.uniform(0.5, 10.0, len(pairs)), None, 0.7, 300.0))
    return out


@needs_blas
@pytest.mark.parametrize("case", range(len(_instances())))
def test_the_compiled_newton_loop_equals_the_numpy_loop(case):
    A, pairs, ds, start, wa, wl = _instances()[case]
    fast, slow = _both(formation_targets, A, pairs, ds, w_anchor=wa, w_link=wl, start=start)
    np.testing.assert_array_equal(fast, slow)
    assert not np.array_equal(fast, A)  # the links pulled


# ------------------------------------------------------------------------- sparse solve
def _newton_matrix(n, i, j, active, blk, c2):
    """The sparse Newton system written densely, independently of the solver: ``c2 I`` plus
    ``[[B, -B], [-B, B]]`` on the coordinates of every active link."""
    H = c2 * np.eye(2 * n)
    for q, B in zip(active, blk.reshape(-1, 2, 2)):
        a, b = 2 * i[q], 2 * j[q]
        H[a:a + 2, a:a + 2] += B
        H[b:b + 2, b:b + 2] += B
        H[a:a + 2, b:b + 2] -= B
        H[b:b + 2, a:a + 2] -= B.T
    return H


def _random_system(rng, n, reach):
    A, pairs = _geometric(rng, n, reach, 10.0 * math.sqrt(n))
    i, j = pairs[:, 0].copy(), pairs[:, 1].copy()
    active = np.flatnonzero(rng.random(len(pairs)) < 0.7)
    blk = np.empty((active.size, 4))
    for t in range(active.size):  # 2 w (c I + (1 - c) u u^T), c in [0, 1): the link blocks' form
        u = rng.normal(size=2)
        u /= np.linalg.norm(u)
        c = rng.uniform(0.0, 0.95)
        blk[t] = (2 * 100.0 * (c * np.eye(2) + (1 - c) * np.outer(u, u))).reshape(-1)
    return i, j, active, blk


@pytest.mark.parametrize("n, reach", [(3, 100.0), (45, 14.0), (100, 11.0), (80, 25.0)])
def test_the_block_cholesky_solves_the_newton_system(n, reach):
    rng = np.random.default_rng(n)
    i, j, active, blk = _random_system(rng, n, reach)
    rhs = rng.normal(size=2 * n)
    elim = M._block_elimination(n, i, j)
    x = M._block_cholesky_solve(n, *elim, i, j, active, blk, 2.0, rhs)
    H = _newton_matrix(n, i, j, active, blk, 2.0)
    ref = np.linalg.solve(H, rhs)
    np.testing.assert_allclose(x, ref, rtol=1e-11, atol=1e-12 * np.max(np.abs(ref)))
    assert np.max(np.abs(H @ x - rhs)) <= 1e-12 * np.max(np.abs(H)) * np.max(np.abs(x)) * 2 * n
    # the order is a permutation, and every column of the factor lists later robots only
    order, pos, colptr, rowpos, link_slot = elim
    assert sorted(order) == list(range(n)) and np.array_equal(pos[order], np.arange(n))
    for k in range(n):
        rows = rowpos[colptr[k]:colptr[k + 1]]
        assert np.all(rows > k) and np.all(np.diff(rows) > 0)


@pytest.mark.parametrize("n, reach", [(3, 100.0), (45, 14.0), (100, 11.0), (80, 25.0)])
def test_the_compiled_block_cholesky_equals_its_twin(n, reach):
    K = _kernels()
    rng = np.random.default_rng(100 + n)
    i, j, active, blk = _random_system(rng, n, reach)
    # a self pair and a duplicate pair share the bookkeeping of the others
    i, j = np.concatenate([i, [0, i[0]]]), np.concatenate([j, [0, j[0]]])
    rhs = rng.normal(size=2 * n)
    py = M._block_elimination(n, i, j)
    jit = K.block_elimination(n, i, j)
    for a, b in zip(py, jit):
        np.testing.assert_array_equal(a, b)
    x, ok = K.block_cholesky_solve(n, *jit, i, j, active, blk, 2.0, rhs)
    assert ok
    np.testing.assert_array_equal(x, M._block_cholesky_solve(n, *py, i, j, active, blk, 2.0, rhs))


def test_minimum_degree_eliminates_a_tree_without_fill():
    # a path 0 - 1 - ... - 9 plus isolated robots: leaves first, no block beyond the links
    n = 14
    i = np.arange(9)
    j = np.arange(1, 10)
    order, pos, colptr, rowpos, link_slot = M._block_elimination(n, i, j)
    assert list(order[:4]) == [10, 11, 12, 13]  # degree 0, by index
    assert colptr[-1] == 9  # one block per link: no fill
    assert sorted(link_slot.tolist()) == list(range(9))


def test_the_sparse_solve_reaches_the_dense_solves_minimiser():
    # the same instance solved with the block Cholesky (n = 60) and, with the dense limit
    # raised, by the dense LU: the same minimiser to rounding
    rng = np.random.default_rng(5)
    A, pairs = _geometric(rng, 60, 13.0, 90.0)
    ds = rng.uniform(0.5, 8.0, len(pairs))
    sparse = formation_targets(A, pairs, ds)
    before = M._DENSE_MAX
    M._DENSE_MAX = 200
    try:
        dense = formation_targets(A, pairs, ds)
    finally:
        M._DENSE_MAX = before
    np.testing.assert_allclose(sparse, dense, rtol=0, atol=1e-9)
    F = formation_objective(sparse, A, pairs, ds, w_anchor=1.0, w_link=100.0)
    assert F <= formation_objective(dense, A, pairs, ds, w_anchor=1.0, w_link=100.0) * (1 + 1e-12)


def test_separation_targets_reject_bad_pairs_and_targets():
    A = np.zeros((3, 2))
    with pytest.raises(M.InputError, match=r"^d_star must be finite and >= 0; got -1.0$"):
        formation_targets(A, [[0, 1]], [-1.0])
    with pytest.raises(M.InputError, match=r"^d_star must be finite and >= 0; got nan$"):
        formation_targets(A, [[0, 1]], [np.nan])
    with pytest.raises(M.InputError, match=r"^pairs must index the 3 anchors \(0 \.\. 2\); got 0 \.\. 3$"):
        formation_targets(A, [[0, 3]], [1.0])


# ------------------------------------------------------------------------- small kernels
def test_pair_maxima_equal_np_maximum_at():
    rng = np.random.default_rng(2)
    for L, E in ((1, 1), (5, 12), (40, 300)):
        inv = rng.integers(0, L, E)
        w = rng.normal(size=E)
        w[rng.random(E) < 0.1] = np.nan
        with np.errstate(invalid="ignore"):  # numpy warns on the NaN it propagates
            fast, slow = _both(M._pair_max, inv, w, L)
        np.testing.assert_array_equal(fast, slow)


def test_feedback_steps_equal_the_python_loop():
    rng = np.random.default_rng(4)
    for _ in range(20):
        k = int(rng.integers(1, 60))
        g = np.where(rng.random(k) < 0.3, 0.0, rng.uniform(0.0, 5.0, k))
        d = rng.uniform(0.0, 2.0, k)
        r = np.where(rng.random(k) < 0.3, 0.0, d * np.exp(rng.normal(0.0, 2.0, k)))  # blocked, under, over
        args = (g, d, r, 1e-3 * 0.2 * 1e-3, 5.0 * 0.2, 5.0)
        fast, slow = _both(M._feedback_gains, *args)
        np.testing.assert_array_equal(fast, slow)
        assert np.all((fast >= 0) & (fast <= 5.0))


def _table_mapping():
    return FormationMapping(np.array([[0.0, 0.0], [5.0, 0.0]]),
                            expected_rate=lambda d: np.where(d <= 12.0, 2.0 * np.exp(-0.15 * d) * (1 - d / 30), 0.0),
                            R=12.0, v_max=1.5, d_min=1.0, table_points=517)


def test_table_separations_equal_the_numpy_inverse():
    m = _table_mapping()
    rng = np.random.default_rng(6)
    w = np.concatenate([rng.uniform(0.0, 2.0, 2000), m._table_w[::7], [m.rate_at_R, m.rate_max, 0.0, np.nan, 3.0]])
    fast, slow = _both(m.separations, w)
    np.testing.assert_array_equal(fast, slow)
    fast, slow = _both(m.separations, w[:12].reshape(3, 4))
    np.testing.assert_array_equal(fast, slow)
    assert fast.shape == (3, 4)


def _grid_cover(P, W, H, r, res):
    """Brute force: every cell centre of the grid against every robot."""
    nx, ny = max(1, int(round(W / res))), max(1, int(round(H / res)))
    cx, cy = W / nx, H / ny
    X, Y = np.meshgrid((np.arange(nx) + 0.5) * cx, (np.arange(ny) + 0.5) * cy, indexing="ij")
    hit = np.zeros((nx, ny), dtype=bool)
    for x, y in P:
        hit |= (X - x) ** 2 + (Y - y) ** 2 <= r * r
    return hit.mean()


@pytest.mark.parametrize("n, r, res", [(1, 5.0, 0.5), (15, 8.0, 0.5), (40, 3.0, 0.37), (7, 30.0, 2.0), (5, 0.4, 0.5)])
def test_the_compiled_coverage_count_equals_the_numpy_grid_and_a_brute_force_count(n, r, res):
    rng = np.random.default_rng(n)
    W, H = 60.0, 40.0
    for _ in range(5):
        P = rng.uniform(-5.0, 65.0, (n, 2))  # some robots outside the box
        fast, slow = _both(coverage_fraction, P, W, H, r, resolution=res)
        assert fast == slow
        assert fast == pytest.approx(_grid_cover(P, W, H, r, res), abs=1e-12)


def test_pair_index_equals_np_unique():
    rng = np.random.default_rng(8)
    for n, E in ((2, 1), (15, 160), (100, 900)):
        edges = rng.integers(0, n, (E, 2))
        fast, slow = _both(M._pair_index, n, edges)
        for a, b in zip(fast, slow):
            np.testing.assert_array_equal(a, b)
        pairs, inv = fast
        assert np.all(pairs[:, 0] <= pairs[:, 1])
        np.testing.assert_array_equal(pairs[inv], np.sort(edges, axis=1))  # every edge's own pair


@needs_blas
@pytest.mark.parametrize("bound", ["endpoint", "average"])
def test_candidate_bounds_equal_the_numpy_bounds(bound):
    # the compiled distances, table reads (np.interp's rule) and Gauss-Legendre sum
    rng = np.random.default_rng(12)
    for n, box in ((2, 10.0), (3, 30.0), (15, 60.0), (100, 150.0)):
        A = rng.uniform(0.0, box, (n, 2))
        m = FormationMapping(A, expected_rate=lambda d: np.where(d <= 12.0, 2.0 * np.exp(-0.15 * d), 0.0), R=12.0,
                             v_max=1.5, d_min=1.0, bound=bound, table_points=1000 + n)
        for dt in (0.3, 1.0, 5.0):
            P = A + rng.normal(0.0, 2.0, A.shape)
            P[0] = P[1] + [0.5, 0.0]  # one pair closer than d_min
            (pf, wf), (ps, ws) = _both(m.candidates, P, dt)
            np.testing.assert_array_equal(pf, ps)
            np.testing.assert_array_equal(wf, ws)
            assert wf.size == pf.shape[0] and np.all(wf <= m.rate_max)


def test_observe_sums_equal_the_pair_maxima():
    K = _kernels()
    rng = np.random.default_rng(13)
    for L, E in ((1, 2), (30, 80), (200, 700)):
        inv = rng.integers(0, L, E)
        d, r = rng.uniform(0.0, 0.01, E), rng.uniform(0.0, 0.01, E)
        act, da, ra = K.observe_sums(inv, d, r, L, 0.004)
        _jit.use_jit(False)
        try:
            dsum, rsum = M._pair_max(inv, d, L), M._pair_max(inv, r, L)
        finally:
            _jit.use_jit(True)
        want = np.flatnonzero(dsum >= 0.004)
        np.testing.assert_array_equal(act, want)
        np.testing.assert_array_equal(da, dsum[want])
        np.testing.assert_array_equal(ra, rsum[want])


def test_a_mapping_run_is_the_same_with_and_without_the_kernels():
    # plan, observe (feedback), replan and candidates over a few samples, both paths
    rng = np.random.default_rng(14)
    A = rng.uniform(0.0, 60.0, (15, 2))

    def run():
        m = FormationMapping(A, expected_rate=lambda d: np.where(d <= 14.0, 2.0 * np.exp(-0.15 * d), 0.0), R=14.0,
                             v_max=1.5, d_min=1.0, feedback_gain=5.0, bound="average")
        out = []
        P = A.copy()
        for k in range(4):
            pairs, wmax = m.candidates(P, 1.0)
            edges = np.concatenate([pairs, pairs[:, ::-1]])
            omega = np.concatenate([wmax, 0.5 * wmax]) * rng.uniform(0.0, 1.0, 2 * len(pairs))
            plan = m.plan(float(k), P, edges, omega, 1.0)
            for s in range(1, 5):
                m.observe(k + 0.2 * (s - 1), k + 0.2 * s, edges, omega * 0.2, omega * 0.2 * rng.uniform(0, 2, omega.size))
                plan = m.replan(k + 0.2 * s, P)
            P = 0.5 * (P + plan.targets)
            out += [pairs, wmax, plan.targets, plan.d_star, np.array(sorted(m.gain.items()))]
        return out

    state = rng.bit_generator.state
    fast = run()
    rng.bit_generator.state = state
    _jit.use_jit(False)
    try:
        slow = run()
    finally:
        _jit.use_jit(True)
    assert len(fast) == len(slow)
    for a, b in zip(fast, slow):
        np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------------- the mapping
def test_formation_targets_are_one_read_only_array_until_the_next_solve():
    A = np.array([[0.0, 0.0], [20.0, 0.0], [40.0, 0.0]])
    m = FormationMapping(A, expected_rate=lambda d: np.where(d <= 12.0, 2.0 * np.exp(-0.15 * d), 0.0), R=12.0,
                         v_max=1.5, d_min=1.0, feedback_gain=5.0)
    T0, _ = m.targets(0.0, A)
    assert not T0.flags.writeable
    edges = np.array([[0, 1], [1, 0], [1, 2]])
    m.plan(0.0, A, edges, [0.5, 0.5, 0.5], dt=1.0)
    T1, _ = m.targets(0.0, A)
    assert T1 is m.targets(0.02, A)[0] and not T1.flags.writeable
    assert not np.array_equal(T1, A)
    m.observe(0.0, 0.2, edges, np.full(3, 0.1), np.zeros(3))  # nothing realised: the gains rise
    m.replan(0.2, A)
    T2, _ = m.targets(0.2, A)
    assert T2 is not T1 and not np.array_equal(T2, T1)


@needs_blas
def test_a_fresh_process_loads_the_cached_loop_kernel_and_agrees():
    # the loop kernel names numpy's BLAS symbols in its cached machine code: a new process
    # must bind them before it loads the cache, and get the numpy loop's bits
    code = (
        "import numpy as np\n"
        "from rhcast.comms import _jit\n"
        "from rhcast.control.mapping import formation_targets\n"
        "rng = np.random.default_rng(9)\n"
        "A = rng.uniform(0, 60, (15, 2)); pairs = np.array([[a, b] for a in range(15) for b in range(a + 1, 15)"
        " if np.linalg.norm(A[a] - A[b]) < 20]); ds = rng.uniform(1, 6, len(pairs))\n"
        "assert _jit.kernel('formation_newton') is not None\n"
        "fast = formation_targets(A, pairs, ds)\n"
        "_jit.use_jit(False)\n"
        "print(np.array_equal(fast, formation_targets(A, pairs, ds)))\n"
    )
    env = dict(os.environ)
    env.pop(_jit.ENV_FLAG, None)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300,
                         cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True"]
