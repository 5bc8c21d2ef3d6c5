"""The RK45-kinks integrator's parts against their definitions (found by mutation testing,
docs/testing.md, "Run 4").

The helpers against the formulas they implement (CSR gathers, the cubic Hermite interpolant,
the safeguarded root, the sub-interval schedule); the subsystems of a step against a graph
search over the closure's equations written out term by term; the work counters against
counts taken at the right-hand sides; the global error against a tightly converged DOP853
solution, which must shrink with the tolerance.
"""

from __future__ import annotations

import functools

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from rhcast.comms import _closure_kinks as kinks
from rhcast.comms import moment_closure

# --------------------------------------------------------------------------- helpers


def test_csr_gathers_are_the_rows_concatenated():
    rng = np.random.default_rng(0)
    D = (rng.random((9, 7)) < 0.3) * 1.0
    D[[2, 5, 8]] = 0.0  # empty rows, the last one included
    A = sp.csr_matrix(D)
    A.indices = A.indices.astype(np.int32)
    for nodes in (np.array([], dtype=np.int64), np.array([3]), np.arange(9), np.array([8, 0, 8, 2]),
                  np.flatnonzero(np.diff(A.indptr) == 0)):
        want = np.concatenate([A.indices[A.indptr[v]:A.indptr[v + 1]] for v in nodes] or [np.zeros(0, np.int32)])
        got = kinks._gather_csr(A.indptr, A.indices, nodes)
        np.testing.assert_array_equal(got, want)
        assert got.dtype == A.indices.dtype
        pos = np.concatenate([np.arange(A.indptr[v], A.indptr[v + 1]) for v in nodes] or [np.zeros(0, int)])
        np.testing.assert_array_equal(kinks._gather_range(A.indptr, nodes), pos)
    assert np.diff(A.indptr).min() == 0  # some rows are empty


def test_hermite_cubic_meets_its_end_values_and_slopes():
    rng = np.random.default_rng(1)
    y0, y1, m0, m1 = rng.normal(size=(4, 50))
    c = kinks._hermite_coefs(y0, y1, m0, m1)
    np.testing.assert_allclose(kinks._poly(c, 0.0), y0, atol=1e-15)
    np.testing.assert_allclose(kinks._poly(c, 1.0), y1, atol=1e-14)
    np.testing.assert_allclose(kinks._dpoly(c, 0.0), m0, atol=1e-15)
    np.testing.assert_allclose(kinks._dpoly(c, 1.0), m1, atol=1e-14)
    tau = rng.uniform(0, 1, 50)
    for k in range(50):
        p = np.polynomial.Polynomial([c[0][k], c[1][k], c[2][k], c[3][k]])
        assert kinks._poly(tuple(ci[k] for ci in c), tau[k]) == pytest.approx(p(tau[k]), abs=1e-14)
        assert kinks._dpoly(tuple(ci[k] for ci in c), tau[k]) == pytest.approx(p.deriv()(tau[k]), abs=1e-13)


def test_cubic_root_without_a_sign_change_or_with_a_root_at_an_end():
    # no sign change: the end with the smaller magnitude; a root at an end: that end
    coef = (np.array([0.2, -3.0, 0.0, 1.0, 0.5]),
            np.array([0.1, 1.0, 1.0, -1.0, 0.0]),
            np.array([0.0, 0.5, 0.0, 0.0, -0.5]),
            np.array([0.0, 0.0, 0.0, 0.0, 0.0]))
    # values at 1: 0.3, -1.5, 1.0, 0.0, 0.0
    np.testing.assert_array_equal(kinks._cubic_root(coef), [0.0, 1.0, 0.0, 1.0, 1.0])
    # a linear function: Newton lands on the root at once
    lin = (np.array([-0.25]), np.array([1.0]), np.array([0.0]), np.array([0.0]))
    assert kinks._cubic_root(lin)[0] == 0.25
    # a cubic whose root Newton would overshoot from the secant start: the bracket holds
    c = np.polynomial.polynomial.polyfromroots([0.9, -0.95, 5.0]) * -1.0
    r = kinks._cubic_root(tuple(np.array([v]) for v in c))
    assert r[0] == pytest.approx(0.9, abs=1e-12)


