"""Channel contracts found by mutation testing (docs/testing.md, "Run 4").

Closed forms at the ends of their ranges (``d = R`` is in range, ``d_min = R`` is allowed)
and with their documented defaults, against the point-robot formulas written out here;
parameters normalised to floats (so models serialise); every bad argument named with its
value; the link layer with two robots, robots exactly at range and trees listed after
other shapes; transmissions with empty pair lists and ignored rate-0 pairs.
"""

from __future__ import annotations

import inspect
import json
import re

import numpy as np
import pymunk
import pytest

from rhcast.comms import channel as ch
from rhcast.comms.channel import (
    ChannelModel, ConstantBeta, ExponentialBeta, InverseSquareBeta, LinkLayer, blocking_area,
    certain_los_distance, expected_rate, link_state, make_beta, separation_for_rate, transmit,
)
from rhcast.errors import InputError


def point_rate(d, beta0, lam, rho):
    """Constant-beta expected rate of point robots at ``d >= 2 rho``: ``beta0 exp(-lam (2 rho d - pi rho^2))``."""
    return beta0 * np.exp(-lam * (2 * rho * d - np.pi * rho ** 2))


def point_separation(omega, beta0, lam, rho):
    """The inverse of :func:`point_rate` in ``d``."""
    return (np.log(beta0 / omega) / lam + np.pi * rho ** 2) / (2 * rho)


def full(message: str) -> str:
    return "^" + re.escape(message) + "$"


def tree_space(centers, radius=0.5):
    space = pymunk.Space()
    for c in centers:
        s = pymunk.Circle(space.static_body, radius, offset=tuple(map(float, c)))
        s.filter = ch.TREE_FILTER
        space.add(s)
    return space


# --------------------------------------------------------------------------- closed forms

def test_defaults_are_point_robots_and_a_constant_rate():
    assert make_beta() == ConstantBeta(beta0=1.0)
    lam, rho, R = 0.05, 0.5, 30.0
    d = np.array([1.0, 5.0, 20.0, 30.0])
    np.testing.assert_allclose(expected_rate(d, beta=2.0, density=lam, radius=rho, R=R),
                               point_rate(d, 2.0, lam, rho), rtol=1e-13)
    # default d_min = 2 robot_radius = 0: the inverse reaches below 2 rho, on the formula above it
    omega = point_rate(np.array([2.0, 10.0, 25.0]), 2.0, lam, rho)
    np.testing.assert_allclose(separation_for_rate(omega, beta=2.0, density=lam, radius=rho, R=R),
                               point_separation(omega, 2.0, lam, rho), rtol=1e-12)


def test_a_separation_of_exactly_R_is_in_range():
    lam, rho, R = 0.05, 0.5, 25.0
    r = float(expected_rate(R, beta=1.5, density=lam, radius=rho, R=R))
    assert r == pytest.approx(point_rate(R, 1.5, lam, rho), rel=1e-13) and r > 0
    assert float(expected_rate(np.nextafter(R, np.inf), beta=1.5, density=lam, radius=rho, R=R)) == 0.0


def test_d_min_may_equal_R_and_then_every_achievable_rate_maps_to_R():
    kw = dict(beta=1.0, density=0.05, radius=0.5, R=20.0)
    rR = float(expected_rate(20.0, **kw))
    assert separation_for_rate([0.0, rR], d_min=20.0, **kw).tolist() == [20.0, 20.0]
    assert ChannelModel(density=0.05, radius=0.5, R=20.0, beta=1.0, d_min=20.0).max_rate == pytest.approx(rR)


def test_a_d_min_beyond_R_is_refused_and_the_message_says_where_it_came_from():
    with pytest.raises(InputError, match=full("d_min must be <= R = 5 m; got 8 m (2 * robot_radius by default)")):
        ChannelModel(beta=1.0, density=0.1, radius=0.5, robot_radius=4.0, R=5.0)
    with pytest.raises(InputError, match=full("d_min must be <= R = 5 m; got 6 m")):
        ChannelModel(beta=1.0, density=0.1, radius=0.5, robot_radius=0.1, R=5.0, d_min=6.0)


