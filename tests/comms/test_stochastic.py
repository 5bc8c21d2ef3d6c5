"""Exact stochastic simulation against the exact chain (Monte Carlo, 4.5 standard errors)."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from rhcast.comms import exact, stochastic
from tests.conftest import random_rates

Z = 4.5  # standard errors allowed for every Monte Carlo comparison
SAMPLES = 20_000


def _w_and_x0():
    rng = np.random.default_rng(7)
    W = random_rates(rng, 8, 0.45)
    W += np.diag(np.ones(7), -1)  # a path 0 -> 1 -> ... -> 7 keeps every node reachable
    return W, np.eye(8, dtype=int)[0]


def test_marginals_and_broadcast_time_match_exact_chain():
    W, x0 = _w_and_x0()
    t = np.array([0.3, 0.8, 1.5, 3.0])
    T = stochastic.sample_broadcast_times(W, x0, SAMPLES, rng=11)
    emp = (T[:, None, :] <= t[:, None]).mean(axis=0)
    p = exact.marginals(W, x0, t)
    se = np.sqrt(np.maximum(p * (1 - p), 1e-12) / SAMPLES)
    assert np.all(np.abs(emp - p) <= Z * se + 1e-12), np.max(np.abs(emp - p) / se)
    tb = T.max(axis=1)
    assert abs(tb.mean() - exact.expected_broadcast_time(W, x0)) <= Z * tb.std(ddof=1) / np.sqrt(SAMPLES)
    cdf = exact.broadcast_cdf(W, x0, t)
    emp_cdf = (tb[:, None] <= t).mean(axis=0)
    assert np.all(np.abs(emp_cdf - cdf) <= Z * np.sqrt(np.maximum(cdf * (1 - cdf), 1e-12) / SAMPLES) + 1e-12)


def test_sampled_simulator_with_time_varying_rates_matches_exact_chain():
    # open-loop rates that change at every sample time; the exact answer chains the
    # transient distributions of the interval generators (same state indexing from x0)
    W, x0 = _w_and_x0()
    dt, t_end = 0.4, 1.6
    scale = lambda tk: 0.5 + (int(round(tk / dt)) % 3)  # noqa: E731
    v = None
    chain0 = exact.ReachableChain.build(W, x0)
    v = chain0.initial()
    for k in range(int(round(t_end / dt))):
        v = exact.ReachableChain.build(W * scale(k * dt), x0).propagate(v, dt)
    p = chain0.node_marginals(v)
    n_runs = 10_000
    hits = np.zeros(8)
    gen = np.random.default_rng(5)
    for _ in range(n_runs):
        run = stochastic.simulate_sampled(lambda tk, x: W * scale(tk), x0, dt=dt, t_max=t_end, rng=gen)
        hits += run.informed_times < t_end
    se = np.sqrt(np.maximum(p * (1 - p), 1e-12) / n_runs)
    assert np.all(np.abs(hits / n_runs - p) <= Z * se + 1e-12)


def test_sampled_run_records_decisions_and_counters():
    W, x0 = _w_and_x0()
    seen = []

    def policy(tk, x):
        seen.append((tk, x.sum()))
        return W

    run = stochastic.simulate_sampled(policy, x0, dt=0.5, t_max=100.0, rng=3)
    assert run.status == "complete" and np.isfinite(run.broadcast_time)
    assert run.n_decisions == len(run.decisions) == len(seen) == run.sample_times.size
    np.testing.assert_allclose(run.sample_times, 0.5 * np.arange(run.n_decisions))
    assert run.n_events == 7
    assert [s for _, s in seen] == list(run.states.sum(axis=1))
    assert run.broadcast_time <= run.sample_times[-1] + 0.5


def test_sampled_run_stops_at_t_max_when_rates_are_zero():
    run = stochastic.simulate_sampled(lambda tk, x: np.zeros((3, 3)), [1, 0, 0], dt=1.0, t_max=3.0, rng=0)
    assert run.status == "t_max" and run.n_decisions == 3 and run.n_events == 0
    assert np.isinf(run.informed_times[1:]).all()


def test_decision_objects_with_W_are_recorded():
    class D:
        def __init__(self, W):
            self.W = W

    W, x0 = _w_and_x0()
    run = stochastic.simulate_sampled(lambda tk, x: D(W), x0, dt=1.0, t_max=50.0, rng=1)
    assert all(isinstance(d, D) for d in run.decisions)


def test_same_seed_same_samples_different_seed_different():
    G = nx.fast_gnp_random_graph(200, 0.03, seed=1)
    W = nx.to_scipy_sparse_array(G, format="csr")
    x0 = np.eye(200, dtype=int)[0]
    a = stochastic.sample_broadcast_times(W, x0, 5, rng=42)
    b = stochastic.sample_broadcast_times(W, x0, 5, rng=np.random.default_rng(42))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, stochastic.sample_broadcast_times(W, x0, 5, rng=43))
    pol = lambda tk, x: W  # noqa: E731
    r1 = stochastic.simulate_sampled(pol, x0, dt=0.3, t_max=30, rng=9)
    r2 = stochastic.simulate_sampled(pol, x0, dt=0.3, t_max=30, rng=9)
    np.testing.assert_array_equal(r1.informed_times, r2.informed_times)


def test_unreachable_nodes_are_never_informed():
    W = np.zeros((3, 3))
    W[1, 0] = 1.0
    T = stochastic.broadcast_times(W, [1, 0, 0], rng=0)
    assert T[0] == 0 and np.isfinite(T[1]) and np.isinf(T[2])


def test_informed_counts():
    T = np.array([[0.0, 1.0, np.inf], [0.0, 0.5, 2.0]])
    np.testing.assert_array_equal(stochastic.informed_counts(T, [0.0, 1.0, 3.0]), [[1, 2, 2], [1, 2, 3]])
    with pytest.raises(ValueError, match="size"):
        stochastic.sample_broadcast_times(np.zeros((2, 2)), [1, 0], 0, rng=0)


def test_first_passage_is_dijkstra_on_one_exponential_per_stored_rate():
    # the documented draw: standard exponentials in storage order, divided by the rates;
    # checked against scipy's Dijkstra run here on the same draws, with and without a limit
    # (a short limit exercises the no-search shortcut)
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    rng = np.random.default_rng(3)
    for trial in range(60):
        n = int(rng.integers(2, 25))
        WT = sp.csr_matrix(random_rates(rng, n, 0.3))
        src = np.flatnonzero(rng.random(n) < 0.2)
        limit = [np.inf, 0.05, 0.5][trial % 3]
        fp = stochastic.first_passage(WT, src, rng=np.random.default_rng(trial), limit=limit)
        G = WT.copy()
        G.data = np.random.default_rng(trial).standard_exponential(G.data.size) / G.data
        if src.size:
            want = dijkstra(G, indices=src, min_only=True, limit=limit)
        else:
            want = np.full(n, np.inf)
        np.testing.assert_array_equal(fp.times, want)
        for i in np.flatnonzero(np.isfinite(fp.times) & (fp.times > 0)):
            j = fp.predecessors[i]  # the last hop of i's shortest path
            assert fp.times[j] + G[j, i] == pytest.approx(fp.times[i], rel=1e-12)
        assert np.all(fp.predecessors[~np.isfinite(fp.times) | (fp.times == 0)] == -1)


def test_first_passage_input_errors():
    import scipy.sparse as sp

    with pytest.raises(ValueError, match="square scipy.sparse"):
        stochastic.first_passage(np.zeros((2, 2)), [0], rng=0)
    with pytest.raises(ValueError, match="finite rates > 0"):
        stochastic.first_passage(sp.csr_matrix(np.array([[0, -1.0], [0, 0]])), [0], rng=0)
    with pytest.raises(ValueError, match="sources"):
        stochastic.first_passage(sp.csr_matrix((2, 2)), [2], rng=0)
    with pytest.raises(ValueError, match="limit must be > 0"):
        stochastic.first_passage(sp.csr_matrix((2, 2)), [0], rng=0, limit=0.0)
