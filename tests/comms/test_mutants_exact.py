"""Exact chain: reachability, hitting times of every state and the error budget ``tol``.

References are built in the test from the definitions (docs/models.md): a graph search for
reachability, the generator written state by state from ``W`` for the hitting times, and the
analytic two-node marginal for ``tol``. Added after mutation testing (docs/testing.md).
"""

from __future__ import annotations

import warnings

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp

from rhcast.comms import exact
from rhcast.errors import ExactLimitError
from tests.conftest import random_rates


def reachable_by_search(W: np.ndarray, informed: np.ndarray) -> np.ndarray:
    """Nodes reachable from ``informed`` along edges j -> i with ``W[i, j] > 0`` (networkx BFS)."""
    n = W.shape[0]
    G = nx.DiGraph()
    G.add_nodes_from(range(n))
    G.add_edges_from((j, i) for i in range(n) for j in range(n) if i != j and W[i, j] > 0)
    out = np.zeros(n, dtype=bool)
    for s in np.flatnonzero(informed):
        out[s] = True
        out[list(nx.descendants(G, s))] = True
    return out


def local_states(n: int, x0: np.ndarray) -> list[np.ndarray]:
    """Informed masks of the local states ``b``: bit ``k`` of ``b`` = ``k``-th uninformed node."""
    free = np.flatnonzero(x0 == 0)
    states = []
    for b in range(1 << free.size):
        x = x0.astype(bool).copy()
        x[free[[k for k in range(free.size) if b >> k & 1]]] = True
        states.append(x)
    return states


