"""The dual QP solver (:mod:`rhcast.control._dual_qp`) against definitions computed here.

Prompted by mutation testing (docs/testing.md, "Run 5: the dual QP solver"). References
are independent: ``numpy.linalg.solve`` for the Cholesky solve, cvxpy with Clarabel at
tight tolerances for the subproblem, the budget rows written out for ``_solve_dual``.
"""

from __future__ import annotations

import numpy as np
import pytest

from rhcast import InputError
from rhcast.control._dual_qp import TOL, _cholesky_solve, levels, solve_groups
from tests.control.dual_reference import objective as _objective
from tests.control.dual_reference import projection as _projection
from tests.control.dual_reference import reference as _reference


def _random_instance(rng):
    ng = int(rng.integers(1, 4))
    V = int(rng.integers(ng + 2, 14))
    grp = np.concatenate([np.arange(ng), rng.integers(0, ng, V - ng)])
    lo = rng.uniform(0.0, 0.3, V)
    hi = lo + rng.uniform(0.2, 1.5, V)
    T = np.bincount(grp, weights=lo, minlength=ng) + rng.uniform(0.2, 0.8, ng) * np.bincount(
        grp, weights=hi - lo, minlength=ng)
    k = int(rng.integers(2, 6))
    J = -rng.uniform(0.1, 1.0, (k, V)) * (rng.random((k, V)) < 0.7)
    J[np.arange(k), rng.integers(0, V, k)] = -rng.uniform(0.1, 1.0, k)
    # the zero of each row inside its range over the box: the row needs a Newton step
    off = -(J @ (0.5 * (lo + hi))) + rng.uniform(-0.1, 0.3, k)
    return J, off, lo, hi, grp, T


def _assert_optimal(y, J, off, rho, lo, hi, grp, T):
    x, best = _reference(J, off, rho, lo, hi, grp, T)
    assert np.all(y >= lo) and np.all(y <= hi)
    np.testing.assert_allclose(np.bincount(grp, weights=y, minlength=T.size), T, rtol=0, atol=1e-9)
    assert _objective(y, J, off, rho) <= best + 10 * TOL * (1 + abs(best)) + 1e-9
    np.testing.assert_allclose(y, x, rtol=0, atol=1e-4 * (1 + np.abs(x).max()))


# ---------------------------------------------------------------- the Cholesky solve


