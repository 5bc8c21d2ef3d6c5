"""The directly assembled QP (default cost) against the cvxpy program (a cost callable).

With ``cost=None`` the controller builds its SCP subproblems in scipy.sparse and calls
Clarabel itself; with a cost callable it goes through the compiled cvxpy program. Both pose
the same strictly convex QP, so their solutions agree to solver tolerance: checked here on
random subproblems (every budget model, capped or not, per-node rows and the network row)
and on whole decisions.
"""

from __future__ import annotations

import itertools

import cvxpy as cp
import numpy as np
import pytest

from rhcast.control import Budget, RecedingHorizonController, Topology
from rhcast.control._program import DirectProgram, Linearization, Program
from rhcast.errors import ConfigError
from tests.control import oracle


def _pattern(rng, n: int, kind: str, p: float = 0.5) -> np.ndarray:
    A = rng.random((n, n)) < p
    np.fill_diagonal(A, False)
    if kind == "link":
        A = np.triu(A, 1)
        A = A | A.T
    return A


def _programs(bud: Budget, constraint: str, parametric: bool):
    kw = dict(predictor="rmc", constraint=constraint, dt=1.0, slack_weight=1e3, jacobian_hops=None)
    cvx = Program(bud, parametric=parametric, cost_fn=cp.sum_squares, solver="CLARABEL", trust_radius=1.0, **kw)
    cvx.compile()
    return DirectProgram(bud, **kw), cvx


@pytest.mark.parametrize("kind, constraint, capped", list(itertools.product(
    ("receiver", "sender", "link"), ("per-node", "network"), (False, True))))
def test_direct_qp_solves_the_cvxpy_subproblem(kind, constraint, capped):
    rng = np.random.default_rng(abs(hash((kind, constraint, capped))) % 2**32)
    checked = 0
    for _ in range(6):
        n = int(rng.integers(3, 8))
        A = _pattern(rng, n, kind)
        if not A.any():
            continue
        bud = Budget.build(A.astype(float), mu=rng.uniform(0.5, 3.0, n), kind=kind)
        direct, cvx = _programs(bud, constraint, parametric=capped)
        use = bud
        if capped:  # random caps, a third of the links not candidates
            caps = rng.uniform(0.1, 2.0, bud.n_edges) * (rng.random(bud.n_edges) > 1 / 3)
            use = bud.capped(caps, omega_min=0.05)
            cvx.set_bounds(use)
        E = bud.n_edges
        center = use.repair(rng.uniform(0.0, 2.0, E))
        rows = np.flatnonzero(rng.random(n) < 0.7) if constraint == "per-node" else np.zeros(1, dtype=np.int64)
        if rows.size == 0:
            continue
        jac = -rng.uniform(0.0, 1.0, (rows.size, E)) * (rng.random((rows.size, E)) < 0.6) * use.active
        # offsets from below (slack never needed) to well above (always needed), and mixed
        offset = rng.uniform(-1.0, 1.0, rows.size) - jac @ center
        lin = Linearization(center=center, rows=rows, jac=jac, offset=offset)
        radius = float(rng.choice([0.05, 0.5, 5.0]))
        w_direct, status_d = direct.solve_linearized(use, lin, radius)
        w_cvx, status_c = cvx.solve_linearized(use, lin, radius)
        assert w_direct is not None and w_cvx is not None, (status_d, status_c)

        def objective(w):
            return float(w @ w + 1e3 * np.maximum(lin.value(w), 0.0).sum())

        # interior-point tolerance is relative to the objective (slack terms weigh 1e3): equal
        # optima, and rates equal to about the square root of that tolerance
        f_d, f_c = objective(w_direct), objective(w_cvx)
        assert f_d == pytest.approx(f_c, rel=1e-6, abs=1e-6)
        np.testing.assert_allclose(w_direct, w_cvx, atol=2e-3)
        # both solutions are points of U inside the trust region
        for w in (w_direct, w_cvx):
            assert use.violation(w) <= 1e-8
            assert np.max(np.abs(w - center)) <= radius + 1e-7
        checked += 1
    assert checked >= 3


