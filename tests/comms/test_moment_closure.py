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
    with pytest.raises(InputError, match="method must be one of DOP853, RK45, rk4"):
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
