"""Rates -> motion: coverage anchors and coverage on analytic cases, the separation-target
solve against its closed form and an independent least-squares solve, visit frequencies and
their schedule against the commanded frequencies, and the realised-rate accounting."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.stats import norm

from rhcast.control.mapping import (
    FormationMapping, PatrolMapping, coverage_anchors, coverage_fraction, formation_objective,
    formation_targets, pair_rates, visit_hazard,
)
from rhcast.control.realised import rate_ratio, reliability_from_intervals, reliability_table, wilson_interval
from rhcast.errors import ConfigError, InputError
from rhcast.records import IntervalRates

BETA, A_DECAY, R = 2.0, 0.15, 12.0


def exp_rate(d):
    """Analytic channel for the tests: beta exp(-a d) within R, 0 beyond."""
    d = np.asarray(d, dtype=float)
    return np.where(d <= R, BETA * np.exp(-A_DECAY * d), 0.0)


def exp_inverse(w):
    return -np.log(np.asarray(w, dtype=float) / BETA) / A_DECAY


def lens_area(r, d):
    """Area of the intersection of two discs of radius r whose centres are d apart."""
    if d >= 2 * r:
        return 0.0
    return 2 * r * r * math.acos(d / (2 * r)) - 0.5 * d * math.sqrt(4 * r * r - d * d)


# ------------------------------------------------------------------------------ anchors
def test_one_anchor_sits_at_the_centre_of_the_box():
    np.testing.assert_allclose(coverage_anchors(1, 30.0, 10.0), [[15.0, 5.0]], atol=0.05)


def test_four_anchors_in_a_square_are_the_quadrant_centres():
    # the centroidal Voronoi tessellation of a square with 4 generators is its 2 x 2 grid
    a = coverage_anchors(4, 10.0, 10.0)
    want = np.array([[2.5, 2.5], [2.5, 7.5], [7.5, 2.5], [7.5, 7.5]])
    d = np.linalg.norm(want[:, None] - a[None], axis=-1)
    assert sorted(d.argmin(axis=1)) == [0, 1, 2, 3]  # one anchor per quadrant
    assert d.min(axis=1).max() < 0.25  # Lloyd on a sample grid: within ~1 grid cell


def test_anchors_are_deterministic_inside_the_box_and_spread_out():
    a = coverage_anchors(15, 60.0, 40.0)
    b = coverage_anchors(15, 60.0, 40.0)
    np.testing.assert_array_equal(a, b)
    a[0, 0] = -1.0  # the caller gets a copy; the cache is untouched
    assert coverage_anchors(15, 60.0, 40.0)[0, 0] > 0
    assert np.all((b > 0) & (b < [60.0, 40.0]))
    d = np.linalg.norm(b[:, None] - b[None], axis=-1) + np.eye(15) * 1e9
    # a hexagonal packing of 15 cells of 160 m^2 has neighbours ~13.6 m apart
    assert d.min() > 0.6 * math.sqrt(60 * 40 / 15)


def test_anchors_reject_bad_input():
    with pytest.raises(InputError, match="n must be"):
        coverage_anchors(0, 10, 10)
    with pytest.raises(InputError, match="width and height"):
        coverage_anchors(3, -1, 10)


# ------------------------------------------------------------------------------ coverage
def test_coverage_of_one_disc_inside_the_box_is_its_area_share():
    got = coverage_fraction([[20.0, 15.0]], 40.0, 30.0, 5.0, resolution=0.05)
    assert got == pytest.approx(math.pi * 25 / 1200, rel=2e-3)


def test_coverage_of_disjoint_discs_adds_and_a_corner_disc_counts_a_quarter():
    P = [[8.0, 8.0], [30.0, 20.0], [0.0, 0.0]]
    got = coverage_fraction(P, 40.0, 30.0, 4.0, resolution=0.05)
    assert got == pytest.approx((2 + 0.25) * math.pi * 16 / 1200, rel=3e-3)


def test_coverage_of_overlapping_discs_is_the_union():
    r, d = 5.0, 6.0
    got = coverage_fraction([[20.0, 15.0], [20.0 + d, 15.0]], 40.0, 30.0, r, resolution=0.05)
    assert got == pytest.approx((2 * math.pi * r * r - lens_area(r, d)) / 1200, rel=3e-3)


def test_coverage_limits():
    assert coverage_fraction([[5.0, 5.0]], 10.0, 10.0, 20.0) == 1.0
    assert coverage_fraction([[5.0, 5.0]], 10.0, 10.0, 0.0) == 0.0
    assert coverage_fraction([[50.0, 50.0]], 10.0, 10.0, 3.0) == 0.0


# ------------------------------------------------------------------------------ formation
def test_one_link_between_two_anchors_meets_the_closed_form():
    # symmetric: each robot moves x towards the other; w_a x = w_l e with e = D - 2x - d*
    A = np.array([[0.0, 0.0], [10.0, 0.0]])
    for wl in (1.0, 10.0, 100.0):
        P = formation_targets(A, [[0, 1]], [4.0], w_anchor=1.0, w_link=wl)
        gap = 4.0 + (10.0 - 4.0) / (1.0 + 2.0 * wl)
        np.testing.assert_allclose(P[:, 1], 0.0, atol=1e-9)
        assert P[1, 0] - P[0, 0] == pytest.approx(gap, rel=1e-7)
        assert P[0, 0] + P[1, 0] == pytest.approx(10.0, abs=1e-9)


def test_links_that_already_meet_their_target_do_not_move_anyone():
    A = np.array([[0.0, 0.0], [3.0, 0.0], [30.0, 30.0]])
    np.testing.assert_allclose(formation_targets(A, [[0, 1]], [5.0]), A)
    np.testing.assert_allclose(formation_targets(A, np.zeros((0, 2), int), []), A)


def test_formation_solve_reaches_the_minimum_of_an_independent_least_squares_solve():
    rng = np.random.default_rng(7)
    n = 12
    A = rng.uniform(0, 40, (n, 2))
    pairs = np.array([[i, j] for i in range(n) for j in range(i + 1, n) if np.linalg.norm(A[i] - A[j]) < 18])
    ds = rng.uniform(2, 8, len(pairs))
    P = formation_targets(A, pairs, ds, w_anchor=1.0, w_link=50.0)

    def res(x):
        X = x.reshape(n, 2)
        d = np.linalg.norm(X[pairs[:, 0]] - X[pairs[:, 1]], axis=1)
        return np.concatenate([(X - A).ravel(), math.sqrt(50.0) * np.maximum(0, d - ds)])

    ref = least_squares(res, A.ravel(), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    F = formation_objective(P, A, pairs, ds, w_anchor=1.0, w_link=50.0)
    assert F <= 2 * ref.cost * (1 + 1e-7)
    assert F >= 2 * ref.cost * (1 - 1e-6)  # sanity: not below a converged solve
    # the minimiser lies in the anchors' hull, so in the box
    assert np.all(P >= A.min(axis=0) - 1e-9) and np.all(P <= A.max(axis=0) + 1e-9)


def _mapping(anchors, **kw):
    return FormationMapping(anchors, expected_rate=exp_rate, separation_for_rate=exp_inverse, R=R, v_max=1.5,
                            d_min=1.0, **kw)


def test_separation_targets_invert_the_rate_and_cap_at_the_range_ends():
    m = _mapping(np.zeros((2, 2)))
    w = np.array([BETA * math.exp(-A_DECAY * 3.0), BETA * math.exp(-A_DECAY * 7.5), 10.0, 1e-4])
    np.testing.assert_allclose(m.separations(w), [3.0, 7.5, 1.0, R])


def test_pair_rates_keep_the_larger_direction():
    pairs, rate = pair_rates(4, [[1, 0], [0, 1], [2, 3], [1, 2]], [0.3, 0.5, 0.2, 0.1])
    np.testing.assert_array_equal(pairs, [[0, 1], [1, 2], [2, 3]])
    np.testing.assert_allclose(rate, [0.5, 0.1, 0.2])


def test_candidates_are_the_pairs_within_planning_range_with_the_reachable_rate():
    P = np.array([[0.0, 0.0], [10.0, 0.0], [26.0, 0.0], [0.0, 40.0]])
    m = _mapping(P)
    dt = 2.0  # planning range R + 2 v dt = 12 + 6 = 18
    pairs, wmax = m.candidates(P, dt)
    np.testing.assert_array_equal(pairs, [[0, 1], [1, 2]])
    np.testing.assert_allclose(wmax, exp_rate([max(10 - 6.0, 1.0), max(16 - 6.0, 1.0)]), rtol=1e-5)


def test_formation_plan_realises_the_desired_rate_at_the_targets():
    # strong link weight: at the targets the expected rate is within 1 % of the request
    A = coverage_anchors(6, 40.0, 40.0)
    m = _mapping(A, w_link=1e4)
    edges = np.array([[0, 1], [1, 0], [2, 3], [4, 5]])
    omega = np.array([0.6, 0.6, 0.9, 0.45])
    plan = m.plan(0.0, A, edges, omega, dt=1.0)
    T, modes = m.targets(0.0, A)
    d = np.linalg.norm(T[plan.pairs[:, 0]] - T[plan.pairs[:, 1]], axis=1)
    np.testing.assert_allclose(exp_rate(d), plan.rate, rtol=1e-2)
    assert set(modes) == {"formation"}
    # a link the controller switched off holds nobody: the targets go back to the anchors
    m.plan(1.0, T, edges, np.zeros(4), dt=1.0)
    np.testing.assert_allclose(m.targets(1.0, T)[0], A)


def test_formation_mapping_rejects_bad_config():
    with pytest.raises(ConfigError, match="d_min"):
        FormationMapping(np.zeros((2, 2)), expected_rate=exp_rate, separation_for_rate=exp_inverse, R=5.0,
                         v_max=1.0, d_min=6.0)
    with pytest.raises(ConfigError, match="v_max"):
        FormationMapping(np.zeros((2, 2)), expected_rate=exp_rate, separation_for_rate=exp_inverse, R=5.0,
                         v_max=-1.0, d_min=1.0)


# ------------------------------------------------------------------------------ patrol
def const_rate(d):
    return np.where(np.asarray(d, dtype=float) <= 8.0, 1.0, 0.0)


def test_visit_hazard_of_a_constant_rate_is_dwell_plus_in_range_legs():
    H = visit_hazard(const_rate, tau_c=2.0, contact_distance=1.5, R=8.0, speed=2.0)
    assert H == pytest.approx(2.0 + 2 * (8.0 - 1.5) / 2.0, rel=1e-3)  # quadrature over the cut at R
    H = visit_hazard(exp_rate, tau_c=3.0, contact_distance=2.0, R=R, speed=1.0)
    legs = 2 * BETA / A_DECAY * (math.exp(-A_DECAY * 2.0) - math.exp(-A_DECAY * R))
    assert H == pytest.approx(3.0 * BETA * math.exp(-A_DECAY * 2.0) + legs, rel=1e-10)


def _line_patrol(**kw):
    homes = np.array([[0.0, 0.0], [20.0, 0.0], [40.0, 0.0]])
    args = dict(expected_rate=const_rate, R=8.0, speed=2.0, tau_c=2.0, contact_distance=1.5, visit_range=25.0,
                detour=1.0, utilisation=0.8, arrive_tol=0.3)
    args.update(kw)
    return PatrolMapping(homes, **args), homes


def test_visit_frequencies_follow_the_rate_the_shares_and_the_time_budget():
    m, _ = _line_patrol()
    np.testing.assert_array_equal(m.pairs, [[0, 1], [1, 2]])
    H = m.H
    # receiver budget style: 0 wants 0.2 from 1, 1 wants 0.05 from 0; pair (1, 2) symmetric
    edges = np.array([[0, 1], [1, 0], [1, 2], [2, 1]])
    plan = m.frequencies(edges, [0.2, 0.05, 0.1, 0.1])
    np.testing.assert_allclose(plan.frequency, [0.2 / H, 0.1 / H])
    np.testing.assert_allclose(plan.visits[0, 1], 0.2 / H * 0.8)  # share 0.2 / (0.2 + 0.05)
    np.testing.assert_allclose(plan.visits[1, 0], 0.2 / H * 0.2)
    np.testing.assert_allclose(plan.visits[1, 2], plan.visits[2, 1])
    np.testing.assert_allclose(plan.scale, 1.0)  # well within everyone's time
    # over budget: every robot ends within its utilisation, the busiest exactly at it
    big = m.frequencies(edges, [5.0, 5.0, 5.0, 5.0])
    load = np.sum(big.visits * m._cost, axis=1)
    assert load.max() == pytest.approx(0.8, rel=1e-12)
    assert np.all(load <= 0.8 + 1e-12)
    prob = _line_patrol(success="probability")[0].frequencies(edges, [0.2, 0.05, 0.1, 0.1])
    np.testing.assert_allclose(prob.frequency, np.array([0.2, 0.1]) / (1 - math.exp(-H)))


def _kinematic_patrol(m, homes, edges, omega, T, h=0.1, speed=2.0):
    """Robots drive straight to their targets at ``speed``; returns the pair hazard integrals."""
    P = homes.copy()
    m.reset()
    m.plan(0.0, P, edges, omega, dt=1.0)
    hazard = np.zeros(len(m.pairs))
    steps = int(round(T / h))
    for k in range(steps):
        t = k * h
        targets, modes = m.targets(t, P)
        for i in np.flatnonzero(m.mode == 2):  # dwelling visitors always find their host home
            assert np.linalg.norm(P[m.peer[i]] - homes[m.peer[i]]) <= m.arrive_tol
        d = np.linalg.norm(P[m.pairs[:, 0]] - P[m.pairs[:, 1]], axis=1)
        hazard += const_rate(d) * h
        v = targets - P
        dist = np.linalg.norm(v, axis=1, keepdims=True)
        P = np.where(dist <= speed * h, targets, P + v / np.maximum(dist, 1e-12) * speed * h)
    return hazard


def test_schedule_realises_the_commanded_visit_frequencies_and_hazard():
    m, homes = _line_patrol()
    edges = np.array([[0, 1], [1, 0], [1, 2], [2, 1]])
    omega = np.array([0.2, 0.2, 0.2, 0.2])
    T = 2400.0
    hazard = _kinematic_patrol(m, homes, edges, omega, T)
    f = m.plan_.visits
    for i, j in ((0, 1), (1, 0), (1, 2), (2, 1)):
        # deterministic schedule: completions lag the credits by at most the cap plus one trip
        assert abs(m.completed[i, j] - f[i, j] * T) <= m.credit_cap + 1
    # hazard semantics: the pair's hazard integral matches the desired rate integral
    np.testing.assert_allclose(hazard / (0.2 * T), 1.0, rtol=0.06)


def test_patrol_mapping_rejects_bad_config():
    with pytest.raises(ConfigError, match="success"):
        _line_patrol(success="maybe")
    with pytest.raises(ConfigError, match="utilisation"):
        _line_patrol(utilisation=1.5)
    with pytest.raises(ConfigError, match="contact_distance"):
        _line_patrol(contact_distance=9.0)


# ------------------------------------------------------------------------------ accounting
def _interval(t0, edges, desired, realised, q=None, u0=None, u1=None, n=3):
    nanq = np.full(n, np.nan) if q is None else np.asarray(q, float)
    z = np.zeros(n, bool)
    return IntervalRates(t0=t0, t1=t0 + 1.0, edges=np.asarray(edges), desired=np.asarray(desired, float),
                         realised=np.asarray(realised, float), q_pred=nanq,
                         uninformed_at_start=z if u0 is None else np.asarray(u0), uninformed_at_end=z if u1 is None
                         else np.asarray(u1))


def test_rate_ratio_pools_and_spreads_over_edges():
    everyone = [True, True, True]
    recs = [_interval(0.0, [[0, 1], [1, 2]], [1.0, 2.0], [0.5, 2.0], u0=everyone),
            _interval(1.0, [[0, 1], [2, 0]], [1.0, 0.1], [1.5, 0.0], u0=everyone)]
    rr = rate_ratio(recs, min_desired=0.5)
    assert rr.pooled == pytest.approx(4.0 / 4.1)
    assert rr.n_links == 2  # (2, 0) asked for 0.1 < 0.5
    np.testing.assert_array_equal(rr.edges, [[0, 1], [1, 2]])
    np.testing.assert_allclose(rr.ratios, [1.0, 1.0])
    assert math.isnan(rate_ratio([]).pooled)


def test_rate_ratio_counts_only_edges_into_uninformed_robots_by_default():
    # robot 1 informed at the start: the hazard on (1, 0) changes nothing and is left out
    recs = [_interval(0.0, [[0, 1], [1, 0]], [1.0, 0.01], [1.2, 1.2], u0=[True, False, True])]
    assert rate_ratio(recs).pooled == pytest.approx(1.2)
    assert rate_ratio(recs, receivers="all").pooled == pytest.approx(2.4 / 1.01)


def test_wilson_interval_matches_the_formula():
    lo, hi = wilson_interval(5, 10)
    assert float(lo) == pytest.approx(0.2366, abs=1e-4) and float(hi) == pytest.approx(0.7634, abs=1e-4)
    z = norm.ppf(0.975)
    lo, hi = wilson_interval(0, 20)
    assert float(lo) == 0.0 and float(hi) == pytest.approx(z * z / (20 + z * z), rel=1e-12)


def test_reliability_table_bins_predictions_and_outcomes():
    q = [0.05, 0.08, 0.55, 0.95, 1.0]
    y = [False, True, True, True, True]
    tab = reliability_table(q, y, bins=10)
    assert tab.total == 5
    assert tab.count[0] == 2 and tab.count[5] == 1 and tab.count[9] == 2
    assert tab.observed[0] == 0.5 and tab.predicted[0] == pytest.approx(0.065)
    assert [r["count"] for r in tab.rows()] == [2, 1, 2]


def test_reliability_from_intervals_uses_nodes_uninformed_at_the_start():
    recs = [_interval(0.0, [[0, 1]], [1.0], [1.0], q=[0.0, 0.3, 0.9], u0=[False, True, True],
                      u1=[False, False, True]),
            _interval(1.0, [[0, 1]], [1.0], [1.0], q=[0.0, 0.0, 0.2], u0=[False, False, True],
                      u1=[False, False, False])]
    tab = reliability_from_intervals(recs, bins=5)
    assert tab.total == 3
    assert tab.count[1] == 2 and tab.observed[1] == 0.0  # q = 0.3 and 0.2, both informed
    assert tab.count[4] == 1 and tab.observed[4] == 1.0  # q = 0.9, stayed


def test_reliability_of_calibrated_bernoulli_predictions():
    # outcomes drawn with exactly the predicted probability: every bin's CI covers its mean
    rng = np.random.default_rng(3)
    q = rng.uniform(0, 1, 20000)
    y = rng.random(q.size) < q
    tab = reliability_table(q, y, bins=10, confidence=0.999)
    assert np.all((tab.lo <= tab.predicted) & (tab.predicted <= tab.hi))


def test_reliability_rejects_bad_input():
    with pytest.raises(InputError, match="q_pred"):
        reliability_table([1.2], [True])
    with pytest.raises(InputError, match="same length"):
        reliability_table([0.2, 0.3], [True])


def test_formation_with_the_forest_channel_realises_the_expected_rate_at_the_targets():
    from rhcast.comms.channel import ChannelModel, make_beta

    ch = ChannelModel(beta=make_beta("constant", beta0=1.0), density=0.14, radius=0.3, R=20.0, robot_radius=0.25,
                      d_min=1.0)
    A = coverage_anchors(8, 50.0, 50.0)
    m = FormationMapping(A, expected_rate=ch.expected_rate,
                         separation_for_rate=lambda w: ch.separation_for_rate(w, clip=True), R=ch.R, v_max=1.5,
                         d_min=ch.d_min, w_link=1e4)
    pairs, wmax = m.candidates(A, 1.0)
    assert np.all(wmax <= ch.max_rate + 1e-12) and np.all(wmax > 0)
    omega = np.minimum(0.6, wmax)
    edges = np.concatenate([pairs, pairs[:, ::-1]])
    plan = m.plan(0.0, A, edges, np.concatenate([omega, omega]), dt=1.0)
    T = m.targets(0.0, A)[0]
    d = np.linalg.norm(T[plan.pairs[:, 0]] - T[plan.pairs[:, 1]], axis=1)
    got = ch.expected_rate(d)
    # every pair reaches at least 99 % of its rate; pairs already closer than d* do better
    assert np.all(got >= 0.99 * plan.rate)


def test_table_inverse_agrees_with_the_exact_inverse_to_the_table_step():
    m_table = _mapping(np.zeros((2, 2)))
    m_exact = FormationMapping(np.zeros((2, 2)), expected_rate=exp_rate, separation_for_rate=exp_inverse, R=R,
                               v_max=1.5, d_min=1.0)
    w = np.linspace(exp_rate(R) * 1.001, exp_rate(1.0) * 0.999, 200)
    np.testing.assert_allclose(m_table.separations(w), m_exact.separations(w), atol=(R - 1.0) / 4096)
    # and the rate at the interpolated separation is omega to within 1e-6 (relative)
    assert np.all(exp_rate(m_table.separations(w)) >= w * (1 - 1e-6))


def test_feedback_tightens_a_blocked_pair_and_relaxes_a_pair_that_overdelivers():
    A = np.array([[0.0, 0.0], [16.0, 0.0], [40.0, 40.0], [56.0, 40.0]])
    m = _mapping(A, feedback_gain=5.0, w_link=1e4)
    edges = np.array([[0, 1], [1, 0], [2, 3], [3, 2]])
    omega = np.full(4, 0.6)
    m.plan(0.0, A, edges, omega, dt=1.0)
    d0 = m.plan_.d_star.copy()
    np.testing.assert_allclose(d0, exp_inverse(0.6))
    # pair (0, 1) realised nothing (blocked), pair (2, 3) exactly what it was asked
    for k in range(5):
        m.observe(0.2 * k, 0.2 * (k + 1), edges, omega * 0.2, np.array([0.0, 0.0, 0.12, 0.12]))
    m.replan(1.0, A)
    g = 5.0 * 0.2 * 5  # five spans of 0.2 s at the clipped log-error of -1
    np.testing.assert_allclose(m.plan_.d_star[0], max(exp_inverse(0.6 * math.exp(g)), 1.0))
    np.testing.assert_allclose(m.plan_.d_star[1], d0[1])
    # then the blocked pair clears and delivers e times the request: the gain falls back
    m.observe(1.0, 1.2, edges, omega * 0.2, np.array([0.12 * math.e] * 2 + [0.12] * 2))
    assert m.gain[1] == pytest.approx(g - 5.0 * 0.2 * 1.0)
    # pairs not asked for any more decay to nothing
    for k in range(12):
        m.observe(2.0 + k, 3.0 + k, edges, np.zeros(4), np.zeros(4))
    assert m.gain == {}
    m_off = _mapping(A)  # feedback_gain = 0: the pure expected-rate mapping
    m_off.plan(0.0, A, edges, omega, dt=1.0)
    m_off.observe(0.0, 1.0, edges, omega, np.zeros(4))
    m_off.replan(1.0, A)
    np.testing.assert_allclose(m_off.plan_.d_star, d0)


def test_average_bound_is_the_mean_rate_along_the_closing_trajectory():
    P = np.array([[0.0, 0.0], [10.0, 0.0]])
    m = _mapping(P, bound="average")
    pairs, wmax = m.candidates(P, 2.0)  # closes at 2 v = 3 m/s from 10 m: 10 -> 4 m over 2 s
    want = BETA / (A_DECAY * 6.0) * (math.exp(-A_DECAY * 4.0) - math.exp(-A_DECAY * 10.0))
    assert wmax[0] == pytest.approx(want, rel=1e-5)  # the bounds read the rate table (4096 points)
    assert wmax[0] < _mapping(P).candidates(P, 2.0)[1][0]  # below the endpoint bound
