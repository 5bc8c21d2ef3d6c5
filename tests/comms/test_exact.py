"""Exact CTMC: analytic cases, an independent expm reference, and structural invariants."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import expm_multiply

from rhcast.comms import exact
from tests.conftest import random_rates


def hypoexp_cdf(rates: np.ndarray, t: np.ndarray) -> np.ndarray:
    """CDF of a sum of independent exponentials with distinct rates (analytic formula)."""
    rates = np.asarray(rates, dtype=float)
    out = np.ones_like(t, dtype=float)
    for i, a in enumerate(rates):
        coef = np.prod([b / (b - a) for j, b in enumerate(rates) if j != i])
        out -= coef * np.exp(-a * t)
    return out


def path(rates) -> np.ndarray:
    n = len(rates) + 1
    W = np.zeros((n, n))
    for k, a in enumerate(rates):
        W[k + 1, k] = a  # k -> k + 1
    return W


def test_two_nodes_analytic():
    a = 1.7
    W = np.array([[0.0, 0.0], [a, 0.0]])
    t = np.linspace(0, 3, 7)
    p = exact.marginals(W, [1, 0], t)
    np.testing.assert_allclose(p[:, 0], 1.0)
    np.testing.assert_allclose(p[:, 1], 1 - np.exp(-a * t), atol=1e-12)
    np.testing.assert_allclose(exact.broadcast_cdf(W, [1, 0], t), 1 - np.exp(-a * t), atol=1e-12)
    assert exact.expected_broadcast_time(W, [1, 0]) == pytest.approx(1 / a, rel=1e-12)


def test_path_last_node_is_hypoexponential():
    rates = np.array([0.5, 1.3, 2.0, 3.1, 0.9])
    W = path(rates)
    x0 = np.eye(len(rates) + 1, dtype=int)[0]
    t = np.linspace(0, 8, 17)
    p = exact.marginals(W, x0, t)
    for m in range(1, len(rates) + 1):
        np.testing.assert_allclose(p[:, m], hypoexp_cdf(rates[:m], t), atol=1e-11)
    np.testing.assert_allclose(exact.broadcast_cdf(W, x0, t), hypoexp_cdf(rates, t), atol=1e-11)
    assert exact.expected_broadcast_time(W, x0) == pytest.approx(np.sum(1 / rates), rel=1e-12)


def test_star_leaves_independent():
    a = np.array([0.4, 1.0, 2.5, 0.7])
    n = len(a) + 1
    W = np.zeros((n, n))
    W[1:, 0] = a  # centre 0 sends to every leaf
    x0 = np.eye(n, dtype=int)[0]
    t = np.linspace(0, 6, 13)
    p = exact.marginals(W, x0, t)
    np.testing.assert_allclose(p[:, 1:], 1 - np.exp(-np.outer(t, a)), atol=1e-12)
    cdf = np.prod(1 - np.exp(-np.outer(t, a)), axis=1)
    np.testing.assert_allclose(exact.broadcast_cdf(W, x0, t), cdf, atol=1e-12)
    # E[max of independent exponentials] by inclusion-exclusion
    e = sum(
        (-1) ** (len(S) + 1) / a[list(S)].sum()
        for k in range(1, len(a) + 1)
        for S in itertools.combinations(range(len(a)), k)
    )
    assert exact.expected_broadcast_time(W, x0) == pytest.approx(e, rel=1e-12)


def test_against_expm_multiply_on_generator(rng):
    W = random_rates(rng, 8, 0.4)
    x0 = np.zeros(8, int)
    x0[[0, 3]] = 1
    chain = exact.ReachableChain.build(W, x0)
    Q = chain.generator()
    assert chain.n_states == 2**6
    np.testing.assert_allclose(np.asarray(Q.sum(axis=1)).ravel(), 0.0, atol=1e-12)
    for h in (0.0, 0.2, 1.0, 4.0):
        ref = expm_multiply(Q.T.tocsr() * h, chain.initial())
        np.testing.assert_allclose(chain.propagate(chain.initial(), h), ref, atol=1e-12)
        c = rng.random(chain.n_states)
        np.testing.assert_allclose(chain.propagate_back(c, h), expm_multiply(Q * h, c), atol=1e-12)
    # the operator forms agree with the matrix
    v = rng.random(chain.n_states)
    np.testing.assert_allclose(chain.forward(v), Q.T @ v, atol=1e-12)
    np.testing.assert_allclose(chain.backward(v), Q @ v, atol=1e-12)


def test_long_horizon_is_split_and_stays_a_distribution(rng):
    # Lambda * t far above the single-series limit: still a distribution, converges to full state
    W = random_rates(rng, 6, 0.6, scale=50.0) + path([1.0] * 5)
    chain = exact.ReachableChain.build(W, [1, 0, 0, 0, 0, 0])
    v = chain.propagate(chain.initial(), 40.0)
    assert v.min() >= -1e-15 and v.sum() == pytest.approx(1.0, abs=1e-11)
    assert v[chain.full] == pytest.approx(1.0, abs=1e-9)


def test_hitting_time_matches_dense_solve(rng):
    W = random_rates(rng, 7, 0.5) + path([1.0] * 6)
    x0 = np.eye(7, dtype=int)[0]
    Q = exact.ReachableChain.build(W, x0).generator().toarray()
    h = np.linalg.solve(-Q[:-1, :-1], np.ones(Q.shape[0] - 1))
    assert exact.expected_broadcast_time(W, x0) == pytest.approx(h[0], rel=1e-10)


def test_unreachable_node_gives_inf_and_all_informed_gives_zero():
    W = path([1.0, 1.0])
    W[2, 1] = 0.0  # node 2 cut off
    assert exact.expected_broadcast_time(W, [1, 0, 0]) == np.inf
    p = exact.marginals(W, [1, 0, 0], [5.0])
    assert p[0, 2] == 0.0
    assert exact.expected_broadcast_time(W, [1, 1, 1]) == 0.0
    np.testing.assert_allclose(exact.marginals(W, [1, 1, 1], [0.0, 1.0]), 1.0)


def test_sparse_and_dense_input_agree(rng):
    W = random_rates(rng, 9, 0.3)
    x0 = np.eye(9, dtype=int)[4]
    t = [0.5, 1.5]
    np.testing.assert_allclose(exact.marginals(sp.csr_matrix(W), x0, t), exact.marginals(W, x0, t), atol=1e-14)
    assert exact.expected_broadcast_time(sp.coo_matrix(W), x0) == exact.expected_broadcast_time(W, x0)


def test_more_informed_nodes_only_shrink_the_chain(rng):
    W = random_rates(rng, 12, 0.3)
    x0 = np.zeros(12, int)
    x0[:9] = 1
    assert exact.ReachableChain.build(W, x0).n_states == 8
    p = exact.marginals(W, x0, [0.0, 1.0])
    np.testing.assert_array_equal(p[0], x0)


def _generator_by_definition(W: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Dense generator over the supersets of ``x0``, entry by entry from the SI rates."""
    free = np.flatnonzero(x0 == 0)
    m = free.size
    Q = np.zeros((1 << m, 1 << m))
    for s in range(1 << m):
        x = x0.astype(bool).copy()
        x[free] = (s >> np.arange(m)) & 1
        for k, node in enumerate(free):
            if not x[node]:
                Q[s, s | (1 << k)] = W[node, x].sum()
        Q[s, s] = -Q[s].sum()
    return Q


