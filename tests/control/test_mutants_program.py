"""The cvxpy program (a user ``cost``, and ``onehop``) against optima solved independently.

Mutation testing (docs/testing.md) found parts of :class:`rhcast.control._program.Program`
that only the comparison with the direct QP touched. Here a decision taken through the cvxpy
program is judged by a definition written out in the test: the ``onehop`` step under the
receiver budget solved by hand for a weighted quadratic cost (its rows decouple), the
same step on a topology (per-edge caps, parametric bounds), and the reported cost at the
returned rates.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from rhcast.control import RecedingHorizonController, Topology
from tests.control import oracle

#: 0 - 1 - 2 - 3 - 4 path plus the chord 0 - 2 (undirected)
A5 = np.zeros((5, 5))
for _i, _j in [(0, 1), (1, 2), (2, 3), (3, 4), (0, 2)]:
    A5[_i, _j] = A5[_j, _i] = 1.0
MU, DT = 2.0, 1.0


def _weights(edges: np.ndarray) -> np.ndarray:
    """A price per edge ``j -> i`` that differs between edges: ``1 + (i + 2 j) / 4``."""
    return 1.0 + (edges[:, 0] + 2.0 * edges[:, 1]) / 4.0


def _row_optimum(c: np.ndarray, total: float, cap: np.ndarray | None = None) -> np.ndarray:
    """``argmin sum c_e w_e^2`` over ``sum w = total``, ``0 <= w <= cap``: ``w_e = lam / (2 c_e)``
    clipped at the caps, the level ``lam`` found by bisection (water-filling)."""
    cap = np.full(c.size, np.inf) if cap is None else cap
    lo, hi = 0.0, 2.0 * c.max() * (total + 1.0)
    for _ in range(200):
        lam = 0.5 * (lo + hi)
        if np.minimum(lam / (2 * c), cap).sum() < total:
            lo = lam
        else:
            hi = lam
    return np.minimum(0.5 * (lo + hi) / (2 * c), cap)


def onehop_weighted_optimum(A, x, mu, r, C, caps=None):
    """The per-node ``onehop`` step with cost ``sum C_ij W_ij^2`` under the receiver budget.

    ``exp(-dt s_i) <= e^{-r dt}`` is ``s_i >= r`` for the informed in-rate ``s_i``, so each row
    is a separate problem: the unconstrained row optimum if it already has ``s_i >= r``, and
    otherwise (the constraint binds) the informed in-edges share exactly ``r`` and the others
    ``row total - r``, each group at its own water level (KKT of a separable quadratic).
    ``caps``: per-edge upper bounds (``(n, n)``); the row total is then ``min(mu, sum caps)``.
    """
    n = A.shape[0]
    W = np.zeros((n, n))
    for i in range(n):
        nbrs = np.flatnonzero(A[i] if caps is None else (A[i] > 0) & (caps[i] > 0))
        if nbrs.size == 0:
            continue
        cap = None if caps is None else caps[i, nbrs]
        total = mu if caps is None else min(mu, float(cap.sum()))
        W[i, nbrs] = _row_optimum(C[i, nbrs], total, cap)
        inf = x[nbrs]
        if x[i] or not inf.any() or W[i, nbrs[inf]].sum() >= r:
            continue
        W[i, nbrs[inf]] = _row_optimum(C[i, nbrs[inf]], r, None if cap is None else cap[inf])
        W[i, nbrs[~inf]] = _row_optimum(C[i, nbrs[~inf]], total - r, None if cap is None else cap[~inf])
    return W


def _weighted(A):
    edges = RecedingHorizonController(A, mu=MU, r=0.3, dt=DT, predictor="onehop").edges
    c = _weights(edges)
    C = np.zeros(A.shape)
    C[edges[:, 0], edges[:, 1]] = c
    return c, C


@pytest.mark.parametrize("informed", [(0,), (0, 3)])
@pytest.mark.parametrize("r", [0.4, 1.2])
def test_onehop_step_with_a_weighted_cost_is_the_hand_solved_optimum(informed, r):
    c, C = _weighted(A5)
    ctrl = RecedingHorizonController(A5, mu=MU, r=r, dt=DT, predictor="onehop",
                                     cost=lambda w: cp.sum(cp.multiply(c, cp.square(w))))
    x = np.zeros(5, dtype=bool)
    x[list(informed)] = True
    d = ctrl.decide(0.0, x)
    W = onehop_weighted_optimum(A5, x, MU, r, C)
    np.testing.assert_allclose(d.W, W, atol=1e-5)
    assert d.cost == pytest.approx(float((C * d.W ** 2).sum()), rel=1e-12)  # the cost at the rates
    assert d.iterations == 1 and ctrl.compiles == 1
    oracle.check_decision(d, x, A=A5, mu=MU, r=r, dt=DT, omega_min=0.0, predictor="onehop", kind="receiver",
                          constraint="per-node", feas_tol=ctrl.feas_tol)


def _topology(n, links, caps):
    rows = [i for i, j in links] + [j for i, j in links]
    cols = [j for i, j in links] + [i for i, j in links]
    return Topology(n=n, rows=np.array(rows), cols=np.array(cols), omega_max=np.array(list(caps) * 2, float))


@pytest.mark.parametrize("cost", ["weighted", "default"])
def test_onehop_step_on_a_topology_meets_its_caps_at_the_hand_solved_optimum(cost):
    """The parametric program: caps and budget rows change from step to step without a
    recompile, and every step is the optimum of its own capped problem."""
    links = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 2)]
    kwargs = dict(mu=MU, r=0.9, dt=DT, predictor="onehop", superset=np.ones((5, 5)))
    if cost == "weighted":
        # on a topology omega is ordered as the superset, whatever its length: price by index
        kwargs["cost"] = lambda w: cp.sum(cp.multiply(1.0 + np.arange(w.shape[0]) % 3, cp.square(w)))
    ctrl = RecedingHorizonController(A5, **kwargs)
    sup = ctrl.superset_edges
    C = np.zeros((5, 5))
    C[sup[:, 0], sup[:, 1]] = (1.0 + np.arange(len(sup)) % 3) if cost == "weighted" else 1.0
    # every uninformed node has an informed candidate in-link able to carry r (no slack)
    x = np.array([1, 0, 0, 1, 0], dtype=bool)
    for k, cap_values in enumerate([(1.5, 0.8, 1.0, 1.0, 0.6), (1.0, 2.0, 0.4, 1.2, 0.7)]):
        T = _topology(5, links, cap_values)
        caps = np.zeros((5, 5))
        caps[T.rows, T.cols] = T.omega_max
        d = ctrl.decide(float(k), x, topology=T)
        W = onehop_weighted_optimum(A5, x, MU, 0.9, C, caps=caps)
        # an interior-point method stops ~1e-4 short of an active cap (here W[1, 2] = 0.8)
        np.testing.assert_allclose(d.W, W, atol=1e-3)
        assert np.all(d.W <= caps + 1e-9)
        assert d.cost == pytest.approx(float((C * d.W ** 2).sum()), rel=1e-9)
        oracle.check_decision(d, x, A=A5, mu=MU, r=0.9, dt=DT, omega_min=0.0, predictor="onehop",
                              kind="receiver", constraint="per-node", feas_tol=ctrl.feas_tol, caps=caps)
    assert ctrl.compiles == 2  # the fixed graph's, then the superset's once


@pytest.mark.parametrize("predictor", ["exact", "rmc"])
def test_scp_with_a_user_cost_reports_that_cost_and_lowers_it_below_the_warm_start(predictor):
    """SCP through the cvxpy program: a valid decision whose reported cost is the user's cost
    at the returned rates; when the even split already meets the constraint no step can pay
    more than it."""
    c, C = _weighted(A5)
    ctrl = RecedingHorizonController(A5, mu=MU, r=0.05, dt=DT, predictor=predictor,
                                     cost=lambda w: cp.sum(cp.multiply(c, cp.square(w))))
    x = np.array([1, 0, 0, 0, 0], dtype=bool)
    even = ctrl.budget.to_matrix(ctrl.budget.even_split())
    b = oracle.targets(x, 0.05, DT, "per-node")
    assert oracle.violation(oracle.exact_q(even, x, DT), b, "per-node") == 0.0  # the premise
    d = ctrl.decide(0.0, x)
    assert d.status == "optimal"
    assert d.cost == pytest.approx(float((C * d.W ** 2).sum()), rel=1e-12)
    # the unconstrained optimum of each row (water-filling) is feasible here, and it is the step
    W = onehop_weighted_optimum(A5, np.ones(5, dtype=bool), MU, 0.0, C)
    assert d.cost <= float((C * even ** 2).sum())
    np.testing.assert_allclose(d.W, W, atol=1e-4)
    oracle.check_decision(d, x, A=A5, mu=MU, r=0.05, dt=DT, omega_min=0.0, predictor=predictor, kind="receiver",
                          constraint="per-node", feas_tol=ctrl.feas_tol)


@pytest.mark.parametrize("n, blocks", [(8, 2), (14, 5)])
def test_a_long_parametric_pattern_is_compiled_in_blocks_that_pose_the_same_subproblem(n, blocks):
    """A superset whose Jacobian pattern exceeds one block (256 entries) is compiled as a sum of
    blocks; the subproblem must stay the one the direct QP solves (itself checked against its
    definition in test_mutants_qp.py): two blocks, and five with a partial last one. Every
    pattern entry is non-zero and every row near its bound, so each entry shapes the optimum."""
    from rhcast.control import Budget
    from rhcast.control._program import DirectProgram, Linearization, Program

    rng = np.random.default_rng(n)
    A = (rng.random((n, n)) < 0.28) if n > 8 else np.ones((n, n), dtype=bool)
    np.fill_diagonal(A, False)
    ring = np.roll(np.eye(n, dtype=bool), 1, axis=0)
    A = A | ring | ring.T
    bud = Budget.build(A.astype(float), mu=rng.uniform(1.0, 2.0, n))
    kw = dict(predictor="rmc", constraint="per-node", dt=1.0, slack_weight=30.0, jacobian_hops=None)
    cvx = Program(bud, parametric=True, cost_fn=cp.sum_squares, solver="CLARABEL", trust_radius=1.0, **kw)
    cvx.compile()
    P = cvx.pat_rows.size
    assert (blocks - 1) * 256 < P <= blocks * 256
    direct = DirectProgram(bud, **kw)
    for trial in range(3):
        use = bud.capped(rng.uniform(0.3, 2.0, bud.n_edges), omega_min=0.0)
        cvx.set_bounds(use)
        center = use.repair(rng.uniform(0.0, 1.5, bud.n_edges))
        rows = np.arange(n)
        jac = -rng.uniform(0.2, 1.0, (n, bud.n_edges))
        offset = rng.uniform(-0.05, 0.05, n) - jac @ center
        lin = Linearization(center=center, rows=rows, jac=jac, offset=offset)
        w_d, _ = direct.solve_linearized(use, lin, 0.5)
        w_c, _ = cvx.solve_linearized(use, lin, 0.5)

        def objective(w):
            return float(w @ w + 30.0 * np.maximum(lin.value(w), 0.0).sum())

        assert objective(w_c) == pytest.approx(objective(w_d), rel=1e-6, abs=1e-6)
        np.testing.assert_allclose(w_c, w_d, atol=2e-3)


def test_the_cost_of_no_edges_is_zero_and_of_one_edge_its_square():
    empty = RecedingHorizonController(np.zeros((3, 3)), mu=MU, r=0.3, dt=DT, cost=cp.sum_squares)
    d = empty.decide(0.0, np.array([1, 0, 0], dtype=bool))
    assert d.message == "no edges" and d.cost == 0.0 and d.omega.size == 0
    one = np.zeros((2, 2))
    one[1, 0] = 1.0  # 0 -> 1 only: the receiver budget puts all of mu on it
    ctrl = RecedingHorizonController(one, mu=1.5, r=0.3, dt=DT, cost=lambda w: 2.0 * cp.sum_squares(w))
    d = ctrl.decide(0.0, np.array([1, 0], dtype=bool))
    np.testing.assert_allclose(d.omega, [1.5])
    assert d.cost == pytest.approx(2.0 * 1.5 ** 2, rel=1e-12)


@pytest.mark.parametrize("hops", [1, 2])
def test_a_truncated_jacobian_pattern_poses_the_same_steps_in_the_cvxpy_program(hops):
    """``jacobian_hops`` keeps only the entries within ``hops - 1`` hops in the compiled
    pattern: the cvxpy program then takes the steps of the direct QP with the same pattern
    (the same subproblems), and they are valid decisions."""
    kw = dict(mu=MU, r=0.3, dt=DT, predictor="exact", jacobian_hops=hops, jacobian_updates="exact",
              max_iter=40, tol=1e-10, rel_stop=1e-10)
    cvx, direct = RecedingHorizonController(A5, cost=cp.sum_squares, **kw), RecedingHorizonController(A5, **kw)
    x = np.array([1, 0, 0, 0, 0], dtype=bool)
    d, e = cvx.decide(0.0, x), direct.decide(0.0, x)
    assert d.status == e.status
    assert d.cost + 1e3 * d.slack == pytest.approx(e.cost + 1e3 * e.slack, rel=1e-5)
    np.testing.assert_allclose(d.omega, e.omega, atol=2e-3)
    oracle.check_decision(d, x, A=A5, mu=MU, r=0.3, dt=DT, omega_min=0.0, predictor="exact", kind="receiver",
                          constraint="per-node", feas_tol=cvx.feas_tol)


def test_onehop_on_a_superset_longer_than_a_block_is_the_hand_solved_optimum():
    """The one-hop program on a superset of more than 256 edges (17 nodes, complete) is
    compiled in blocks; each step is still the optimum of its own capped problem."""
    n = 17
    A = np.ones((n, n)) - np.eye(n)
    ctrl = RecedingHorizonController(np.zeros((n, n)), mu=MU, r=0.9, dt=DT, predictor="onehop", superset=A)
    assert len(ctrl.superset_edges) == n * (n - 1) > 256
    rng = np.random.default_rng(5)
    rows, cols = np.nonzero(A)
    caps = rng.uniform(0.35, 1.0, rows.size)  # three informed in-links carry r = 0.9: feasible
    T = Topology(n=n, rows=rows, cols=cols, omega_max=caps)
    C = np.zeros((n, n))
    C[rows, cols] = caps
    x = np.zeros(n, dtype=bool)
    x[[1, 5, 11]] = True  # edge 0 (1 -> 0) feeds an uninformed node
    d = ctrl.decide(0.0, x, topology=T)
    W = onehop_weighted_optimum(A, x, MU, 0.9, np.ones((n, n)), caps=C)
    np.testing.assert_allclose(d.W, W, atol=1e-3)
    assert d.status == "optimal"
    oracle.check_decision(d, x, A=A, mu=MU, r=0.9, dt=DT, omega_min=0.0, predictor="onehop", kind="receiver",
                          constraint="per-node", feas_tol=ctrl.feas_tol, caps=C)


@pytest.mark.parametrize("predictor", ["onehop", "exact"])
def test_a_last_node_without_links_is_unreachable_through_the_cvxpy_program(predictor):
    """The highest-numbered node has no link: the program's rows still cover every node."""
    A = np.zeros((5, 5))
    A[:4, :4] = A5[:4, :4]
    ctrl = RecedingHorizonController(A, mu=MU, r=0.3, dt=DT, predictor=predictor, cost=cp.sum_squares,
                                     jacobian_hops=1)
    x = np.array([1, 0, 0, 0, 0], dtype=bool)
    d = ctrl.decide(0.0, x)
    assert d.unreachable == (4,) and d.status == "relaxed" and d.q[4] == pytest.approx(1.0, abs=1e-12)
    oracle.check_decision(d, x, A=A, mu=MU, r=0.3, dt=DT, omega_min=0.0, predictor=predictor, kind="receiver",
                          constraint="per-node", feas_tol=ctrl.feas_tol)


def test_a_non_convex_cost_or_a_missing_solver_is_a_config_error_that_says_so():
    from rhcast.errors import ConfigError

    with pytest.raises(ConfigError, match=r"^cost must be convex in omega \(a DCP cvxpy expression\)$"):
        RecedingHorizonController(A5, mu=MU, r=0.3, dt=DT, cost=lambda w: -cp.sum_squares(w))
    missing = next(s for s in ("GUROBI", "MOSEK", "CPLEX", "XPRESS", "COPT") if s not in cp.installed_solvers())
    with pytest.raises(ConfigError, match=rf"^solver '{missing}' is not available: .*not installed"):
        RecedingHorizonController(A5, mu=MU, r=0.3, dt=DT, cost=cp.sum_squares, solver=missing)
