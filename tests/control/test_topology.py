"""The controller on a changing topology: candidate links and per-edge caps at every step.

Decisions are judged by ``tests/control/oracle.py`` (exact chain, recomputed predictors,
budgets with caps written out as docs/controller-topology.md states them); compiles are
counted with the controller's ``compiles`` attribute.
"""

from __future__ import annotations

import itertools

import cvxpy as cp
import networkx as nx
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from rhcast.control import Budget, OpenLoop, Policy, RecedingHorizonController, Topology, run_network
from rhcast.errors import InputError
from rhcast.records import DecisionRecord, Informed, from_dict
from tests.control import oracle

COMBOS = list(itertools.product(("exact", "rmc", "onehop"), ("receiver", "sender", "link"),
                                ("per-node", "network")))


def _graph(n=7, p=0.45, seed=3):
    k = 0
    while True:
        G = nx.gnp_random_graph(n, p, seed=seed + k)
        if nx.is_connected(G):
            return nx.to_numpy_array(G)
        k += 1


def _topology(P: np.ndarray, caps: np.ndarray) -> Topology:
    rows, cols = np.nonzero(P)
    return Topology(n=P.shape[0], rows=rows, cols=cols, omega_max=caps[rows, cols])


def _caps_matrix(topology: Topology) -> np.ndarray:
    C = np.zeros((topology.n, topology.n))
    C[topology.rows, topology.cols] = topology.omega_max
    return C


@pytest.mark.parametrize("predictor, kind, constraint", COMBOS)
def test_topology_equal_to_the_fixed_graph_gives_the_fixed_decision(predictor, kind, constraint):
    A = _graph()
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.3, dt=1.0, predictor=predictor, budget=kind, constraint=constraint)
    T = Topology.from_adjacency(A)  # caps 1e300: only the budget binds
    rng = np.random.default_rng(1)
    for k in range(2):
        x = rng.random(7) < 0.3
        x[0] = True
        ctrl.reset()
        d_fixed = ctrl.decide(float(k), x)
        ctrl.reset()
        d_topo = ctrl.decide(float(k), x, topology=T)
        assert d_topo.status == d_fixed.status
        np.testing.assert_allclose(d_topo.W, d_fixed.W, atol=1e-6)
        np.testing.assert_allclose(d_topo.q, d_fixed.q, atol=1e-7)
        assert d_topo.slack == pytest.approx(d_fixed.slack, abs=1e-7)
        np.testing.assert_array_equal(d_fixed.edges, ctrl.edges)


@st.composite
def moving_team(draw, kind: str):
    """A superset pattern, then per step a random candidate set (sometimes outside the
    superset) with random caps, and a growing informed state."""
    n = draw(st.integers(3, 6))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    superset = np.triu(rng.random((n, n)) < 0.5, 1)
    superset = superset | superset.T
    mu = float(rng.uniform(0.5, 3.0))
    r = draw(st.floats(0.05, 1.5))
    omega_min = draw(st.sampled_from([0.0, 0.2]))
    steps = []
    x = np.zeros(n, dtype=bool)
    x[rng.integers(n)] = True
    for _ in range(draw(st.integers(2, 3))):
        P = rng.random((n, n)) < draw(st.floats(0.2, 0.9))
        if kind != "sender" and draw(st.booleans()):
            P = np.triu(P, 1)
            P = P | P.T  # pairs, as in range-based candidates
        np.fill_diagonal(P, False)
        # caps: generous, binding (below the even share) or zero (a listed link that cannot carry)
        caps = rng.choice([1e300, 3.0, 0.5, 0.1, 0.0], size=(n, n), p=[0.3, 0.2, 0.25, 0.15, 0.1])
        steps.append((P, caps, x.copy()))
        x = x | (rng.random(n) < 0.3)
    return n, superset.astype(float), mu, r, omega_min, steps