def _schedule_reference(cluster, theta, n_clusters):
    """The schedule from its definition: per cluster, the events inside (END, 1 - END) in
    time order, each merged into the last kept one when within MERGE of it."""
    kept = [[] for _ in range(n_clusters)]
    boundary = np.zeros(cluster.size, dtype=np.int64)
    for k in sorted(range(cluster.size), key=lambda k: (cluster[k], theta[k])):
        c, t = cluster[k], theta[k]
        if not (kinks._END < t < 1.0 - kinks._END):
            continue
        if kept[c] and t - kept[c][-1] <= kinks._MERGE:
            boundary[k] = len(kept[c])
            continue
        kept[c].append(t)
        boundary[k] = len(kept[c])
    P = max(len(v) for v in kept) + 1
    T0 = np.zeros((n_clusters, P))
    L = np.zeros((n_clusters, P))
    for c, ts in enumerate(kept):
        bounds = [0.0, *ts, 1.0]
        T0[c, :len(bounds) - 1] = bounds[:-1]
        L[c, :len(bounds) - 1] = np.diff(bounds)
        T0[c, len(bounds) - 1:] = 1.0
    return T0, L, boundary


def test_schedule_against_its_definition_on_random_events():
    rng = np.random.default_rng(2)
    for _ in range(200):
        C = int(rng.integers(1, 5))
        m = int(rng.integers(1, 12))
        cluster = rng.integers(0, C, m)
        theta = rng.choice([rng.uniform(0, 1), 0.0, 1.0, 1e-13, 1 - 1e-13, 0.5], m,
                           p=[0.0, 0.05, 0.05, 0.05, 0.05, 0.8]) if rng.random() < 0.2 else rng.uniform(0, 1, m)
        theta = np.where(rng.random(m) < 0.2, np.round(theta, 1), theta)  # some exact ties and near-ties
        T0, L, boundary = kinks._schedule(cluster, theta, C)
        rT0, rL, rb = _schedule_reference(cluster, theta, C)
        np.testing.assert_allclose(T0, rT0, atol=0, rtol=0)
        np.testing.assert_allclose(L, rL, atol=1e-15)
        np.testing.assert_array_equal(boundary, rb)
        np.testing.assert_allclose(L.sum(axis=1), 1.0, atol=1e-15)


# --------------------------------------------------------------------------- the subsystems of a step


def _terms_written_out(n, rows, cols):
    """(row fed, operands read) of every term q = kind * E + e, from the closure's equations."""
    E = rows.size
    feeds, reads = np.empty(4 * E, dtype=np.int64), []
    for e, (i, j) in enumerate(zip(rows.tolist(), cols.tolist())):
        eq = [(i, {i, 2 * n + i, j}),                   # a: min(1 - ui_i, un_i, ui_j) feeds ui_i
              (n + i, {n + i, 3 * n + i, n + j}),       # b: max(0, li_j - li_i, ln_i + li_j - 1) feeds li_i
              (2 * n + i, {2 * n + i, n + j}),          # c: max(0, un_i + li_j - 1) feeds un_i
              (3 * n + i, {3 * n + i, j})]              # d: min(ln_i, ui_j) feeds ln_i
        for kind, (row, ops) in enumerate(eq):
            feeds[kind * E + e] = row
    for q in range(4 * E):
        kind, e = divmod(q, E)
        i, j = int(rows[e]), int(cols[e])
        reads.append([{i, 2 * n + i, j}, {n + i, 3 * n + i, n + j}, {2 * n + i, n + j}, {3 * n + i, j}][kind])
    return feeds, reads


def _subsystems_reference(n, rows, cols, q, hops):
    N = 4 * n
    feeds, reads = _terms_written_out(n, rows, cols)
    readers = [set() for _ in range(N)]  # rows whose terms read each entry
    for t, ops in enumerate(reads):
        for o in ops:
            readers[o].add(int(feeds[t]))
    core = {int(feeds[t]) for t in q}
    frontier = set(core)
    for _ in range(hops - 1):
        frontier = {r for o in frontier for r in readers[o]} - core
        core |= frontier
    core = sorted(core)
    idx = {r: k for k, r in enumerate(core)}
    G = nx.Graph()
    G.add_nodes_from(range(len(core)))
    for o in core:
        for r in readers[o]:
            if r in idx:
                G.add_edge(idx[o], idx[r])
    subsystems = []
    cluster_of = {}
    for comp in nx.connected_components(G):
        rows_c = {core[k] for k in comp}
        for r in rows_c:
            cluster_of[r] = frozenset(rows_c)
        subsystems.append(frozenset(rows_c | {r for o in rows_c for r in readers[o]}))
    terms_of_row = [[] for _ in range(N)]
    for t in range(4 * rows.size):
        terms_of_row[int(feeds[t])].append(t)
    return subsystems, cluster_of, terms_of_row


