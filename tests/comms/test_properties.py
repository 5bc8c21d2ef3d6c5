"""Property tests (hypothesis, derandomized) on random graphs with n <= 10 and random rates."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rhcast.comms import exact, moment_closure

TIMES = np.array([0.0, 0.1, 0.3, 0.7, 1.2, 2.0, 3.5])


@st.composite
def networks(draw, n_max: int = 10):
    n = draw(st.integers(1, n_max))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    p = draw(st.floats(0.1, 1.0))
    scale = draw(st.sampled_from([0.2, 1.0, 3.0, 10.0]))
    A = rng.random((n, n)) < p
    np.fill_diagonal(A, False)
    W = A * rng.uniform(0.0, scale, size=(n, n))
    x0 = rng.random(n) < draw(st.floats(0.0, 0.6))
    x0[rng.integers(n)] = True
    return W, x0.astype(int)


SETTINGS = settings(derandomize=True, max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(networks())
def test_exact_marginals_inside_moment_closure_bounds(net):
    W, x0 = net
    p = exact.marginals(W, x0, TIMES)
    lo, up = moment_closure.bounds(W, x0, TIMES)
    assert np.all(lo <= p + 1e-8), (lo - p).max()
    assert np.all(p <= up + 1e-8), (p - up).max()
    assert np.all(lo <= up + 1e-8)


@SETTINGS
@given(networks())
def test_marginals_are_probabilities_and_non_decreasing(net):
    W, x0 = net
    p = exact.marginals(W, x0, TIMES)
    assert p.shape == (TIMES.size, W.shape[0])
    assert np.all((p >= 0) & (p <= 1))
    assert np.all(np.diff(p, axis=0) >= -1e-12)
    np.testing.assert_array_equal(p[0], x0)
    cdf = exact.broadcast_cdf(W, x0, TIMES)
    assert np.all(np.diff(cdf) >= -1e-12)
    # Pr(all informed) can never exceed any single marginal
    assert np.all(cdf <= p.min(axis=1) + 1e-12)


@SETTINGS
@given(networks(n_max=8))
def test_generator_rows_sum_to_zero_and_rates_are_non_negative(net):
    W, x0 = net
    Q = exact.ReachableChain.build(W, x0).generator()
    np.testing.assert_allclose(np.asarray(Q.sum(axis=1)).ravel(), 0.0, atol=1e-12)
    Qd = Q.toarray()
    off = Qd - np.diag(np.diag(Qd))
    assert off.min() >= 0.0
    # transitions only add informed nodes: the off-diagonal part is strictly upper triangular
    assert np.all(np.tril(off) == 0)