@pytest.mark.parametrize("predictor, kind, constraint", COMBOS)
def test_random_topologies_respect_caps_budgets_and_statuses(predictor, kind, constraint):
    # no shrink phase: each example compiles controllers, shrinking would take minutes
    @settings(derandomize=True, max_examples=3 if predictor == "rmc" else 5, deadline=None, database=None,
              phases=(Phase.explicit, Phase.generate),
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(moving_team(kind))
    def run(team):
        n, superset, mu, r, omega_min, steps = team
        ctrl = RecedingHorizonController(np.zeros((n, n)), mu=mu, r=r, dt=1.0, budget=kind, predictor=predictor,
                                         constraint=constraint, omega_min=omega_min, superset=superset)
        for k, (P, caps, x) in enumerate(steps):
            T = _topology(P, caps)
            d = ctrl.decide(float(k), x, topology=T)
            C = _caps_matrix(T)
            oracle.check_decision(d, x, A=P, mu=mu, r=r, dt=1.0, omega_min=omega_min, predictor=predictor,
                                  kind=kind, constraint=constraint, feas_tol=ctrl.feas_tol, caps=C)
            # the decision's edge list is the superset, which covers every candidate
            sup = np.zeros((n, n), dtype=bool)
            sup[d.edges[:, 0], d.edges[:, 1]] = True
            assert np.all(sup[P & (C > 0)])
            # unreachable: uninformed nodes with no path along links that may carry a rate
            live = nx.DiGraph()
            live.add_nodes_from(range(n))
            Cl = np.minimum(C, C.T) if kind == "link" else C
            live.add_edges_from((j, i) for i, j in zip(*np.nonzero(P & (Cl > 0))))
            reach = set().union(*(nx.descendants(live, s) | {s} for s in np.flatnonzero(x)))
            assert d.unreachable == tuple(i for i in range(n) if i not in reach)

    run()


def test_no_recompile_inside_the_superset_and_one_per_growth():
    # a cost callable: the cvxpy programs (the default cost compiles nothing, see below)
    n = 6
    ctrl = RecedingHorizonController(np.zeros((n, n)), mu=2.0, r=0.3, dt=1.0, predictor="rmc", budget="link",
                                     superset=np.ones((n, n)), cost=cp.sum_squares)
    assert ctrl.compiles == 0  # no fixed edges, the superset compiles on first use
    rng = np.random.default_rng(0)
    x = np.eye(n, dtype=bool)[0]
    for k in range(6):
        P = np.triu(rng.random((n, n)) < 0.5, 1)
        P = P | P.T
        ctrl.decide(float(k), x, topology=_topology(P, rng.uniform(0.2, 3.0, (n, n))))
        assert ctrl.compiles == 1
    # a superset of the path 0-1-2-3-4-5 only: a link outside it triggers one recompile
    path = np.zeros((n, n))
    for i in range(n - 1):
        path[i, i + 1] = path[i + 1, i] = 1
    ctrl = RecedingHorizonController(path, mu=2.0, r=0.3, dt=1.0, predictor="exact", cost=cp.sum_squares)
    assert ctrl.compiles == 1  # the fixed graph
    ctrl.decide(0.0, x, topology=Topology.from_adjacency(path, 1.0))
    assert ctrl.compiles == 2  # the superset (the path), compiled on first use
    ctrl.decide(1.0, x, topology=Topology.from_adjacency(path, 0.5))
    assert ctrl.compiles == 2
    grown = path.copy()
    grown[0, 3] = 1  # 3 -> 0 only; the superset adds both directions
    d = ctrl.decide(2.0, x, topology=Topology.from_adjacency(grown, 1.0))
    assert ctrl.compiles == 3
    assert {(0, 3), (3, 0)} <= set(map(tuple, d.edges.tolist()))
    assert d.W[3, 0] == 0.0  # 0 -> 3 is in the superset but not a candidate
    # back inside the (grown) superset: no recompile; the reverse direction needs none either
    ctrl.decide(3.0, x, topology=Topology.from_adjacency(grown.T, 1.0))
    ctrl.decide(4.0, x, topology=Topology.from_adjacency(path, 1.0))
    assert ctrl.compiles == 3
    # a listed link with cap 0 is no candidate: it does not grow the superset
    far = path.copy()
    far[5, 0] = 1
    T = Topology.from_adjacency(far, np.where(far.astype(bool) & (np.arange(n)[:, None] == 5), 0.0, 1.0))
    assert ctrl.decide(5.0, x, topology=T).W[5, 0] == 0.0 and ctrl.compiles == 3
    # reset returns to the initial superset: the next run recompiles the same growth
    ctrl.reset()
    ctrl.decide(0.0, x, topology=Topology.from_adjacency(grown, 1.0))
    assert ctrl.compiles == 4


def test_default_cost_compiles_nothing_and_expresses_rates_on_the_grown_superset():
    n = 6
    path = np.zeros((n, n))
    for i in range(n - 1):
        path[i, i + 1] = path[i + 1, i] = 1
    x = np.eye(n, dtype=bool)[0]
    ctrl = RecedingHorizonController(path, mu=2.0, r=0.3, dt=1.0, predictor="exact")
    ref = RecedingHorizonController(path, mu=2.0, r=0.3, dt=1.0, predictor="exact", cost=cp.sum_squares)
    grown = path.copy()
    grown[0, 3] = 1
    for k, T in enumerate([Topology.from_adjacency(path, 1.0), Topology.from_adjacency(grown, 1.0)]):
        d, d_ref = ctrl.decide(float(k), x, topology=T), ref.decide(float(k), x, topology=T)
        np.testing.assert_array_equal(d.edges, d_ref.edges)
        assert d.status == d_ref.status
        np.testing.assert_allclose(d.omega, d_ref.omega, atol=1e-5)
    assert ctrl.compiles == 0 and ref.compiles == 3
    assert {(0, 3), (3, 0)} <= set(map(tuple, d.edges.tolist()))


def test_reused_controller_replays_a_moving_run_bit_for_bit():
    n = 6
    rng = np.random.default_rng(5)
    topologies = []
    for _ in range(5):
        P = np.triu(rng.random((n, n)) < 0.45, 1)
        P = P | P.T
        topologies.append(_topology(P, rng.uniform(0.1, 2.0, (n, n))))
    states = [np.arange(n) < k for k in (1, 1, 2, 3, 5)]
    ctrl = RecedingHorizonController(np.zeros((n, n)), mu=2.0, r=0.3, dt=1.0, predictor="rmc", budget="link")

    def replay():
        ctrl.reset()
        return [ctrl.decide(float(k), x, topology=T) for k, (x, T) in enumerate(zip(states, topologies))]

    first, second = replay(), replay()
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a.omega, b.omega)
        np.testing.assert_array_equal(a.edges, b.edges)
        assert a.status == b.status and a.iterations == b.iterations


