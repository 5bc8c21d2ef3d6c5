"""The link layer, the transmission draw and the first-passage primitive per physics step:
the compiled kernels (``link_update``, ``gather_refresh``, ``frontier_size``,
``frontier_fires``, ``fp_delays``) against the numpy path bit for bit, and the public
semantics against independent references (pymunk's segment queries, brute-force distances,
the exponential and Erlang laws)."""

from __future__ import annotations

import math

import numpy as np
import pymunk
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from rhcast.comms import _jit
from rhcast.comms.channel import (TREE_FILTER, ConstantBeta, ExponentialBeta, InverseSquareBeta, LinkLayer,
                                  _transmit, link_state, transmit)
from rhcast.comms.stochastic import _first_passage, first_passage

pytestmark = pytest.mark.skipif(not _jit.jit_available(), reason="numba is not available")

FIELDS = ("pairs", "distance", "in_range", "los", "rate")
CACHES = ("_vi", "_vj", "_codes", "_anc", "_has", "_cand_row", "_cand_tree", "_cand_cx", "_cand_cy", "_cand_r2")


def _with(flag: bool, fn, *args, **kwargs):
    _jit.use_jit(flag)
    try:
        return fn(*args, **kwargs)
    finally:
        _jit.use_jit(True)


def _walk(rng, n, steps, box, *, pause_every=0):
    """Robot positions of a random walk with speed changes, pauses (nobody moves) and single
    movers (one robot moves, the others hold)."""
    P = rng.uniform(0.0, box, (n, 2))
    V = rng.normal(0.0, 0.15, (n, 2))
    out = []
    for k in range(steps):
        if k % 37 == 0:
            V = rng.normal(0.0, 0.15, (n, 2))
        if pause_every and k % pause_every in (1, 2):
            pass  # nobody moves
        elif pause_every and k % pause_every == 3:
            P = P.copy()
            P[k % n] += V[k % n]
        else:
            P = np.clip(P + V, 0.0, box)
        out.append(np.array(P, copy=True))
    return out


@pytest.mark.parametrize("seed, margin, beta", [
    (0, 1.0, ConstantBeta(beta0=1.0)),
    (1, 0.5, InverseSquareBeta(beta0=2.0, length=6.0)),
    (2, 0.0, ConstantBeta(beta0=0.5)),
    (3, 0.8, ExponentialBeta(beta0=1.5, length=9.0)),  # rates from the model, in Python
])
def test_link_updates_equal_the_numpy_path_bit_for_bit(seed, margin, beta):
    # every update's state, the counters and the caches themselves (candidate trees in the
    # same order), over rebuilds, refreshes and steps where nobody or one robot moves
    rng = np.random.default_rng(seed)
    trees = rng.uniform(-5.0, 45.0, (400, 2))
    radii = rng.uniform(0.2, 0.7, 400)
    layers = {flag: LinkLayer(trees, radii, R=11.0, beta=beta, planning_range=14.0, margin=margin)
              for flag in (True, False)}
    for P in _walk(rng, 12, 260, 40.0, pause_every=9):
        states = {flag: _with(flag, layer.update, P) for flag, layer in layers.items()}
        for name in FIELDS:
            np.testing.assert_array_equal(getattr(states[True], name), getattr(states[False], name))
            assert getattr(states[True], name).dtype == getattr(states[False], name).dtype
        for name in CACHES:
            np.testing.assert_array_equal(getattr(layers[True], name), getattr(layers[False], name))
    a, b = layers[True].stats, layers[False].stats
    assert a == b
    assert a.rebuilds > 2 and a.refreshes > 20 and a.los_pairs > 500