def test_cholesky_solve_inverts_positive_definite_matrices():
    rng = np.random.default_rng(41)
    for n in [0, 1, 2, 3, 5, 8, 13]:
        for _ in range(5):
            B = rng.normal(size=(n, n))
            A = B @ B.T + 0.1 * np.eye(n)
            b = rng.normal(size=n)
            x = _cholesky_solve(A.copy(), b)
            assert x is not None
            np.testing.assert_allclose(x, np.linalg.solve(A, b) if n else b, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(A @ x, b, rtol=0, atol=1e-9 * (1 + np.abs(b).sum()))


@pytest.mark.parametrize("A", [
    [[-1.0]],                          # a negative first pivot
    [[0.0]],                           # a zero first pivot
    [[1.0, 1.0], [1.0, 1.0]],          # singular: the second pivot is 1 - 1 * 1 = 0 exactly
    [[1.0, 2.0], [2.0, 1.0]],          # indefinite: the second pivot is 1 - 4 < 0
    [[4.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]],  # singular in the middle
    [[np.nan]],
])
def test_cholesky_solve_gives_none_without_a_positive_pivot(A):
    A = np.array(A)
    assert _cholesky_solve(A.copy(), np.ones(A.shape[0])) is None


# ---------------------------------------------------------------- the levels


def test_every_level_meets_its_definition_also_where_no_variable_is_free():
    # tau_g is defined by sum_{e in g} clip(u_e - tau_g, lo_e, hi_e) = T_g; for a row whose
    # total is at an end of its range (every variable at lo, or at hi) or whose variables
    # have no room (lo = hi) no variable is free, and the level must still satisfy it
    rng = np.random.default_rng(61)
    unfree = 0
    for trial in range(60):
        ng = int(rng.integers(1, 6))
        V = int(rng.integers(ng, 16))
        grp = np.concatenate([np.arange(ng), rng.integers(0, ng, V - ng)])
        lo = rng.uniform(0.0, 1.0, V)
        hi = lo + rng.uniform(0.1, 2.0, V)
        kind = rng.integers(0, 4, ng)  # 0: at sum lo, 1: at sum hi, 2: no room, 3: inside
        room = kind[grp] != 2
        hi = np.where(room, hi, lo)
        u = rng.normal(0.0, 2.0, V)
        s_lo = np.bincount(grp, weights=lo, minlength=ng)
        s_hi = np.bincount(grp, weights=hi, minlength=ng)
        T = np.select([kind == 0, kind == 1], [s_lo, s_hi], s_lo + rng.uniform(0.1, 0.9, ng) * (s_hi - s_lo))
        tau, y, free = levels(u, lo, hi, grp, T)
        for g in range(ng):
            m = grp == g
            unfree += not free[m].any()
            assert np.isfinite(tau[g])
            assert np.clip(u[m] - tau[g], lo[m], hi[m]).sum() == pytest.approx(T[g], rel=0, abs=1e-12)
        np.testing.assert_array_equal(y, np.clip(y, lo, hi))
    assert unfree >= 80


def test_levels_of_a_row_without_variables():
    # a budget row with no variable (total 0, its only point) among the others, last or not:
    # the others' levels are those computed without it
    rng = np.random.default_rng(67)
    for trial in range(20):
        V = int(rng.integers(2, 10))
        grp = np.concatenate([[0, 1], rng.integers(0, 2, V - 2)])
        lo = rng.uniform(0.0, 1.0, V)
        hi = lo + rng.uniform(0.1, 2.0, V)
        u = rng.normal(0.0, 2.0, V)
        T = np.bincount(grp, weights=lo, minlength=2) + rng.uniform(0.0, 1.0, 2) * np.bincount(
            grp, weights=hi - lo, minlength=2)
        tau, y, free = levels(u, lo, hi, grp, T)
        # an empty row appended, or put first (the others' indices shifted)
        tau_last, y_last, free_last = levels(u, lo, hi, grp, np.append(T, 0.0))
        tau_first, y_first, free_first = levels(u, lo, hi, grp + 1, np.concatenate([[0.0], T]))
        for t2, y2, f2 in ((tau_last[:2], y_last, free_last), (tau_first[1:], y_first, free_first)):
            np.testing.assert_allclose(y2, y, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(f2, free)
            for g in range(2):
                m = grp == g
                assert np.clip(u[m] - t2[g], lo[m], hi[m]).sum() == pytest.approx(T[g], rel=0, abs=1e-12)


# ---------------------------------------------------------------- rows of positive slope


def test_rows_of_positive_slope_are_priced_where_they_bind():
    # linearised rows with positive entries (Broyden's updates can flip the predictor's
    # signs) whose value is positive somewhere in the box and negative elsewhere: the
    # solve must price them (a multiplier strictly inside [0, rho] at the optimum) and
    # certify the optimum, here with entries above 1 and offsets below -(number of entries)
    rng = np.random.default_rng(71)
    for trial in range(12):
        ng = int(rng.integers(1, 3))
        V = int(rng.integers(4, 10))
        grp = np.concatenate([np.arange(ng), rng.integers(0, ng, V - ng)])
        lo, hi = np.zeros(V), np.ones(V)
        T = 0.5 * np.bincount(grp, minlength=ng).astype(float)
        k = int(rng.integers(1, 4))
        J = np.zeros((k, V))
        for r in range(k):
            cols = rng.choice(V, 2, replace=False)
            J[r, cols] = rng.uniform(3.0, 4.0, 2)
        mid = J @ np.full(V, 0.5)  # the rows at the least-norm point, y = 1/2
        off = -mid + rng.uniform(0.2, 0.5, k)  # positive there: the rows bind
        assert np.all(off + 2 <= 0) and np.all(off + J.sum(axis=1) > 0)
        y, it = solve_groups(J, off, 100.0, lo, hi, grp, T)
        assert y is not None and it > 0
        _assert_optimal(y, J, off, 100.0, lo, hi, grp, T)


# ---------------------------------------------------------------- rows without entries


def test_rows_without_entries_anywhere_among_the_rows():
    # a linearised row whose Jacobian is 0 on every active edge (a node the pattern cannot
    # reach) is constant: its multiplier is fixed, but the Hessian of the other rows is still
    # laid out over all k rows, the empty ones last or first included
    rng = np.random.default_rng(43)
    stepped = 0
    for trial in range(24):
        J, off, lo, hi, grp, T = _random_instance(rng)
        k = J.shape[0]
        empty = [k - 1] if trial % 3 == 0 else ([0] if trial % 3 == 1 else [0, k - 1])
        J[empty] = 0.0
        off[empty] = rng.choice([-1.0, 1.0], len(empty))  # constant rows, with and without slack
        rho = float(rng.choice([10.0, 1e3]))
        y, it = solve_groups(J, off, rho, lo, hi, grp, T)
        assert y is not None
        stepped += it > 0
        _assert_optimal(y, J, off, rho, lo, hi, grp, T)
    assert stepped >= 12


# ---------------------------------------------------------------- argument checks


def test_solve_groups_names_every_array_of_the_wrong_shape():
    Jv, off, lo, hi = np.ones((2, 3)), np.zeros(2), np.zeros(3), np.ones(3)
    grp, totals = np.array([0, 0, 1]), np.array([1.0, 0.5])
    assert solve_groups(Jv, off, 1.0, lo, hi, grp, totals)[0] is not None  # the valid call
    with pytest.raises(InputError, match=r"hi must have shape \(3,\) to match Jv \(2, 3\); got \(4,\)"):
        solve_groups(Jv, off, 1.0, lo, np.ones(4), grp, totals)
    with pytest.raises(InputError, match=r"grp must have shape \(3,\) to match Jv \(2, 3\); got \(2,\)"):
        solve_groups(Jv, off, 1.0, lo, hi, grp[:2], totals)
    with pytest.raises(InputError, match=r"lo must have shape \(3,\) to match Jv \(2, 3\); got \(1, 3\)"):
        solve_groups(Jv, off, 1.0, lo[None], hi, grp, totals)
    with pytest.raises(InputError, match=r"off must have shape \(2,\) to match Jv \(2, 3\); got \(3,\)"):
        solve_groups(Jv, np.zeros(3), 1.0, lo, hi, grp, totals)
    with pytest.raises(InputError, match=r"totals must be a 1-d array, one entry per budget row; got shape \(1, 2\)"):
        solve_groups(Jv, off, 1.0, lo, hi, grp, totals[None])
    with pytest.raises(InputError, match=r"grp must hold budget rows 0 \.\. 1; got values in \[-1, 1\]"):
        solve_groups(Jv, off, 1.0, lo, hi, np.array([0, -1, 1]), totals)
    with pytest.raises(InputError, match=r"grp must hold budget rows 0 \.\. 1; got values in \[0, 2\]"):
        solve_groups(Jv, off, 1.0, lo, hi, np.array([2, 0, 1]), totals)
    with pytest.raises(InputError, match=r"Jv must be a \(k, V\) array; got shape \(2, 3, 1\)"):
        solve_groups(Jv[..., None], off, 1.0, lo, hi, grp, totals)


def test_no_variables_leaves_only_the_constant_rows():
    # V = 0 (every edge of the budget rows capped to 0, say): nothing to choose, y is empty
    # and certified at once
    y, it = solve_groups(np.zeros((3, 0)), np.array([-1.0, 0.5, 2.0]), 10.0, np.zeros(0), np.zeros(0),
                         np.zeros(0, dtype=np.int64), np.zeros(0))
    assert y is not None and y.shape == (0,) and it == 0


# ---------------------------------------------------------------- the stopping rule


def test_the_solve_stops_exactly_when_the_duality_gap_certifies():
    # the starting multipliers (module docstring): rho on the rows >= 0 over the whole box,
    # 0 on the others; their minimiser y0 is the projection of -A^T z0 / 2 onto the box
    # with the budget rows. With no Newton step allowed (max_iter = 0) the solve returns y0
    # iff F(y0) - D(z0) <= tol (1 + |F(y0)|), and None otherwise
    rng = np.random.default_rng(47)
    checked = one_step = 0
    for trial in range(40):
        J, off, lo, hi, grp, T = _random_instance(rng)
        rho = float(rng.choice([1.0, 10.0]))
        down = np.where(J > 0, J * lo, J * hi).sum(axis=1)
        z0 = np.where(off + down >= 0.0, rho, 0.0)
        y0 = _projection(-(J.T @ z0) / 2.0, lo, hi, grp, T)
        r = J @ y0 + off
        F0 = float(y0 @ y0 + rho * np.maximum(r, 0.0).sum())
        D0 = float(y0 @ y0 + z0 @ r)
        ratio = (F0 - D0) / (1.0 + abs(F0))
        if ratio <= 1e-6:  # no row binds at y0: the start is optimal
            continue
        checked += 1
        y, it = solve_groups(J, off, rho, lo, hi, grp, T, tol=1.05 * ratio, max_iter=0)
        assert it == 0 and y is not None
        np.testing.assert_allclose(y, y0, rtol=0, atol=1e-9)
        assert solve_groups(J, off, rho, lo, hi, grp, T, tol=0.95 * ratio, max_iter=0) == (None, 0)
        # one Newton step allowed: a certified answer reports that step, an uncertified one None
        y, it = solve_groups(J, off, rho, lo, hi, grp, T, tol=0.95 * ratio, max_iter=1)
        assert it == 1
        one_step += y is not None
        # with steps allowed, a loose tolerance still gives a point within it of the optimum
        tol = float(rng.choice([1e-3, 1e-6]))
        y, it = solve_groups(J, off, rho, lo, hi, grp, T, tol=tol)
        _, best = _reference(J, off, rho, lo, hi, grp, T)
        F = _objective(y, J, off, rho)
        assert best - 1e-9 <= F <= best + tol * (1.0 + abs(F)) + 1e-9
    assert checked >= 20 and one_step >= 10


def test_without_rows_the_projection_of_zero_certifies_at_once():
    # no linearised row: F = D = |y|^2 for every y, the gap is 0 exactly, so even tol = 0
    # certifies the starting point, the least-norm point of the box with the budget rows
    rng = np.random.default_rng(53)
    for _ in range(10):
        J, off, lo, hi, grp, T = _random_instance(rng)
        y, it = solve_groups(J[:0], off[:0], 1.0, lo, hi, grp, T, tol=0.0)
        assert it == 0
        np.testing.assert_allclose(y, _projection(np.zeros(lo.size), lo, hi, grp, T), rtol=0, atol=1e-9)


# ---------------------------------------------------------------- the compiled path


@pytest.fixture
def kernels_on():
    from rhcast.comms import _jit

    before = _jit._STATE["enabled"]
    _jit.use_jit(True)
    yield
    _jit.use_jit(before)


def test_with_the_kernels_on_the_solve_runs_compiled(kernels_on, monkeypatch):
    # the compiled twin answers alone (the numpy solver is made to fail), optimally, and
    # reports an uncertified solve as None like the numpy path
    from rhcast.comms import _jit
    from rhcast.control import _dual_qp

    assert _jit.kernel("qp_dual") is not None

    def numpy_path(*args, **kwargs):
        raise AssertionError("the numpy solver ran with the kernels on")

    monkeypatch.setattr(_dual_qp, "_solve_groups_numpy", numpy_path)
    rng = np.random.default_rng(59)
    for trial in range(6):
        J, off, lo, hi, grp, T = _random_instance(rng)
        y, it = solve_groups(J, off, 10.0, lo, hi, grp, T)
        assert y is not None and isinstance(it, int)
        _assert_optimal(y, J, off, 10.0, lo, hi, grp, T)
        y, it = solve_groups(J, off, 10.0, lo, hi, grp, T, tol=0.0, max_iter=0)
        assert y is None and it == 0


def test_every_returned_point_is_within_its_tolerance_of_the_optimum():
    # the certificate's promise, at every tolerance and after any number of steps: a
    # point returned at tol has F(y) - F* <= F(y) - D(z) <= tol (1 + |F(y)|), F* the
    # optimum (here from the conic reference); swept over tolerances fine enough that the
    # first trial points of the arc search are judged at their own gap
    rng = np.random.default_rng(73)
    returned = 0
    for trial in range(20):
        J, off, lo, hi, grp, T = _random_instance(rng)
        rho = float(rng.choice([1.0, 10.0, 100.0]))
        _, best = _reference(J, off, rho, lo, hi, grp, T)
        for tol in np.geomspace(1e-7, 1.0, 50):
            for max_iter in (1, 2):
                y, it = solve_groups(J, off, rho, lo, hi, grp, T, tol=float(tol), max_iter=max_iter)
                if y is None:
                    continue
                returned += 1
                F = _objective(y, J, off, rho)
                assert F - best <= tol * (1.0 + abs(F)) + 1e-9, (trial, tol, max_iter, F, best)
    assert returned >= 500
