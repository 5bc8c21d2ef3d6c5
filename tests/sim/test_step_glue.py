"""The world's and the co-simulation loop's per-step glue: the same run with and without the
compiled kernels (link layer, transmissions, rate ledger, targets check), the timings it
reports, and the StepInfo contract."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from rhcast import records
from rhcast.comms import _jit
from rhcast.sim import StepInfo, World, WorldConfig
from rhcast.sim.cosim import Recorder, run_cosim
from rhcast.sim.scenario import load_scenario

pytestmark = pytest.mark.skipif(not _jit.jit_available(), reason="numba is not available")

CFG = WorldConfig.from_dict({"forest": {"width": 30.0, "height": 30.0, "density": 0.2},
                             "robots": {"count": 6, "spread": 4.0}, "source": 2})


def _records(flag: bool, cfg, seed: int):
    _jit.use_jit(flag)
    try:
        rec = Recorder()
        res = run_cosim(cfg, seed=seed, observers=[rec])
    finally:
        _jit.use_jit(True)
    return res, rec.records


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True
    return a == b


def test_a_cosimulation_is_the_same_with_and_without_the_kernels():
    # every record (poses, links, transmissions, decisions, targets, interval ledgers) and
    # the metrics, bit for bit: the compiled link layer, transmission draw, rate ledger and
    # targets check change no number
    cfg = load_scenario("forest-formation", overrides={
        "robots": {"count": 8}, "run": {"duration": 5.0, "stop_when_informed": False, "informed_bounds": False}})
    on, rec_on = _records(True, cfg, 3)
    off, rec_off = _records(False, cfg, 3)
    assert on.metrics() == off.metrics()
    np.testing.assert_array_equal(on.informed_times, off.informed_times)
    assert [type(r) for r in rec_on] == [type(r) for r in rec_off]
    for a, b in zip(rec_on, rec_off):
        if isinstance(a, records.Summary):
            continue  # its metrics are compared above
        for f in dataclasses.fields(a):
            if f.name == "solve_time":  # wall clock
                continue
            assert _same(getattr(a, f.name), getattr(b, f.name)), (type(a).__name__, f.name)
    tx = [r for r in rec_on if isinstance(r, records.Transmission)]
    ledgers = [r for r in rec_on if isinstance(r, records.IntervalRates)]
    assert tx and any(np.any(r.realised > 0) for r in ledgers)  # the comparison is not vacuous


def test_the_timings_keep_their_parts():
    cfg = load_scenario("forest-formation", overrides={"robots": {"count": 5}, "run": {"duration": 2.0}})
    res = run_cosim(cfg, seed=1)
    assert set(res.timings) == {"setup", "physics", "los", "channel", "controller", "mapping", "coverage",
                                "bounds", "observers", "cpu"}
    assert res.timings["los"] > 0 and res.timings["physics"] > 0 and res.timings["channel"] > 0
    assert res.timings["physics"] + res.timings["los"] + res.timings["mapping"] <= res.wall_time


def test_the_world_times_its_link_layer():
    w = World(CFG)
    w.reset(seed=1)
    assert w.link_seconds == 0.0
    w.set_targets(w.positions + 2.0)
    for _ in range(20):
        w.step()
    spent = w.link_seconds
    assert spent > 0
    w.reset(seed=1)
    assert w.link_seconds == 0.0


def test_step_info_is_a_frozen_dataclass_of_read_only_arrays():
    w = World(CFG)
    w.reset(seed=2)
    w.set_targets(w.positions + 1.0)
    info = w.step()
    assert type(info) is StepInfo and dataclasses.is_dataclass(info)
    assert [f.name for f in dataclasses.fields(StepInfo)] == [
        "t", "step", "positions", "velocities", "contacts", "informed", "link_state", "transmissions"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        info.t = 3.0  # type: ignore[misc]
    for a in (info.positions, info.velocities, info.contacts, info.informed):
        assert not a.flags.writeable
    assert info.t == w.t and info.step == 1 and info.link_state is w.link_state
    assert info.links.t == info.t and np.array_equal(info.links.pairs, info.link_state.pairs)
    moved = dataclasses.replace(info, t=9.0)
    assert moved.t == 9.0 and moved.positions is info.positions
    back = pickle.loads(pickle.dumps(info))
    assert back.t == info.t and np.array_equal(back.positions, info.positions)
    assert info != moved and info == info  # eq=False: identity


def test_no_draw_while_no_link_crosses_the_frontier():
    # robots far apart (out of range): no transmission can happen, and the channel stream is
    # not touched (the world skips the draw on a state it already found quiet)
    cfg = WorldConfig.from_dict({"forest": {"width": 60.0, "height": 60.0, "density": 0.0},
                                 "robots": {"count": 3, "placement": "points",
                                            "points": [[5.0, 5.0], [55.0, 5.0], [5.0, 55.0]]},
                                 "channel": {"range": 10.0}, "source": 0})
    w = World(cfg)
    w.reset(seed=0)
    state = w._channel_rng.bit_generator.state
    for _ in range(30):
        info = w.step()
        assert not info.transmissions
    assert w._channel_rng.bit_generator.state == state
    assert w.informed.tolist() == [True, False, False]