def test_channel_model_keeps_its_d_min_and_passes_every_parameter_on():
    cm = ChannelModel(beta=ExponentialBeta(beta0=2.0, length=30.0), density=0.05, radius=0.5,
                      robot_radius=0.3, R=30.0, d_min=3.0)
    assert cm.d_min == 3.0
    kw = dict(beta=cm.beta, density=0.05, radius=0.5, robot_radius=0.3, R=30.0)
    assert cm.max_rate == pytest.approx(float(expected_rate(3.0, **kw)), rel=1e-15)
    omega = np.array([0.1, 0.5, 1.0, 5.0])  # the last one is above the maximum rate
    np.testing.assert_array_equal(cm.separation_for_rate(omega, clip=True),
                                  separation_for_rate(omega, d_min=3.0, clip=True, **kw))
    assert cm.separation_for_rate(5.0, clip=True) == 3.0
    with pytest.raises(InputError, match="maximum expected rate"):
        cm.separation_for_rate(5.0)  # clip is off by default


def test_validated_parameters_are_python_floats_and_serialise():
    b = ExponentialBeta(beta0=np.float32(2.0), length=np.int64(7))
    c = InverseSquareBeta(beta0=3, length=np.int32(4))
    for m in (b, c):
        assert all(type(v) is float for k, v in m.to_dict().items() if k != "model")
        assert make_beta(**json.loads(json.dumps(m.to_dict()))) == m
    cm = ChannelModel(beta=1, density=np.int64(0), radius=1, robot_radius=np.float32(0.25), R=np.int64(9),
                      d_min=np.int64(1))
    for name in ("density", "radius", "robot_radius", "R", "d_min"):
        assert type(getattr(cm, name)) is float, name


def test_a_number_in_gives_a_numpy_scalar_out():
    kw = dict(density=0.1, radius=0.5)
    for value in (ch.los_probability(3.0, **kw), blocking_area(3.0, radius=0.5),
                  expected_rate(3.0, beta=2.0, R=5.0, **kw), separation_for_rate(0.5, beta=2.0, R=5.0, **kw),
                  ExponentialBeta()(3.0), InverseSquareBeta()(3.0), ConstantBeta()(3.0)):
        assert isinstance(value, np.floating) and not isinstance(value, np.ndarray), type(value)
    assert isinstance(ch.los_probability([3.0], **kw), np.ndarray)


def test_constant_beta_keeps_the_shape_of_its_input():
    b = ConstantBeta(beta0=2.5)
    assert b(np.zeros((3, 4))).shape == (3, 4)
    assert np.all(b(np.zeros((3, 4))) == 2.5)
    assert b(np.zeros(0)).shape == (0,)
    assert np.ndim(b(1.0)) == 0