@pytest.mark.parametrize("kind, constraint", list(itertools.product(("receiver", "sender", "link"),
                                                                    ("per-node", "network"))))
def test_default_cost_and_cvxpy_cost_take_the_same_decisions(kind, constraint):
    # the exact predictor: q is smooth, so SCP with exact Jacobians run to convergence ends at
    # the KKT point near the common start (rmc's min/max kinks can leave two symmetric local
    # optima, and the paths may pick different ones; its subproblems are covered above)
    predictor = "exact"
    rng = np.random.default_rng([len(predictor), len(kind), len(constraint)])
    for _ in range(2):
        n = 6
        A = _pattern(rng, n, kind, p=0.6)
        ring = np.roll(np.eye(n, dtype=bool), 1, axis=0)
        A = A | ring | ring.T
        np.fill_diagonal(A, False)
        A = A.astype(float)
        r = float(rng.uniform(0.1, 1.5))
        # run to convergence with exact Jacobians: stopped early, or with Broyden slopes (which
        # depend on the path), solver-tolerance differences can end the two runs at different
        # points of a flat descent
        kw = dict(mu=2.0, r=r, dt=1.0, predictor=predictor, budget=kind, constraint=constraint, max_iter=80,
                  rel_stop=1e-10, tol=1e-10, jacobian_updates="exact")
        direct = RecedingHorizonController(A, **kw)
        cvx = RecedingHorizonController(A, cost=cp.sum_squares, **kw)
        x = np.eye(n, dtype=bool)[int(rng.integers(n))]
        for k in range(2):
            d, e = direct.decide(float(k), x), cvx.decide(float(k), x)
            assert d.status == e.status
            merit_d, merit_e = d.cost + 1e3 * d.slack, e.cost + 1e3 * e.slack
            assert merit_d == pytest.approx(merit_e, rel=1e-3)
            if d.status == "optimal" and d.message.startswith("converged") and e.message.startswith("converged"):
                # (an infeasible step can crawl for hundreds of iterations on the flat l1 merit,
                # whose minimisers need not be unique there)
                np.testing.assert_allclose(d.omega, e.omega, atol=1e-3)
                assert d.cost == pytest.approx(e.cost, rel=1e-5, abs=1e-8)
            oracle.check_decision(d, x, A=A, mu=2.0, r=r, dt=1.0, omega_min=0.0, predictor=predictor, kind=kind,
                                  constraint=constraint, feas_tol=direct.feas_tol)
            x = x | (A[:, x].any(axis=1) & (rng.random(n) < 0.5))


def test_default_cost_on_a_topology_never_compiles():
    n = 8
    rng = np.random.default_rng(4)
    ctrl = RecedingHorizonController(np.zeros((n, n)), mu=2.0, r=0.3, dt=1.0, predictor="rmc", budget="link")
    x = np.eye(n, dtype=bool)[0]
    for k in range(4):
        P = _pattern(rng, n, "link", p=0.45)
        caps = rng.uniform(0.2, 2.0, (n, n))
        rows, cols = np.nonzero(P)
        d = ctrl.decide(float(k), x, topology=Topology(n=n, rows=rows, cols=cols, omega_max=caps[rows, cols]))
        C = np.zeros((n, n))
        C[rows, cols] = caps[rows, cols]
        oracle.check_decision(d, x, A=P.astype(float), mu=2.0, r=0.3, dt=1.0, omega_min=0.0, predictor="rmc",
                              kind="link", constraint="per-node", feas_tol=ctrl.feas_tol, caps=C)
        assert set(d.timings) <= {"predict", "jacobian", "solve", "compile"} and "compile" not in d.timings
        x = x | (rng.random(n) < 0.3)
    assert ctrl.compiles == 0


