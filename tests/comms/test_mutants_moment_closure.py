"""Moment closure: the result's documented fields and counters (found by mutation testing).

References: the Lemma 1 combination written out here, the step count of a fixed-step RK4
that lands on every output time, and the initial state for horizons of length zero
(docs/testing.md lists the mutants these tests kill).
"""

from __future__ import annotations

import numpy as np
import pytest

from rhcast.comms import exact, moment_closure
from tests.conftest import random_rates


def _network(seed=2, n=7):
    rng = np.random.default_rng(seed)
    W = random_rates(rng, n, 0.5)
    x0 = np.eye(n, dtype=int)[0]
    return W, x0


@pytest.mark.parametrize("method", moment_closure.METHODS)
def test_solution_fields_are_the_lemma_1_combination_of_the_trajectories(method):
    W, x0 = _network()
    t = np.array([0.0, 0.4, 0.4, 1.5])
    sol = moment_closure.solve(W, x0, t, method=method)
    assert sol.method == method
    np.testing.assert_array_equal(sol.t, t)
    # E[X_i] >= Pr(X_i = 1) lower bound and >= 1 - (upper bound on Pr(X_i = 0)); symmetric above
    np.testing.assert_array_equal(sol.lower, np.maximum(sol.li, 1.0 - sol.un))
    np.testing.assert_array_equal(sol.upper, np.minimum(sol.ui, 1.0 - sol.ln))
    # (the closure's equations keep ui + ln = 1 and li + un = 1 exactly; the two terms
    # differ by the integration error only, which the combination trims)
    p = exact.marginals(W, x0, t)
    assert np.all(sol.lower <= p + 1e-7) and np.all(p <= sol.upper + 1e-7)
    assert sol.nfev > 0
    assert (sol.nlocal > 0) == (method == "RK45-kinks")


def test_rk4_counts_four_evaluations_per_step_and_lands_on_every_time():
    W, x0 = _network()
    # 0 -> 0.3 in 3 steps of 0.1, 0.3 -> 1.0 in 7, a repeated time costs nothing
    sol = moment_closure.solve(W, x0, [0.0, 0.3, 1.0, 1.0], method="rk4", step=0.1)
    assert sol.nfev == 4 * (3 + 7)
    # a step that does not divide the span: ceil(0.25 / 0.1) = 3 steps
    assert moment_closure.solve(W, x0, [0.25], method="rk4", step=0.1).nfev == 12
    # landing exactly on 0.3 and 1.0 is the same as integrating to each of them alone
    alone = moment_closure.solve(W, x0, [0.3], method="rk4", step=0.1)
    np.testing.assert_allclose(sol.upper[1], alone.upper[0], rtol=0, atol=1e-15)


@pytest.mark.parametrize("method", moment_closure.METHODS)
def test_zero_horizon_returns_the_initial_state_without_integrating(method):
    W, x0 = _network()
    sol = moment_closure.solve(W, x0, [0.0, 0.0], method=method)
    assert sol.ui.shape == (2, x0.size)
    for field in (sol.lower, sol.upper, sol.ui, sol.li):
        np.testing.assert_array_equal(field, np.tile(x0, (2, 1)))
    for field in (sol.un, sol.ln):
        np.testing.assert_array_equal(field, np.tile(1 - x0, (2, 1)))
    assert sol.nfev == 0 and sol.nlocal == 0


def test_expected_informed_bounds_are_node_sums_with_the_same_integrator():
    W, x0 = _network()
    t = [0.5, 2.0]
    kw = dict(method="rk4", step=0.5)  # coarse on purpose: differs from the default integrator
    lo, up = moment_closure.expected_informed_bounds(W, x0, t, **kw)
    blo, bup = moment_closure.bounds(W, x0, t, **kw)
    assert lo.shape == up.shape == (2,)
    np.testing.assert_array_equal(lo, blo.sum(axis=1))
    np.testing.assert_array_equal(up, bup.sum(axis=1))
    assert not np.array_equal(up, moment_closure.bounds(W, x0, t)[1].sum(axis=1))


def closure_rhs_by_definition(W: np.ndarray):
    """The closure's equations (docs/models.md) written edge by edge, ``y = [ui, li, un, ln]``."""
    n = W.shape[0]
    edges = [(i, j, W[i, j]) for i in range(n) for j in range(n) if i != j and W[i, j] > 0]

    def f(t, y):
        ui, li, un, ln = np.clip(y, 0.0, 1.0).reshape(4, n)
        d = np.zeros((4, n))
        for i, j, w in edges:
            d[0, i] += w * min(1 - ui[i], un[i], ui[j])
            d[1, i] += w * max(0.0, max(1 - li[i], ln[i]) + li[j] - 1)
            d[2, i] -= w * max(0.0, un[i] + li[j] - 1)
            d[3, i] -= w * min(ln[i], ui[j])
        return d.ravel()

    return f


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_integrator_solves_the_closure_equations_written_out(seed):
    from scipy.integrate import solve_ivp

    rng = np.random.default_rng(seed)
    n = 6
    W = random_rates(rng, n, 0.6) * rng.uniform(0.3, 3.0, size=(n, n))
    x0 = (rng.random(n) < 0.3).astype(int)
    x0[0] = 1
    t = np.array([0.2, 0.7, 1.5, 3.0])
    y0 = np.concatenate([x0, x0, 1 - x0, 1 - x0]).astype(float)
    # many small steps through the kinks: accurate to ~1e-9 against every method's 1e-6
    ref = solve_ivp(closure_rhs_by_definition(W), (0.0, t[-1]), y0, method="DOP853", t_eval=t, rtol=1e-11,
                    atol=1e-13, max_step=0.01).y.T
    for method in moment_closure.METHODS:
        sol = moment_closure.solve(W, x0, t, method=method)
        got = np.hstack([sol.ui, sol.li, sol.un, sol.ln])
        np.testing.assert_allclose(got, np.clip(ref, 0, 1), atol=2e-6, err_msg=method)


@pytest.mark.parametrize("W", [np.array([[0.0, 0.0], [1.7, 0.0]]),  # one edge: a one-edge update
                               np.array([[0.0, 0.4, 0.0], [1.7, 0.0, 0.0], [0.0, 2.2, 0.0]])])
def test_incremental_update_reproduces_the_full_evaluation(W):
    """After any state entries move, ``rhs_codes_update`` gives the full ``rhs_codes`` exactly."""
    cl = moment_closure.Closure(W)
    n = W.shape[0]
    rng = np.random.default_rng(9)
    y = rng.random(4 * n)
    for changed in ([1], [n + 1], [2 * n + 1, 3 * n], list(range(4 * n))):
        f, codes = cl.rhs_codes(y)
        y2 = y.copy()
        y2[changed] = rng.random(len(changed))
        cl.rhs_codes_update(y2, f, codes, np.array(changed))
        f_full, codes_full = cl.rhs_codes(y2)
        np.testing.assert_array_equal(f, f_full)
        np.testing.assert_array_equal(codes, codes_full)
