"""The SCP subproblem for the default cost ``sum omega^2``: through its dual, or assembled for Clarabel.

With ``receiver`` and ``sender`` budgets :func:`solve_qp` solves the subproblem through its
dual (:mod:`rhcast.control._dual_qp`, a certified projected Newton method), with ``link``
budgets (up to :data:`LINK_MAX_NODES` nodes) by a certified interior-point method
(:mod:`rhcast.control._link_qp`); on larger ``link`` cells, or when a solve does not
certify, it assembles the QP below and hands it to Clarabel.

With the quadratic cost every SCP subproblem (docs/controller.md, section 5) is a convex QP
with linear constraints::

    minimise    sum_e w_e^2 + rho * sum_r s_r
    subject to  w in U (capped), s >= 0,
                max(lb, c - radius) <= w <= min(ub, c + radius)      (bounds and trust region)
                J_r w + o_r <= s_r                                   (linearised rows)

so it is assembled here in ``scipy.sparse`` form and handed to Clarabel without cvxpy: no
compile, whatever the edge list, in about a millisecond. It is the same problem the cvxpy
program of :mod:`rhcast.control._program` poses (the tests check that both give the same
solutions to solver tolerance); the assembly uses only exact reformulations:

- the trust region and the bounds are one box, and an upper bound that a budget row and the
  other edges' lower bounds already imply is not a row;
- edges that cannot carry a rate (upper bound 0: links that are not candidates now) are
  not variables (their rate is 0);
- ``link``: the two directions of a pair are one variable (``omega_ij = omega_ji``), which
  then counts twice in the cost and in the linearised rows;
- a linearised row whose value is ``<= 0`` everywhere in the box never needs slack and is
  dropped; a row whose value is ``>= 0`` everywhere in the box always needs exactly that
  much slack, so it becomes the linear cost term ``rho * (J_r w + o_r)`` and is dropped.

At the heavily infeasible steps of large networks most rows are of the last kind, which
leaves a QP of the budget rows and the box alone.
"""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp

from rhcast.comms import _jit
from rhcast.control._dual_qp import solve_groups
from rhcast.control._link_qp import solve_link
from rhcast.control.budget import Budget

__all__ = ["solve_qp"]

#: ``link`` budgets on at most this many nodes go through :func:`solve_link` (an interior-point
#: method whose Newton system is dense in the budget rows, so its cost grows as n^3: measured
#: faster than Clarabel at 15 and at 100 nodes; docs/controller.md, section 5).
LINK_MAX_NODES = 100
#: Clarabel statuses whose solution is accepted (``AlmostSolved`` is cvxpy's OPTIMAL_INACCURATE).
_ACCEPT = ("Solved", "AlmostSolved")


def _settings() -> clarabel.DefaultSettings:
    """Clarabel's defaults without iterative refinement of the KKT solves (a third less time
    per QP at n = 100, solutions within ~1e-4 of the refined ones: SCP judges every candidate
    by the predictor, and maps it onto U, so this accuracy is ample) and without presolve."""
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.iterative_refinement_enable = False
    # presolve only drops constraints with infinite bounds, which these QPs never have:
    # the same solutions bit for bit, a quarter less time per QP
    s.presolve_enable = False
    return s


def solve_qp(bud: Budget, center: np.ndarray, radius: float, jac: np.ndarray, offset: np.ndarray,
             slack_weight: float) -> tuple[np.ndarray | None, str]:
    """Solve one SCP subproblem with the cost ``sum omega^2``.

    Args:
        bud: the (possibly capped) budget on the decision edge list.
        center: ``(E,)`` trust-region centre, a point of ``bud``'s U.
        radius: infinity-norm trust radius.
        jac: ``(k, E)`` linearised rows (zeros off the Jacobian pattern).
        offset: ``(k,)`` their offsets: row ``r`` reads ``jac[r] @ w + offset[r] <= s_r``.
        slack_weight: price ``rho`` of one unit of slack.

    Returns:
        ``(w, status)``: the solution mapped onto U (:meth:`Budget.repair`), or ``None`` and
        the reason.
    """
    E = bud.n_edges
    act = bud.active_edges
    lb = np.full(E, bud.omega_min) if bud.lower is None else bud.lower
    ub = np.full(E, bud.omega_max) if bud.upper is None else bud.upper
    off = np.asarray(offset, dtype=np.float64)
    if bud.kind != "link" and act.size:
        w = _solve_dual(bud, act, lb, ub, center, radius, jac, off, slack_weight)
        if w is not None:
            return bud.repair(w), "optimal"
    elif act.size and bud.n <= LINK_MAX_NODES:
        w, _ = solve_link(act, lb, ub, center, radius, bud.pair, bud.rows, bud.cols, jac, off, slack_weight, bud.mu)
        if w is not None:
            return bud.repair(w), "optimal"
    built = _assemble_compiled(bud, act, lb, ub, center, radius, jac, off, slack_weight)
    if built is None:
        built = _assemble(bud, act, lb, ub, center, radius, jac, off, slack_weight)
    P, qv, A, rhs, cones, V, vact = built
    try:
        solver = clarabel.DefaultSolver(P, qv, A, rhs, cones, _settings())
        sol = solver.solve()
    except Exception as exc:  # noqa: BLE001 - a solver failure is a status
        return None, f"solver error: {exc}"
    status = str(sol.status)
    y = np.asarray(sol.x[:V], dtype=np.float64)
    if status not in _ACCEPT or not np.all(np.isfinite(y)):
        return None, f"solver status {status}"
    w = np.zeros(E)
    w[act] = y[vact]
    return bud.repair(w), "optimal" if status == "Solved" else "optimal_inaccurate"


