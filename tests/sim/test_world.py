"""The World contract: reset builds everything from config and seed, step advances h."""

from __future__ import annotations

import numpy as np
import pytest

from rhcast import ConfigError, InputError
from rhcast.sim import STREAMS, ResetNeeded, StepInfo, World, WorldConfig

CFG = WorldConfig.from_dict({"forest": {"width": 30.0, "height": 30.0, "density": 0.2},
                             "robots": {"count": 6, "spread": 4.0}, "source": 2})


def test_reset_then_step_advances_time_by_h_exactly():
    w = World(CFG)
    info = w.reset(seed=1)
    assert isinstance(info, StepInfo) and info.t == 0.0 and info.step == 0
    assert info.informed.tolist() == [False, False, True, False, False, False]
    assert np.isinf(w.informed_times[[0, 1, 3, 4, 5]]).all() and w.informed_times[2] == 0.0
    assert w.source == 2 and w.n == 6 and w.h == 1 / 50
    for k in range(1, 251):
        info = w.step()
    assert info.step == 250 and info.t == 250 * (1 / 50) and w.t == info.t and w.step_count == 250
    assert info.positions.shape == (6, 2) and info.velocities.shape == (6, 2) and info.contacts.shape == (6,)


def test_step_info_arrays_are_read_only_copies():
    w = World(CFG)
    info = w.reset(seed=1)
    with pytest.raises(ValueError):
        info.positions[0, 0] = 3.0
    w.set_targets(w.positions + 1.0)
    later = w.step()
    assert not np.shares_memory(later.positions, info.positions)
    p = w.positions
    p[0] = -1.0
    assert not np.array_equal(w.positions, p)


def test_using_the_world_before_reset_is_an_error():
    w = World(CFG)
    for use in (w.step, lambda: w.t, lambda: w.positions, lambda: w.forest, lambda: w.seed_sequence("policy"),
                lambda: w.set_targets(np.zeros((6, 2)))):
        with pytest.raises(ResetNeeded, match="reset"):
            use()
    with pytest.raises(InputError, match="WorldConfig"):
        World({"robots": {}})  # type: ignore[arg-type]


def test_reset_rebuilds_from_the_seed_and_nothing_else_reseeds():
    w = World(CFG)
    a = w.reset(seed=4)
    forest_a = w.forest
    w.set_targets(w.positions + [3.0, 0.0])
    for _ in range(100):
        w.step()
    b = w.reset(seed=4)
    assert np.array_equal(a.positions, b.positions) and b.t == 0.0
    assert np.array_equal(w.forest.centers, forest_a.centers)
    c = w.reset(seed=5)
    assert not np.array_equal(c.positions, a.positions)


def test_unseeded_reset_can_be_reproduced_from_the_recorded_seed():
    w = World(CFG)
    a = w.reset()
    s = w.seed
    assert isinstance(s, int)
    b = World(CFG).reset(seed=s)
    assert np.array_equal(a.positions, b.positions)


def test_streams_are_spawned_per_concern_in_a_fixed_order():
    w = World(CFG)
    w.reset(seed=9)
    children = np.random.SeedSequence(9).spawn(len(STREAMS))  # what SeedSequence.spawn gives
    for k, name in enumerate(STREAMS):
        ss = w.seed_sequence(name)
        assert ss.entropy == 9 and ss.spawn_key == (k,)
        assert np.array_equal(ss.generate_state(4), children[k].generate_state(4))
    with pytest.raises(InputError, match="valid streams: forest, placement, channel, policy, mapping"):
        w.seed_sequence("motion")


def test_changing_the_robots_changes_neither_the_forest_nor_the_policy_stream():
    a, b = World(CFG), World(CFG.updated({"robots": {"count": 12, "radius": 0.2}}))
    a.reset(seed=3)
    b.reset(seed=3)
    assert np.array_equal(a.forest.centers, b.forest.centers) and np.array_equal(a.forest.radii, b.forest.radii)
    assert a.seed_sequence("policy").generate_state(2).tolist() == b.seed_sequence("policy").generate_state(2).tolist()


def test_a_seed_sequence_seed_composes():
    parent = np.random.SeedSequence(123)
    child = parent.spawn(1)[0]
    w = World(CFG)
    w.reset(seed=child)
    assert w.seed_sequence("forest").spawn_key == child.spawn_key + (0,)
    with pytest.raises(InputError, match="seed must be"):
        w.reset(seed=-1)
    with pytest.raises(InputError, match="seed must be"):
        w.reset(seed=1.5)  # type: ignore[arg-type]


def test_placement_failure_at_reset_is_a_config_error():
    w = World(CFG.updated({"forest": {"density": 4.0, "radius": 0.4}}))
    with pytest.raises(ConfigError, match="robots.count"):
        w.reset(seed=0)


def test_records_of_the_world():
    w = World(CFG)
    w.reset(seed=2)
    rec = w.forest_record()
    assert rec.width == 30.0 and rec.centers.shape == (w.forest.n_trees, 2)
    poses = w.poses_record()
    assert poses.t == 0.0 and np.array_equal(poses.positions, w.positions)
    assert w.space is w.team.space and len(w.team.bodies) == 6
