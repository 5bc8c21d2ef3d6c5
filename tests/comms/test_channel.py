"""The channel: closed forms against Monte Carlo forests and grid areas, the link layer against
brute-force geometry and pymunk, transmissions against exponential / hypoexponential laws.

Monte Carlo comparisons allow 4 standard errors (fixed seeds); KS tests use a fixed seed and
require p > 1e-3.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pymunk
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import stats
from scipy.spatial import cKDTree

from rhcast.comms import channel as ch
from rhcast.comms.channel import (
    BETA_MODELS, ChannelModel, ConstantBeta, ExponentialBeta, InverseSquareBeta, LinkLayer,
    blocking_area, certain_los_distance, expected_rate, link_state, los_probability, make_beta,
    separation_for_rate, transmit,
)
from rhcast.errors import InputError
from rhcast.records import Links, from_dict

Z = 4.0


# --------------------------------------------------------------------------- helpers (independent geometry)

def seg_dist(a, b, c):
    """Distance from points c (k, 2) to segments [a, b] (k, 2), by projection (no library code)."""
    a, b, c = (np.asarray(v, dtype=float) for v in (a, b, c))
    ab = b - a
    L2 = (ab ** 2).sum(-1)
    t = np.where(L2 > 0, ((c - a) * ab).sum(-1) / np.where(L2 > 0, L2, 1), 0.0)
    t = np.clip(t, 0, 1)
    return np.linalg.norm(a + t[..., None] * ab - c, axis=-1)


def mc_los(lam, rho, rb, d, n_real, seed):
    """Monte Carlo Pr(LOS | both robot discs free) in independent Poisson forests.

    Robots at (0, 0) and (d, 0). The window contains every point that matters (the stadium
    and the two robot neighbourhoods). A realisation is rejected when a tree overlaps a
    robot disc (centre closer than rho + rb); an accepted one is blocked when a tree disc
    meets the segment (centre within rho of it).
    """
    rng = np.random.default_rng(seed)
    Rp = rho + rb
    x0, x1, y0, y1 = -Rp - rho, d + Rp + rho, -Rp - rho, Rp + rho
    counts = rng.poisson(lam * (x1 - x0) * (y1 - y0), n_real)
    px = rng.uniform(x0, x1, counts.sum())
    py = rng.uniform(y0, y1, counts.sum())
    rid = np.repeat(np.arange(n_real), counts)
    overlap = (np.hypot(px, py) < Rp) | (np.hypot(px - d, py) < Rp)
    gap = np.where(px < 0, -px, np.where(px > d, px - d, 0.0))
    blocks = np.hypot(gap, py) <= rho
    rejected = np.bincount(rid, overlap, minlength=n_real) > 0
    blocked = np.bincount(rid, blocks, minlength=n_real) > 0
    acc = ~rejected
    return int(acc.sum()), int((acc & ~blocked).sum())


def poisson_forest(rng, lam, W, H):
    return rng.uniform([0, 0], [W, H], size=(rng.poisson(lam * W * H), 2))


def make_space(centers, radii):
    space = pymunk.Space()
    for c, r in zip(centers, np.broadcast_to(radii, (len(centers),))):
        s = pymunk.Circle(space.static_body, float(r), offset=(float(c[0]), float(c[1])))
        s.filter = ch.TREE_FILTER
        space.add(s)
    return space


def free_positions(rng, n, W, H, centers, radii, rb):
    """n robot centres uniform in the box with the robot disc clear of every tree."""
    out = []
    while len(out) < n:
        p = rng.uniform([0, 0], [W, H])
        if centers.size == 0 or np.all(np.hypot(*(centers - p).T) > radii + rb):
            out.append(p)
    return np.array(out)


def brute_links(P, centers, radii, R, planning, beta):
    n = len(P)
    i, j = np.triu_indices(n, 1)
    d = np.hypot(*(P[j] - P[i]).T)
    keep = d <= planning
    i, j, d = i[keep], j[keep], d[keep]
    if centers.size:
        dist = seg_dist(P[i][:, None, :], P[j][:, None, :], centers[None, :, :])
        blocked = (dist <= np.broadcast_to(radii, (len(centers),))[None, :]).any(axis=1)
    else:
        blocked = np.zeros(len(i), bool)
    in_range = d <= R
    los = in_range & ~blocked
    return np.c_[i, j], d, in_range, los, np.where(los, beta(d), 0.0)


# --------------------------------------------------------------------------- closed forms

AREA_CASES = [  # (rho, rb, d): point robots, overlapping excluded discs, partly and fully covered
    (0.5, 0.0, 3.0), (0.5, 0.0, 0.6), (0.5, 0.3, 0.4), (0.5, 0.3, 1.4), (0.5, 0.3, 2.5),
    (0.3, 0.6, 1.75), (0.3, 0.6, 4.0), (1.0, 0.2, 0.9), (1.0, 0.2, 7.0),
]


@pytest.mark.parametrize("rho,rb,d", AREA_CASES)
def test_blocking_area_matches_grid_count_of_its_definition(rho, rb, d):
    # midpoint grid over the points within rho of the segment and outside both excluded discs
    Rp = rho + rb
    nx, ny = 3000, 600
    xs = np.linspace(-rho, d + rho, nx + 1)
    ys = np.linspace(-rho, rho, ny + 1)
    hx, hy = xs[1] - xs[0], ys[1] - ys[0]
    X, Y = np.meshgrid(0.5 * (xs[1:] + xs[:-1]), 0.5 * (ys[1:] + ys[:-1]))
    gap = np.where(X < 0, -X, np.where(X > d, X - d, 0.0))
    inside = (np.hypot(gap, Y) <= rho) & (np.hypot(X, Y) >= Rp) & (np.hypot(X - d, Y) >= Rp)
    grid_area = inside.sum() * hx * hy
    # boundary length times the cell diagonal bounds the miscounted cells
    tol = (2 * d + 2 * np.pi * rho + 4 * np.pi * Rp) * np.hypot(hx, hy)
    assert abs(blocking_area(d, radius=rho, robot_radius=rb) - grid_area) <= tol


def test_point_robots_reduce_to_the_stadium_formula():
    lam, rho = 0.05, 0.5
    d = np.linspace(2 * rho, 40.0, 200)
    p = los_probability(d, density=lam, radius=rho)
    np.testing.assert_allclose(p, np.exp(-lam * (2 * rho * d - np.pi * rho ** 2)), rtol=1e-13)
    np.testing.assert_allclose(blocking_area(d, radius=rho), 2 * rho * d - np.pi * rho ** 2, rtol=1e-12)


LOS_CASES = [  # (lambda, rho, rb, d)
    (0.05, 0.5, 0.0, 10.0),
    (0.5, 0.5, 0.0, 0.6),    # point robots closer than 2 rho
    (0.3, 0.5, 0.3, 1.4),    # excluded discs overlap, rectangle partly covered
    (0.3, 0.5, 0.3, 2.5),
    (0.5, 0.3, 0.6, 1.75),   # between the certain-LOS distance and 2 (rho + rb)
    (0.5, 0.3, 0.6, 4.0),
    (1.0, 0.2, 0.1, 0.6),
    (0.1, 1.0, 0.5, 6.0),
    (0.3, 0.5, 0.3, 1.0),    # below the certain-LOS distance: always clear
]


@pytest.mark.parametrize("lam,rho,rb,d", LOS_CASES)
def test_los_probability_matches_monte_carlo_in_poisson_forests(lam, rho, rb, d):
    n, k = mc_los(lam, rho, rb, d, 60_000, seed=int(1000 * (lam + rho + rb + d)))
    p = float(los_probability(d, density=lam, radius=rho, robot_radius=rb))
    assert n > 3000
    if p == 1.0:
        assert k == n
    else:
        se = np.sqrt(p * (1 - p) / n)
        assert abs(k / n - p) <= Z * se, (k / n, p, (k / n - p) / se)


def test_monte_carlo_rejects_the_point_robot_formula_with_inflated_radius():
    # the comparison above has the power to tell the right formula from the naive one
    lam, rho, rb, d = 0.3, 0.5, 0.3, 2.5
    n, k = mc_los(lam, rho, rb, d, 60_000, seed=3)
    rp = rho + rb
    naive = np.exp(-lam * (2 * rp * d - np.pi * rp ** 2))
    assert abs(k / n - naive) > 10 * np.sqrt(naive * (1 - naive) / n)


def test_certain_los_distance_is_where_the_blocking_area_vanishes():
    rho, rb = 0.5, 0.3
    dc = certain_los_distance(radius=rho, robot_radius=rb)
    assert dc == pytest.approx(2 * np.sqrt(rb * (2 * rho + rb)))
    assert 2 * rb < dc < 2 * (rho + rb)
    assert blocking_area(np.linspace(0, dc, 50), radius=rho, robot_radius=rb).max() == 0.0
    assert blocking_area(dc * (1 + 1e-6), radius=rho, robot_radius=rb) > 0
    assert certain_los_distance(radius=0.5) == 0.0


def test_scalar_in_scalar_out_and_array_shapes_preserved():
    p = los_probability(3.0, density=0.1, radius=0.5)
    assert np.ndim(p) == 0 and isinstance(float(p), float)
    d = np.linspace(0, 10, 12).reshape(3, 4)
    assert los_probability(d, density=0.1, radius=0.5).shape == (3, 4)
    assert expected_rate(d, beta=2.0, density=0.1, radius=0.5, R=5.0).shape == (3, 4)
    assert np.all(los_probability(d, density=0.0, radius=0.5) == 1.0)
    assert np.all(los_probability(d, density=3.0, radius=0.0) == 1.0)


BETAS = [ConstantBeta(beta0=2.0), ExponentialBeta(beta0=3.0, length=7.0), InverseSquareBeta(beta0=1.5, length=4.0)]


def test_beta_models_values_registry_and_round_trip():
    d = np.array([0.0, 4.0, 7.0])
    np.testing.assert_allclose(BETAS[0](d), 2.0)
    np.testing.assert_allclose(BETAS[1](d), 3.0 * np.exp(-d / 7.0))
    np.testing.assert_allclose(BETAS[2](d), [1.5, 0.75, 1.5 / (1 + (7 / 4) ** 2)])
    assert set(BETA_MODELS) == {"constant", "exponential", "inverse-square"}
    for b in BETAS:
        assert make_beta(**b.to_dict()) == b
    with pytest.raises(ValueError, match="valid models: constant, exponential, inverse-square"):
        make_beta("free-space")
    with pytest.raises(InputError, match="no parameter"):
        make_beta("constant", length=3.0)
    with pytest.raises(InputError, match="beta0 must be > 0"):
        ExponentialBeta(beta0=0.0, length=1.0)
    with pytest.raises(InputError, match="length must be > 0"):
        InverseSquareBeta(beta0=1.0, length=-1.0)


@settings(derandomize=True, max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lam=st.floats(0, 3), rho=st.floats(0, 2), rb=st.floats(0, 1), R=st.floats(0.5, 60),
       k=st.integers(0, 2))
def test_expected_rate_is_non_increasing_and_los_in_unit_interval(lam, rho, rb, R, k):
    d = np.linspace(0, 1.3 * R, 3001)
    p = los_probability(d, density=lam, radius=rho, robot_radius=rb)
    assert np.all((p >= 0) & (p <= 1))
    assert np.all(np.diff(p) <= 1e-15)
    r = expected_rate(d, beta=BETAS[k], density=lam, radius=rho, robot_radius=rb, R=R)
    assert np.all(np.diff(r) <= 1e-14 * BETAS[k].beta0)
    assert np.all(r[d > R] == 0)


@pytest.mark.parametrize("beta", BETAS)
@pytest.mark.parametrize("rb", [0.0, 0.3])
def test_separation_for_rate_inverts_expected_rate(beta, rb):
    kw = dict(beta=beta, density=0.08, radius=0.5, robot_radius=rb, R=25.0)
    rmax = float(expected_rate(2 * rb, **kw))
    rR = float(expected_rate(25.0, **kw))
    omega = np.linspace(rR, rmax, 41)[1:]
    d = separation_for_rate(omega, **kw)
    assert d.shape == omega.shape
    assert np.all((d >= 2 * rb) & (d <= 25.0))
    assert np.all(np.diff(d) <= 0)  # more rate, closer robots
    assert np.all(expected_rate(d, **kw) >= omega)
    # largest such separation: a hair further falls short
    assert np.all(expected_rate(d * (1 + 1e-9) + 1e-12, **kw) < omega)
    # omega = 0 and anything the range limit achieves map to R
    np.testing.assert_array_equal(separation_for_rate([0.0, rR, 0.5 * rR], **kw), 25.0)
    assert separation_for_rate(rmax, **kw) >= 2 * rb


def test_separation_on_the_flat_part_is_its_right_end():
    # constant beta: the rate is beta0 up to the certain-LOS distance
    kw = dict(beta=2.0, density=0.2, radius=0.5, robot_radius=0.3, R=20.0)
    d = separation_for_rate(2.0, **kw)
    # the blocking area grows like (d - d_c)^2 past d_c, so in double precision the rate
    # stays exactly beta0 for about sqrt(eps) beyond it
    assert d == pytest.approx(certain_los_distance(radius=0.5, robot_radius=0.3), rel=1e-6)
    assert expected_rate(d, **kw) == 2.0


def test_separation_errors_and_clip():
    kw = dict(beta=ExponentialBeta(beta0=1.0, length=10.0), density=0.1, radius=0.5, robot_radius=0.2, R=20.0)
    rmax = float(expected_rate(0.4, **kw))
    with pytest.raises(InputError, match=r"maximum expected rate .* at index 1"):
        separation_for_rate([0.1, 2 * rmax], **kw)
    assert separation_for_rate(2 * rmax, clip=True, **kw) == pytest.approx(0.4)
    with pytest.raises(InputError, match="omega must be >= 0"):
        separation_for_rate(-0.1, **kw)
    with pytest.raises(InputError, match="NaN"):
        separation_for_rate(np.nan, **kw)
    with pytest.raises(InputError, match="d_min must be <= R"):
        separation_for_rate(0.1, d_min=30.0, **kw)
    # a stated minimum separation moves the maximum rate with it
    assert separation_for_rate(float(expected_rate(3.0, **kw)), d_min=3.0, **kw) == pytest.approx(3.0)


@pytest.mark.parametrize("call,match", [
    (lambda: los_probability(1.0, density=-1.0, radius=0.5), "density must be >= 0"),
    (lambda: los_probability(1.0, density=0.1, radius=-0.5), "radius must be >= 0"),
    (lambda: los_probability(1.0, density=0.1, radius=0.5, robot_radius=-1), "robot_radius must be >= 0"),
    (lambda: los_probability([1.0, -2.0], density=0.1, radius=0.5), r"d must be >= 0 .*-2"),
    (lambda: los_probability([1.0, np.inf], density=0.1, radius=0.5), "d must be finite"),
    (lambda: los_probability(1.0, density=np.nan, radius=0.5), "density must be a finite"),
    (lambda: los_probability("x", density=0.1, radius=0.5), "d must be a number"),
    (lambda: expected_rate(1.0, beta=1.0, density=0.1, radius=0.5, R=0.0), "R must be > 0"),
    (lambda: expected_rate(1.0, beta="fast", density=0.1, radius=0.5, R=1.0), "beta must be a BetaModel"),
    (lambda: expected_rate(1.0, beta=-1.0, density=0.1, radius=0.5, R=1.0), "beta0 must be > 0"),
])
def test_bad_channel_input_is_named(call, match):
    with pytest.raises(InputError, match=match):
        call()


def test_channel_model_bundles_the_closed_forms():
    cm = ChannelModel(beta=ExponentialBeta(beta0=2.0, length=40.0), density=0.05, radius=0.5,
                      robot_radius=0.3, R=30.0)
    assert cm.d_min == 0.6
    assert cm.max_rate == pytest.approx(float(expected_rate(0.6, beta=cm.beta, density=0.05, radius=0.5,
                                                             robot_radius=0.3, R=30.0)))
    d = cm.separation_for_rate([0.3, 1.0])
    np.testing.assert_array_less(np.array([0.3, 1.0]) - 1e-15, cm.expected_rate(d))
    assert ChannelModel(beta=1.5, density=0.0, radius=0.5, R=5.0).beta == ConstantBeta(beta0=1.5)
    with pytest.raises(InputError, match="d_min must be <= R"):
        ChannelModel(beta=1.0, density=0.1, radius=0.5, robot_radius=4.0, R=5.0)


# --------------------------------------------------------------------------- link layer

def test_link_layer_and_pymunk_queries_match_brute_force_geometry():
    beta = ExponentialBeta(beta0=2.0, length=15.0)
    for seed in range(4):
        rng = np.random.default_rng(seed)
        W = H = 60.0
        C = poisson_forest(rng, 0.12, W, H)
        radii = rng.uniform(0.2, 0.8, len(C)) if seed % 2 else np.full(len(C), 0.5)
        P = free_positions(rng, 40, W, H, C, radii, 0.3)
        space = make_space(C, radii)
        for R, planning in ((12.0, None), (10.0, 16.0)):
            want = brute_links(P, C, radii, R, planning or R, beta)
            got_ref = link_state(space, P, R=R, beta=beta, planning_range=planning)
            for margin in (0.0, 1.0):
                got = LinkLayer.from_space(space, R=R, beta=beta, planning_range=planning, margin=margin).update(P)
                for g in (got_ref, got):
                    np.testing.assert_array_equal(g.pairs, want[0])
                    np.testing.assert_allclose(g.distance, want[1], rtol=1e-14)
                    np.testing.assert_array_equal(g.in_range, want[2])
                    np.testing.assert_array_equal(g.los, want[3])
                    np.testing.assert_allclose(g.rate, want[4], rtol=1e-14)
            assert 0 < got.los.sum() < got.in_range.sum()  # the forest decides some links


def test_link_layer_cache_equals_fresh_queries_along_random_walks():
    rng = np.random.default_rng(5)
    W = 50.0
    C = poisson_forest(rng, 0.2, W, W)
    radii = rng.uniform(0.3, 0.7, len(C))
    space = make_space(C, radii)
    beta = InverseSquareBeta(beta0=1.0, length=5.0)
    layer = LinkLayer.from_space(space, R=11.0, beta=beta, planning_range=13.0, margin=0.6)
    P = free_positions(rng, 25, W, W, C, radii, 0.25)
    for step in range(300):
        if step == 150:  # a robot joins: the caches start over
            P = np.vstack([P, free_positions(rng, 1, W, W, C, radii, 0.25)])
        jump = 0.05 if step % 37 else 1.5  # mostly small moves, sometimes past the margin
        P = np.clip(P + rng.normal(0, jump, P.shape), 0, W)
        got = layer.update(P)
        want = link_state(space, P, R=11.0, beta=beta, planning_range=13.0)
        for f in dataclasses.fields(got):
            np.testing.assert_array_equal(getattr(got, f.name), getattr(want, f.name), err_msg=f"{f.name} @ {step}")
    s = layer.stats
    assert s.updates == 300 and s.rebuilds < 100 and s.refreshes < 0.2 * s.los_pairs


def test_robots_do_not_block_and_trees_only_are_read():
    space = make_space(np.array([[5.0, 0.0]]), 0.5)
    robot = pymunk.Body(1.0, 1.0)
    robot.position = (5.0, 3.0)
    shape = pymunk.Circle(robot, 0.4)
    shape.filter = ch.ROBOT_FILTER
    space.add(robot, shape)
    P = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 3.0], [10.0, 3.0]])
    for got in (link_state(space, P, R=20.0, beta=1.0), LinkLayer.from_space(space, R=20.0, beta=1.0).update(P)):
        los = {tuple(p): bool(v) for p, v in zip(got.pairs.tolist(), got.los)}
        assert los[(0, 1)] is False and los[(2, 3)] is True  # the tree blocks, the robot does not
    c, r = ch.forest_from_space(space)
    np.testing.assert_array_equal(c, [[5.0, 0.0]])
    np.testing.assert_array_equal(r, [0.5])


def test_forest_from_space_rejects_shapes_it_cannot_cache():
    space = pymunk.Space()
    poly = pymunk.Poly.create_box(space.static_body, (1, 1))
    poly.filter = ch.TREE_FILTER
    space.add(poly)
    with pytest.raises(InputError, match=re.escape("tree shapes must be pymunk.Circle; found Poly "
                                                   "(use link_state, which queries the space, for other shapes)")):
        ch.forest_from_space(space)
    space = pymunk.Space()
    body = pymunk.Body(1.0, 1.0)
    tree = pymunk.Circle(body, 0.5)
    tree.filter = ch.TREE_FILTER
    space.add(body, tree)
    with pytest.raises(InputError, match=re.escape("tree shapes must be on static bodies (the forest does not move)")):
        ch.forest_from_space(space)


def test_link_state_converts_to_a_links_record():
    state = LinkLayer(np.array([[5.0, 0.2]]), 0.5, R=12.0, beta=2.0, planning_range=15.0).update(
        [[0.0, 0.0], [10.0, 0.0], [0.0, 14.0], [40.0, 40.0]])
    rec = state.to_record(1.25)
    assert isinstance(rec, Links) and rec.t == 1.25
    assert rec.pairs.tolist() == [[0, 1], [0, 2]]
    assert rec.in_range.tolist() == [True, False] and rec.los.tolist() == [False, False]
    np.testing.assert_array_equal(rec.rate, [0.0, 0.0])
    assert from_dict(Links, rec.to_dict()) == rec
    assert state.up.tolist() == [False, False]


def test_link_layer_edge_cases_and_errors():
    layer = LinkLayer(np.zeros((0, 2)), np.zeros(0), R=5.0, beta=1.0)
    assert layer.update(np.zeros((0, 2))).pairs.shape == (0, 2)
    assert layer.update([[0.0, 0.0]]).pairs.shape == (0, 2)
    s = layer.update([[0.0, 0.0], [3.0, 4.0], [3.0, 3.9999999]])  # d = R exactly is in range
    assert s.los.all() and s.pairs.tolist() == [[0, 1], [0, 2], [1, 2]]
    with pytest.raises(InputError, match=r"positions must be an \(n, 2\)"):
        layer.update(np.zeros((3, 3)))
    with pytest.raises(InputError, match="positions must be finite"):
        layer.update([[0.0, np.nan]])
    with pytest.raises(InputError, match="planning_range must be >= R"):
        LinkLayer(np.zeros((0, 2)), 0.5, R=5.0, beta=1.0, planning_range=4.0)
    with pytest.raises(InputError, match="margin must be >= 0"):
        LinkLayer(np.zeros((0, 2)), 0.5, R=5.0, beta=1.0, margin=-1.0)
    with pytest.raises(InputError, match="tree radii must be >= 0"):
        LinkLayer([[0.0, 0.0]], -0.5, R=5.0, beta=1.0)


def test_simulated_line_of_sight_fraction_matches_the_closed_form():
    # one pair per cell of a large pymunk forest; cells are wider than everything a pair
    # depends on (stadium and robot neighbourhoods), so the cells are independent trials,
    # and a cell whose robot discs touch a tree is rejected (the conditioning)
    lam, rho, rb, d, cell = 0.25, 0.4, 0.25, 4.0, 6.5
    rng = np.random.default_rng(11)
    k = 48
    C = poisson_forest(rng, lam, k * cell, k * cell)
    space = make_space(C, rho)
    mids = (np.stack(np.meshgrid(np.arange(k), np.arange(k)), -1).reshape(-1, 2) + 0.5) * cell
    th = rng.uniform(0, np.pi, len(mids))
    u = 0.5 * d * np.c_[np.cos(th), np.sin(th)]
    A, B = mids - u, mids + u
    kd = cKDTree(C)
    free = (kd.query(A)[0] > rho + rb) & (kd.query(B)[0] > rho + rb)
    P = np.empty((2 * free.sum(), 2))
    P[0::2], P[1::2] = A[free], B[free]
    state = LinkLayer.from_space(space, R=d * 1.001, beta=1.0).update(P)
    np.testing.assert_array_equal(state.los, link_state(space, P, R=d * 1.001, beta=1.0).los)
    own = state.pairs[:, 1] == state.pairs[:, 0] + 1
    own &= state.pairs[:, 0] % 2 == 0
    assert own.sum() == free.sum()
    p = float(los_probability(d, density=lam, radius=rho, robot_radius=rb))
    n = int(own.sum())
    frac = state.los[own].mean()
    assert abs(frac - p) <= Z * np.sqrt(p * (1 - p) / n), (frac, p, n)


# --------------------------------------------------------------------------- transmissions

def _trunc_exp_cdf(rate, h):
    return lambda t: (1 - np.exp(-rate * t)) / (1 - np.exp(-rate * h))


def test_one_link_informs_at_an_exponential_time():
    beta, h, N = 1.3, 0.8, 6000
    gen = np.random.default_rng(21)
    times = []
    for _ in range(N):
        tx = transmit([True, False], [[0, 1]], [beta], h, rng=gen)
        if len(tx):
            assert tx.receiver.tolist() == [1] and tx.sender.tolist() == [0]
            times.append(tx.time[0])
    p = 1 - np.exp(-beta * h)
    assert abs(len(times) / N - p) <= Z * np.sqrt(p * (1 - p) / N)
    assert max(times) < h
    assert stats.kstest(times, _trunc_exp_cdf(beta, h)).pvalue > 1e-3


def test_a_chain_relays_inside_the_step_at_hypoexponential_times():
    a, b, h, N = 1.5, 0.7, 2.0, 6000
    gen = np.random.default_rng(22)
    t2 = []
    for _ in range(N):
        # listed in reverse order and direction: links are unordered
        tx = transmit(np.array([1, 0, 0]), np.array([[2, 1], [1, 0]]), np.array([b, a]), h, rng=gen)
        got = dict(zip(tx.receiver.tolist(), zip(tx.sender.tolist(), tx.time.tolist())))
        if 2 in got:
            assert got[2][0] == 1 and got[1][0] == 0 and got[1][1] < got[2][1] < h
            t2.append(got[2][1])

    def cdf(t):  # Exp(a) + Exp(b)
        return 1 - (b * np.exp(-a * t) - a * np.exp(-b * t)) / (b - a)

    p = cdf(h)
    assert abs(len(t2) / N - p) <= Z * np.sqrt(p * (1 - p) / N)
    assert stats.kstest(t2, lambda t: cdf(t) / p).pvalue > 1e-3


def test_the_recorded_sender_is_the_first_arrival():
    # node 2 hears 0 directly (rate a) or through 1 (0 -> 1 at rate b, 1 -> 2 at rate c):
    # Pr(via 1) = Pr(E01 + E12 < E02) = b / (a + b) * c / (a + c)
    a, b, c, N = 1.0, 2.0, 1.5, 6000
    gen = np.random.default_rng(23)
    via1 = 0
    for _ in range(N):
        tx = transmit([True, False, False], [[0, 2], [0, 1], [1, 2]], [a, b, c], 60.0, rng=gen)
        s = dict(zip(tx.receiver.tolist(), tx.sender.tolist()))
        assert set(s) == {1, 2}
        via1 += s[2] == 1
        assert s[1] == 0 or s[1] == 2
    p = b / (a + b) * c / (a + c)
    assert abs(via1 / N - p) <= Z * np.sqrt(p * (1 - p) / N)


def test_transmissions_are_valid_on_random_graphs():
    rng = np.random.default_rng(24)
    for _ in range(200):
        n = int(rng.integers(2, 30))
        i, j = np.triu_indices(n, 1)
        keep = rng.random(i.size) < 0.2
        pairs = np.c_[i[keep], j[keep]]
        rate = rng.uniform(0, 3, len(pairs)) * (rng.random(len(pairs)) < 0.8)
        x = rng.random(n) < 0.3
        h = float(rng.uniform(0.05, 2.0))
        tx = transmit(x, pairs, rate, h, rng=rng)
        up = {(min(p), max(p)) for p, r in zip(pairs.tolist(), rate) if r > 0}
        when = {k: 0.0 for k in np.flatnonzero(x).tolist()}
        assert np.all(np.diff(tx.time) >= 0) and np.all((tx.time >= 0) & (tx.time < h))
        assert len(set(tx.receiver.tolist())) == len(tx)
        for t, r, s in zip(tx.time, tx.receiver.tolist(), tx.sender.tolist()):
            assert not x[r] and (min(r, s), max(r, s)) in up
            assert s in when and when[s] < t  # the sender was informed first
            when[r] = t


def test_transmit_is_reproducible_order_free_and_draws_a_known_number():
    rng = np.random.default_rng(25)
    n = 40
    i, j = np.triu_indices(n, 1)
    keep = rng.random(i.size) < 0.15
    pairs = np.c_[i[keep], j[keep]]
    rate = rng.uniform(0.1, 2, len(pairs))
    x = np.zeros(n, bool)
    x[:5] = True
    a = transmit(x, pairs, rate, 0.5, rng=7)
    b = transmit(x, pairs, rate, 0.5, rng=np.random.default_rng(7))
    perm = rng.permutation(len(pairs))
    c = transmit(x, pairs[perm][:, ::-1], rate[perm], 0.5, rng=7)
    for u in (b, c):
        np.testing.assert_array_equal(a.time, u.time)
        np.testing.assert_array_equal(a.receiver, u.receiver)
        np.testing.assert_array_equal(a.sender, u.sender)
    assert len(a) > 0
    # one standard exponential per directed edge into an uninformed node
    n_edges = int((~x[pairs[:, 0]]).sum() + (~x[pairs[:, 1]]).sum())
    g1, g2 = np.random.default_rng(8), np.random.default_rng(8)
    transmit(x, pairs, rate, 0.5, rng=g1)
    g2.standard_exponential(n_edges)
    assert g1.bit_generator.state == g2.bit_generator.state
    # nothing to do: no informed-uninformed pair up -> no draws at all
    g3 = np.random.default_rng(9)
    s0 = g3.bit_generator.state
    y = np.zeros(n, bool)
    y[0] = True
    none_up = transmit(y, pairs, np.where((pairs == 0).any(axis=1), 0.0, rate), 0.5, rng=g3)
    assert len(none_up) == 0 and g3.bit_generator.state == s0
    assert len(transmit(np.ones(n, bool), pairs, rate, 0.5, rng=g3)) == 0


def test_transmission_records():
    tx = transmit([True, False], [[0, 1]], [1e3], 1.0, rng=0)
    (rec,) = tx.records(10.0)
    assert rec.receiver == 1 and rec.sender == 0 and 10.0 <= rec.t < 11.0


@pytest.mark.parametrize("args,match", [
    (([1, 0], [[0, 1]], [1.0], 0.0), "h must be > 0"),
    (([1, 0], [[0, 1]], [-1.0], 1.0), "rate must hold finite rates >= 0"),
    (([1, 0], [[0, 1]], [1.0, 2.0], 1.0), "one entry per pair"),
    (([1, 0], [[0, 2]], [1.0], 1.0), r"node indices in \[0, n\)"),
    (([1, 0], [[0.0, 1.0]], [1.0], 1.0), "integer node indices"),
    (([1, 0], [[1, 1]], [1.0], 1.0), "itself"),
    (([1, 0, 0], [[0, 1], [1, 0]], [1.0, 1.0], 1.0), "repeat a pair"),
    (([2, 0], [[0, 1]], [1.0], 1.0), "informed must be"),
    (([1, 0], [0, 1], [1.0], 1.0), r"pairs must be an \(L, 2\)"),
])
def test_bad_transmit_input_is_named(args, match):
    with pytest.raises(InputError, match=match):
        transmit(*args, rng=0)
