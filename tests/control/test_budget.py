"""Budget models: the points the library produces lie in U, and bad budgets are named."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from rhcast.control import Budget, expected_broadcast_time_bound
from rhcast.errors import ConfigError


def _adj(seed=0, n=12, p=0.3, directed=False):
    G = nx.gnp_random_graph(n, p, seed=seed, directed=directed)
    return nx.to_numpy_array(G).T  # adjacency[i, j] = 1 when j -> i


@pytest.mark.parametrize("kind", ["receiver", "sender", "link"])
@pytest.mark.parametrize("omega_min", [0.0, 0.05])
def test_even_split_auxiliary_and_repair_lie_in_U(kind, omega_min):
    A = _adj(1)
    b = Budget.build(A, mu=2.0, kind=kind, omega_min=omega_min)
    rng = np.random.default_rng(0)
    assert b.violation(b.even_split()) <= 1e-12
    for _ in range(5):
        x = rng.random(b.n) < 0.4
        w = b.auxiliary(x)
        assert b.violation(w) <= 1e-12
        noisy = b.even_split() * (1 + 1e-7 * rng.standard_normal(b.n_edges))
        assert b.violation(b.repair(noisy)) <= 1e-12


def test_receiver_even_split_is_mu_over_in_degree():
    A = _adj(2)
    b = Budget.build(A, mu=2.0)
    W = b.to_matrix(b.even_split())
    deg = A.sum(axis=1)
    np.testing.assert_allclose(W.sum(axis=1)[deg > 0], 2.0)
    i, j = np.nonzero(A)
    np.testing.assert_allclose(W[i, j], 2.0 / deg[i])


def test_auxiliary_puts_receiver_budget_on_informed_links():
    A = np.array([[0, 1, 1], [1, 0, 1], [1, 1, 0]], float)
    b = Budget.build(A, mu=2.0)
    W = b.to_matrix(b.auxiliary(np.array([True, False, False])))
    assert W[1, 0] == 2.0 and W[2, 0] == 2.0 and W[1, 2] == 0.0


@pytest.mark.parametrize("kwargs, match", [
    (dict(kind="both"), "budget must be one of receiver, sender, link"),
    (dict(mu=-1.0), "mu must be finite and > 0"),
    (dict(mu=[1.0, 2.0]), "mu must be a scalar or have length n"),
    (dict(omega_min=1.5), "omega_min = 1.5 is infeasible"),
])
def test_bad_budget_is_named(kwargs, match):
    args = dict(mu=2.0, kind="receiver", omega_min=0.0) | kwargs
    with pytest.raises(ConfigError, match=match):
        Budget.build(_adj(0, n=5, p=0.9), **args)


def test_link_needs_symmetric_adjacency():
    with pytest.raises(ConfigError, match="symmetric"):
        Budget.build(np.array([[0, 1], [0, 0]]), mu=1.0, kind="link")


def test_broadcast_time_bound_formula():
    # N0 = 14, r = 0.22, dt = 1: tau_1 = ceil(ln 14 / 0.22) = 12
    tau1 = 12.0
    expect = tau1 + 14 * np.exp(-0.22 * tau1) / (1 - np.exp(-0.22))
    assert expected_broadcast_time_bound(14, 0.22, 1.0) == pytest.approx(expect, rel=1e-14)
    assert expected_broadcast_time_bound(0, 0.22, 1.0) == 0.0
    assert expected_broadcast_time_bound(1, 0.5, 1.0) == pytest.approx(1 / (1 - np.exp(-0.5)))