def test_switching_paths_between_updates_keeps_the_layer_exact():
    # the compiled and numpy updates share the layer's caches: alternating them gives the
    # states of either path alone
    rng = np.random.default_rng(7)
    trees = rng.uniform(0.0, 30.0, (200, 2))
    mixed = LinkLayer(trees, 0.4, R=10.0, beta=1.0, planning_range=12.0, margin=0.6)
    ref = LinkLayer(trees, 0.4, R=10.0, beta=1.0, planning_range=12.0, margin=0.6)
    for k, P in enumerate(_walk(rng, 9, 150, 30.0, pause_every=7)):
        got = _with(k % 3 != 0, mixed.update, P)
        want = _with(False, ref.update, P)
        for name in FIELDS:
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    assert mixed.stats == ref.stats


def _space(trees, radii):
    space = pymunk.Space()
    for (x, y), r in zip(trees, radii):
        c = pymunk.Circle(space.static_body, float(r), offset=(float(x), float(y)))
        c.filter = TREE_FILTER
        space.add(c)
    return space


@pytest.mark.parametrize("flag", [True, False])
def test_link_layer_agrees_with_the_space_queries_along_a_walk(flag):
    # the reference: one pymunk segment query per in-range pair at every step
    rng = np.random.default_rng(11)
    trees = rng.uniform(0.0, 30.0, (150, 2))
    radii = rng.uniform(0.3, 0.6, 150)
    space = _space(trees, radii)
    layer = LinkLayer(trees, radii, R=9.0, beta=1.0, planning_range=11.0, margin=0.7)
    disagree = 0
    for P in _walk(rng, 8, 120, 30.0, pause_every=11):
        got = _with(flag, layer.update, P)
        want = link_state(space, P, R=9.0, beta=1.0, planning_range=11.0)
        np.testing.assert_array_equal(got.pairs, want.pairs)
        np.testing.assert_array_equal(got.in_range, want.in_range)
        np.testing.assert_allclose(got.distance, want.distance, rtol=0, atol=1e-12)
        disagree += int(np.count_nonzero(got.los != want.los))
    assert disagree == 0


def test_the_same_state_is_the_same_object():
    # callers (the world's quiet-step shortcut, the loop's ledger) cache by identity: a state
    # equal to the last one is handed out again, and equal pairs share one array
    for flag in (True, False):
        layer = LinkLayer([[5.0, 0.2]], 0.5, R=20.0, beta=1.0, margin=1.0)
        P = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [50.0, 50.0]])
        a = _with(flag, layer.update, P)
        assert _with(flag, layer.update, P.copy()) is a  # nobody moved
        Q = P.copy()
        Q[3] += 0.3  # only a robot without listed pairs moved: the same state
        assert _with(flag, layer.update, Q) is a
        R_ = Q.copy()
        R_[2] += 0.01  # a pair's distance changed: a new state on the same pairs
        b = _with(flag, layer.update, R_)
        assert b is not a and b.pairs is a.pairs
        assert not np.array_equal(b.distance, a.distance)
        for name in FIELDS:
            assert not getattr(b, name).flags.writeable
        assert a.los.tolist() == [False, True, True]  # the tree blocks 0-1


def _seg_dist(p, a, b):
    """Distance from point p to the segment [a, b] (an independent formula)."""
    ab = b - a
    L2 = float(ab @ ab)
    s = 0.0 if L2 == 0 else min(1.0, max(0.0, float((p - a) @ ab) / L2))
    return float(np.linalg.norm(p - (a + s * ab)))


