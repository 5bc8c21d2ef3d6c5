"""The default moment-closure integrator (RK45-kinks): its pair, its kink machinery, its accuracy."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from rhcast.comms import _closure_kinks as kinks
from rhcast.comms import exact, moment_closure

GRAPH_SEEDS = (2, 5)


def _integrator(W):
    cl = moment_closure.Closure(W)
    return cl, kinks.KinkRK45(cl.n, cl.rows, cl.cols, cl.w, cl.rhs_codes)


def test_pair_is_fifth_order_on_a_smooth_problem():
    # one link, no kinks: un_1 = exp(-a t) exactly. Loose tolerances make every step max_step,
    # so the error of the pair alone is measured: it must fall like h^5.
    a = 2.0
    cl, integ = _integrator(np.array([[0.0, 0.0], [a, 0.0]]))
    errs = []
    for h in (0.2, 0.1, 0.05):
        Y, st = integ.integrate(moment_closure.Closure.initial([1, 0]), np.array([2.0]), rtol=1e3, atol=1e3,
                                max_step=h)
        assert st.kinks == 0 and st.rejected == 0
        errs.append(abs(Y[-1, 2 * 2 + 1] - np.exp(-2 * a)))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 4.6) and np.all(orders < 5.6), orders


def test_peano_kernel_matches_the_pair_on_a_ramp():
    # psi(theta) = (pair's quadrature of max(0, tau - theta) over [0, 1]) - exact integral,
    # computed here from the Butcher weights and nodes written out independently
    b = np.array([35 / 384, 0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84])
    c = np.array([0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1])
    theta = np.linspace(0.0, 1.0, 101)
    expected = np.array([(b * np.maximum(0.0, c - th)).sum() - (1 - th) ** 2 / 2 for th in theta])
    np.testing.assert_allclose(kinks._psi(theta), expected, atol=1e-15)
    # the envelope used for the kink error estimate bounds it
    inner = theta[1:-1]
    assert np.all(np.abs(kinks._psi(inner)) <= kinks.PSI_ENVELOPE * inner * (1 - inner))


def test_cubic_root_finds_the_sign_change():
    rng = np.random.default_rng(0)
    roots = rng.uniform(0.02, 0.98, 200)
    # cubic with a simple root r in (0, 1) and its other roots outside [0, 1]
    others = rng.uniform(1.2, 3.0, (200, 2)) * rng.choice([-1, 1], (200, 2))
    scale = rng.uniform(0.1, 5.0, 200)
    coefs = np.array([np.polynomial.polynomial.polyfromroots([r, o1, o2]) * s
                      for r, (o1, o2), s in zip(roots, others, scale)])
    found = kinks._cubic_root(tuple(coefs.T))
    np.testing.assert_allclose(found, roots, atol=1e-12)


def test_schedule_merges_close_times_and_pads():
    cluster = np.array([0, 0, 1, 0, 1, 1])
    theta = np.array([0.5, 0.2, 0.9, 0.5 + 1e-6, 0.0, 0.3])
    T0, L, boundary = kinks._schedule(cluster, theta, 2)
    np.testing.assert_allclose(T0[0], [0.0, 0.2, 0.5])
    np.testing.assert_allclose(L[0], [0.2, 0.3, 0.5])
    np.testing.assert_allclose(T0[1], [0.0, 0.3, 0.9])
    np.testing.assert_allclose(L.sum(axis=1), 1.0)
    # the merged event shares its neighbour's boundary; an event at the start is dropped
    assert boundary[3] == boundary[0] == 2 and boundary[1] == 1 and boundary[4] == 0


def test_codes_agree_with_the_candidates_written_out():
    rng = np.random.default_rng(3)
    W = (rng.random((12, 12)) < 0.4) * rng.uniform(0.1, 2.0, (12, 12))
    np.fill_diagonal(W, 0.0)
    cl = moment_closure.Closure(W)
    n, r, c = cl.n, cl.rows, cl.cols
    for _ in range(5):
        y = rng.random(4 * n)
        f, codes = cl.rhs_codes(y)
        np.testing.assert_array_equal(f, cl.rhs(0.0, y))
        ui, li, un, ln = np.clip(y, 0, 1).reshape(4, n)
        cands = [np.stack([1 - ui[r], un[r], ui[c]]), np.stack([0 * r, li[c] - li[r], ln[r] + li[c] - 1]),
                 np.stack([0 * r, un[r] + li[c] - 1]), np.stack([ln[r], ui[c]])]
        for k, (cand, opt) in enumerate(zip(cands, (np.argmin, np.argmax, np.argmax, np.argmin))):
            np.testing.assert_array_equal(codes[k], opt(cand, axis=0))  # random values: no ties


@pytest.mark.parametrize("seed", GRAPH_SEEDS)
def test_default_agrees_with_a_fine_rk4_reference(seed):
    G = nx.fast_gnp_random_graph(300, 5 / 299, seed=seed)
    W = nx.to_scipy_sparse_array(G, format="csr")
    x0 = np.eye(300, dtype=int)[0]
    t = [0.5, 1.0, 1.5]
    # RK4 with step 2e-4: its kink error (~step^2) is ~1e-8 here
    ref = moment_closure.solve(W, x0, t, method="rk4", step=2e-4)
    sol = moment_closure.solve(W, x0, t)
    assert sol.method == "RK45-kinks" and sol.nlocal > 0
    err = max(np.abs(sol.lower - ref.lower).max(), np.abs(sol.upper - ref.upper).max())
    assert err < 1e-7, err


def test_resolving_the_kinks_is_what_makes_it_accurate_and_cheap():
    # the same pair and tolerances with kink resolution switched off: the step control fights
    # every kink (many more steps and rejections) and still ends further from the reference
    G = nx.fast_gnp_random_graph(300, 5 / 299, seed=2)
    W = nx.to_scipy_sparse_array(G, format="csr")
    x0 = np.eye(300, dtype=int)[0]
    ref = moment_closure.solve(W, x0, [1.0], method="rk4", step=2e-4)
    refy = np.concatenate([ref.ui[-1], ref.li[-1], ref.un[-1], ref.ln[-1]])
    cl, integ = _integrator(W)
    rtol, atol = moment_closure.DEFAULT_TOLERANCES["RK45-kinks"]
    errs, work = {}, {}
    for frac in (kinks.KINK_FRACTION, np.inf):
        integ.kink_fraction = frac
        Y, st = integ.integrate(moment_closure.Closure.initial(x0), np.array([1.0]), rtol=rtol, atol=atol,
                                max_step=1.0 / integ.lam)
        errs[frac] = np.abs(np.clip(Y[-1], 0, 1) - refy).max()
        work[frac] = st.nfev
    assert errs[kinks.KINK_FRACTION] < 1e-7
    assert errs[np.inf] > 5 * errs[kinks.KINK_FRACTION]
    assert work[np.inf] > 3 * work[kinks.KINK_FRACTION]


def test_bounds_contain_exact_marginals_on_loopy_small_networks():
    for seed in range(4):
        G = nx.gnp_random_graph(12, 0.35, seed=seed)
        rng = np.random.default_rng(seed)
        W = nx.to_numpy_array(G) * rng.uniform(0.2, 3.0, (12, 12))
        x0 = np.eye(12, dtype=int)[seed % 12]
        t = np.linspace(0, 3, 13)
        p = exact.marginals(W, x0, t)
        lo, up = moment_closure.bounds(W, x0, t)
        assert np.all(lo <= p + 1e-8) and np.all(p <= up + 1e-8)


def test_partial_update_is_the_full_evaluation_bit_for_bit():
    rng = np.random.default_rng(9)
    W = nx.to_scipy_sparse_array(nx.fast_gnp_random_graph(200, 0.03, seed=1), format="csr")
    W = W.multiply(rng.uniform(0.3, 2.0, W.shape)).tocsr()
    cl = moment_closure.Closure(W)
    for _ in range(5):
        y = rng.random(4 * cl.n)
        f, codes = cl.rhs_codes(y)
        changed = np.unique(rng.integers(0, 4 * cl.n, 15))
        y[changed] = rng.random(changed.size)
        cl.rhs_codes_update(y, f, codes, changed)
        f_full, codes_full = cl.rhs_codes(y)
        np.testing.assert_array_equal(f, f_full)
        np.testing.assert_array_equal(codes, codes_full)
