"""The channel inside the World: links every step, exact transmissions, seeded events."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from rhcast.comms import exact, stochastic
from rhcast.comms.channel import link_state
from rhcast.sim import World, WorldConfig


def _events(seed, steps=500):
    cfg = WorldConfig.from_dict({"forest": {"width": 40.0, "height": 40.0, "density": 0.15},
                                 "robots": {"count": 12, "placement": "uniform"},
                                 "channel": {"range": 15.0, "beta": 0.8, "beta_model": "exponential",
                                             "decay_length": 10.0}})
    w = World(cfg)
    w.reset(seed=seed)
    rng = np.random.default_rng(0)
    out = []
    for k in range(steps):
        if k % 100 == 0:
            w.set_targets(rng.uniform(2, 38, (12, 2)))
        info = w.step()
        out += [(r.t, r.receiver, r.sender) for r in info.transmissions]
    return out, w


def test_same_config_and_seed_same_transmissions_bit_for_bit():
    a, _ = _events(3, steps=800)
    b, _ = _events(3, steps=800)
    assert len(a) > 3 and a == b
    c, _ = _events(4, steps=800)
    assert c != a


def test_transmissions_follow_the_links_of_the_step_start():
    cfg = WorldConfig.from_dict({"forest": {"width": 40.0, "height": 40.0, "density": 0.15},
                                 "robots": {"count": 12, "placement": "uniform"},
                                 "channel": {"range": 15.0, "beta": 0.8, "planning_range": 18.0}})
    w = World(cfg)
    prev = w.reset(seed=8)
    w.set_targets(np.random.default_rng(1).uniform(2, 38, (12, 2)))
    seen = 0
    for _ in range(600):
        info = w.step()
        # the link record at t is the channel reference at the positions of t
        ref = link_state(w.space, info.positions, R=15.0, beta=0.8, planning_range=18.0)
        assert np.array_equal(info.links.pairs, ref.pairs) and np.array_equal(info.links.los, ref.los)
        assert np.array_equal(info.links.rate, ref.rate) and info.links.t == info.t
        up = {tuple(p) for p, r in zip(prev.links.pairs.tolist(), prev.links.rate) if r > 0}
        informed = prev.informed.copy()
        for tr in info.transmissions:
            assert prev.t <= tr.t < info.t
            assert informed[tr.sender] and not informed[tr.receiver]
            assert (min(tr.sender, tr.receiver), max(tr.sender, tr.receiver)) in up
            assert w.informed_times[tr.receiver] == tr.t
            informed[tr.receiver] = True
            seen += 1
        assert np.array_equal(informed, info.informed)
        prev = info
    assert seen >= 3


def test_static_robots_without_trees_broadcast_like_the_exact_chain():
    """Five robots at fixed points in an empty world, constant beta on in-range pairs: the
    broadcast time's law is that of the CTMC with W[i, j] = beta on those pairs, compared
    with exact samples (two-sample KS) and with the exact mean (within 4 standard errors)."""
    pts = [[5.0, 5.0], [12.0, 5.0], [19.0, 5.0], [12.0, 12.0], [26.0, 5.0]]
    cfg = WorldConfig.from_dict({"forest": {"density": 0.0, "width": 40.0, "height": 20.0},
                                 "robots": {"count": 5, "placement": "points", "points": pts},
                                 "channel": {"range": 9.0, "beta": 3.0}})
    P = np.array(pts)
    D = np.hypot(*(P[:, None, :] - P[None, :, :]).transpose(2, 0, 1))
    Wm = np.where((D <= 9.0) & (D > 0), 3.0, 0.0)
    x0 = np.eye(5, dtype=int)[0]
    tb = []
    w = World(cfg)
    for seed in range(200):
        w.reset(seed=seed)
        while not w.informed.all():
            w.step()
        tb.append(w.informed_times.max())
    tb = np.array(tb)
    ref = stochastic.sample_broadcast_times(Wm, x0, 2000, rng=1).max(axis=1)
    assert stats.ks_2samp(tb, ref).pvalue > 1e-3
    mean = exact.expected_broadcast_time(Wm, x0)
    assert abs(tb.mean() - mean) < 4 * tb.std(ddof=1) / np.sqrt(tb.size)


def test_channel_model_of_the_config():
    m = WorldConfig().channel_model()
    assert m.R == 20.0 and m.radius == 0.3 and m.robot_radius == 0.25 and m.density == 0.2
    assert float(m.expected_rate(5.0)) == pytest.approx(2.0 * float(m.los_probability(5.0)))
    with pytest.raises(Exception, match="forest.radius"):
        WorldConfig.from_dict({"forest": {"radius": {"dist": "uniform", "low": 0.1, "high": 0.2}}}).channel_model()
