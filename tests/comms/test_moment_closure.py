"""Robust moment closure: analytic tight cases and integrator agreement."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from rhcast.comms import exact, moment_closure
from rhcast.errors import InputError
from tests.conftest import random_rates


def test_two_nodes_bounds_are_tight():
    # for a single link the closure is exact: un_1 = exp(-a t) and ui_1 = 1 - exp(-a t)
    a = 1.3
    t = np.linspace(0, 4, 9)
    sol = moment_closure.solve(np.array([[0, 0], [a, 0.0]]), [1, 0], t)
    np.testing.assert_allclose(sol.un[:, 1], np.exp(-a * t), atol=1e-9)
    np.testing.assert_allclose(sol.lower[:, 1], 1 - np.exp(-a * t), atol=1e-9)
    np.testing.assert_allclose(sol.upper[:, 1], 1 - np.exp(-a * t), atol=1e-9)
    np.testing.assert_allclose(sol.q_upper[:, 1], np.exp(-a * t), atol=1e-9)


def test_initial_state_is_exact_and_bounds_ordered(rng):
    W = random_rates(rng, 20, 0.2)
    x0 = np.eye(20, dtype=int)[0]
    sol = moment_closure.solve(W, x0, [0.0, 0.5, 1.0, 3.0])
    np.testing.assert_array_equal(sol.lower[0], x0)
    np.testing.assert_array_equal(sol.upper[0], x0)
    assert np.all(sol.lower <= sol.upper + 1e-10)
    assert np.all((sol.lower >= 0) & (sol.upper <= 1))
    assert np.all(np.diff(sol.lower, axis=0) >= -1e-10)


def test_bounds_contain_exact_on_a_15_node_network():
    G = nx.gnp_random_graph(15, 0.3, seed=4)
    W = nx.to_numpy_array(G)
    x0 = np.eye(15, dtype=int)[0]
    t = np.linspace(0, 3, 7)
    p = exact.marginals(W, x0, t)
    lo, up = moment_closure.bounds(W, x0, t)
    assert np.all(lo <= p + 1e-8) and np.all(p <= up + 1e-8)
    slo, sup = moment_closure.expected_informed_bounds(W, x0, t)
    np.testing.assert_allclose(slo, lo.sum(axis=1))
    assert np.all(slo <= p.sum(axis=1) + 1e-8) and np.all(p.sum(axis=1) <= sup + 1e-8)


def test_rk4_agrees_with_adaptive_default(rng):
    G = nx.fast_gnp_random_graph(300, 5 / 299, seed=2)
    W = nx.to_scipy_sparse_array(G, format="csr")
    x0 = np.eye(300, dtype=int)[0]
    lo, up = moment_closure.bounds(W, x0, [0.5, 1.0])
    lo4, up4 = moment_closure.bounds(W, x0, [0.5, 1.0], method="rk4", step=0.005)
    assert np.abs(lo - lo4).max() < 1e-4 and np.abs(up - up4).max() < 1e-4


def test_unknown_method_names_the_choices():
    with pytest.raises(InputError, match="method must be one of RK45-kinks, DOP853, RK45, rk4; got 'BDF'"):
        moment_closure.bounds(np.zeros((2, 2)), [1, 0], [1.0], method="BDF")


def test_saturated_network_stays_bounded_over_long_horizons():
    # regression: a lower bound rounded above 1 used to feed back on itself and blow up
    # (li reached 6.9 by t = 3.5 on this network); the right-hand side now sees [0, 1] only
    W = np.array([[0.0, 5.41, 3.00, 4.23], [0.28, 0.0, 6.71, 6.47],
                  [6.15, 3.84, 0.0, 9.81], [6.86, 6.50, 6.88, 0.0]])
    x0 = [1, 1, 0, 1]
    t = np.array([0.0, 1.0, 3.5, 10.0, 30.0])
    sol = moment_closure.solve(W, x0, t)
    for arr in (sol.ui, sol.li, sol.un, sol.ln):
        assert np.all((arr >= 0) & (arr <= 1))
    p = exact.marginals(W, x0, t)
    assert np.all(sol.lower <= p + 1e-8) and np.all(p <= sol.upper + 1e-8)
    np.testing.assert_allclose(sol.lower[-1], 1.0, atol=1e-8)


# ------------------------------------------------------------------------------ output times


def _path_marginals(a: float, b: float, t: np.ndarray) -> np.ndarray:
    """Exact E[X] on the path 0 -> 1 -> 2 (rates a, b) from node 0: hypoexponential CDFs."""
    p1 = 1 - np.exp(-a * t)
    p2 = 1 - (b * np.exp(-a * t) - a * np.exp(-b * t)) / (b - a)
    return np.column_stack([np.ones_like(t), p1, p2])


REPEATED = np.array([0.0, 0.0, 0.4, 0.4, 0.4, 1.1, 1.1, 2.0])


@pytest.mark.parametrize("method", moment_closure.METHODS)
def test_bounds_accept_repeated_times(method):
    # one link: the closure is exact, lower = upper = 1 - exp(-a t) at every (repeated) time
    a = 1.7
    lo, up = moment_closure.bounds(np.array([[0.0, 0.0], [a, 0.0]]), [1, 0], REPEATED, method=method)
    exact_p = 1 - np.exp(-a * REPEATED)
    tol = 2e-5 if method == "rk4" else 1e-8
    np.testing.assert_allclose(lo[:, 1], exact_p, atol=tol)
    np.testing.assert_allclose(up[:, 1], exact_p, atol=tol)
    # equal times give identical rows, and the same values as the distinct times alone
    lo_u, up_u = moment_closure.bounds(np.array([[0.0, 0.0], [a, 0.0]]), [1, 0], np.unique(REPEATED), method=method)
    inv = np.searchsorted(np.unique(REPEATED), REPEATED)
    np.testing.assert_array_equal(lo, lo_u[inv])
    np.testing.assert_array_equal(up, up_u[inv])


def test_exact_marginals_accept_repeated_times():
    a, b = 1.3, 0.6
    W = np.zeros((3, 3))
    W[1, 0], W[2, 1] = a, b
    p = exact.marginals(W, [1, 0, 0], REPEATED)
    np.testing.assert_allclose(p, _path_marginals(a, b, REPEATED), atol=1e-12)
    assert np.array_equal(p[0], p[1]) and np.array_equal(p[2], p[4])
    cdf = exact.broadcast_cdf(W, [1, 0, 0], REPEATED)
    np.testing.assert_allclose(cdf, _path_marginals(a, b, REPEATED)[:, 2], atol=1e-12)


def test_path_bounds_contain_the_exact_marginals_at_repeated_times():
    a, b = 1.3, 0.6
    W = np.zeros((3, 3))
    W[1, 0], W[2, 1] = a, b
    p = _path_marginals(a, b, REPEATED)
    lo, up = moment_closure.bounds(W, [1, 0, 0], REPEATED)
    assert np.all(lo <= p + 1e-8) and np.all(p <= up + 1e-8)


def test_bad_integrator_arguments_name_the_argument():
    W = np.array([[0.0, 0.0], [1.0, 0.0]])
    with pytest.raises(InputError, match=r"rtol must be a finite number > 0; got 0\.0"):
        moment_closure.bounds(W, [1, 0], [1.0], rtol=0.0)
    with pytest.raises(InputError, match=r"atol must be a finite number >= 0; got -1\.0"):
        moment_closure.bounds(W, [1, 0], [1.0], method="DOP853", atol=-1.0)
    with pytest.raises(InputError, match=r"step must be a finite number > 0; got nan"):
        moment_closure.bounds(W, [1, 0], [1.0], method="rk4", step=float("nan"))
    with pytest.raises(InputError, match=r"t must be non-decreasing \(repeated times are allowed\); got t\[1\] = 1"):
        moment_closure.bounds(W, [1, 0], [0.5, 1.0, 0.5])


def _rhs_by_definition(W: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The closure's right-hand side written out edge by edge (docs/models.md)."""
    n = W.shape[0]
    ui, li, un, ln = np.clip(y, 0.0, 1.0).reshape(4, n)
    f = np.zeros((4, n))
    for i, j in zip(*np.nonzero(W)):
        w = W[i, j]
        f[0, i] += w * min(1.0 - ui[i], un[i], ui[j])
        f[1, i] += w * max(0.0, max(1.0 - li[i], ln[i]) + li[j] - 1.0)
        f[2, i] -= w * max(0.0, un[i] + li[j] - 1.0)
        f[3, i] -= w * min(ln[i], ui[j])
    return f.ravel()


@pytest.mark.parametrize("unit", [True, False])
def test_rhs_matches_the_definition_and_returns_fresh_arrays(rng, unit):
    # a returned right-hand side must not change when the closure is evaluated again
    G = nx.gnp_random_graph(12, 0.4, seed=3)
    W = nx.to_numpy_array(G) * (1.0 if unit else rng.uniform(0.2, 3.0, (12, 12)))
    cl = moment_closure.Closure(W)
    y1, y2 = rng.uniform(-0.1, 1.1, (2, 48))
    f1 = cl.rhs(0.0, y1)
    g1, codes1 = cl.rhs_codes(y1)
    kept = f1.copy()
    cl.rhs(0.0, y2)
    cl.rhs_codes(y2)
    np.testing.assert_allclose(f1, _rhs_by_definition(W, y1), rtol=0, atol=1e-14)
    np.testing.assert_array_equal(f1, kept)
    np.testing.assert_array_equal(g1, kept)
    np.testing.assert_allclose(cl.rhs_codes(y2, codes=False)[0], _rhs_by_definition(W, y2), rtol=0, atol=1e-14)

