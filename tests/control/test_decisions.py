"""Every decision judged against independent definitions (hypothesis, derandomized).

For random small graphs, budgets, decay rates and informed states, and every predictor x
budget x constraint combination, each decision is checked against targets computed here
from ``x``, ``r`` and ``dt``, the exact chain run on the returned ``W`` from ``x`` over
``dt``, the predictor's ``q`` recomputed from its definition, and the budget set U
recomputed from the adjacency (see ``tests/control/oracle.py``). A controller that
inflates its targets or calls a step with slack ``optimal`` fails here.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from rhcast.control import RecedingHorizonController
from tests.control import oracle

COMBOS = list(itertools.product(("exact", "rmc", "onehop"), ("receiver", "sender", "link"),
                                ("per-node", "network")))
#: ``rmc`` steps cost ~0.1 s (a Python RK4 Jacobian per iterate); fewer examples keep the
#: file near 20 s while still covering every combination.
EXAMPLES = {"exact": 8, "rmc": 3, "onehop": 8}


@st.composite
def problems(draw, kind: str):
    """A random graph (directed unless ``link``), budgets, ``r``, ``dt``, ``omega_min`` and states."""
    n = draw(st.integers(3, 6))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    p = draw(st.floats(0.25, 0.9))
    A = rng.random((n, n)) < p
    np.fill_diagonal(A, False)
    if kind == "link":
        A = np.triu(A, 1)
        A = A | A.T
    mu = draw(st.sampled_from(["scalar", "vector"]))
    mu = float(rng.uniform(0.5, 3.0)) if mu == "scalar" else rng.uniform(0.5, 3.0, size=n)
    # r spans easy steps (constraint slack at the even split), binding ones and infeasible ones
    r = draw(st.floats(0.05, 2.0))
    dt = draw(st.sampled_from([0.5, 1.0]))
    deg = oracle.budget_rows(A.astype(float), kind)
    mu_v = np.broadcast_to(mu, (n,))
    room = np.min(mu_v[deg > 0] / deg[deg > 0]) if np.any(deg > 0) else 1.0
    omega_min = draw(st.sampled_from([0.0, 0.0, 0.3])) * room
    states = []
    for _ in range(draw(st.integers(2, 3))):
        x = rng.random(n) < draw(st.floats(0.0, 0.7))
        x[rng.integers(n)] = True
        states.append(x)
    return A.astype(float), mu, r, dt, omega_min, states


@pytest.mark.parametrize("predictor, kind, constraint", COMBOS)
def test_every_decision_meets_independent_targets_budgets_and_statuses(predictor, kind, constraint):
    # no shrink phase: every example builds and solves a controller, and shrinking a failure
    # would take minutes; the failing example is reported as drawn
    @settings(derandomize=True, max_examples=EXAMPLES[predictor], deadline=None, database=None,
              phases=(Phase.explicit, Phase.generate),
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(problems(kind))
    def run(problem):
        A, mu, r, dt, omega_min, states = problem
        ctrl = RecedingHorizonController(A, mu=mu, r=r, dt=dt, budget=kind, predictor=predictor,
                                         constraint=constraint, omega_min=omega_min)
        for k, x in enumerate(states):  # warm starts carry over, as in a run
            d = ctrl.decide(float(k) * dt, x.astype(int))
            oracle.check_decision(d, x, A=A, mu=mu, r=r, dt=dt, omega_min=omega_min, predictor=predictor, kind=kind,
                           constraint=constraint, feas_tol=ctrl.feas_tol)

    run()


@pytest.mark.parametrize("predictor", ["exact", "rmc", "onehop"])
@pytest.mark.parametrize("r, status", [(0.9, "optimal"), (0.99, "optimal"), (1.003, "relaxed"), (1.05, "relaxed")])
def test_single_link_status_and_slack_match_the_closed_form(predictor, r, status):
    # 0 -> 1 with receiver budget mu = 1: node 1's only rate is mu, so q_1 = e^{-mu dt} under
    # every predictor and the constraint e^{-mu dt} <= e^{-r dt} holds iff r <= mu. Just past
    # r = mu the step is infeasible by e^{-mu dt} - e^{-r dt} (0.0011 at r = 1.003): small
    # slack must not be called optimal.
    A = np.array([[0.0, 0.0], [1.0, 0.0]])
    ctrl = RecedingHorizonController(A, mu=1.0, r=r, dt=1.0, predictor=predictor)
    d = ctrl.decide(0.0, [1, 0])
    np.testing.assert_allclose(d.target, [0.0, np.exp(-r)], rtol=1e-14)
    assert d.status == status
    assert d.W[1, 0] == pytest.approx(1.0, abs=1e-12)
    assert d.slack == pytest.approx(max(np.exp(-1.0) - np.exp(-r), 0.0), abs=oracle.RMC_TOL)


@st.composite
def reachable_problems(draw, kind: str):
    """As :func:`problems`, plus a ring through every node so each one can be reached."""
    A, mu, _, dt, omega_min, states = draw(problems(kind))
    n = A.shape[0]
    ring = np.roll(np.eye(n), 1, axis=0)  # i -> i + 1
    A = np.maximum(A, np.maximum(ring, ring.T) if kind == "link" else ring)
    np.fill_diagonal(A, 0.0)
    deg = oracle.budget_rows(A, kind)
    omega_min = min(omega_min, float(np.min(np.broadcast_to(mu, (n,)) / deg)))
    return A, mu, dt, omega_min, states[0]


@pytest.mark.parametrize("predictor, kind, constraint", COMBOS)
def test_decisions_at_the_edge_of_feasibility(predictor, kind, constraint):
    # Bisect (in log r) for the decay rate where the step turns from optimal to relaxed: just
    # past it the slack is tiny, the case where a loose optimality test would pass. Every
    # decision met on the way is judged by oracle.check_decision.
    @settings(derandomize=True, max_examples=1 if predictor == "rmc" else 2, deadline=None, database=None,
              phases=(Phase.explicit, Phase.generate),
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(reachable_problems(kind))
    def run(problem):
        A, mu, dt, omega_min, x = problem
        if x.all():
            return
        lo, hi = np.log(0.01), np.log(30.0)
        for _ in range(9):
            r = float(np.exp(0.5 * (lo + hi)))
            ctrl = RecedingHorizonController(A, mu=mu, r=r, dt=dt, budget=kind, predictor=predictor,
                                             constraint=constraint, omega_min=omega_min)
            d = ctrl.decide(0.0, x.astype(int))
            oracle.check_decision(d, x, A=A, mu=mu, r=r, dt=dt, omega_min=omega_min, predictor=predictor, kind=kind,
                           constraint=constraint, feas_tol=ctrl.feas_tol)
            if d.status == "optimal":
                lo = np.log(r)
            else:
                hi = np.log(r)

    run()