def generator_by_definition(W: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Dense ``Q`` over the local states: node ``i`` is informed at rate ``sum_j W[i, j] X_j``."""
    states = local_states(W.shape[0], x0)
    index = {tuple(x): b for b, x in enumerate(states)}
    Q = np.zeros((len(states), len(states)))
    for b, x in enumerate(states):
        for i in np.flatnonzero(~x):
            rate = sum(W[i, j] for j in np.flatnonzero(x) if j != i)
            y = x.copy()
            y[i] = True
            Q[b, index[tuple(y)]] += rate
            Q[b, b] -= rate
    return Q


def graphs(seed: int, count: int):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        n = int(rng.integers(2, 7))
        W = random_rates(rng, n, float(rng.uniform(0.2, 0.7)))
        W[rng.random((n, n)) < 0.3] = 1.0  # exact unit rates occur in practice
        np.fill_diagonal(W, 0.0)
        x0 = (rng.random(n) < 0.3).astype(int)
        x0[rng.integers(n)] = 1
        yield W, x0


@pytest.mark.parametrize("seed", range(3))
def test_reachable_is_the_directed_graph_search(seed):
    for W, x0 in graphs(seed, 40):
        got = exact.reachable(sp.csr_matrix(W), x0.astype(bool))
        np.testing.assert_array_equal(got, reachable_by_search(W, x0))


def test_reachable_follows_edge_direction():
    W = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # only 0 -> 1
    np.testing.assert_array_equal(exact.reachable(sp.csr_matrix(W), np.array([False, True, False])),
                                  [False, True, False])
    np.testing.assert_array_equal(exact.reachable(sp.csr_matrix(W), np.array([True, False, False])),
                                  [True, True, False])


@pytest.mark.parametrize("seed", range(2))
def test_hitting_time_of_every_state_solves_the_generator_system(seed):
    """``h = (-Q_TT)^{-1} 1`` on the states that can reach the full state, ``inf`` elsewhere."""
    checked_inf = 0
    for W, x0 in graphs(100 + seed, 30):
        states = local_states(W.shape[0], x0)
        Q = generator_by_definition(W, x0)
        finite = np.array([reachable_by_search(W, x).all() for x in states])
        ref = np.full(len(states), np.inf)
        ref[-1] = 0.0
        T = np.flatnonzero(finite[:-1])  # transient states that reach the full state
        if T.size:
            ref[T] = np.linalg.solve(-Q[np.ix_(T, T)], np.ones(T.size))
        chain = exact.ReachableChain.build(W, x0)
        np.testing.assert_allclose(chain.generator().toarray(), Q, rtol=1e-14, atol=1e-14)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # inf for unreachable states comes without warnings
            h = chain.hitting_time()
        np.testing.assert_array_equal(np.isinf(h), np.isinf(ref))
        np.testing.assert_allclose(h[~np.isinf(ref)], ref[~np.isinf(ref)], rtol=1e-10)
        checked_inf += int(np.isinf(ref).sum())
    assert checked_inf > 0  # the cases include unreachable nodes


@pytest.mark.parametrize("tol", [1e-1, 1e-3, 1e-6, 1e-13])
def test_tol_is_the_total_variation_budget_per_output_time(tol):
    """Two nodes, 0 -> 1 at rate a: ``Pr(X_1(t) = 1) = 1 - e^{-a t}``.

    Each output time propagates from the previous one with error ``<= tol``, so the ``k``-th
    (1-based) is within ``k tol``.
    """
    a, t = 2.0, np.array([0.4, 1.5, 3.0])
    W = np.array([[0.0, 0.0], [a, 0.0]])
    ref = 1 - np.exp(-a * t)
    budget = tol * np.arange(1, t.size + 1) + 1e-15
    errors = {
        "marginals": exact.marginals(W, [1, 0], t, tol=tol)[:, 1] - ref,
        "broadcast_cdf": exact.broadcast_cdf(W, [1, 0], t, tol=tol) - ref,
        "expected_informed": exact.expected_informed(W, [1, 0], t, tol=tol) - 1 - ref,
    }
    for name, err in errors.items():
        assert np.all(np.abs(err) <= budget), name
        if tol >= 1e-3:
            # the series really is cut at the budget: a loose tol buys a cheaper, less exact answer
            assert np.abs(err[0]) > 1e-3 * tol, name


def test_slow_chain_uniformized_below_unit_rate():
    """Path 0 -> 1 -> 2 at rates 0.3, 0.2 (every exit rate < 1): node 2 is hypoexponential.

    ``Pr(X_2(t) = 1) = 1 - (b e^{-a t} - a e^{-b t}) / (b - a)``; the uniformisation rate is
    0.3 here, so the jump matrix must be built with that rate and not a floor of 1.
    """
    a, b = 0.3, 0.2
    W = np.array([[0.0, 0.0, 0.0], [a, 0.0, 0.0], [0.0, b, 0.0]])
    t = np.array([0.5, 2.0, 7.0])
    p = exact.marginals(W, [1, 0, 0], t)
    np.testing.assert_allclose(p[:, 1], 1 - np.exp(-a * t), atol=1e-12)
    np.testing.assert_allclose(p[:, 2], 1 - (b * np.exp(-a * t) - a * np.exp(-b * t)) / (b - a), atol=1e-12)


def test_limit_on_uninformed_nodes_is_inclusive_and_names_the_alternatives():
    W = np.ones((4, 4)) - np.eye(4)
    x0 = [1, 0, 0, 0]
    assert exact.ReachableChain.build(W, x0, max_uninformed=3).n_states == 8  # exactly at the limit
    with pytest.raises(ExactLimitError, match=r"2\^3 states.*moment_closure"):
        exact.ReachableChain.build(W, x0, max_uninformed=2)


def test_chain_is_read_only_and_its_jump_matrices_are_valid_transposes():
    W, x0 = next(graphs(7, 1))
    n = W.shape[0]
    chain = exact.ReachableChain.build(W, x0)
    assert chain.n == n
    for arr in (chain.informed, chain.free, chain.rates, chain.total):
        assert not arr.flags.writeable
        with pytest.raises(ValueError):
            arr.flat[0] = arr.flat[0]
    # P = I + Q / Lambda from the generator written state by state; PT its transpose, both
    # well-formed CSR (column indices in range and sorted within rows)
    Q = generator_by_definition(W, x0)
    lam = float(np.max(-np.diag(Q)))
    for M, ref in ((chain.P, np.eye(len(Q)) + Q / lam), (chain.PT, (np.eye(len(Q)) + Q / lam).T)):
        M.check_format(full_check=True)
        assert M.indices.min() >= 0 and M.indices.max() < len(Q)
        np.testing.assert_allclose(M.toarray(), ref, rtol=1e-14, atol=1e-15)