@pytest.mark.parametrize("predictor", ["exact", "rmc"])
def test_jacobian_columns_skipped_for_unreached_senders_are_zero(predictor):
    # edges whose sender cannot be informed within the horizon (no path of positive rates
    # from the informed set) are left out of the predictor call: their columns are exactly 0
    from rhcast.control.predictors import PREDICTORS

    n = 7
    A = np.zeros((n, n))
    for i, j in [(0, 1), (1, 2), (2, 3), (4, 5), (5, 6), (3, 4)]:
        A[i, j] = A[j, i] = 1.0
    bud = Budget.build(A, mu=2.0)
    prog = DirectProgram(bud, predictor=predictor, constraint="per-node", dt=1.0, slack_weight=1e3,
                         jacobian_hops=None)
    omega = bud.even_split()
    omega[(bud.rows == 4) & (bud.cols == 3)] = 0.0  # 3 -> 4 off: nodes 4, 5, 6 cannot be reached
    x = np.eye(n, dtype=bool)[0]
    q, J = prog.predict(bud, omega, x)
    q_ref, J_ref = PREDICTORS[predictor](bud.to_matrix(omega), x, 1.0, bud.rows, bud.cols)
    np.testing.assert_array_equal(q, q_ref)
    np.testing.assert_allclose(J, J_ref, atol=1e-15)
    assert np.any(J_ref[:, (bud.rows == 4) & (bud.cols == 3)] != 0.0)  # the off link itself counts


@pytest.mark.parametrize("predictor", ["exact", "rmc"])
def test_exact_jacobian_updates_meet_the_oracle(predictor):
    rng = np.random.default_rng(9)
    A = _pattern(rng, 6, "receiver", p=0.5)
    ring = np.roll(np.eye(6, dtype=bool), 1, axis=0)
    A = (A | ring).astype(float)
    np.fill_diagonal(A, 0.0)
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.4, dt=1.0, predictor=predictor, jacobian_updates="exact")
    x = np.eye(6, dtype=bool)[0]
    for k in range(3):
        d = ctrl.decide(float(k), x)
        oracle.check_decision(d, x, A=A, mu=2.0, r=0.4, dt=1.0, omega_min=0.0, predictor=predictor,
                              kind="receiver", constraint="per-node", feas_tol=ctrl.feas_tol)
        x = x | (A[:, x].any(axis=1) & (rng.random(6) < 0.6))
    with pytest.raises(ConfigError, match="jacobian_updates must be one of broyden, exact; got 'newton'"):
        RecedingHorizonController(A, mu=2.0, r=0.4, dt=1.0, jacobian_updates="newton")


def test_a_step_repeated_from_its_converged_point_is_what_scp_would_return():
    # a step that SCP ended at its first solve ("converged") is remembered; the same state
    # from the same warm start returns it again, equal to a recomputation from scratch
    rng = np.random.default_rng(2)
    A = _pattern(rng, 7, "receiver", p=0.5)
    ring = np.roll(np.eye(7, dtype=bool), 1, axis=0)
    A = (A | ring).astype(float)
    np.fill_diagonal(A, 0.0)
    ctrl = RecedingHorizonController(A, mu=2.0, r=0.2, dt=1.0, predictor="rmc")
    x = np.eye(7, dtype=bool)[0]
    first = ctrl.decide(0.0, x)
    second = ctrl.decide(1.0, x)  # warm start = first.omega
    third = ctrl.decide(2.0, x)
    assert third.message == "converged" and third.iterations == 1
    fresh = RecedingHorizonController(A, mu=2.0, r=0.2, dt=1.0, predictor="rmc")
    fresh._fixed.last_omega = second.omega.copy()
    again = fresh.decide(2.0, x)
    np.testing.assert_array_equal(third.omega, again.omega)
    np.testing.assert_array_equal(third.q, again.q)
    assert (third.status, third.iterations, third.message, third.t) == (again.status, again.iterations,
                                                                        again.message, 2.0)
    assert third.omega is not second.omega and first.t == 0.0
