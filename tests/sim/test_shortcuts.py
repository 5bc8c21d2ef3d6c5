"""The world's shortcuts change nothing: a resting team skips pymunk and the controller, the
link layer hands back its last state while nobody moves; both give the full computation's
results bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from rhcast.comms.channel import LinkLayer, link_state
from rhcast.sim import World, WorldConfig
from rhcast.sim import robots as robots_mod

# trees, slow links (transmissions keep happening while the team rests), robots apart
CFG = WorldConfig.from_dict({"forest": {"width": 40.0, "height": 40.0, "density": 0.15},
                             "robots": {"count": 8, "spread": 12.0},
                             "channel": {"range": 14.0, "beta": 0.05}, "source": 0})


def _script(seed: int) -> tuple[list, World]:
    """Rest; drive (two pairs brought close together) and stop there; drive, stop and rest;
    drive again. Every step's output."""
    w = World(CFG)
    w.reset(seed=seed)
    rng = np.random.default_rng(seed + 100)
    start = w.positions
    near = np.vstack([start[:2] + [0.3, 0.0], start[:2] + [-0.3, 0.0], start[4:]])
    out = []

    def run(steps, until_stopped=False):
        for _ in range(steps):
            info = w.step()
            ls = info.link_state
            out.append((info.t, info.positions, info.velocities, info.contacts, info.informed,
                        ls.pairs, ls.distance, ls.in_range, ls.los, ls.rate,
                        tuple((tr.t, tr.receiver, tr.sender) for tr in info.transmissions)))
            if until_stopped and np.abs(info.velocities).max() < 1e-6:
                return

    def stop_here():
        # a robot that arrived sits within rounding of its target, not on it: retargeting
        # it to where it is brings it to rest exactly
        w.set_targets(w.positions)

    run(300)                      # starts on its targets: at rest
    w.set_targets(near)
    run(2000, until_stopped=True)
    stop_here()
    run(200)                      # near pairs: stepped in full
    w.set_targets(np.clip(start + rng.uniform(-4.0, 4.0, start.shape), 1.0, 39.0))
    run(2000, until_stopped=True)
    stop_here()
    run(300)                      # at rest again
    w.set_targets(np.clip(start + rng.uniform(-4.0, 4.0, start.shape), 1.0, 39.0))
    run(200)
    return out, w


def _team_state(w: World) -> tuple:
    t = w.team
    return (t._best.copy(), t._stuck_for.copy(), t._stalls.copy(), t._hist.copy(), t._hist_count,
            t._commit_label.copy(), t._commit_side.copy(), t.corrections_total, t.bumps_total, t.replans_total,
            w.informed_times, w.links.stats)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_resting_team_shortcut_gives_the_full_steps_bit_for_bit(seed, monkeypatch):
    fast, wf = _script(seed)
    assert wf.team.rest_steps_total > 400  # the shortcut was taken (in both rests)
    assert sum(len(s[-1]) for s in fast) > 0  # and transmissions happened
    monkeypatch.setattr(robots_mod, "REST_SHORTCUT", False)
    full, wr = _script(seed)
    assert wr.team.rest_steps_total == 0
    assert len(fast) == len(full)
    for a, b in zip(fast, full):
        for x, y in zip(a, b):
            if isinstance(x, np.ndarray):
                assert x.dtype == y.dtype and np.array_equal(x, y)
                # the same bits, signed zeros included
                assert x.tobytes() == y.tobytes()
            else:
                assert x == y
    for x, y in zip(_team_state(wf), _team_state(wr)):
        assert (np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y)


def test_link_layer_returns_its_last_state_while_nobody_moves_and_it_is_exact():
    rng = np.random.default_rng(3)
    C = rng.uniform(0, 50, (300, 2))
    layer = LinkLayer(C, 0.4, R=20.0, beta=1.0, planning_range=25.0)
    P = rng.uniform(0, 50, (12, 2))
    a = layer.update(P)
    before = layer.stats
    b = layer.update(P.copy())
    assert b is a  # the same object: nobody moved
    after = layer.stats
    # the counters advance as if the state had been computed again
    assert after.updates == before.updates + 1 and after.rebuilds == before.rebuilds
    assert after.los_pairs - before.los_pairs == int(a.in_range.sum()) and after.refreshes == before.refreshes
    # moving one robot gives a new state, equal to a fresh layer's and to the reference
    Q = P.copy()
    Q[3] += [0.5, -0.2]
    c = layer.update(Q)
    assert c is not a
    fresh = LinkLayer(C, 0.4, R=20.0, beta=1.0, planning_range=25.0).update(Q)
    for f in ("pairs", "distance", "in_range", "los", "rate"):
        assert np.array_equal(getattr(c, f), getattr(fresh, f))
    import pymunk

    from rhcast.comms.channel import TREE_FILTER

    space = pymunk.Space()
    for x, y in C.tolist():
        s = pymunk.Circle(space.static_body, 0.4, offset=(x, y))
        s.filter = TREE_FILTER
        space.add(s)
    ref = link_state(space, Q, R=20.0, beta=1.0, planning_range=25.0)
    assert np.array_equal(c.pairs, ref.pairs) and np.array_equal(c.los, ref.los)
    # the pairs array is shared while the pair list stands, and read-only
    d = layer.update(Q + 1e-3)
    assert d.pairs is c.pairs or not np.array_equal(d.pairs, c.pairs)
    with pytest.raises(ValueError):
        d.pairs[0, 0] = 5