def test_capped_receiver_budget_spends_what_its_links_can_carry():
    # node 0 informed; node 3 hears 0, 1, 2 with caps 0.2, 5, 5: mu = 2 -> the cap binds on 0 -> 3
    n = 4
    rows, cols = np.array([3, 3, 3, 1, 2]), np.array([0, 1, 2, 0, 0])
    caps = np.array([0.2, 5.0, 5.0, 0.3, 0.4])
    T = Topology(n=n, rows=rows, cols=cols, omega_max=caps)
    ol = OpenLoop(np.zeros((n, n)), mu=2.0).decide(0.0, [1, 0, 0, 0], topology=T)
    np.testing.assert_allclose(ol.W[3, [0, 1, 2]], [0.2, 0.9, 0.9], rtol=1e-12)  # water-filled
    # nodes 1 and 2 have one link each, capped below mu: they spend the cap
    assert ol.W[1, 0] == pytest.approx(0.3) and ol.W[2, 0] == pytest.approx(0.4)
    ctrl = RecedingHorizonController(np.zeros((n, n)), mu=2.0, r=0.3, dt=1.0, predictor="exact")
    d = ctrl.decide(0.0, [1, 0, 0, 0], topology=T)
    np.testing.assert_allclose(d.W.sum(axis=1), [0.0, 0.3, 0.4, 2.0], atol=1e-8)
    assert d.W[3, 0] <= 0.2 + 1e-9
    oracle.check_decision(d, np.array([True, False, False, False]), A=_caps_matrix(T) > 0, mu=2.0, r=0.3, dt=1.0,
                          omega_min=0.0, predictor="exact", kind="receiver", constraint="per-node",
                          feas_tol=ctrl.feas_tol, caps=_caps_matrix(T))


def test_link_budget_needs_both_directions_and_takes_the_symmetric_cap():
    n = 3
    # 0 <-> 1 listed both ways with caps 0.5 / 2.0; 0 -> 2 listed one way only
    T = Topology(n=n, rows=np.array([0, 1, 2]), cols=np.array([1, 0, 0]), omega_max=np.array([0.5, 2.0, 1.0]))
    for policy in (OpenLoop(np.zeros((n, n)), mu=1.0, budget="link"),
                   RecedingHorizonController(np.zeros((n, n)), mu=1.0, r=0.3, dt=1.0, budget="link",
                                             predictor="onehop")):
        d = policy.decide(0.0, [1, 0, 0], topology=T)
        assert d.W[0, 1] == d.W[1, 0] and 0.0 < d.W[1, 0] <= 0.5
        assert d.W[2, 0] == 0.0 and d.W[0, 2] == 0.0
        assert d.unreachable == (2,)