def _solve_dual(bud: Budget, act, lb, ub, center, radius, jac, off, slack_weight) -> np.ndarray | None:
    """The subproblem with ``receiver`` / ``sender`` budgets through its dual
    (:mod:`rhcast.control._dual_qp`): the rates on the decision edges, or None when the
    solve did not certify (the caller then uses Clarabel)."""
    lo = np.maximum(lb, center - radius)[act]
    hi = np.minimum(ub, center + radius)[act]
    g, tot = _budget_rows(bud)
    nodes, grp = np.unique(g[act], return_inverse=True)
    y, _ = solve_groups(jac[:, act], off, slack_weight, lo, hi, grp, tot[nodes])
    if y is None:
        return None
    w = np.zeros(bud.n_edges)
    w[act] = y
    return w


def _budget_rows(bud: Budget) -> tuple[np.ndarray, np.ndarray]:
    """``(g, tot)``: the node whose budget row each edge draws on, and every node's right-hand
    side (``mu`` for ``link`` and uncapped budgets, a capped budget's totals otherwise)."""
    return bud._groups(), (bud.mu if (bud.kind == "link" or bud.total is None) else bud.total)


def _cones(n_eq: int, n_rows: int) -> list:
    return ([clarabel.ZeroConeT(n_eq)] if n_eq else []) + [clarabel.NonnegativeConeT(n_rows - n_eq)]


def _diag_P(V: int, ks: int, mult: float) -> sp.csc_matrix:
    """``2 mult I`` on the rate variables, 0 on the slacks (canonical CSC, as scipy builds it)."""
    return sp.csc_matrix((np.full(V, 2.0 * mult), np.arange(V, dtype=np.int32),
                          np.concatenate([np.arange(V, dtype=np.int32), np.full(ks + 1, V, dtype=np.int32)])),
                         shape=(V + ks, V + ks))


def _assemble_compiled(bud: Budget, act, lb, ub, center, radius, jac, off, slack_weight):
    """The QP of :func:`_assemble`, built by a compiled kernel (the same matrices, bit for bit;
    ``tests/comms/test_jit.py``), or None when the kernels are off."""
    kern = _jit.kernel("qp_assemble")
    if kern is None:
        return None
    link = bud.kind == "link"
    g, tot = _budget_rows(bud)
    pair = bud.pair if link else np.zeros(0, dtype=np.int64)
    c = np.ascontiguousarray  # one argument layout: one compiled specialization to load
    ok, data, indices, indptr, rhs, qv, V, ks, n_eq, vact, mult = kern(
        c(act, dtype=np.int64), c(lb, dtype=np.float64), c(ub, dtype=np.float64), c(center, dtype=np.float64),
        float(radius), link, c(pair, dtype=np.int64), c(jac, dtype=np.float64), c(off, dtype=np.float64),
        float(slack_weight), c(g, dtype=np.int64), c(tot, dtype=np.float64))
    if not ok:  # pragma: no cover - no two entries share a position in these QPs
        return None
    A = sp.csc_matrix((data, indices, indptr), shape=(rhs.size, V + ks))
    return _diag_P(V, ks, mult), qv, A, rhs, _cones(n_eq, rhs.size), V, vact