@pytest.mark.parametrize("layout", ["uniform", "line", "one", "outside"])
def test_refreshed_candidates_are_the_trees_near_each_segment(layout):
    # after the first update every in-range pair's candidates are exactly the trees whose
    # disc grown by the margin meets its segment (brute force), in tree order, whatever the
    # grid: trees on a line (a flat grid), a single tree, robots outside the trees' box
    rng = np.random.default_rng(5)
    if layout == "uniform":
        trees = rng.uniform(0.0, 30.0, (300, 2))
    elif layout == "line":
        trees = np.column_stack([np.linspace(0.0, 30.0, 60), np.full(60, 12.0)])
    elif layout == "one":
        trees = np.array([[14.0, 15.0]])
    else:
        trees = rng.uniform(10.0, 12.0, (40, 2))
    radii = rng.uniform(0.2, 0.6, trees.shape[0])
    margin = 0.9
    P = rng.uniform(-3.0, 33.0, (10, 2))
    layer = LinkLayer(trees, radii, R=18.0, beta=1.0, margin=margin)
    _with(True, layer.update, P)
    reach = margin + 1e-6
    for k in np.flatnonzero(layer._has):
        a, b = P[layer._vi[k]], P[layer._vj[k]]
        got = layer._cand_tree[layer._cand_row == k]
        dist = np.array([_seg_dist(c, a, b) for c in trees])
        sure_in = np.flatnonzero(dist < radii + reach - 1e-9)
        sure_out = np.flatnonzero(dist > radii + reach + 1e-9)
        assert np.all(np.diff(got) > 0)
        assert set(sure_in) <= set(got.tolist()) and not set(sure_out) & set(got.tolist())
    assert layer._has.any()


def test_a_forest_without_trees():
    for flag in (True, False):
        layer = LinkLayer(np.zeros((0, 2)), np.zeros(0), R=10.0, beta=1.0)
        st = _with(flag, layer.update, [[0.0, 0.0], [3.0, 4.0], [30.0, 0.0]])
        assert st.pairs.tolist() == [[0, 1]] and st.los.tolist() == [True] and st.distance.tolist() == [5.0]


# ----------------------------------------------------------------------------- transmissions

def _random_step(rng, n, p_up, rate_hi):
    pairs = np.array([(a, b) for a in range(n) for b in range(a + 1, n)], dtype=np.int64)
    rate = np.where(rng.random(len(pairs)) < p_up, rng.uniform(0.0, rate_hi, len(pairs)), 0.0)
    x = rng.random(n) < rng.uniform(0.05, 0.6)
    x[rng.integers(n)] = True
    return x, pairs, rate