def test_assembled_matrices_match_the_definition_for_two_chains_of_one_size(rng):
    # the sparse pattern depends on the number of uninformed nodes only and is shared
    # (cached) between chains of that size; the values must still be each chain's own
    for seed in range(2):
        W = random_rates(np.random.default_rng(seed), 7, 0.5)
        x0 = np.zeros(7, int)
        x0[[seed, 5]] = 1
        chain = exact.ReachableChain.build(W, x0)
        Q = _generator_by_definition(W, x0)
        lam = chain.uniform_rate
        P = np.eye(Q.shape[0]) + Q / lam
        np.testing.assert_allclose(chain.generator().toarray(), Q, atol=1e-13)
        np.testing.assert_allclose(chain.P.toarray(), P, atol=1e-13)
        np.testing.assert_allclose(chain.PT.toarray(), P.T, atol=1e-13)
        for M in (chain.P, chain.PT):  # sorted rows (the compiled kernels rely on it)
            assert all(np.all(np.diff(M.indices[a:b]) > 0) for a, b in zip(M.indptr[:-1], M.indptr[1:]))


def test_large_chain_assembly_path_gives_the_same_matrices(rng, monkeypatch):
    # chains above the pattern-cache size are assembled in one pass: the same matrices
    W = random_rates(rng, 8, 0.5)
    x0 = np.eye(8, dtype=int)[2]
    cached = exact.ReachableChain.build(W, x0)
    monkeypatch.setattr(exact, "_PATTERN_CACHE_MAX_M", -1)
    direct = exact.ReachableChain.build(W, x0)
    for tr in (False, True):
        for un in (False, True):
            a = cached._assemble(transpose=tr, uniformized=un)
            b = direct._assemble(transpose=tr, uniformized=un)
            np.testing.assert_array_equal(a.indptr, b.indptr)
            np.testing.assert_array_equal(a.indices, b.indices)
            np.testing.assert_array_equal(a.data, b.data)