def _assemble(bud: Budget, act, lb, ub, center, radius, jac, off, slack_weight):
    """The QP in Clarabel's form ``(P, q, A, b, cones)``, the number of rate variables and
    the variable of every active edge (see the module docstring)."""
    E = bud.n_edges
    lo = np.maximum(lb, center - radius)
    hi = np.minimum(ub, center + radius)
    # variables: one per active edge, or one per active pair for ``link``
    if bud.kind == "link":
        lead = act[act < bud.pair[act]]  # the first edge of each active pair
        var_of = -np.ones(E, dtype=np.int64)
        var_of[lead] = np.arange(lead.size)
        var_of[bud.pair[lead]] = np.arange(lead.size)
        V = lead.size
        mult = 2.0
        lo_v = np.maximum(lo[lead], lo[bud.pair[lead]])
        hi_v = np.minimum(hi[lead], hi[bud.pair[lead]])
        Jv = jac[:, lead] + jac[:, bud.pair[lead]]
    else:
        var_of = -np.ones(E, dtype=np.int64)
        var_of[act] = np.arange(act.size)
        V = act.size
        mult = 1.0
        lo_v, hi_v = lo[act], hi[act]
        Jv = jac[:, act]
    # classify the rows by the range of their value over the box
    pos = Jv > 0
    up = np.where(pos, Jv * hi_v, Jv * lo_v).sum(axis=1)
    down = np.where(pos, Jv * lo_v, Jv * hi_v).sum(axis=1)
    always = off + down >= 0.0
    keep = np.flatnonzero(~always & (off + up > 0.0))
    c = slack_weight * Jv[always].sum(axis=0)
    ks = keep.size
    kr, kc = np.nonzero(Jv[keep])
    # A x + s = b with s in the cones; x = [y (V), slack (ks)]; rows: budget equalities
    # (receiver/sender), then y <= hi, -y <= -lo, J y - slack <= -off, -slack <= 0, and
    # the link budget rows
    g, tot = _budget_rows(bud)
    nodes, grp = np.unique(g[act], return_inverse=True)
    nb = nodes.size
    vact = var_of[act]
    b_budget = tot[nodes]
    # an upper bound that the budget rows and the other lower bounds imply is dropped (with
    # the full trust radius that is every one): y_e <= T_v - (lower bounds of v's other edges)
    lo_e = lo_v[vact]
    room = b_budget - np.bincount(grp, weights=lo_e, minlength=nb)
    implied = np.full(V, np.inf)
    np.minimum.at(implied, vact, room[grp] + lo_e)
    upper = np.flatnonzero(hi_v < implied)
    nu = upper.size
    n_eq = 0 if bud.kind == "link" else nb
    r_up = n_eq
    r_lo = r_up + nu
    r_lin = r_lo + V
    r_pos = r_lin + ks
    r_link = r_pos + ks
    n_rows = r_link + (nb if bud.kind == "link" else 0)
    vr = np.arange(V)
    sr = np.arange(ks)
    budget_rows = grp if bud.kind != "link" else r_link + grp
    rows = np.concatenate([budget_rows, r_up + np.arange(nu), r_lo + vr, r_lin + kr, r_lin + sr, r_pos + sr])
    cols = np.concatenate([vact, upper, vr, kc, V + sr, V + sr])
    vals = np.concatenate([np.ones(act.size), np.ones(nu), -np.ones(V), Jv[keep][kr, kc], -np.ones(ks), -np.ones(ks)])
    A = sp.csc_matrix((vals, (rows, cols)), shape=(n_rows, V + ks))
    rhs = np.concatenate([b_budget if bud.kind != "link" else np.zeros(0), hi_v[upper], -lo_v, -off[keep],
                          np.zeros(ks), b_budget if bud.kind == "link" else np.zeros(0)])
    P = sp.csc_matrix((np.full(V, 2.0 * mult), (vr, vr)), shape=(V + ks, V + ks))
    qv = np.concatenate([c, np.full(ks, slack_weight)])
    return P, qv, A, rhs, _cones(n_eq, n_rows), V, vact


_PRIMED = {"done": False}


def prime() -> None:
    """Load the compiled QP kernels now: the assembly (a tiny QP, not solved) and the dual
    solver (a tiny subproblem, through :func:`solve_groups` and so with the argument types
    every later call passes). Set-up, not a first step; once per process."""
    if _PRIMED["done"] or not _jit.jit_active():
        return
    _PRIMED["done"] = True
    bud = Budget.build(np.array([[0.0, 0.0], [1.0, 0.0]]), mu=1.0)
    E = bud.n_edges
    _assemble_compiled(bud, np.flatnonzero(bud.active), np.zeros(E), np.ones(E), bud.even_split(), 0.5,
                       np.ones((1, E)), np.zeros(1), 1.0)
    solve_groups(np.array([[-1.0, 0.0, -0.5]]), np.array([0.2]), 1e3, np.zeros(3), np.ones(3),
                 np.array([0, 0, 1]), np.array([1.0, 0.5]))
    # the link solver, through solve_qp's own call (its argument types)
    link = Budget.build(np.ones((3, 3)) - np.eye(3), mu=1.0, kind="link").capped(np.ones(6))
    solve_qp(link, link.even_split(), 0.25, np.array([[-1.0, 0.0, -0.5, 0.0, 0.2, 0.0]]), np.array([0.2]), 1e3)
