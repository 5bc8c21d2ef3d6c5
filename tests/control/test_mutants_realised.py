"""Realised-rate and reliability accounting against their definitions, field by field.

Prompted by mutation testing (docs/testing.md, "Mutation testing"). Each summary of
:mod:`rhcast.control.realised` is recomputed here from its definition (docs/cosim.md,
"Realised against desired"): the pooled ratio and the per-edge ratios summed edge by edge in
Python, the Wilson score interval from its formula, the reliability bins by counting; the
empty and degenerate cases (no record, no edge, one edge, no edge reaching ``min_desired``,
empty bins, one case in a bin), 0/1 integer states read like booleans, the input checks and
their messages, and no numpy warnings on empty bins.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy.stats import norm

from rhcast.control.realised import rate_ratio, reliability_from_intervals, reliability_table, wilson_interval
from rhcast.errors import InputError
from rhcast.records import IntervalRates


def _rec(edges, desired, realised, u0, u1=None, q=None, t0=0.0):
    n = len(u0)
    return IntervalRates(t0=t0, t1=t0 + 1.0, edges=np.asarray(edges, dtype=np.int64).reshape(-1, 2),
                         desired=np.asarray(desired, dtype=np.float64), realised=np.asarray(realised, dtype=np.float64),
                         q_pred=np.full(n, np.nan) if q is None else np.asarray(q, dtype=np.float64),
                         uninformed_at_start=np.asarray(u0), uninformed_at_end=np.asarray(u0 if u1 is None else u1))


def _ratio_by_hand(recs, min_desired, receivers="uninformed"):
    """Pooled ratio, totals and per-edge ratios summed edge by edge."""
    d_e, r_e, tot_d, tot_r = {}, {}, 0.0, 0.0
    for rec in recs:
        for (i, j), d, r in zip(np.asarray(rec.edges).tolist(), rec.desired.tolist(), rec.realised.tolist()):
            if receivers == "uninformed" and not bool(rec.uninformed_at_start[i]):
                continue
            d_e[(i, j)] = d_e.get((i, j), 0.0) + d
            r_e[(i, j)] = r_e.get((i, j), 0.0) + r
            tot_d += d
            tot_r += r
    kept = sorted(e for e in d_e if d_e[e] >= min_desired and d_e[e] > 0)
    return tot_d, tot_r, kept, [r_e[e] / d_e[e] for e in kept]


def _random_records(seed, n=5, k=8):
    rng = np.random.default_rng(seed)
    recs = []
    for t in range(k):
        E = np.array([(i, j) for i in range(n) for j in range(n) if i != j and rng.random() < 0.4] or [(0, 1)])
        d = rng.uniform(0.0, 1.5, len(E)) * (rng.random(len(E)) < 0.8)
        r = d * rng.uniform(0.2, 2.0, len(E))
        recs.append(_rec(E, d, r, rng.random(n) < 0.6, t0=float(t)))
    return recs


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("receivers", ["uninformed", "all"])
@pytest.mark.parametrize("min_desired", [0.0, 0.5, 2.0])
def test_rate_ratio_against_sums_edge_by_edge(seed, receivers, min_desired):
    recs = _random_records(seed)
    rr = rate_ratio(recs, min_desired=min_desired, receivers=receivers)
    tot_d, tot_r, kept, ratios = _ratio_by_hand(recs, min_desired, receivers)
    assert rr.desired == pytest.approx(tot_d, rel=1e-12) and rr.realised == pytest.approx(tot_r, rel=1e-12)
    assert rr.pooled == pytest.approx(tot_r / tot_d, rel=1e-12)
    assert rr.n_links == len(kept) > 0
    assert rr.edges.dtype == np.int64 and rr.edges.shape == (len(kept), 2)
    np.testing.assert_array_equal(rr.edges, kept)
    np.testing.assert_allclose(rr.ratios, ratios, rtol=1e-12)
    ordered = sorted(ratios)

    def quantile(p):  # numpy's default (linear) quantile, written out
        h = (len(ordered) - 1) * p
        lo = math.floor(h)
        return ordered[lo] + (h - lo) * (ordered[min(lo + 1, len(ordered) - 1)] - ordered[lo])

    assert (rr.p10, rr.median, rr.p90) == pytest.approx((quantile(0.1), quantile(0.5), quantile(0.9)), rel=1e-12)


def _assert_empty_spread(rr):
    assert rr.n_links == 0 and math.isnan(rr.p10) and math.isnan(rr.median) and math.isnan(rr.p90)
    assert type(rr.n_links) is int
    assert rr.edges.shape == (0, 2) and rr.edges.dtype == np.int64
    assert rr.ratios.shape == (0,) and rr.ratios.dtype == np.float64


def test_rate_ratio_of_nothing_and_of_edges_into_informed_robots_only():
    rr = rate_ratio([])
    assert math.isnan(rr.pooled) and (rr.desired, rr.realised) == (0.0, 0.0)
    assert type(rr.desired) is float and type(rr.realised) is float
    _assert_empty_spread(rr)
    # every receiver informed: nothing counts, by default
    recs = [_rec([[0, 1], [1, 0]], [1.0, 2.0], [0.5, 0.5], [False, False])]
    rr = rate_ratio(recs)
    assert math.isnan(rr.pooled) and (rr.desired, rr.realised) == (0.0, 0.0)
    _assert_empty_spread(rr)
    # an interval without edges next to one with edges into informed robots only
    recs.append(_rec(np.zeros((0, 2)), [], [], [True, False]))
    _assert_empty_spread(rate_ratio(recs))
    # with every edge counted the same records have a pooled ratio
    assert rate_ratio(recs, receivers="all").pooled == pytest.approx(1.0 / 3.0)


def test_rate_ratio_of_one_edge_and_of_edges_that_never_reach_min_desired():
    one = rate_ratio([_rec([[1, 0]], [0.8], [0.4], [False, True])])
    assert one.n_links == 1 and one.pooled == pytest.approx(0.5)
    np.testing.assert_array_equal(one.edges, [[1, 0]])
    assert (one.p10, one.median, one.p90) == (0.5, 0.5, 0.5)
    small = rate_ratio([_rec([[1, 0], [2, 0]], [0.2, 0.3], [0.1, 0.3], [False, True, True])], min_desired=0.5)
    assert small.pooled == pytest.approx(0.4 / 0.5)
    _assert_empty_spread(small)


def test_an_edge_that_asked_exactly_min_desired_counts():
    rr = rate_ratio([_rec([[1, 0], [2, 0]], [0.5, 0.25], [1.0, 0.25], [False, True, True])], min_desired=0.5)
    assert rr.n_links == 1
    np.testing.assert_array_equal(rr.edges, [[1, 0]])
    np.testing.assert_allclose(rr.ratios, [2.0])
    # min_desired = 0: every edge that asked for anything counts, however little
    rr = rate_ratio([_rec([[1, 0], [2, 0]], [1e-6, 0.0], [2e-6, 1.0], [False, True, True])], min_desired=0.0)
    np.testing.assert_array_equal(rr.edges, [[1, 0]])
    np.testing.assert_allclose(rr.ratios, [2.0])


def test_integer_states_and_edges_read_like_booleans_and_int64():
    rng = np.random.default_rng(4)
    recs = _random_records(9)
    as_int = [_rec(r.edges.astype(np.int32), r.desired, r.realised, r.uninformed_at_start.astype(np.int64),
                   r.uninformed_at_end.astype(np.int64), q=rng.uniform(0, 1, 5), t0=r.t0) for r in recs]
    as_bool = [_rec(r.edges, r.desired, r.realised, r.uninformed_at_start, r.uninformed_at_end, q=a.q_pred, t0=r.t0)
               for r, a in zip(recs, as_int)]
    as_int = [IntervalRates(t0=r.t0, t1=r.t1, edges=r.edges.astype(np.int32), desired=r.desired, realised=r.realised,
                            q_pred=r.q_pred, uninformed_at_start=r.uninformed_at_start,
                            uninformed_at_end=r.uninformed_at_end) for r in as_int]
    a, b = rate_ratio(as_int), rate_ratio(as_bool)
    assert a.edges.dtype == np.int64
    np.testing.assert_array_equal(a.edges, b.edges)
    np.testing.assert_array_equal(a.ratios, b.ratios)
    assert (a.pooled, a.desired, a.n_links) == (b.pooled, b.desired, b.n_links)
    ta, tb = reliability_from_intervals(as_int, bins=4), reliability_from_intervals(as_bool, bins=4)
    np.testing.assert_array_equal(ta.count, tb.count)
    np.testing.assert_array_equal(ta.observed, tb.observed)


def test_rate_ratio_rejects_bad_input_and_says_why():
    ok = [_rec([[1, 0]], [1.0], [1.0], [False, True])]
    rate_ratio(ok, min_desired=0.0)
    for bad in (-0.1, math.inf, math.nan):
        with pytest.raises(InputError, match=r"^min_desired must be a finite number >= 0; got "):
            rate_ratio(ok, min_desired=bad)
    with pytest.raises(InputError, match=r"^receivers must be one of uninformed, all; got 'some'$"):
        rate_ratio(ok, receivers="some")
    short = IntervalRates(t0=0.0, t1=1.0, edges=np.array([[1, 0], [0, 1]]), desired=np.array([1.0]),
                          realised=np.array([1.0]), q_pred=np.zeros(2), uninformed_at_start=np.ones(2, bool),
                          uninformed_at_end=np.ones(2, bool))
    with pytest.raises(InputError, match=r"^every interval record needs one desired and one realised value per edge$"):
        rate_ratio([short])


def _wilson(k, n, c):
    z = norm.ppf(0.5 + c / 2)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize("confidence", [0.5, 0.9, 0.95, 0.999])
def test_wilson_interval_against_its_formula_including_one_trial(confidence):
    k = np.array([0, 1, 0, 3, 7, 20, 1])
    n = np.array([1, 1, 2, 10, 10, 20, 3])
    lo, hi = wilson_interval(k, n, confidence=confidence)
    want = np.array([_wilson(a, b, confidence) for a, b in zip(k, n)])
    np.testing.assert_allclose(lo, want[:, 0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(hi, want[:, 1], rtol=1e-12, atol=1e-15)


def test_wilson_interval_without_trials_is_nan_silently_and_bad_levels_are_rejected():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lo, hi = wilson_interval([0, 2], [0, 4])
    assert lo.dtype == np.float64 and hi.dtype == np.float64
    assert math.isnan(lo[0]) and math.isnan(hi[0]) and 0 < lo[1] < hi[1] < 1
    for bad in (0.0, 1.0, 1.5, -0.5):
        with pytest.raises(InputError, match=r"^confidence must be in \(0, 1\); got "):
            wilson_interval(1, 2, confidence=bad)


def _table_by_hand(q, y, bins):
    count, k, s = np.zeros(bins, int), np.zeros(bins), np.zeros(bins)
    for qq, yy in zip(q, y):
        b = min(int(qq * bins), bins - 1) if qq < 1 else bins - 1
        count[b] += 1
        k[b] += yy
        s[b] += qq
    return count, k, s


@pytest.mark.parametrize("bins", [1, 3, 10])
def test_reliability_table_against_counting(bins):
    rng = np.random.default_rng(bins)
    q = rng.uniform(0, 1, 40) ** 2
    q[:3] = [0.0, 1.0, 0.5]
    y = rng.random(40) < q
    tab = reliability_table(q, y, bins=bins, confidence=0.9)
    count, k, s = _table_by_hand(q, y, bins)
    np.testing.assert_array_equal(tab.count, count)
    np.testing.assert_allclose(tab.edges, np.arange(bins + 1) / bins)
    full = count > 0
    np.testing.assert_allclose(tab.predicted[full], s[full] / count[full], rtol=1e-12)
    np.testing.assert_allclose(tab.observed[full], k[full] / count[full], rtol=1e-12)
    want = np.array([_wilson(a, b, 0.9) for a, b in zip(k[full], count[full])])
    np.testing.assert_allclose(tab.lo[full], np.clip(want[:, 0], 0, 1), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(tab.hi[full], np.clip(want[:, 1], 0, 1), rtol=1e-12, atol=1e-15)
    assert tab.confidence == 0.9 and tab.total == 40


def test_reliability_table_with_empty_bins_and_single_cases_has_nan_there_silently():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tab = reliability_table([0.05, 0.95], [True, False], bins=4)
    for name in ("predicted", "observed", "lo", "hi"):
        v = getattr(tab, name)
        assert v.dtype == np.float64
        assert np.isnan(v[1:3]).all() and np.isfinite(v[[0, 3]]).all()
    assert tab.predicted[0] == 0.05 and tab.observed[0] == 1.0
    assert tab.predicted[3] == 0.95 and tab.observed[3] == 0.0
    assert tab.rows() == [
        {"bin": [0.0, 0.25], "count": 1, "predicted": 0.05, "observed": 1.0, "ci": [float(tab.lo[0]), float(tab.hi[0])]},
        {"bin": [0.75, 1.0], "count": 1, "predicted": 0.95, "observed": 0.0, "ci": [float(tab.lo[3]), float(tab.hi[3])]},
    ]


def test_reliability_table_reads_its_inputs_flat():
    q = np.array([[0.1, 0.6], [0.9, 0.35]])
    y = np.array([[True, False], [True, True]])
    a, b = reliability_table(q, y, bins=5), reliability_table(q.ravel(), y.ravel(), bins=5)
    np.testing.assert_array_equal(a.count, b.count)
    np.testing.assert_array_equal(a.observed, b.observed)


def test_reliability_table_checks_its_input():
    reliability_table([0.0, 1.0], [True, False], bins=1)  # the ends of [0, 1] are probabilities
    for q in ([1.2], [-0.1], [np.nan], [np.inf]):
        with pytest.raises(InputError, match=r"^q_pred must hold finite probabilities in \[0, 1\]$"):
            reliability_table(q, [True])
    for bins in (0, -1, 2.0, "3"):
        with pytest.raises(InputError, match=r"^bins must be an integer >= 1; got "):
            reliability_table([0.5], [True], bins=bins)
    with pytest.raises(InputError, match=r"^q_pred and stayed must have the same length; got 2 and 1$"):
        reliability_table([0.2, 0.3], [True])


def test_reliability_from_intervals_of_nothing_is_an_empty_table():
    tab = reliability_from_intervals([], bins=4, confidence=0.8)
    assert tab.confidence == 0.8 and tab.total == 0
    np.testing.assert_array_equal(tab.count, np.zeros(4))
    np.testing.assert_allclose(tab.edges, [0.0, 0.25, 0.5, 0.75, 1.0])
    assert np.isnan(tab.predicted).all() and np.isnan(tab.lo).all()
    # intervals whose predictions are all nan (a policy that predicts nothing): empty too
    nothing = reliability_from_intervals([_rec([[1, 0]], [1.0], [1.0], [False, True])], bins=2)
    assert nothing.total == 0 and nothing.count.shape == (2,)


def test_reliability_from_intervals_passes_its_level_on_and_reads_rounded_predictions_as_probabilities():
    recs = [_rec([[1, 0]], [1.0], [1.0], [False, True, True], [False, False, True], q=[0.0, -1e-12, 1 + 1e-12]),
            _rec([[1, 0]], [1.0], [1.0], [False, True, True], [False, True, True], q=[0.0, 0.3, 0.7])]
    tab = reliability_from_intervals(recs, bins=2, confidence=0.8)
    direct = reliability_table([0.0, 1.0, 0.3, 0.7], [False, True, True, True], bins=2, confidence=0.8)
    assert tab.confidence == 0.8
    for name in ("count", "predicted", "observed", "lo", "hi"):
        np.testing.assert_array_equal(getattr(tab, name), getattr(direct, name))


def test_the_default_tables_have_ten_bins():
    q = np.linspace(0.0, 1.0, 23)
    y = q > 0.5
    tab = reliability_table(q, y)
    assert tab.count.shape == (10,) and tab.confidence == 0.95
    np.testing.assert_allclose(tab.edges, np.linspace(0.0, 1.0, 11))
    recs = [_rec([[1, 0]], [1.0], [1.0], [False, True, True], [False, True, False], q=[0.0, 0.55, 0.25])]
    assert reliability_from_intervals(recs).count.shape == (10,)