@pytest.mark.parametrize("call,message", [
    (lambda: blocking_area(1.0, radius=-0.5), "radius must be >= 0; got -0.5"),
    (lambda: blocking_area(1.0, radius=0.5, robot_radius=-1.0), "robot_radius must be >= 0; got -1.0"),
    (lambda: certain_los_distance(radius=-0.5), "radius must be >= 0; got -0.5"),
    (lambda: certain_los_distance(radius=0.5, robot_radius="a"), "robot_radius must be a real number; got 'a'"),
    (lambda: expected_rate(1.0, beta=1.0, density=-1.0, radius=0.5, R=5.0), "density must be >= 0; got -1.0"),
    (lambda: expected_rate(1.0, beta=1.0, density=0.1, radius=-0.5, R=5.0), "radius must be >= 0; got -0.5"),
    (lambda: expected_rate(1.0, beta=1.0, density=0.1, radius=0.5, robot_radius=-2.0, R=5.0),
     "robot_radius must be >= 0; got -2.0"),
    (lambda: separation_for_rate(0.1, beta=1.0, density=0.1, radius=0.5, R=5.0, d_min=-1.0),
     "d_min must be >= 0; got -1.0"),
    (lambda: link_state(pymunk.Space(), [[0.0, 0.0]], R=0.0, beta=1.0), "R must be > 0; got 0.0"),
    (lambda: LinkLayer(np.zeros((0, 2)), 0.5, R=0.0, beta=1.0), "R must be > 0; got 0.0"),
    (lambda: LinkLayer(np.zeros((0, 2)), 0.5, R=5.0, beta=1.0, planning_range="far"),
     "planning_range must be a real number; got 'far'"),
    (lambda: ExponentialBeta(beta0=1.0, length=0.0), "ExponentialBeta.length must be > 0; got 0.0"),
    (lambda: ExponentialBeta(beta0=0.0), "ExponentialBeta.beta0 must be > 0; got 0.0"),
    (lambda: ConstantBeta(beta0=-1.0), "ConstantBeta.beta0 must be > 0; got -1.0"),
    (lambda: InverseSquareBeta(beta0=1.0, length=0.0), "InverseSquareBeta.length must be > 0; got 0.0"),
    (lambda: InverseSquareBeta(beta0=1.0, length=np.inf), "InverseSquareBeta.length must be a finite number; got inf"),
])
def test_every_bad_parameter_is_named_with_its_value(call, message):
    with pytest.raises(InputError, match=full(message)):
        call()


def test_bad_rates_to_invert_are_named_with_their_position():
    kw = dict(beta=1.0, density=0.05, radius=0.5, R=20.0)
    with pytest.raises(InputError, match=full("omega must be a number or an array of rates >= 0 (1/s)")):
        separation_for_rate(["fast"], **kw)
    with pytest.raises(InputError, match=full("omega must not be NaN")):
        separation_for_rate([0.1, np.nan], **kw)
    with pytest.raises(InputError, match=full("omega must be >= 0 (1/s); got -0.5 at index 2")):
        separation_for_rate([[0.1, 0.2], [-0.5, 0.3]], **kw)
    with pytest.raises(InputError, match=r"maximum expected rate 1 1/s \(at d_min = 0 m\); got 7 at index 3 "):
        separation_for_rate([[0.1, 0.2], [0.3, 7.0]], **kw)


# --------------------------------------------------------------------------- link layer

def test_two_robots_make_one_pair_and_fewer_make_none():
    space = tree_space([])
    for state in (link_state(space, [[0.0, 0.0], [3.0, 4.0]], R=10.0, beta=2.0),
                  LinkLayer.from_space(space, R=10.0, beta=2.0).update([[0.0, 0.0], [3.0, 4.0]])):
        assert state.pairs.tolist() == [[0, 1]] and state.distance.tolist() == [5.0]
        assert state.rate.tolist() == [2.0]
    for P in (np.zeros((0, 2)), [[1.0, 2.0]]):
        for state in (link_state(space, P, R=10.0, beta=2.0), LinkLayer.from_space(space, R=10.0, beta=2.0).update(P)):
            assert state.pairs.shape == (0, 2) and state.pairs.dtype == np.int64
            for a in (state.distance, state.in_range, state.los, state.rate):
                assert a.shape == (0,)


def test_robots_all_out_of_range_make_no_pairs():
    P = [[0.0, 0.0], [30.0, 0.0], [0.0, 30.0]]
    for state in (link_state(tree_space([]), P, R=10.0, beta=1.0),
                  LinkLayer(np.zeros((0, 2)), 0.5, R=10.0, beta=1.0).update(P)):
        assert state.pairs.shape == (0, 2) and state.pairs.dtype == np.int64
        for a in (state.distance, state.in_range, state.los, state.rate):
            assert a.shape == (0,)


