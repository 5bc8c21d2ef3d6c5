"""``rhcast.tools.stats`` against scipy's independent implementations and analytic coverage."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as ss

from rhcast.errors import InputError
from rhcast.tools.stats import mean_ci, paired_bootstrap, paired_t, relative_gain, t_quantile


@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
@pytest.mark.parametrize("n", [2, 5, 40])
def test_mean_ci_matches_scipy_t_interval(n, confidence):
    x = np.random.default_rng(n).normal(3.0, 2.0, size=n)
    lo, hi = ss.t.interval(confidence, n - 1, loc=x.mean(), scale=ss.sem(x))
    est = mean_ci(x, confidence=confidence)
    assert est.mean == pytest.approx(x.mean(), rel=1e-15)
    assert est.lo == pytest.approx(lo, rel=1e-12, abs=1e-12) and est.hi == pytest.approx(hi, rel=1e-12)
    assert est.n == n and tuple(est) == (est.mean, est.half_width)


def test_the_95_percent_quantile_is_exactly_0975():
    # (1 + 0.95) / 2 is computed through rounding, so the golden paper numbers stay bit for bit
    assert t_quantile(0.95, 10) == ss.t.ppf(0.975, 9)


def test_t_interval_covers_the_mean_95_percent_of_the_time():
    # 4000 normal samples of size 5: coverage is exactly 0.95 for normal data; 3 standard errors
    rng = np.random.default_rng(7)
    samples = rng.normal(1.0, 3.0, size=(4000, 5))
    hits = 0
    for s in samples:
        e = mean_ci(s)
        hits += e.lo <= 1.0 <= e.hi
    se = np.sqrt(0.95 * 0.05 / 4000)
    assert abs(hits / 4000 - 0.95) < 3 * se


def test_degenerate_samples_have_no_interval():
    assert np.isnan(mean_ci([]).mean) and mean_ci([]).n == 0
    one = mean_ci([2.5])
    assert one.mean == 2.5 and np.isnan(one.half_width)
    assert np.isnan(mean_ci([1.0, np.inf]).half_width)


def test_paired_t_matches_scipy_ttest_rel():
    rng = np.random.default_rng(3)
    a = rng.normal(5, 1, 25)
    b = a - 0.3 + rng.normal(0, 0.2, 25)  # strongly paired
    res = ss.ttest_rel(a, b).confidence_interval(0.95)
    p = paired_t(a, b)
    assert p.diff == pytest.approx(np.mean(a - b), rel=1e-14)
    assert p.lo == pytest.approx(res.low, rel=1e-12) and p.hi == pytest.approx(res.high, rel=1e-12)
    assert (p.mean_a, p.mean_b, p.n) == (pytest.approx(a.mean()), pytest.approx(b.mean()), 25)
    # pairing is what makes it narrow: the unpaired interval of the same means is much wider
    assert p.half_width < 0.3 * mean_ci(a).half_width


def test_paired_bootstrap_agrees_with_scipy_percentile_bootstrap():
    rng = np.random.default_rng(11)
    ctrl = rng.gamma(4.0, 1.0, size=60)
    open_t = ctrl * 1.3 + rng.normal(0, 0.3, size=60)
    ours = paired_bootstrap(open_t, ctrl, rng=5, resamples=20000)
    ref = ss.bootstrap((open_t, ctrl), lambda a, b, axis=-1: relative_gain(a, b), paired=True, vectorized=True,
                       n_resamples=20000, method="percentile", random_state=np.random.default_rng(6))
    assert ours.value == pytest.approx((open_t.mean() - ctrl.mean()) / ctrl.mean(), rel=1e-14)
    # two independent Monte Carlo estimates of the same quantiles: within a few 1e-3
    assert ours.lo == pytest.approx(ref.confidence_interval.low, abs=4e-3)
    assert ours.hi == pytest.approx(ref.confidence_interval.high, abs=4e-3)
    assert ours.lo < ours.value < ours.hi


def test_paired_bootstrap_of_a_mean_difference_matches_the_normal_limit():
    # statistic mean(a - b): bootstrap sd of the resampled mean is sd_pop(d) / sqrt(n) (exactly),
    # and with n = 400 the percentile interval is close to mean +- 1.96 of it
    rng = np.random.default_rng(2)
    d = rng.normal(0.5, 1.0, size=400)
    b = rng.normal(size=400)
    res = paired_bootstrap(b + d, b, lambda x, y: np.mean(x - y, axis=-1), rng=1, resamples=20000)
    half = 1.959963984540054 * d.std() / np.sqrt(d.size)
    assert res.lo == pytest.approx(d.mean() - half, abs=0.1 * half)
    assert res.hi == pytest.approx(d.mean() + half, abs=0.1 * half)


def test_paired_bootstrap_is_seeded_and_validates():
    a, b = np.arange(1.0, 9.0), np.arange(2.0, 10.0)
    assert paired_bootstrap(a, b, rng=4) == paired_bootstrap(a, b, rng=4)
    assert np.isnan(paired_bootstrap([1.0], [2.0], rng=0).lo)
    with pytest.raises(InputError, match="same length"):
        paired_bootstrap(a, b[:3], rng=0)
    with pytest.raises(InputError, match="resamples must be"):
        paired_bootstrap(a, b, rng=0, resamples=0)
    with pytest.raises(InputError, match="confidence must be"):
        mean_ci(a, confidence=95)
    with pytest.raises(InputError, match="1-D"):
        mean_ci(np.ones((2, 2)))