@pytest.mark.parametrize("kind", ["receiver", "sender", "link"])
@pytest.mark.parametrize("omega_min", [0.0, 0.3])
def test_capped_points_lie_in_the_capped_set(kind, omega_min):
    rng = np.random.default_rng(2)
    for _ in range(20):
        n = int(rng.integers(2, 8))
        P = rng.random((n, n)) < 0.6
        if kind == "link":
            P = np.triu(P, 1)
            P = P | P.T
        np.fill_diagonal(P, False)
        mu = rng.uniform(0.5, 3.0, n)
        b = Budget.build(P, mu=mu, kind=kind)
        caps = rng.choice([np.inf, 2.0, 0.4, 0.05, 0.0], size=b.n_edges)
        cb = b.capped(caps, omega_min)
        C = np.zeros((n, n))
        C[b.rows, b.cols] = caps
        C = np.minimum(C, 1e300)
        x = rng.random(n) < 0.4
        x[0] = True
        noisy = cb.even_split() + 1e-7 * rng.standard_normal(b.n_edges)
        for w in (cb.even_split(), cb.auxiliary(x), cb.repair(noisy), cb.repair(rng.uniform(0, 3, b.n_edges))):
            assert cb.violation(w) <= 1e-12
            oracle.assert_in_budget(b.to_matrix(w), P, kind=kind, mu=mu, omega_min=omega_min, caps=C)


def test_policies_satisfy_the_protocol_and_reject_bad_topologies():
    A = _graph()
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.3, dt=1.0, predictor="onehop")
    ol = OpenLoop(A, mu=2.0)
    assert isinstance(ctrl, Policy) and isinstance(ol, Policy)
    x = np.eye(7, dtype=int)[0]
    for policy in (ctrl, ol):
        with pytest.raises(InputError, match="topology must be a rhcast.control.Topology or None; got ndarray"):
            policy.decide(0.0, x, topology=A)
        with pytest.raises(InputError, match="topology.n must equal .* n = 7; got 3"):
            policy.decide(0.0, x, topology=Topology.from_adjacency(np.ones((3, 3))))


def test_run_network_emits_informed_and_decision_records_in_time_order():
    A = _graph()
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.3, dt=1.0, predictor="exact")
    seen = []
    run = run_network(ctrl, np.eye(7, dtype=int)[0], rng=3, t_max=40.0, observers=[seen.append])
    quiet = run_network(ctrl, np.eye(7, dtype=int)[0], rng=3, t_max=40.0)
    np.testing.assert_array_equal(run.informed_times, quiet.informed_times)  # observing changes nothing
    kinds = [type(r) for r in seen]
    assert kinds == [Informed, DecisionRecord] * run.n_decisions + [Informed]
    times = [r.t for r in seen]
    assert times == sorted(times)
    for k, d in enumerate(run.decisions):
        inf, rec = seen[2 * k], seen[2 * k + 1]
        np.testing.assert_array_equal(inf.informed, run.states[k])
        assert rec.t == d.t == run.sample_times[k]
        np.testing.assert_array_equal(rec.omega, d.omega)
        np.testing.assert_array_equal(rec.edges, ctrl.edges)
        assert (rec.status, rec.slack, rec.iterations) == (d.status, d.slack, d.iterations)
        assert from_dict(DecisionRecord, rec.to_dict()) == rec  # JSON round trip
    assert seen[-1].informed.all() and seen[-1].t == run.n_decisions * 1.0


def test_links_listed_with_zero_cap_prepare_the_superset_and_stale_links_are_dropped():
    n = 6
    x = np.eye(n, dtype=bool)[0]
    ctrl = RecedingHorizonController(np.zeros((n, n)), mu=2.0, r=0.3, dt=1.0, predictor="onehop", budget="link")

    def topo(live, soon=()):
        rows, cols, caps = [], [], []
        for (i, j), c in [(e, 1.0) for e in live] + [(e, 0.0) for e in soon]:
            rows += [i, j]
            cols += [j, i]
            caps += [c, c]
        return Topology(n=n, rows=np.array(rows), cols=np.array(cols), omega_max=np.array(caps))

    def pairs(d):
        return {tuple(sorted(e)) for e in d.edges.tolist()}

    d = ctrl.decide(0.0, x, topology=topo([(0, 1), (1, 2)], soon=[(2, 3)]))
    assert ctrl.compiles == 1 and pairs(d) == {(0, 1), (1, 2), (2, 3)}
    d = ctrl.decide(1.0, x, topology=topo([(0, 1), (1, 2), (2, 3)]))  # (2, 3) came as announced
    assert ctrl.compiles == 1 and d.W[3, 2] > 0
    # a live link that was never listed: one recompile, and the superset becomes what is
    # listed now, so (0, 1), no longer listed, is dropped
    d = ctrl.decide(2.0, x, topology=topo([(1, 2), (2, 3), (3, 4)], soon=[(4, 5)]))
    assert ctrl.compiles == 2 and pairs(d) == {(1, 2), (2, 3), (3, 4), (4, 5)}
    assert d.unreachable == (1, 2, 3, 4, 5)  # the source lost its only link