def test_robots_exactly_at_range_are_in_range_in_both_implementations():
    # 3-4-5 triangles: the distances are exact in floating point
    P = np.array([[0.0, 0.0], [3.0, 4.0], [6.0, 8.0], [0.0, 5.0]])
    space = tree_space([[30.0, 30.0]])
    for state in (link_state(space, P, R=5.0, beta=1.0), LinkLayer.from_space(space, R=5.0, beta=1.0).update(P),
                  link_state(space, P, R=5.0, beta=1.0, planning_range=5.0)):
        assert state.pairs.tolist() == [[0, 1], [0, 3], [1, 2], [1, 3]]
        assert state.in_range.all() and state.los.all()


def test_positions_that_are_not_numbers_are_an_input_error():
    with pytest.raises(InputError, match=full("positions must be an (n, 2) array of robot centres (m)")):
        link_state(pymunk.Space(), [["a", "b"], ["c", "d"]], R=5.0, beta=1.0)
    with pytest.raises(InputError, match=full("positions must be finite; found NaN or inf")):
        link_state(pymunk.Space(), [[0.0, 0.0], [np.inf, 0.0]], R=5.0, beta=1.0)


def test_trees_listed_after_other_shapes_are_all_read():
    space = pymunk.Space()
    robot = pymunk.Body(1.0, 1.0)
    shape = pymunk.Circle(robot, 0.4)
    shape.filter = ch.ROBOT_FILTER
    space.add(robot, shape)
    for c in ([5.0, 0.0], [9.0, 1.0]):
        t = pymunk.Circle(space.static_body, 0.5, offset=tuple(c))
        t.filter = ch.TREE_FILTER
        space.add(t)
    centres, radii = ch.forest_from_space(space)
    assert sorted(map(tuple, centres.tolist())) == [(5.0, 0.0), (9.0, 1.0)]
    assert radii.tolist() == [0.5, 0.5] and centres.dtype == radii.dtype == np.float64
    empty = ch.forest_from_space(pymunk.Space())
    assert empty[0].shape == (0, 2) and empty[1].shape == (0,)


def test_from_space_takes_the_constructors_margin():
    space = tree_space([[5.0, 0.0]])
    assert LinkLayer.from_space(space, R=10.0, beta=1.0, margin=0.3).margin == 0.3
    default = inspect.signature(LinkLayer).parameters["margin"].default
    assert LinkLayer.from_space(space, R=10.0, beta=1.0).margin == default


def test_short_and_zero_length_segments_match_the_space_query():
    # robots closer than 1 m (and coincident ones) among dense trees: the layer's projection
    # onto a short segment against pymunk's query, and against a brute-force distance
    rng = np.random.default_rng(41)
    C = rng.uniform(0, 12, (60, 2))
    radii = rng.uniform(0.2, 0.6, 60)
    space = pymunk.Space()
    for c, r in zip(C, radii):
        s = pymunk.Circle(space.static_body, float(r), offset=tuple(c))
        s.filter = ch.TREE_FILTER
        space.add(s)
    A = rng.uniform(1, 11, (150, 2))
    ang = rng.uniform(0, 2 * np.pi, 150)
    length = np.where(np.arange(150) % 10 == 0, 0.0, rng.uniform(0.05, 0.95, 150))
    B = A + length[:, None] * np.c_[np.cos(ang), np.sin(ang)]
    blocked_seen = 0
    for a, b in zip(A, B):
        P = np.array([a, b])
        got = LinkLayer(C, radii, R=1.0, beta=1.0).update(P)
        want = link_state(space, P, R=1.0, beta=1.0)
        assert got.pairs.tolist() == want.pairs.tolist() == [[0, 1]]
        assert got.los.tolist() == want.los.tolist()
        # distance from each tree centre to the segment, sampled densely (0.5 mm apart)
        pts = a + np.linspace(0, 1, 2001)[:, None] * (b - a)
        dist = np.min(np.hypot(*(pts[:, None, :] - C[None, :, :]).transpose(2, 0, 1)), axis=0)
        margin = np.abs(dist - radii).min()
        if margin > 1e-6:  # far enough from tangency for the sampled distance to decide
            assert bool(got.los[0]) == bool(np.all(dist > radii))
        blocked_seen += not got.los[0]
    assert 10 < blocked_seen < 140