@pytest.mark.parametrize("seed", range(6))
def test_step_subsystems_are_the_dependency_hops_of_the_kinks(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(6, 25))
    G = nx.gnp_random_graph(n, 3.0 / n, seed=seed, directed=True)
    W = nx.to_numpy_array(G) * rng.uniform(0.2, 2.0, (n, n))
    cl = moment_closure.Closure(W)
    integ = kinks.KinkRK45(cl.n, cl.rows, cl.cols, cl.w, cl.rhs_codes)
    E = cl.rows.size
    if E == 0:
        pytest.skip("no edges")
    for hops in (1, 2, 3):
        integ.hops = hops
        q = np.unique(rng.integers(0, 4 * E, int(rng.integers(1, 6))))
        X = np.zeros(q.size, dtype=np.int8)
        Y = np.ones(q.size, dtype=np.int8)
        theta = rng.uniform(0, 1, q.size)
        plan = kinks._Plan.build(integ, q, X, Y, theta)
        subsystems, cluster_of, terms_of_row = _subsystems_reference(n, cl.rows, cl.cols, q, hops)
        got = sorted(sorted(plan.copy_row[plan.copy_cluster == c].tolist()) for c in range(plan.n_clusters))
        assert got == sorted(sorted(s) for s in subsystems)
        assert plan.n_clusters == len(subsystems)
        N = 4 * n
        np.testing.assert_array_equal(plan.keys, np.sort(plan.keys))
        np.testing.assert_array_equal(plan.copy_row, plan.keys % N)
        for k, t in enumerate(q.tolist()):
            # the event belongs to the cluster whose core holds its row
            row = int(cl.rows[t % E]) + (t // E) * n
            members = set(plan.copy_row[plan.copy_cluster == plan.ev_cluster[k]].tolist())
            assert cluster_of[row] <= members and row in members
        # every copy's terms are the terms feeding its row, each once
        for c_idx in range(plan.keys.size):
            mine = sorted(plan.terms[plan.term_copy == c_idx].tolist())
            assert mine == sorted(terms_of_row[int(plan.copy_row[c_idx])])
        # find: the copy of every (cluster, row), -1 outside
        for c in range(plan.n_clusters):
            rows_c = plan.copy_row[plan.copy_cluster == c]
            found = plan.find(np.full(N, c), np.arange(N), N)
            assert set(np.flatnonzero(found >= 0).tolist()) == set(rows_c.tolist())
            np.testing.assert_array_equal(plan.copy_row[found[found >= 0]], np.flatnonzero(found >= 0))
            np.testing.assert_array_equal(plan.copy_cluster[found[found >= 0]], c)
        assert set(plan.shadow.tolist()) == set(plan.copy_row.tolist())


# --------------------------------------------------------------------------- counters and accuracy


def _network(seed, n, p):
    G = nx.gnp_random_graph(n, p, seed=seed, directed=True)
    rng = np.random.default_rng(seed)
    return nx.to_numpy_array(G) * rng.uniform(0.3, 3.0, (n, n))


NETWORKS = ((1, 30, 0.12), (3, 20, 0.25))
TIMES = np.array([0.3, 1.0, 2.5])


@functools.lru_cache(maxsize=None)
def _reference(seed, n, p):
    """DOP853 at rtol 1e-13: its error is far below every tolerance tested here."""
    W = _network(seed, n, p)
    ref = moment_closure.solve(W, np.eye(n, dtype=int)[0], TIMES, method="DOP853", rtol=1e-13, atol=1e-15)
    return ref.lower, ref.upper


# Largest error over the bounds at TIMES, in units of rtol (atol = rtol / 100), measured at
# commit 18bc9ca for rtol = 3e-6, 3e-8, 3e-10: 1.26, 0.61, 1.49 and 0.27, 5.56, 3.84. The
# bounds below allow a factor 2 over them (the integrator, the reference and numpy are
# deterministic): a step control, error estimate or kink correction made worse shows there
# (switching off the correction for misplaced switching times gives 1.60, 2.68, 6.39 on the
# first network), while the errors stay proportional to the tolerance.
ERROR_BOUNDS = {NETWORKS[0]: (2.5, 1.25, 3.0), NETWORKS[1]: (0.55, 11.0, 7.7)}


@pytest.mark.parametrize("net", NETWORKS)
def test_the_global_error_follows_the_tolerance(net):
    lo, up = _reference(*net)
    W = _network(*net)
    x0 = np.eye(net[1], dtype=int)[0]
    errs = {}
    for rtol, bound in zip((3e-6, 3e-8, 3e-10), ERROR_BOUNDS[net]):
        s = moment_closure.solve(W, x0, TIMES, method="RK45-kinks", rtol=rtol, atol=rtol / 100)
        errs[rtol] = max(np.abs(s.lower - lo).max(), np.abs(s.upper - up).max())
        assert errs[rtol] < bound * rtol, (rtol, errs[rtol] / rtol)
    assert errs[3e-10] < errs[3e-8] < errs[3e-6]


def test_work_counters_count_the_evaluations():
    W = _network(1, 30, 0.12)
    cl = moment_closure.Closure(W)
    calls = {"full": 0, "local": 0}

    def rhs_codes(y, codes=True):
        calls["full"] += 1
        return cl.rhs_codes(y, codes)

    integ = kinks.KinkRK45(cl.n, cl.rows, cl.cols, cl.w, rhs_codes, cl.rhs_codes_update)
    local_rhs = kinks._Local.rhs

    def counted(self, Z, tau):
        calls["local"] += 1
        return local_rhs(self, Z, tau)

    kinks._Local.rhs = counted
    try:
        integ._trace = []
        Y, st = integ.integrate(moment_closure.Closure.initial(np.eye(30, dtype=int)[0]), TIMES,
                                rtol=3e-8, atol=3e-10)
    finally:
        kinks._Local.rhs = local_rhs
    assert st.nfev == calls["full"] > 0
    # one evaluation at the start, six per attempted step (the pair's stages and the new
    # point); corrected steps are brought up to date by the partial update instead
    assert calls["full"] == 1 + 6 * (st.steps + st.rejected) and st.rejected > 0
    assert st.nlocal == calls["local"] > 0
    assert st.steps == len(integ._trace) and st.kinks > 0
    assert st.kinks == sum(p.q.size for _, _, p in integ._trace if p is not None)
    assert st.local_rows == sum(p.copy_row.size for _, _, p in integ._trace if p is not None)
    t = np.array([tc for tc, _, _ in integ._trace])
    assert np.all(np.diff(t) > 0) and set(TIMES.tolist()) <= set(t.tolist())


def test_without_the_partial_update_each_corrected_step_is_evaluated_in_full():
    # the partial update equals the full evaluation bit for bit, so both integrations agree
    # exactly; without it every corrected step costs one more full evaluation
    W = _network(3, 20, 0.25)
    cl = moment_closure.Closure(W)
    y0 = moment_closure.Closure.initial(np.eye(20, dtype=int)[0])
    calls = {"n": 0}

    def rhs_codes(y, codes=True):
        calls["n"] += 1
        return cl.rhs_codes(y, codes)

    with_update = kinks.KinkRK45(cl.n, cl.rows, cl.cols, cl.w, cl.rhs_codes, cl.rhs_codes_update)
    Y1, st1 = with_update.integrate(y0, TIMES, rtol=3e-8, atol=3e-10)
    plain = kinks.KinkRK45(cl.n, cl.rows, cl.cols, cl.w, rhs_codes)
    plain._trace = []
    Y2, st2 = plain.integrate(y0, TIMES, rtol=3e-8, atol=3e-10)
    np.testing.assert_array_equal(Y2, Y1)
    corrected = sum(p is not None for _, _, p in plain._trace)
    assert corrected > 0 and st2.steps == st1.steps
    assert st2.nfev == calls["n"] == 1 + 6 * (st2.steps + st2.rejected) + corrected


def test_a_network_without_links_keeps_its_initial_state():
    # nothing can be transmitted: every bound stays where it starts, at every time
    x0 = np.array([1, 0, 0, 1])
    sol = moment_closure.solve(np.zeros((4, 4)), x0, [0.5, 2.0], method="RK45-kinks")
    np.testing.assert_array_equal(sol.lower, np.tile(x0, (2, 1)))
    np.testing.assert_array_equal(sol.upper, np.tile(x0, (2, 1)))
