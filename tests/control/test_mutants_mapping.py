"""Rates -> motion: the mappings against their definitions, beyond ``test_mapping.py``.

Prompted by mutation testing (docs/testing.md, "Mutation testing"). Checked here: coverage
on its grid against the definition evaluated cell by cell (default resolution included);
the separation-target solve at its optimality condition (a finite-difference gradient of
the objective), with weights other than 1, pairs closer than 1 m, more than 40 robots (the
sparse Newton system) and its documented few iterations; the table inverse and the bounds
at and beyond the range; the realised-rate feedback step by step (one span, the clip of the
log-error, the decay, pairs whose receiver is not robot 0, pairs not asked for in a span);
the patrol schedule's dispatch (a credit of exactly one, the order of two due visits that
exclude each other, giving up when stuck) and its mode strings; input checks and messages.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from rhcast.control.mapping import (
    FormationMapping, PatrolMapping, coverage_anchors, coverage_fraction, formation_objective,
    formation_targets, pair_rates, visit_hazard,
)
from rhcast.errors import ConfigError, InputError
from tests.control.test_mapping import R, exp_inverse, exp_rate  # the analytic channel


def _mapping(anchors, exact=True, **kw):
    inv = {"separation_for_rate": exp_inverse} if exact else {}
    return FormationMapping(anchors, expected_rate=exp_rate, R=R, v_max=1.5, d_min=1.0, **inv, **kw)


# ------------------------------------------------------------------------------ coverage
def _coverage_by_cells(P, w, h, radius, res):
    """The documented grid: nx x ny cells, a cell covered when its centre is within radius."""
    nx, ny = max(1, int(round(w / res))), max(1, int(round(h / res)))
    cx = (np.arange(nx) + 0.5) * (w / nx)
    cy = (np.arange(ny) + 0.5) * (h / ny)
    X, Y = np.meshgrid(cx, cy, indexing="ij")
    d2 = (X[..., None] - P[:, 0]) ** 2 + (Y[..., None] - P[:, 1]) ** 2
    return float((d2 <= radius * radius).any(axis=-1).mean())


@pytest.mark.parametrize("case", range(6))
def test_coverage_is_the_share_of_covered_cell_centres(case):
    rng = np.random.default_rng(case)
    w, h = [(40.0, 30.0), (3.0, 40.0), (25.0, 2.0), (10.0, 10.0), (60.0, 45.0), (25.0, 2.5)][case]
    radius = float(rng.uniform(0.7, 6.0))
    P = np.column_stack([rng.uniform(-2, w + 2, 6), rng.uniform(-2, h + 2, 6)])
    res = [None, None, 0.37, 1.3 * w, None, None][case]
    got = coverage_fraction(P, w, h, radius, resolution=res)
    default = max(min(radius, w, h) / 20.0, 1e-9 * max(w, h))
    assert got == _coverage_by_cells(P, w, h, radius, default if res is None else res)


def test_coverage_of_a_small_disc_with_the_default_grid_is_its_area_share():
    got = coverage_fraction([[50.0, 50.0]], 100.0, 100.0, 1.0)
    assert got == pytest.approx(math.pi / 1e4, rel=0.03)
    assert coverage_fraction(np.zeros((0, 2)), 10.0, 10.0, 2.0) == 0.0


def test_coverage_and_anchors_check_their_input():
    assert coverage_fraction([[0.25, 0.25]], 0.5, 0.5, 0.1, resolution=0.01) > 0  # boxes below 1 m are boxes
    for w, h in ((0.0, 5.0), (5.0, 0.0), (-1.0, 5.0), (math.inf, 5.0)):
        with pytest.raises(InputError, match=r"^width and height must be finite numbers > 0; got "):
            coverage_fraction([[1.0, 1.0]], w, h, 1.0)
    with pytest.raises(InputError, match=r"^width and height must be numbers > 0; got 'a', 5$"):
        coverage_fraction([[1.0, 1.0]], "a", 5, 1.0)
    for radius in (-1.0, math.inf, math.nan):
        with pytest.raises(InputError, match=r"^radius must be a finite number >= 0; got "):
            coverage_fraction([[1.0, 1.0]], 5.0, 5.0, radius)
    for res in (0.0, -0.1, math.inf):
        with pytest.raises(InputError, match=r"^resolution must be a finite number > 0; got "):
            coverage_fraction([[1.0, 1.0]], 5.0, 5.0, 1.0, resolution=res)
    with pytest.raises(InputError, match=r"^positions must be an array of shape \(n, 2\); got shape \(3,\)$"):
        coverage_fraction([1.0, 2.0, 3.0], 5.0, 5.0, 1.0)
    for n in (True, 2.5, 0, "3"):
        with pytest.raises(InputError, match=r"^n must be an integer >= 1; got "):
            coverage_anchors(n, 10.0, 10.0)
    assert coverage_anchors(np.int64(2), 10.0, 10.0).shape == (2, 2)


# ------------------------------------------------------------------------------ formation solve
def _fd_gradient(P, A, pairs, ds, wa, wl, h=1e-6):
    g = np.zeros(P.size)
    for k in range(P.size):
        e = np.zeros(P.size)
        e[k] = h
        f = lambda x: formation_objective(x.reshape(P.shape), A, pairs, ds, w_anchor=wa, w_link=wl)  # noqa: E731
        g[k] = (f(P.ravel() + e) - f(P.ravel() - e)) / (2 * h)
    return g


def _least_squares_optimum(A, pairs, ds, wa, wl):
    n = A.shape[0]

    def res(x):
        X = x.reshape(n, 2)
        d = np.linalg.norm(X[pairs[:, 0]] - X[pairs[:, 1]], axis=1)
        return np.concatenate([math.sqrt(wa) * (X - A).ravel(), math.sqrt(wl) * np.maximum(0, d - ds)])

    ref = least_squares(res, A.ravel(), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return 2 * ref.cost


def _instance(seed, n, close=False):
    rng = np.random.default_rng(seed)
    A = rng.uniform(0, 6.0 if close else 40.0, (n, 2))
    reach = 4.0 if close else 18.0
    pairs = np.array([[i, j] for i in range(n) for j in range(i + 1, n - 1)  # the last robot has no link
                      if np.linalg.norm(A[i] - A[j]) < reach])
    ds = rng.uniform(0.05, 0.6, len(pairs)) if close else rng.uniform(2, 8, len(pairs))
    return A, pairs, ds


@pytest.mark.parametrize("seed, n, wa, wl, close", [(1, 12, 2.5, 40.0, False), (2, 9, 0.4, 300.0, True),
                                                    (3, 45, 1.7, 60.0, False)])
def test_formation_targets_meet_the_optimality_condition_in_a_few_newton_steps(seed, n, wa, wl, close):
    # n = 45 solves the sparse system (2n > 80 unknowns); "close" links pairs under 1 m apart
    A, pairs, ds = _instance(seed, n, close)
    assert len(pairs) >= n // 2
    P = formation_targets(A, pairs, ds, w_anchor=wa, w_link=wl, max_iter=15)
    g = _fd_gradient(P, A, pairs, ds, wa, wl)
    assert np.max(np.abs(g)) <= 1e-5 * (1 + wa + wl)
    if n < 20:  # (strictly convex: the gradient condition alone pins the minimiser)
        F = formation_objective(P, A, pairs, ds, w_anchor=wa, w_link=wl)
        assert F == pytest.approx(_least_squares_optimum(A, pairs, ds, wa, wl), rel=1e-8)
    # from a warm start near the optimum the same point
    P2 = formation_targets(A, pairs, ds, w_anchor=wa, w_link=wl, start=P + 0.01)
    np.testing.assert_allclose(P2, P, atol=1e-7)


def test_formation_targets_check_their_input():
    A = np.zeros((3, 2))
    with pytest.raises(InputError, match=r"^anchors must be an array of shape \(n, 2\); got shape \(3,\)$"):
        formation_targets(np.zeros(3), [[0, 1]], [1.0])
    with pytest.raises(InputError, match=r"^d_star must have one entry per pair; got 2 for 3 pairs$"):
        formation_targets(A, [[0, 1], [1, 2], [0, 2]], [1.0, 2.0])
    for wa, wl in ((0.0, 1.0), (1.0, 0.0), (-1.0, 1.0)):
        with pytest.raises(InputError, match=r"^w_anchor and w_link must be > 0; got "):
            formation_targets(A, [[0, 1]], [1.0], w_anchor=wa, w_link=wl)
    for start in (np.zeros((4, 2)), np.zeros(6)):
        with pytest.raises(InputError, match=r"^start must be an array of shape \(3, 2\); got shape "):
            formation_targets(A + [[0, 0], [5, 0], [9, 0]], [[0, 1]], [1.0], start=start)


def test_pair_rates_of_nothing_and_its_types():
    pairs, rate = pair_rates(4, [], [])
    assert pairs.shape == (0, 2) and pairs.dtype == np.int64 and rate.shape == (0,) and rate.dtype == np.float64
    pairs, rate = pair_rates(4, np.array([[3, 1], [1, 3]], dtype=np.int32), [1, 2])
    assert pairs.dtype == np.int64 and rate.dtype == np.float64
    np.testing.assert_array_equal(pairs, [[1, 3]])
    np.testing.assert_array_equal(rate, [2.0])
    with pytest.raises(InputError, match=r"^edges and omega must have the same length; got 3 and 2$"):
        pair_rates(4, [[0, 1], [1, 0], [2, 3]], [1.0, 2.0])


# ------------------------------------------------------------------------------ formation mapping
def test_the_default_weights_leave_a_link_half_a_percent_of_its_gap():
    A = np.array([[0.0, 0.0], [20.0, 0.0]])
    m = _mapping(A)
    d_star = exp_inverse(0.8)
    plan = m.plan(0.0, A, [[0, 1], [1, 0]], [0.8, 0.8], dt=1.0)
    np.testing.assert_allclose(plan.d_star, [d_star], rtol=1e-12)
    gap = np.linalg.norm(plan.targets[0] - plan.targets[1])
    assert gap == pytest.approx(d_star + (20.0 - d_star) / (1 + 2 * 100.0), rel=1e-8)
    assert (m.w_anchor, m.w_link, m.omega_floor, m.feedback_max) == (1.0, 100.0, 1e-3, 5.0)


def test_the_mapping_keeps_its_channel_and_uses_the_exact_inverse_when_given():
    m = _mapping(np.zeros((2, 2)))
    assert m.expected_rate is exp_rate and m.separation_for_rate is exp_inverse
    w = np.linspace(exp_rate(R) * 1.01, exp_rate(1.0) * 0.99, 50)
    np.testing.assert_allclose(m.separations(w), exp_inverse(w), rtol=1e-13)


def test_without_an_inverse_the_table_inverts_the_rate_to_its_step():
    m = _mapping(np.zeros((2, 2)), exact=False)
    w = np.linspace(exp_rate(R) * 1.001, exp_rate(1.0) * 0.999, 200)
    d = m.separations(w)
    np.testing.assert_allclose(d, exp_inverse(w), atol=(R - 1.0) / 4096)
    assert np.all(exp_rate(d) >= w * (1 - 1e-6))
    # two table points: the straight line between the range ends
    two = _mapping(np.zeros((2, 2)), exact=False, table_points=2)
    lo, hi = float(exp_rate(R)), float(exp_rate(1.0))
    np.testing.assert_allclose(two.separations([0.5 * (lo + hi)]), [1.0 + 0.5 * (R - 1.0)], rtol=1e-12)


def test_the_bound_at_the_edge_of_the_range_and_the_average_bound_from_beyond_it():
    m = _mapping(np.zeros((2, 2)))
    # 18 m apart, 2 v dt = 6 m: the closest reachable separation is exactly R
    P = np.array([[0.0, 0.0], [18.0, 0.0]])
    pairs, wmax = m.candidates(P, 2.0)
    np.testing.assert_array_equal(pairs, [[0, 1]])
    assert wmax[0] == pytest.approx(float(exp_rate(R)), rel=1e-6)
    # no pair in planning range: no candidates
    pairs, wmax = m.candidates(np.array([[0.0, 0.0], [30.0, 0.0]]), 2.0)
    assert pairs.shape == (0, 2) and pairs.dtype == np.int64 and wmax.shape == (0,)
    # average bound of a pair starting beyond R: 0 until it comes in range
    avg = _mapping(np.zeros((2, 2)), bound="average")
    P = np.array([[0.0, 0.0], [14.0, 0.0]])
    s = np.linspace(0.0, 2.0, 200001)
    want = np.trapezoid(exp_rate(np.maximum(14.0 - 3.0 * s, 1.0)), s) / 2.0
    assert avg.candidates(P, 2.0)[1][0] == pytest.approx(want, rel=0.05)
    with pytest.raises(InputError, match=r"^positions must be an array of shape \(2, 2\); got shape \(3, 2\)$"):
        m.candidates(np.zeros((3, 2)), 1.0)


def _assert_optimal_targets(m, plan):
    g = _fd_gradient(plan.targets, m.anchors, plan.pairs, plan.d_star, m.w_anchor, m.w_link)
    assert np.max(np.abs(g)) <= 1e-4 * (1 + m.w_anchor + m.w_link)


def test_plans_minimise_the_objective_with_the_mappings_weights():
    A = coverage_anchors(6, 30.0, 30.0)
    m = _mapping(A, w_anchor=3.0, w_link=50.0)
    edges = np.array([[0, 1], [1, 0], [2, 3], [5, 4]])
    plan = m.plan(2.5, A, edges, [0.6, 0.3, 0.9, 0.45], dt=1.0)
    assert plan.t == 2.5 and type(plan.t) is float
    _assert_optimal_targets(m, plan)
    np.testing.assert_allclose(plan.rate, [0.6, 0.9, 0.45])
    T, modes = m.targets(3.0, A)
    np.testing.assert_array_equal(T, plan.targets)
    assert modes == ["formation"] * 6
    # a robot without a link holds its anchor
    plan = m.plan(3.5, A, edges[:2], [0.6, 0.3], dt=1.0)
    assert m.targets(3.5, A)[1] == ["formation", "formation", "anchor", "anchor", "anchor", "anchor"]


def test_before_any_plan_the_targets_are_the_anchors():
    A = coverage_anchors(3, 30.0, 30.0)
    m = _mapping(A)
    T, modes = m.targets(0.0, A)
    np.testing.assert_array_equal(T, A)
    assert modes == ["anchor", "anchor", "anchor"]
    assert m.replan(0.0, A) is None
    m.observe(0.0, 1.0, [[0, 1]], [1.0], [0.0])  # feedback off: nothing learnt
    assert m.gain == {}


def test_a_pair_asking_exactly_the_floor_gets_a_target():
    A = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    m = _mapping(A, omega_floor=0.05)
    plan = m.plan(0.0, A, [[1, 0], [2, 0]], [0.05, 0.0499], dt=1.0)
    np.testing.assert_array_equal(plan.pairs, [[0, 1]])


def _blocked_run(feedback_gain=2.0, **kw):
    # two pairs, (0, 1) and (2, 3); robot 0 is no receiver of the blocked one
    A = np.array([[0.0, 0.0], [16.0, 0.0], [40.0, 40.0], [56.0, 40.0]])
    m = _mapping(A, feedback_gain=feedback_gain, w_link=1e3, w_anchor=1.5, **kw)
    edges = np.array([[0, 1], [1, 0], [2, 3], [3, 2]])
    omega = np.full(4, 0.6)
    m.plan(0.0, A, edges, omega, dt=1.0)
    return m, A, edges, omega


def test_one_blocked_span_raises_the_gain_by_the_clipped_log_error():
    m, A, edges, omega = _blocked_run()
    d0 = m.plan_.d_star.copy()
    # pair (2, 3) blocked over one span of 0.25 s; (0, 1) gets exactly what it asked
    m.observe(0.0, 0.25, edges, omega * 0.25, np.array([0.15, 0.15, 0.0, 0.0]))
    g = 2.0 * 0.25 * 1.0  # k tau, the log-error clipped at -1
    assert m.gain == {0 * 4 + 1: 0.0, 2 * 4 + 3: pytest.approx(g, rel=1e-12)}
    plan = m.replan(0.25, A)
    assert plan.t == 0.0  # the sample's plan, re-solved
    np.testing.assert_array_equal(plan.pairs, [[0, 1], [2, 3]])
    np.testing.assert_array_equal(plan.rate, [0.6, 0.6])
    np.testing.assert_allclose(plan.d_star, [d0[0], exp_inverse(0.6 * math.exp(g))], rtol=1e-12)
    _assert_optimal_targets(m, plan)
    # the next sample's plan keeps asking the blocked pair for more
    plan = m.plan(1.0, A, edges, omega, dt=1.0)
    np.testing.assert_allclose(plan.d_star, [d0[0], exp_inverse(0.6 * math.exp(g))], rtol=1e-12)
    # delivering e^2 times the request lowers the gain by k tau (the clip at +1), to 0 at most
    m.observe(1.0, 1.1, edges, omega * 0.1, np.array([0.06, 0.06, 0.06 * math.e**2, 0.06 * math.e**2]))
    assert m.gain[11] == pytest.approx(g - 2.0 * 0.1, rel=1e-12)
    # delivering exactly the request leaves the gain as it is
    before = m.gain[11]
    m.observe(1.1, 1.2, edges, omega * 0.1, omega * 0.1)
    assert m.gain[11] == before


def test_a_single_blocked_pair_is_replanned_and_pairs_not_asked_keep_their_target():
    m, A, edges, omega = _blocked_run()
    d0 = m.plan_.d_star.copy()
    # a span in which only pair (0, 1) was asked for anything, and got nothing
    m.observe(0.0, 0.5, edges, np.array([0.3, 0.3, 0.0, 0.0]), np.zeros(4))
    assert set(m.gain) == {1}
    plan = m.replan(0.5, A)
    np.testing.assert_allclose(plan.d_star, [exp_inverse(0.6 * math.exp(1.0)), d0[1]], rtol=1e-12)
    # one pair only
    one = _mapping(A[:2], feedback_gain=2.0)
    one.plan(0.0, A[:2], edges[:2], omega[:2], dt=1.0)
    one.observe(0.0, 0.5, edges[:2], omega[:2] * 0.5, np.zeros(2))
    np.testing.assert_allclose(one.replan(0.5, A[:2]).d_star, [exp_inverse(0.6 * math.exp(1.0))], rtol=1e-12)
    # the next sample's plan: the same gains (none for the pair not asked)
    plan = m.plan(1.0, A, edges, omega, dt=1.0)
    np.testing.assert_allclose(plan.d_star, [exp_inverse(0.6 * math.exp(1.0)), d0[1]], rtol=1e-12)


def test_a_weak_pair_that_is_asked_counts_and_gains_decay_by_halves():
    A = np.array([[0.0, 0.0], [9.0, 0.0], [40.0, 0.0], [48.0, 0.0]])
    m = _mapping(A, feedback_gain=1.0)
    edges = np.array([[1, 0], [3, 2]])
    # pair (0, 1) asked for nothing in this span (listed first), pair (2, 3) for 0.002 over 0.2 s
    m.observe(0.0, 0.2, edges, np.array([0.0, 0.002]), np.zeros(2))
    assert set(m.gain) == {11} and m.gain[11] == pytest.approx(0.2, rel=1e-12)
    for k in range(8):
        m.observe(1.0 + k, 2.0 + k, edges, np.zeros(2), np.zeros(2))
        want = 0.2 * 0.5 ** (k + 1)
        if want >= 1e-3:
            assert m.gain[11] == pytest.approx(want, rel=1e-12)
        else:
            assert 11 not in m.gain
    assert m.gain == {}


def test_the_gain_saturates_at_feedback_max():
    m, A, edges, omega = _blocked_run(feedback_gain=10.0, feedback_max=5.0)
    for k in range(3):
        m.observe(0.2 * k, 0.2 * (k + 1), edges, omega * 0.2, np.zeros(4))
    assert m.gain == {1: 5.0, 11: 5.0}
    default = _mapping(A, feedback_gain=10.0)
    default.plan(0.0, A, edges, omega, dt=1.0)
    for k in range(4):
        default.observe(0.2 * k, 0.2 * (k + 1), edges, omega * 0.2, np.zeros(4))
    assert default.gain == {1: 5.0, 11: 5.0}


@pytest.mark.parametrize("kwargs, match", [
    (dict(R=0.0), r"^R must be a finite number > 0; got 0.0$"),
    (dict(v_max=0.0), r"^v_max must be a finite number > 0; got 0.0$"),
    (dict(d_min=-1.0), r"^d_min must be a finite number > 0; got -1.0$"),
    (dict(w_anchor=math.inf), r"^w_anchor must be a finite number > 0; got inf$"),
    (dict(w_link=0.0), r"^w_link must be a finite number > 0; got 0.0$"),
    (dict(d_min=12.0), r"^d_min must be below R; got d_min = 12.0, R = 12.0$"),
    (dict(omega_floor=math.inf), r"^omega_floor must be a finite number >= 0; got inf$"),
    (dict(omega_floor=-1.0), r"^omega_floor must be a finite number >= 0; got -1.0$"),
    (dict(feedback_gain=math.inf), r"^feedback_gain must be a finite number >= 0; got inf$"),
    (dict(feedback_max=-0.5), r"^feedback_max must be a finite number >= 0; got -0.5$"),
    (dict(bound="mean"), r"^bound must be one of endpoint, average; got 'mean'$"),
    (dict(expected_rate=lambda d: np.exp(0.1 * np.asarray(d))), r"^expected_rate must be positive and non-increasing"),
    (dict(expected_rate=lambda d: np.zeros_like(np.asarray(d, float))), r"^expected_rate must be positive and non"),
])
def test_formation_mapping_names_a_bad_setting(kwargs, match):
    args = dict(expected_rate=exp_rate, R=R, v_max=1.5, d_min=1.0) | kwargs
    with pytest.raises(ConfigError, match=match):
        FormationMapping(np.zeros((2, 2)), **args)


def test_formation_mapping_accepts_a_flat_rate_a_rate_that_ends_at_zero_and_no_floor():
    for rate in (lambda d: np.full(np.shape(d), 0.7), lambda d: np.maximum(0.0, R - np.asarray(d, float))):
        m = FormationMapping(np.zeros((2, 2)), expected_rate=rate, R=R, v_max=1.0, d_min=1.0, omega_floor=0.0)
        assert m.rate_max >= m.rate_at_R >= 0
    with pytest.raises(InputError, match=r"^anchors must be an array of shape \(n, 2\); got shape \(2,\)$"):
        FormationMapping(np.zeros(2), expected_rate=exp_rate, R=R, v_max=1.0, d_min=1.0)


# ------------------------------------------------------------------------------ patrol
def const_rate(d):
    return np.where(np.asarray(d, dtype=float) <= 8.0, 1.0, 0.0)


def _patrol(homes, **kw):
    args = dict(expected_rate=const_rate, R=8.0, speed=2.0, tau_c=2.0, contact_distance=1.5, visit_range=25.0,
                detour=1.0, utilisation=0.8, arrive_tol=0.3)
    return PatrolMapping(np.asarray(homes, float), **(args | kw))


LINE = [[0.0, 0.0], [20.0, 0.0], [40.0, 0.0]]


def test_the_bound_and_the_plan_are_their_formulas():
    m = _patrol(LINE)
    H = visit_hazard(const_rate, tau_c=2.0, contact_distance=1.5, R=8.0, speed=2.0)
    cost = 2.0 * 1.0 * (20.0 - 1.5) / 2.0 + 2.0
    np.testing.assert_allclose(m.omega_max(), [2 * 0.8 * H / cost] * 2, rtol=1e-12)
    edges, omega = [[0, 1], [1, 0], [1, 2], [2, 1]], [0.2, 0.05, 0.1, 0.1]
    plan = m.plan(3.0, np.asarray(LINE), edges, omega, dt=1.0)
    ref = m.frequencies(edges, omega)
    assert plan.t == 3.0
    for name in ("pairs", "rate", "frequency", "visits", "load", "scale"):
        np.testing.assert_array_equal(getattr(plan, name), getattr(ref, name))


def test_the_dwell_point_of_homes_closer_than_a_metre_and_of_one_site():
    m = _patrol([[0.0, 0.0], [0.6, 0.0], [0.3, 30.0]], visit_range=1.0, contact_distance=0.2)
    np.testing.assert_allclose(m._dwell_point_of(0, 1), [0.4, 0.0])  # towards the visitor's home
    twin = _patrol([[5.0, 5.0], [5.0, 5.0]], visit_range=1.0, contact_distance=0.2)
    p = twin._dwell_point_of(0, 1)
    assert np.all(np.isfinite(p)) and np.linalg.norm(p - [5.0, 5.0]) == pytest.approx(0.2)


def test_everyone_home_and_nothing_due_is_home_and_credits_start_at_the_first_call():
    m = _patrol(LINE)
    H = np.asarray(LINE)
    m.plan(0.0, H, [[0, 1], [1, 0]], [0.2, 0.2], dt=1.0)
    T, modes = m.targets(5.0, H)  # the first call accrues nothing
    np.testing.assert_array_equal(T, H)
    assert modes == ["home"] * 3
    np.testing.assert_array_equal(m.credit, np.full((3, 3), 0.5))
    with pytest.raises(InputError, match=r"^positions must be an array of shape \(3, 2\); got shape \(2, 2\)$"):
        m.targets(5.0, H[:2])


def test_a_credit_of_exactly_one_is_due_and_the_larger_deficit_goes_first():
    m = _patrol(LINE)
    H = np.asarray(LINE)
    m.targets(0.0, H)
    m.credit[0, 1] = 1.0  # due, alone
    T, modes = m.targets(0.0, H)
    assert modes == ["visit:1", "host", "home"]
    np.testing.assert_allclose(T[0], m._dwell_point_of(0, 1))
    assert m.credit[0, 1] == 0.0 and m.hosting[1] == 1 and m.peer[0] == 1
    # the visitor keeps its target while outbound (not the quick everyone-home answer)
    T, modes = m.targets(0.1, H)
    assert modes == ["visit:1", "host", "home"]
    # two due visits that exclude each other (1 -> 2 and 2 -> 1): the larger deficit first
    m2 = _patrol(LINE)
    m2.targets(0.0, H)
    m2.credit[2, 1], m2.credit[1, 2] = 1.2, 1.5
    assert m2.targets(0.0, H)[1] == ["home", "visit:2", "host"]
    m3 = _patrol(LINE)
    m3.targets(0.0, H)
    m3.credit[2, 1], m3.credit[1, 2] = 1.5, 1.2
    assert m3.targets(0.0, H)[1] == ["home", "host", "visit:1"]


def test_a_stuck_visitor_gives_up_frees_its_host_and_goes_home():
    m = _patrol(LINE)
    H = np.asarray(LINE)
    m.targets(0.0, H)
    m.credit[0, 1] = 1.0
    m.targets(0.0, H)
    give_up = 3.0 * (m._cost[0, 1] - m.tau_c) / 2.0  # three times the one-way travel time
    assert m.until[0] == pytest.approx(give_up)
    P = H.copy()  # robot 0 never moves (stuck on trees)
    assert m.targets(give_up - 0.01, P)[1] == ["visit:1", "host", "home"]
    T, modes = m.targets(give_up, P)
    assert modes == ["home", "home", "home"]  # back home at once: it never left
    assert m.mode[0] == 0 and m.hosting[1] == 0 and m.peer[0] == -1
    assert m.completed[0, 1] == 0
    # a visitor that leaves and gives up far from home is returning
    m.credit[0, 1] = 1.0
    m.targets(give_up, P)
    P[0] = [5.0, 0.0]
    assert m.targets(2 * give_up + 1.0, P)[1] == ["return", "home", "home"]
    assert m.hosting[1] == 0
    # still on its way home at the next call, with nobody hosting and nothing due
    T, modes = m.targets(2 * give_up + 1.5, P)
    assert modes == ["return", "home", "home"] and m.mode[0] == 3
    np.testing.assert_array_equal(T, H)


def test_the_table_inverse_interpolates_and_takes_the_far_end_of_a_plateau():
    m = _mapping(np.zeros((2, 2)), exact=False)
    # linear interpolation between table points: far inside one table step (~2.7e-3 m)
    w = np.concatenate([np.linspace(exp_rate(R) * 1.0001, exp_rate(1.0) * 0.9999, 300), [exp_rate(1.001)]])
    np.testing.assert_allclose(m.separations(w), exp_inverse(w), atol=1e-5)

    def plateau(d):  # decreasing, flat at 1.0 between 5 and 7 m
        d = np.asarray(d, dtype=float)
        return np.where(d <= 5, 1.0 + 0.2 * (5 - d), np.where(d <= 7, 1.0, 1.0 - 0.1 * (d - 7)))

    p = FormationMapping(np.zeros((2, 2)), expected_rate=plateau, R=R, v_max=1.0, d_min=1.0)
    # the farthest separation that still delivers the rate: robots need not come closer
    assert p.separations([1.0])[0] == pytest.approx(7.0, abs=(R - 1.0) / 4096)


def test_patrol_settings_defaults_and_messages():
    m = PatrolMapping(np.asarray(LINE), expected_rate=const_rate, R=8.0, speed=2.0, tau_c=2.0, contact_distance=1.5,
                      visit_range=25.0)
    assert (m.detour, m.utilisation, m.credit_cap, m.arrive_tol, m.success) == (1.3, 0.5, 2.0, 0.75, "hazard")
    _patrol(LINE, utilisation=1.0, credit_cap=1.0)  # the ends of the ranges
    base = dict(expected_rate=const_rate, R=8.0, speed=2.0, tau_c=2.0, contact_distance=1.5, visit_range=25.0)
    for name in ("R", "speed", "tau_c", "contact_distance", "visit_range", "arrive_tol"):
        for bad in (0.0, math.inf):
            with pytest.raises(ConfigError, match=rf"^{name} must be a finite number > 0; got "):
                PatrolMapping(np.asarray(LINE), **(base | {name: bad}))
    for kw, match in ((dict(detour=math.inf), r"^detour must be a finite number >= 1; got inf$"),
                      (dict(detour=0.9), r"^detour must be a finite number >= 1; got 0.9$"),
                      (dict(utilisation=0.0), r"^utilisation must be in \(0, 1\]; got 0.0$"),
                      (dict(success="x"), r"^success must be one of hazard, probability; got 'x'$"),
                      (dict(credit_cap=math.inf), r"^credit_cap must be a finite number >= 1; got inf$"),
                      (dict(credit_cap=0.5), r"^credit_cap must be a finite number >= 1; got 0.5$"),
                      (dict(contact_distance=8.0), r"^contact_distance must be below R; got 8.0 >= R = 8.0$")):
        with pytest.raises(ConfigError, match=match):
            PatrolMapping(np.asarray(LINE), **(base | kw))
    with pytest.raises(InputError, match=r"^homes must be an array of shape \(n, 2\); got shape \(2,\)$"):
        PatrolMapping(np.zeros(2), **base)
    with pytest.raises(InputError, match=r"^homes must be finite$"):
        PatrolMapping(np.array([[0.0, np.nan], [1.0, 1.0]]), **base)


def test_patrol_travel_costs_and_a_team_without_candidate_pairs():
    m = _patrol([[0.0, 0.0], [2.0, 0.0], [0.0, 30.0]], detour=1.5)
    np.testing.assert_array_equal(m.pairs, [[0, 1]])
    d = np.linalg.norm(m.homes[m.pairs[:, 0]] - m.homes[m.pairs[:, 1]], axis=1)
    np.testing.assert_allclose(m.home_distance, d)
    np.testing.assert_allclose(m.travel, 2.0 * 1.5 * np.maximum(d - 1.5, 0.0) / 2.0)
    np.testing.assert_allclose(m.cost, m.travel + 2.0)
    # a visit to a host 2 m away: the give-up time is three times max(one-way time, 1 s) / 2
    H = m.homes.copy()
    m.targets(0.0, H)
    m.credit[0, 1] = 1.0
    m.targets(0.0, H)
    assert m.until[0] == pytest.approx(3.0 * max(m._cost[0, 1] - 2.0, 1.0) / 2.0)
    alone = _patrol([[0.0, 0.0], [100.0, 0.0]])
    assert alone.pairs.shape == (0, 2) and alone.pairs.dtype == np.int64
    assert alone.home_distance.shape == (0,) and alone.omega_max().shape == (0,)
    plan = alone.frequencies(np.zeros((0, 2)), [])
    assert plan.scale.shape == (0,) and plan.rate.shape == (0,)


def test_frequencies_report_their_inputs_and_warn_nothing_for_idle_pairs():
    import warnings

    m = _patrol(LINE)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plan = m.frequencies([[0, 1], [1, 0]], [0.2, 0.05])  # pair (1, 2) idle
    assert plan.t == 0.0
    np.testing.assert_array_equal(plan.pairs, m.pairs)
    np.testing.assert_allclose(plan.rate, [0.2, 0.0])
    np.testing.assert_allclose(plan.load, np.sum(plan.visits / plan.scale.max() * m._cost, axis=1), rtol=1e-12)
    assert plan.visits[1, 2] == 0.0 and plan.visits[2, 1] == 0.0


def test_a_blocked_due_visit_does_not_hold_up_the_next_one_and_reset_forgets_the_plan():
    m = _patrol(LINE)
    H = np.asarray(LINE)
    m.plan(0.0, H, [[0, 1]], [0.1], dt=1.0)
    m.targets(0.0, H)
    # 2 -> 1 (largest deficit) cannot go: robot 1 is away (not at home); 0 -> ... none; 1 is
    # the only one away, so make 2 -> 0 due as well
    P = H.copy()
    P[1] = [20.0, 5.0]
    m.credit[2, 1], m.credit[2, 0] = 1.8, 1.2
    T, modes = m.targets(0.0, P)
    assert modes[2] == "visit:0" and m.peer[2] == 0
    assert m.completed.dtype == np.int64 and m.mode.dtype == np.int64
    m.reset()
    assert m.plan_ is None and m.t_last is None and not m.mode.any()


def test_formation_targets_default_weights_are_one_and_one_hundred():
    # one link between anchors 10 m apart: it ends (D - d*) / (1 + 2 w_link / w_anchor) longer than d*
    P = formation_targets(np.array([[0.0, 0.0], [10.0, 0.0]]), [[0, 1]], [4.0])
    assert P[1, 0] - P[0, 0] == pytest.approx(4.0 + 6.0 / (1 + 2 * 100.0), rel=1e-9)


def test_reset_forgets_the_plan_and_the_gains():
    m, A, edges, omega = _blocked_run()
    m.observe(0.0, 0.5, edges, omega * 0.5, np.zeros(4))
    assert m.gain and m.plan_ is not None
    m.reset()
    assert m.plan_ is None and m.gain == {}
    np.testing.assert_array_equal(m.targets(0.0, A)[0], m.anchors)
    m.observe(0.0, 0.5, edges, omega * 0.5, np.zeros(4))  # learns again from nothing
    assert m.gain == {1: pytest.approx(1.0), 11: pytest.approx(1.0)}