def test_bad_forests_are_named():
    with pytest.raises(InputError, match=full("centers must be (m, 2) and radii (m,) or one number")):
        LinkLayer([["a", "b"]], 0.5, R=5.0, beta=1.0)
    with pytest.raises(InputError, match=full("centers must be (m, 2) and radii (m,) or one number")):
        LinkLayer([[0.0, 1.0]], ["big"], R=5.0, beta=1.0)
    with pytest.raises(InputError, match=full("tree centers and radii must be finite")):
        LinkLayer([[0.0, 1.0]], [np.nan], R=5.0, beta=1.0)
    with pytest.raises(InputError, match=full("tree centers and radii must be finite")):
        LinkLayer([[0.0, np.inf]], [1.0], R=5.0, beta=1.0)


def test_a_tree_of_radius_zero_blocks_only_a_segment_through_its_centre():
    layer = LinkLayer([[5.0, 0.0]], 0.0, R=20.0, beta=1.0)
    state = layer.update([[0.0, 0.0], [10.0, 0.0], [0.0, 1.0], [10.0, 1.0]])
    los = dict(zip(map(tuple, state.pairs.tolist()), state.los.tolist()))
    assert los[(0, 1)] is False and los[(2, 3)] is True


def test_a_rebuilt_pair_list_reports_its_own_pairs():
    # before: list (0, 1) reported, (0, 2) listed only; after the rebuild: (0, 2) reported
    # at the same row of the new list
    layer = LinkLayer(np.zeros((0, 2)), 0.5, R=5.0, beta=1.0, margin=1.0)
    a = layer.update([[0.0, 0.0], [4.0, 0.0], [0.0, 6.5]])
    assert a.pairs.tolist() == [[0, 1]]
    b = layer.update([[0.0, 0.0], [40.0, 0.0], [0.0, 4.5]])
    assert b.pairs.tolist() == [[0, 2]] and b.distance.tolist() == [4.5]
    c = layer.update([[0.0, 0.0], [40.0, 0.0], [0.0, 4.6]])  # the list stands
    assert c.pairs.tolist() == [[0, 2]]


def test_cache_counters_count_from_zero():
    # 4 robots, pairs within R = 6: (0, 1), (1, 2), (2, 3) at 5 m; (0, 2) at 10 m is beyond it
    P = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [15.0, 0.0]])
    layer = LinkLayer([[2.5, 0.3], [40.0, 40.0]], 0.5, R=6.0, beta=1.0, margin=0.5)
    assert layer.stats == ch.CacheStats(0, 0, 0, 0, 0)
    layer.update(P)
    s1 = layer.stats
    assert (s1.updates, s1.rebuilds, s1.los_pairs, s1.refreshes) == (1, 1, 3, 3)
    layer.update(P.copy())  # nobody moved: counted as a computation of the same state
    s2 = layer.stats
    assert (s2.updates, s2.rebuilds, s2.los_pairs, s2.refreshes) == (2, 1, 6, 3)
    assert s2.candidates == 2 * s1.candidates > 0
    layer.update(P + 0.01)  # a small move: computed, nothing re-gathered
    s3 = layer.stats
    assert (s3.updates, s3.rebuilds, s3.los_pairs, s3.refreshes) == (3, 1, 9, 3)
    assert s3.candidates == 3 * s1.candidates
    P = P + 0.01
    layer.update(P + [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 2.0]])  # robot 3 moves past the margin
    assert layer.stats.rebuilds == 2 and layer.stats.updates == 4
    layer.reset()
    assert layer.stats == ch.CacheStats(0, 0, 0, 0, 0)


