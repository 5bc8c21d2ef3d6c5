"""The physics step's glue: the packed kernels (``link_step``, ``settle_step``), the link
layer's counters kept in place, the direct pymunk transfer, and the contracts they must keep
(the same numbers as the numpy path and the public pymunk calls, read-only states)."""

from __future__ import annotations

import numpy as np
import pytest

from rhcast.comms import _jit
from rhcast.comms.channel import ConstantBeta, ExponentialBeta, LinkLayer
from rhcast.sim import World, WorldConfig
from tests.conftest import on_numpy_path

pytestmark = pytest.mark.skipif(not _jit.jit_available(), reason="numba is not available")

FIELDS = ("pairs", "distance", "in_range", "los", "rate")


def _walk(rng, n, steps, box):
    """Positions of a random walk with pauses (nobody moves: the 'same state' answer)."""
    P = rng.uniform(0.0, box, (n, 2))
    out = []
    for k in range(steps):
        if k % 9 not in (4, 5):
            P = np.clip(P + rng.normal(0.0, 0.2, (n, 2)), 0.0, box)
        out.append(P.copy())
    return out


def _forest(rng, m, box):
    return rng.uniform(0.0, box, (m, 2)), rng.uniform(0.2, 0.8, m)


@pytest.mark.parametrize("beta", [ConstantBeta(beta0=1.0), ExponentialBeta(beta0=1.5, length=9.0)])
def test_link_layer_states_and_counters_equal_the_numpy_path(beta, kernels_on):
    rng = np.random.default_rng(5)
    C, r = _forest(rng, 120, 40.0)
    walk = _walk(rng, 12, 150, 40.0)
    fast = LinkLayer(C, r, R=12.0, beta=beta, planning_range=15.0, margin=0.7)
    slow = LinkLayer(C, r, R=12.0, beta=beta, planning_range=15.0, margin=0.7)
    for P in walk:
        a = fast.update(P)
        b = on_numpy_path(slow.update, P)
        for f in FIELDS:
            x, y = getattr(a, f), getattr(b, f)
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), f
        assert fast.stats == slow.stats
    s = fast.stats
    assert s.rebuilds > 1 and s.refreshes > 0 and s.updates == len(walk)  # every branch was taken


def test_a_layer_switching_paths_mid_run_gives_the_same_states(kernels_on):
    # the compiled update starts from a state the numpy path made (and back)
    rng = np.random.default_rng(8)
    C, r = _forest(rng, 80, 30.0)
    walk = _walk(rng, 9, 80, 30.0)
    mixed = LinkLayer(C, r, R=10.0, beta=1.0, margin=0.5)
    ref = LinkLayer(C, r, R=10.0, beta=1.0, margin=0.5)
    for k, P in enumerate(walk):
        a = on_numpy_path(mixed.update, P) if (k // 7) % 2 else mixed.update(P)
        b = on_numpy_path(ref.update, P)
        for f in FIELDS:
            assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), (k, f)
    assert mixed.stats == ref.stats


def test_link_state_arrays_are_read_only(kernels_on):
    rng = np.random.default_rng(1)
    C, r = _forest(rng, 30, 20.0)
    layer = LinkLayer(C, r, R=8.0, beta=1.0)
    st = layer.update(rng.uniform(0.0, 20.0, (6, 2)))
    st = layer.update(np.asarray(layer._last[0]) + 0.01)  # a new state from the compiled update
    for f in FIELDS:  # distance, rate and in_range, los are rows of two read-only arrays
        assert not getattr(st, f).flags.writeable
    with pytest.raises(ValueError):
        st.distance[0] = 1.0


def _world(count=12, density=0.35, seed=4):
    cfg = WorldConfig.from_dict({"forest": {"width": 25.0, "height": 25.0, "density": density},
                                 "robots": {"count": count, "spread": 3.0}, "source": 0})
    w = World(cfg)
    w.reset(seed=seed)
    return w


def _run(w, steps, fast: bool, rng_seed=0):
    """Steps with new targets now and then (through trees, into each other, to the box
    edge); returns every step's positions, velocities, contacts and link rates."""
    w.team._fast = fast and w.team._fast
    rng = np.random.default_rng(rng_seed)
    out = []
    for k in range(steps):
        if k % 60 == 0:
            w.set_targets(rng.uniform(-2.0, 27.0, (w.n, 2)))
        info = w.step()
        out.append((info.positions.copy(), info.velocities.copy(), info.contacts.copy(),
                    info.link_state.rate.copy(), [(t.t, t.receiver, t.sender) for t in info.transmissions]))
    return out


def test_the_direct_pymunk_transfer_equals_the_public_calls(kernels_on):
    a = _run(_world(), 400, fast=True)
    b = _run(_world(), 400, fast=False)
    assert any(c.any() for _, _, c, _, _ in a)  # contacts happened: the comparison covers them
    for k, (x, y) in enumerate(zip(a, b)):
        for u, v in zip(x[:4], y[:4]):
            assert u.tobytes() == v.tobytes(), k
        assert x[4] == y[4]


def test_a_compiled_world_equals_the_numpy_world(kernels_on):
    # settle_step, link_step and the kernels handed down per step against the numpy path
    a = _run(_world(density=0.5, seed=7), 300, fast=True)
    b = on_numpy_path(_run, _world(density=0.5, seed=7), 300, fast=True)
    for k, (x, y) in enumerate(zip(a, b)):
        for u, v in zip(x[:4], y[:4]):
            assert u.tobytes() == v.tobytes(), k
        assert x[4] == y[4]


def test_queued_pymunk_work_takes_the_public_step(kernels_on):
    # a post-step callback (or any Python-side queue of the space) must run as pymunk's own
    # step runs it: the direct transfer steps aside for that step
    w = _world()
    w.set_targets(w.positions + 1.0)
    w.step()
    called = []
    w.space.add_post_step_callback(lambda space, key: called.append(key), "probe")
    assert w.team._fast_pymunk() is None
    w.step()
    assert called == ["probe"]
    assert w.team._fast_pymunk() is not None  # the queue is empty again


def test_contacts_are_read_only_and_shared_while_nothing_touches(kernels_on):
    w = _world(count=4, density=0.0)
    w.set_targets(w.positions + 0.5)
    infos = [w.step() for _ in range(5)]
    assert all(not i.contacts.any() and not i.contacts.flags.writeable for i in infos)
    assert all(i.contacts is infos[0].contacts for i in infos)
