"""The controller's error contract: bad input raises a named error that reports the values;
weights are dropped with a warning; a disconnected graph is reported, not an exception."""

from __future__ import annotations

import warnings

import networkx as nx
import numpy as np
import pytest

from rhcast.control import Budget, OpenLoop, RecedingHorizonController, Topology, run_network
from rhcast.errors import ConfigError, InputError, PatternWarning

PATH4 = np.array([[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0]], dtype=float)


def _policies():
    return [RecedingHorizonController(PATH4, mu=1.0, r=0.3, dt=1.0, predictor="onehop"),
            OpenLoop(PATH4, mu=1.0)]


@pytest.mark.parametrize("policy", _policies(), ids=["controller", "open-loop"])
@pytest.mark.parametrize("x, match", [
    ([0, 0, 0, 0], r"x must have at least one informed node .*got all zeros"),
    ([1, 2, 0, 0.5], r"x must hold only 0 and 1 .*got x\[1\] = 2, x\[3\] = 0\.5"),
    ([1, np.nan, 0, 0], r"x must hold only 0 and 1 .*got x\[1\] = nan"),
    ([1, 0], r"x must be a 0/1 vector of length n = 4 .*got shape \(2,\): \[1, 0\]"),
    ("1000", r"x must be a 0/1 vector of length n = 4"),
    ([["a"], ["b"], ["c"], ["d"]], r"x must be a 0/1 vector of length n = 4 .*got shape \(4, 1\)"),
])
def test_bad_state_is_named_with_its_values(policy, x, match):
    with pytest.raises(InputError, match=match):
        policy.decide(0.0, x)


@pytest.mark.parametrize("policy", _policies(), ids=["controller", "open-loop"])
@pytest.mark.parametrize("t, shown", [(np.nan, "nan"), (np.inf, "inf"), (-np.inf, "-inf"), (-1.0, "-1.0"),
                                      ("soon", "'soon'")])
def test_bad_time_is_named_with_its_value(policy, t, shown):
    with pytest.raises(InputError, match=rf"t must be a finite sample time >= 0 .*got {shown}"):
        policy.decide(t, [1, 0, 0, 0])


@pytest.mark.parametrize("make", [lambda A: nx.from_numpy_array(A), lambda A: nx.DiGraph(nx.from_numpy_array(A))],
                         ids=["Graph", "DiGraph"])
def test_networkx_graph_is_refused_with_the_conversion_named(make):
    with pytest.raises(ConfigError, match=r"got a networkx .*Graph\. Convert it with nx\.to_numpy_array\(G\)"):
        RecedingHorizonController(make(PATH4), mu=1.0, r=0.3, dt=1.0)
    with pytest.raises(ConfigError, match=r"nx\.to_numpy_array\(G\)\.T"):
        OpenLoop(make(PATH4), mu=1.0)


@pytest.mark.parametrize("adjacency, kwargs, match", [
    (PATH4 - 3 * np.eye(4)[::-1], {}, r"adjacency must hold finite, non-negative entries .*adjacency\[0, 3\] = -3, "
                                     r"adjacency\[1, 2\] = -2"),
    (np.where(np.eye(4, dtype=bool)[::-1], np.nan, PATH4), {}, r"adjacency\[0, 3\] = nan, adjacency\[1, 2\] = nan"),
    (np.array([["a", "b"], ["c", "d"]]), {}, r"adjacency must be an n x n numeric matrix; got dtype <U1"),
    (np.ones((2, 3)), {}, r"adjacency must be a square n x n matrix; got shape \(2, 3\)"),
    (PATH4, {"mu": [1.0, -2.0, 0.0, np.inf]}, r"mu must be finite and > 0 for every node; got mu\[1\] = -2, "
                                              r"mu\[2\] = 0, mu\[3\] = inf"),
    (PATH4, {"mu": "lots"}, r"mu must be a number > 0 or a length-n vector of them; got 'lots'"),
])
def test_bad_adjacency_and_budget_report_the_values(adjacency, kwargs, match):
    args = {"mu": 1.0} | kwargs
    with pytest.raises(ConfigError, match=match):
        Budget.build(adjacency, **args)