def test_pairs_entering_and_leaving_the_pair_list_at_a_rebuild():
    # scripted moves past the margin: at each rebuild pairs join the list above, below and
    # between the old ones, and others leave it; the layer must equal the space query
    C = np.array([[4.0, 1.0], [20.0, 0.5], [30.0, 20.0], [45.0, 1.0]])
    space = tree_space(C, 0.5)
    layer = LinkLayer.from_space(space, R=8.0, beta=1.0, margin=0.5)
    frames = [
        [[0.0, 0.0], [7.0, 0.0], [40.0, 40.0], [80.0, 80.0], [120.0, 0.0]],   # only (0, 1)
        [[0.0, 0.0], [7.0, 0.0], [40.0, 40.0], [80.0, 80.0], [86.0, 80.0]],   # (3, 4) joins above
        [[0.0, 0.0], [60.0, 0.0], [40.0, 40.0], [80.0, 80.0], [86.0, 80.0]],  # (0, 1) leaves
        [[0.0, 0.0], [60.0, 0.0], [40.0, 40.0], [80.0, 80.0], [86.0, 80.0]],  # nobody moves
        [[15.0, 0.0], [22.0, 0.0], [27.0, 20.0], [33.0, 20.0], [86.0, 80.0]],  # (0, 1), (2, 3) join
        [[15.0, 0.0], [22.0, 0.0], [27.0, 20.0], [33.0, 20.0], [86.0, 80.0], [40.0, 0.0]],  # a 6th robot
        [[15.2, 0.0], [22.0, 0.1], [27.0, 20.0], [33.0, 20.2], [86.0, 80.0], [47.0, 0.0]],
    ]
    for k, P in enumerate(frames):
        got = layer.update(P)
        want = link_state(space, P, R=8.0, beta=1.0)
        for name in ("pairs", "distance", "in_range", "los", "rate"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=f"{name} @ {k}")
    assert layer.stats.rebuilds >= 4
    assert not got.los[got.pairs.tolist().index([0, 1])]  # the tree at (20, 0.5) blocks it


def free_positions(rng, C, radius, n, lo, hi):
    """n points uniform in the square [lo, hi]^2, each outside every tree disc."""
    out = []
    while len(out) < n:
        p = rng.uniform(lo, hi, 2)
        if C.size == 0 or np.hypot(*(C - p).T).min() > radius:
            out.append(p)
    return np.array(out)


def _walk_matches_reference(layer, space, frames, R, planning_range=None):
    changes, last = 0, None
    for k, P in enumerate(frames):
        got = layer.update(P)
        want = link_state(space, P, R=R, beta=1.0, planning_range=planning_range)
        for name in ("pairs", "distance", "in_range", "los", "rate"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=f"{name} @ {k}")
        if last is not None and last.shape == got.los.shape:
            changes += int(np.count_nonzero(last != got.los))
        last = got.los.copy()
    return changes


@pytest.mark.parametrize("mover", [0, 1])
def test_one_robot_drifting_in_every_direction_keeps_the_layer_exact(mover):
    # one endpoint of each pair drifts in a straight line (8 directions, 3 m in 5 cm steps)
    # through a forest, the other stays: candidates must be re-gathered whatever the signs
    rng = np.random.default_rng(43 + mover)
    C = rng.uniform(-10, 30, (120, 2))
    space = tree_space(C, 0.4)
    changes = 0
    for ang in np.repeat(np.arange(8) * np.pi / 4, 3):
        P0 = free_positions(rng, C, 0.4, 1, 5, 15)
        P0 = np.vstack([P0, P0[0] + 7.0 * np.array([np.cos(ang + 2.0), np.sin(ang + 2.0)])])
        step = np.zeros((2, 2))
        step[mover] = 0.05 * np.array([np.cos(ang), np.sin(ang)])
        frames = [P0 + k * step for k in range(81)]
        layer = LinkLayer(C, 0.4, R=12.0, beta=1.0, margin=0.5)
        changes += _walk_matches_reference(layer, space, frames, 12.0)
    assert changes >= 8  # the drifts do cross trees


