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

from rhcast.control import STATUSES, RecedingHorizonController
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


def check_decision(d, x, *, A, mu, r, dt, omega_min, predictor, kind, constraint, feas_tol) -> None:
    """Assert every property of one decision taken at state ``x`` (independent of the controller)."""
    assert d.status in STATUSES
    for arr in (d.W, d.omega, d.q, d.target):
        assert np.all(np.isfinite(arr))
    b = oracle.targets(x, r, dt, constraint)
    np.testing.assert_allclose(d.target, b, rtol=1e-12, atol=0.0, err_msg="target is not (1 - x) e^{-r dt}")
    oracle.assert_in_budget(d.W, A, kind=kind, mu=mu, omega_min=omega_min)
    if x.all():
        assert d.status == "optimal" and d.slack == 0.0
        return
    q_exact = oracle.exact_q(d.W, x, dt)
    q_pred = oracle.predictor_q(predictor, d.W, x, dt)
    viol_exact = oracle.violation(q_exact, b, constraint)
    viol_pred = oracle.violation(q_pred, b, constraint)
    np.testing.assert_allclose(d.q, q_pred, atol=oracle.Q_TOL, err_msg="reported q is not the predictor's q")
    # rmc and onehop bound the exact q from above (rmc up to its RK4 error)
    bound_tol = {"exact": 0.0, "rmc": oracle.RMC_TOL, "onehop": oracle.Q_TOL}[predictor]
    if predictor != "exact":
        assert np.all(q_exact <= q_pred + bound_tol)
        assert np.all(q_exact <= d.q + bound_tol)
    if d.status == "optimal":
        assert viol_pred <= feas_tol + oracle.Q_TOL, f"optimal with predictor violation {viol_pred:.3g}"
        # each node's exact q may exceed the predictor's by bound_tol
        exact_tol = oracle.Q_TOL + x.size * bound_tol
        assert viol_exact <= feas_tol + exact_tol, f"optimal with exact-chain violation {viol_exact:.3g}"
    if d.status == "relaxed":
        assert viol_pred > feas_tol - oracle.Q_TOL, f"relaxed without violation ({viol_pred:.3g})"
    assert d.slack == pytest.approx(viol_pred, abs=oracle.Q_TOL)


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
            check_decision(d, x, A=A, mu=mu, r=r, dt=dt, omega_min=omega_min, predictor=predictor, kind=kind,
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
    # decision met on the way is judged by check_decision.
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
            check_decision(d, x, A=A, mu=mu, r=r, dt=dt, omega_min=omega_min, predictor=predictor, kind=kind,
                           constraint=constraint, feas_tol=ctrl.feas_tol)
            if d.status == "optimal":
                lo = np.log(r)
            else:
                hi = np.log(r)

    run()