def test_transmissions_with_relays_equal_the_numpy_draws():
    # fast links and long steps: messages relayed within the step (a sender informed in the
    # same step); the same times, receivers, senders and generator state on both paths
    rng = np.random.default_rng(3)
    relays = fired = 0
    for trial in range(150):
        x, pairs, rate = _random_step(rng, 14, 0.25, 40.0)
        h = float(rng.choice([0.02, 0.1, 0.5]))
        out = {}
        for flag in (True, False):
            g = np.random.default_rng(trial)
            out[flag] = (_with(flag, transmit, x, pairs, rate, h, rng=g), g.bit_generator.state)
        (a, ga), (b, gb) = out[True], out[False]
        for name in ("time", "receiver", "sender"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert ga == gb
        fired += int(a.receiver.size > 0)
        relays += int(np.count_nonzero(~x[a.sender]))
    assert fired > 50 and relays > 20


def test_the_quick_test_draws_one_exponential_per_frontier_edge_and_reaches_nobody():
    # slow links over one physics step: almost never fires. Both paths draw exactly one
    # standard exponential per directed edge into an uninformed node and return nothing;
    # with no up link across the frontier nothing is drawn at all
    rng = np.random.default_rng(8)
    quiet = 0
    for trial in range(200):
        x, pairs, rate = _random_step(rng, 10, 0.3, 0.05)
        up = rate > 0
        n_edges = int(np.count_nonzero(up & ~x[pairs[:, 0]]) + np.count_nonzero(up & ~x[pairs[:, 1]]))
        frontier = bool(np.any(up & (x[pairs[:, 0]] != x[pairs[:, 1]])))
        for flag in (True, False):
            g = np.random.default_rng(trial)
            tx = _with(flag, _transmit, x, pairs, rate, 0.02, g)
            ref = np.random.default_rng(trial)
            if frontier:
                ref.standard_exponential(n_edges)
            assert g.bit_generator.state == ref.bit_generator.state
            if not frontier:
                assert tx is None
            elif tx.receiver.size == 0:
                quiet += flag
    assert quiet > 100


@pytest.mark.parametrize("flag", [True, False])
def test_one_link_fires_within_h_with_probability_one_minus_exp(flag):
    # a single link of rate lam over a step h: Pr(transmission) = 1 - exp(-lam h) and the
    # time given a transmission is Exp(lam) truncated to [0, h): mean 1/lam - h/(e^{lam h} - 1)
    lam, h, N = 3.0, 0.2, 20000
    g = np.random.default_rng(123)
    x = np.array([True, False])
    pairs = np.array([[0, 1]], dtype=np.int64)
    rate = np.array([lam])
    times = [t.time[0] for t in (_with(flag, _transmit, x, pairs, rate, h, g) for _ in range(N)) if t.receiver.size]
    p = 1.0 - math.exp(-lam * h)
    assert abs(len(times) / N - p) < 4.0 * math.sqrt(p * (1 - p) / N)
    mean = 1.0 / lam - h / math.expm1(lam * h)
    var = np.var(times)
    assert abs(np.mean(times) - mean) < 4.0 * math.sqrt(var / len(times))


@pytest.mark.parametrize("flag", [True, False])
def test_a_relay_within_a_step_follows_the_erlang_law(flag):
    # a chain 0 - 1 - 2 of rate lam: node 2 is informed within h (through 1, in the same
    # step) with probability Pr(Erlang(2, lam) <= h) = 1 - exp(-lam h) (1 + lam h)
    lam, h, N = 4.0, 0.3, 20000
    g = np.random.default_rng(9)
    x = np.array([True, False, False])
    pairs = np.array([[0, 1], [1, 2]], dtype=np.int64)
    rate = np.array([lam, lam])
    hits = 0
    for _ in range(N):
        tx = _with(flag, _transmit, x, pairs, rate, h, g)
        if tx.receiver.size == 2:
            assert tx.receiver.tolist() == [1, 2] and tx.sender.tolist() == [0, 1] and tx.time[0] < tx.time[1] < h
            hits += 1
    p = 1.0 - math.exp(-lam * h) * (1.0 + lam * h)
    assert abs(hits / N - p) < 4.0 * math.sqrt(p * (1 - p) / N)


@pytest.mark.parametrize("limit", [0.05, 1.0, np.inf])
def test_first_passage_is_the_same_with_and_without_the_kernels(limit):
    # the public primitive on random sparse graphs (int32 and int64 index arrays, sources of
    # any size): the same times, predecessors and generator state
    rng = np.random.default_rng(17)
    for trial in range(40):
        n = int(rng.integers(2, 25))
        A = (rng.random((n, n)) < 0.25) * rng.uniform(0.1, 5.0, (n, n))
        np.fill_diagonal(A, 0.0)
        WT = sp.csr_matrix(A)
        if trial % 2:
            WT.indptr = WT.indptr.astype(np.int64)
            WT.indices = WT.indices.astype(np.int64)
        src = rng.choice(n, size=int(rng.integers(0, 3)), replace=False)
        out = {}
        for flag in (True, False):
            g = np.random.default_rng(trial)
            out[flag] = (_with(flag, first_passage, WT, src, rng=g, limit=limit), g.bit_generator.state)
        (a, ga), (b, gb) = out[True], out[False]
        np.testing.assert_array_equal(a.times, b.times)
        np.testing.assert_array_equal(a.predecessors, b.predecessors)
        assert ga == gb


def test_first_passage_delays_are_clipped_like_numpy():
    # tiny draws over large rates underflow towards 0: the kernel's max(e / w, tiny) is
    # numpy's np.maximum, bit for bit (also for subnormal quotients)
    k = _jit.kernel("fp_delays")
    e = np.array([4.0, 1e-300, 5e-324, 1.0, 2.5])
    w = np.array([3.0, 1e10, 1.0, 7.0, 1e-300])
    indptr = np.array([0, 1, 5], dtype=np.int32)  # row 0: entry 0; row 1: entries 1-4
    delay, fires = k(e, w, indptr, np.array([0], dtype=np.int64), 0.5)
    np.testing.assert_array_equal(delay, np.maximum(e / w, np.finfo(float).tiny))
    assert not fires  # row 0's only delay is 4 / 3
    assert k(e, w, indptr, np.array([1], dtype=np.int64), 0.5)[1]
    assert not k(e, w, indptr, np.zeros(0, dtype=np.int64), 0.5)[1]


def test_the_compiled_search_is_csgraphs_dijkstra():
    # random graphs, some with weights on a coarse grid (exact ties between paths): the
    # distances are always csgraph's; so are the predecessors unless the kernel reports a
    # tie, and first_passage then asks csgraph, so its result is csgraph's in every case
    search = _jit.kernel("fp_search")
    rng = np.random.default_rng(4)
    ties = plain = 0
    for trial in range(600):
        n = int(rng.integers(1, 30))
        A = (rng.random((n, n)) < rng.uniform(0.05, 0.5)) * rng.exponential(1.0, (n, n))
        if trial % 3 == 0:
            A = np.ceil(A * 4) / 4
        np.fill_diagonal(A, 0.0)
        G = sp.csr_matrix(A)
        src = rng.choice(n, size=int(rng.integers(1, min(n, 4) + 1)), replace=True)
        limit = float(rng.choice([0.3, 1.0, np.inf]))
        d0, p0, _ = dijkstra(G, directed=True, indices=src, min_only=True, limit=limit, return_predecessors=True)
        p0 = np.where(p0 < 0, -1, p0)
        d1, p1, tie = search(G.indptr, G.indices, G.data, n, src.astype(np.int64), limit)
        np.testing.assert_array_equal(d1, d0)
        if tie:
            ties += 1
        else:
            plain += 1
            np.testing.assert_array_equal(p1, p0)
        class _Fixed:  # a generator whose standard exponentials give the weights of G
            def standard_exponential(self, k):
                return G.data.copy()

        fp = _first_passage(G.indptr, G.indices, np.ones(G.nnz), n, src.astype(np.int64), _Fixed(), limit)
        np.testing.assert_array_equal(fp.times, d0)
        np.testing.assert_array_equal(fp.predecessors, p0)
    assert ties > 20 and plain > 300


@pytest.mark.parametrize("n", [0, 1, 2, 5, 40, 150])
def test_a_rebuild_lists_the_same_pairs_as_the_kd_tree(n):
    # clustered, spread-out and coincident robots: the compiled rebuild's robot grid lists
    # the numpy path's pairs (kd-tree, then the exact distance), with the caches carried over
    rng = np.random.default_rng(n)
    trees = rng.uniform(0.0, 400.0, (300, 2))
    layers = {flag: LinkLayer(trees, 0.5, R=15.0, beta=1.0, planning_range=18.0, margin=1.0)
              for flag in (True, False)}
    for layout in range(4):
        if layout == 0:
            P = rng.uniform(0.0, 400.0, (n, 2))  # spread (cells grow beyond the range)
        elif layout == 1:
            P = rng.normal(50.0, 6.0, (n, 2))  # a cluster: many pairs
        elif layout == 2:
            P = np.repeat(rng.uniform(0, 40, (max(n // 2, 1), 2)), 2, axis=0)[:n]  # coincident robots
        else:
            P = np.column_stack([np.arange(n) * 20.0, np.zeros(n)])  # exactly at the range, in a row
        for flag, layer in layers.items():
            _with(flag, layer.update, P)
            _with(flag, layer._rebuild, P)  # and again, carrying the caches over
        for name in CACHES:
            np.testing.assert_array_equal(getattr(layers[True], name), getattr(layers[False], name))
    assert layers[True].stats == layers[False].stats