def test_the_whole_team_drifting_the_negative_way_rebuilds_the_pair_list():
    # every robot moves by (-0.3, -0.3) per update: pairs come into range only after a rebuild
    rng = np.random.default_rng(44)
    C = rng.uniform(-40, 40, (200, 2))
    space = tree_space(C, 0.4)
    P0 = rng.uniform(0, 30, (20, 2))
    v = rng.uniform(-0.4, 0.0, (20, 2))
    frames = [P0 + k * v for k in range(80)]
    layer = LinkLayer(C, 0.4, R=8.0, beta=1.0, planning_range=9.0, margin=0.6)
    _walk_matches_reference(layer, space, frames, 8.0, 9.0)
    assert layer.stats.rebuilds > 5


def test_a_forest_without_trees_and_a_layer_with_a_wide_margin_stay_exact():
    rng = np.random.default_rng(45)
    P0 = rng.uniform(0, 20, (12, 2))
    frames = [P0 + np.cumsum(rng.normal(0, 0.3, (k + 1, 12, 2)), axis=0)[-1] for k in range(60)]
    _walk_matches_reference(LinkLayer(np.zeros((0, 2)), np.zeros(0), R=7.0, beta=1.0, margin=0.5),
                            tree_space([]), frames, 7.0)
    # big trees and a 3 m margin: candidates reach (radius + margin) = 4.5 m from the segment
    C = rng.uniform(-5, 25, (30, 2))
    space = tree_space(C, 1.5)
    changes = _walk_matches_reference(LinkLayer(C, 1.5, R=9.0, beta=1.0, margin=3.0), space, frames, 9.0)
    assert changes > 0


def test_a_short_pair_near_the_origin_is_gathered():
    # new pairs start with anchors at the origin: a pair there must still get its candidates
    space = tree_space([[0.0, 0.05]], 0.1)
    state = LinkLayer.from_space(space, R=5.0, beta=1.0, margin=1.0).update([[-0.2, 0.0], [0.2, 0.0]])
    assert state.los.tolist() == [False] == link_state(space, [[-0.2, 0.0], [0.2, 0.0]], R=5.0, beta=1.0).los.tolist()


def test_an_unmoved_team_gets_the_same_read_only_state():
    space = tree_space([[5.0, 0.3]], 0.5)
    layer = LinkLayer.from_space(space, R=12.0, beta=1.5)
    P = np.array([[0.0, 0.0], [10.0, 0.0], [3.0, 6.0]])
    a = layer.update(P)
    b = layer.update(P.copy())
    assert b is a
    for name in ("pairs", "distance", "in_range", "los", "rate"):
        assert not getattr(a, name).flags.writeable, name
    c = layer.update(P + [[0.0, 0.0], [0.0, 0.0], [0.0, 0.1]])
    assert c is not a and not c.pairs.flags.writeable and not c.rate.flags.writeable
    assert c.los.tolist() == [False, True, True]


def test_link_record_carries_the_distances():
    state = LinkLayer(np.array([[5.0, 0.2]]), 0.5, R=12.0, beta=2.0, planning_range=15.0).update(
        [[0.0, 0.0], [10.0, 0.0], [0.0, 14.0]])
    rec = state.to_record(2.0)
    assert rec.pairs.tolist() == [[0, 1], [0, 2]]  # (1, 2) is 17.2 m apart, beyond the planning range
    np.testing.assert_array_equal(rec.distance, [10.0, 14.0])


# --------------------------------------------------------------------------- transmissions

