"""One ``rmc`` tangent column per link pair in the controller (``_program.PAIR_COLUMNS``)."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from rhcast.comms.stochastic import broadcast_times
from rhcast.control import RecedingHorizonController, _program
from rhcast.tools.bench_controller import moving_team
from rhcast.tools.graphs import connected_gnp


@pytest.fixture
def pair_switch(monkeypatch):
    def set_(on: bool) -> None:
        monkeypatch.setattr(_program, "PAIR_COLUMNS", on)
    return set_


def test_the_pair_column_is_the_sum_of_the_two_directions_at_positive_rates(pair_switch):
    # every rate positive: the derivative along e_ij + e_ji is the sum of the partials, on
    # the pair's first edge; the reverse edge's column is 0
    A = nx.to_numpy_array(connected_gnp(12, 0.35, 5)[0])
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.3, dt=1.0, predictor="rmc", budget="link")
    prog, bud = ctrl._fixed, ctrl.budget
    omega = bud.even_split()
    assert np.all(omega > 0)
    x = np.eye(12, dtype=bool)[0] | np.eye(12, dtype=bool)[3]
    pair_switch(False)
    q0, J0 = prog.predict(bud, omega, x)
    pair_switch(True)
    q1, J1 = prog.predict(bud, omega, x)
    np.testing.assert_array_equal(q1, q0)
    lead = np.flatnonzero(np.arange(bud.n_edges) < bud.pair)
    np.testing.assert_allclose(J1[:, lead], J0[:, lead] + J0[:, bud.pair[lead]], rtol=1e-12, atol=1e-14)
    assert np.all(J1[:, bud.pair[lead]] == 0.0)


def test_pair_columns_give_the_per_direction_decisions_in_lockstep(pair_switch):
    # two controllers on one moving-team trajectory, pair columns on and off: the same
    # statuses at every step and the same merit C + slack_weight * V to a few times SCP's
    # stopping tolerance (rel_stop = 1e-3 per iteration)
    n, dt, steps = 15, 0.22, 0
    for k in range(2):
        rng = np.random.default_rng([7, k])
        topos = moving_team(n, 5.0, rng=rng, steps=30, cap=2.0)
        on, off = (RecedingHorizonController(np.zeros((n, n)), mu=2.0, r=1.0, dt=dt, predictor="rmc", budget="link")
                   for _ in range(2))
        x = np.eye(n, dtype=bool)[0]
        for s, topo in enumerate(topos):
            pair_switch(True)
            d1 = on.decide(s * dt, x, topology=topo)
            pair_switch(False)
            d2 = off.decide(s * dt, x, topology=topo)
            assert d1.status == d2.status, (k, s)
            m1, m2 = d1.cost + on.slack_weight * d1.slack, d2.cost + off.slack_weight * d2.slack
            assert abs(m1 - m2) <= 5e-3 * (1 + m2), (k, s, m1, m2)
            x = x | (broadcast_times(d2.W, x, rng=rng) <= dt)
            steps += 1
            if x.all():
                break
    assert steps >= 10