def test_weights_are_a_pattern_warned_once_and_self_loops_ignored():
    weighted = PATH4 * np.array([0.5, 1.0, 2.0, 1.0])[None, :]  # columns 0 and 2 hold weights
    with pytest.warns(PatternWarning, match=r"adjacency is a link pattern: .*adjacency\[1, 0\] = 0\.5") as rec:
        ctrl = RecedingHorizonController(weighted, mu=1.0, r=0.3, dt=1.0, predictor="exact")
    assert len(rec) == 1  # one warning for all dropped weights
    plain = RecedingHorizonController(PATH4, mu=1.0, r=0.3, dt=1.0, predictor="exact")
    np.testing.assert_array_equal(ctrl.edges, plain.edges)
    x = np.array([0, 1, 0, 0])
    np.testing.assert_array_equal(ctrl.decide(0.0, x).omega, plain.decide(0.0, x).omega)
    # self-loops (any value) are ignored without a warning; 0/1 patterns warn nothing
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        looped = RecedingHorizonController(PATH4 + 7 * np.eye(4), mu=1.0, r=0.3, dt=1.0, predictor="exact")
        OpenLoop(PATH4.astype(bool), mu=1.0)
    np.testing.assert_array_equal(looped.edges, plain.edges)
    with pytest.warns(PatternWarning):
        Topology.from_adjacency(weighted)


@pytest.mark.parametrize("predictor", ["exact", "rmc", "onehop"])
def test_disconnected_graph_is_reported_per_step_and_in_the_run(predictor):
    # 0 - 1 - 2 connected, 3 - 4 a separate component: 3 and 4 can never be informed
    A = np.zeros((5, 5))
    for i, j in [(0, 1), (1, 2), (3, 4)]:
        A[i, j] = A[j, i] = 1
    ctrl = RecedingHorizonController(A, mu=1.0, r=0.3, dt=1.0, predictor=predictor)
    d = ctrl.decide(0.0, [1, 0, 0, 0, 0])
    assert d.unreachable == (3, 4)
    assert d.status == "relaxed"  # q_3 = q_4 = 1 exceed their targets
    # the reachable part is still served: node 1 (one hop from the source) meets its target
    assert d.q[1] <= np.exp(-0.3) + 1e-7
    run = run_network(ctrl, [1, 0, 0, 0, 0], rng=0, t_max=20.0)
    assert run.status == "t_max"
    assert run.unreachable == (3, 4)
    assert np.all(np.isfinite(run.informed_times[:3])) and np.all(np.isinf(run.informed_times[3:]))
    assert all(dd.unreachable == (3, 4) for dd in run.decisions)
    ol = run_network(OpenLoop(A, mu=1.0), [1, 0, 0, 0, 0], rng=0, t_max=20.0)
    assert ol.unreachable == (3, 4)
    # a connected graph reports nothing
    full = run_network(RecedingHorizonController(PATH4, mu=1.0, r=0.3, dt=1.0, predictor=predictor), [1, 0, 0, 0],
                       rng=0, t_max=40.0)
    assert full.status == "complete" and full.unreachable == ()
    assert all(dd.unreachable == () for dd in full.decisions)


def test_run_network_accepts_a_plain_rate_callable_and_reports_unreachable_from_its_pattern():
    W = np.zeros((3, 3))
    W[1, 0] = 1.0
    run = run_network(lambda t, x: W, [1, 0, 0], rng=0, t_max=10.0, dt=1.0)
    assert run.unreachable == (2,)
    with pytest.raises(InputError, match="policy must have decide"):
        run_network(42, [1, 0, 0], rng=0, t_max=1.0, dt=1.0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(rows=[0, 1], cols=[1, 1], omega_max=[1.0, 1.0]), r"self-loops .*rows\[1\] = 1"),
    (dict(rows=[0, 1], cols=[1, 0], omega_max=[1.0, -0.5]), r"omega_max must be finite and >= 0 .*omega_max\[1\] = -0\.5"),
    (dict(rows=[0, 1], cols=[1, 0], omega_max=[np.nan, 1.0]), r"omega_max\[0\] = nan"),
    (dict(rows=[0, 5], cols=[1, 0], omega_max=[1.0, 1.0]), r"node indices in \[0, 3\); got values in \[0, 5\]"),
    (dict(rows=[0], cols=[1, 0], omega_max=[1.0]), r"same length; got 1, 2 and 1"),
])
def test_bad_topology_reports_the_values(kwargs, match):
    with pytest.raises(InputError, match=match):
        Topology(n=3, **kwargs)