def test_no_pairs_at_all_is_a_step_without_transmissions():
    for pairs, rate in (([], []), (np.zeros((0, 2), dtype=np.int64), np.zeros(0))):
        tx = transmit([True, False], pairs, rate, 1.0, rng=0)
        assert len(tx) == 0 and tx.records(0.0) == []
    full_tx = transmit([True, False], [[0, 1]], [1e3], 1.0, rng=0)
    for tx in (transmit([True, False], [], [], 1.0, rng=0), transmit([True, True], [[0, 1]], [1.0], 1.0, rng=0)):
        for name in ("time", "receiver", "sender"):
            a = getattr(tx, name)
            assert a.shape == (0,) and a.dtype == getattr(full_tx, name).dtype, name
    assert full_tx.receiver.dtype == full_tx.sender.dtype == np.int64


def test_pairs_of_rate_zero_are_ignored_even_when_repeated_or_self_paired():
    x = [True, False, False]
    pairs = [[0, 1], [1, 1], [1, 0], [1, 2]]
    rate = [50.0, 0.0, 0.0, 50.0]
    a = transmit(x, pairs, rate, 1.0, rng=3)
    b = transmit(x, [[0, 1], [1, 2]], [50.0, 50.0], 1.0, rng=3)
    np.testing.assert_array_equal(a.time, b.time)
    assert a.receiver.tolist() == b.receiver.tolist() == [1, 2]


def test_a_repeated_pair_anywhere_in_the_list_is_refused():
    with pytest.raises(InputError, match=full("pairs must not repeat a pair (in either order)")):
        transmit([True, False, False, False], [[0, 1], [2, 3], [1, 2], [3, 2]], [1.0, 1.0, 1.0, 1.0], 1.0, rng=0)
    with pytest.raises(InputError, match=full("pairs must not pair a node with itself")):
        transmit([True, False], [[0, 1], [1, 1]], [1.0, 1.0], 1.0, rng=0)


def test_draws_go_to_the_edges_in_sender_receiver_order():
    # one standard exponential per directed edge into an uninformed node, in the order of
    # (sender, receiver): (0, 1), (0, 2), (1, 2), (2, 1); the informed times are the shortest
    # paths over those delays, written out here
    a, b, c = 0.7, 1.3, 2.1
    for seed in range(5):
        E = np.random.default_rng(seed).standard_exponential(4)
        d01, d02, d12, d21 = E[0] / a, E[1] / b, E[2] / c, E[3] / c
        t1, t2 = min(d01, d02 + d21), min(d02, d01 + d12)
        tx = transmit([True, False, False], [[2, 1], [0, 2], [1, 0]], [c, b, a], 1e9, rng=seed)
        got = dict(zip(tx.receiver.tolist(), tx.time.tolist()))
        np.testing.assert_allclose([got[1], got[2]], [t1, t2], rtol=1e-15)
        senders = dict(zip(tx.receiver.tolist(), tx.sender.tolist()))
        assert senders == {1: 0 if d01 <= d02 + d21 else 2, 2: 0 if d02 <= d01 + d12 else 1}


def test_bad_rates_to_transmit_are_named():
    with pytest.raises(InputError, match=full("rate must be an (L,) array of rates >= 0")):
        transmit([True, False], [[0, 1]], ["x"], 1.0, rng=0)
    with pytest.raises(InputError, match=full("rate must be an (L,) array of rates >= 0")):
        transmit([True, False], [[0, 1]], [object()], 1.0, rng=0)
    with pytest.raises(InputError, match=full("rate must have one entry per pair, shape (1,); got (3,)")):
        transmit([True, False], [[0, 1]], [1.0, 2.0, 3.0], 1.0, rng=0)
    with pytest.raises(InputError, match=full("rate must hold finite rates >= 0 (1/s)")):
        transmit([True, False], [[0, 1]], [np.nan], 1.0, rng=0)
