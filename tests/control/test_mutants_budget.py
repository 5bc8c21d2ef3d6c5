"""Budget models against their definitions written out here (the mutants of control/budget.py).

Every expected value below is computed from the definitions in docs/controller.md (the
budget rows, the even split, the auxiliary law, the capped bounds, the water levels), edge by
edge in plain Python, never from the module's own intermediate arrays.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from rhcast.control import Budget
from rhcast.control.budget import _levels
from rhcast.errors import ConfigError


def _pattern(seed: int, n: int = 7, p: float = 0.5, symmetric: bool = False) -> np.ndarray:
    rng = np.random.default_rng(seed)
    P = rng.random((n, n)) < p
    if symmetric:
        P = np.triu(P, 1)
        P = P | P.T
    np.fill_diagonal(P, False)
    return P


def _edges(P: np.ndarray) -> list[tuple[int, int]]:
    """Directed edges (receiver i, sender j) of the pattern, ``P[i, j]`` = j -> i."""
    return [(int(i), int(j)) for i, j in zip(*np.nonzero(P))]


def _owner(kind: str, i: int, j: int) -> int:
    return j if kind == "sender" else i


@pytest.mark.parametrize("kind", ["receiver", "sender", "link"])
def test_even_split_is_each_budget_over_its_degree(kind):
    P = _pattern(3, symmetric=kind == "link")
    mu = np.linspace(0.5, 2.0, 7)
    b = Budget.build(P, mu=mu, kind=kind)
    W = b.to_matrix(b.even_split())
    indeg, outdeg = P.sum(axis=1), P.sum(axis=0)
    for i, j in _edges(P):
        if kind == "receiver":
            expect = mu[i] / indeg[i]
        elif kind == "sender":
            expect = mu[j] / outdeg[j]
        else:
            expect = min(mu[i] / indeg[i], mu[j] / indeg[j])
        assert W[i, j] == pytest.approx(expect, rel=1e-14)
    assert b.omega_max == mu.max() and b.n_edges == int(P.sum())


@pytest.mark.parametrize("kind", ["receiver", "sender", "link"])
def test_violation_is_the_largest_broken_constraint(kind):
    P = _pattern(4, symmetric=kind == "link")
    mu = np.linspace(1.0, 2.5, 7)
    b = Budget.build(P, mu=mu, kind=kind, omega_min=0.05)
    rng = np.random.default_rng(1)
    edges = _edges(P)
    index = {e: k for k, e in enumerate(edges)}
    for _ in range(10):
        w = rng.uniform(-0.2, 3.0, len(edges))
        worst = 0.0
        for k, _e in enumerate(edges):
            worst = max(worst, 0.05 - w[k], w[k] - mu.max())
        rowsum = {}
        for k, (i, j) in enumerate(edges):
            v = _owner(kind, i, j)
            rowsum[v] = rowsum.get(v, 0.0) + w[k]
        for v, s in rowsum.items():
            worst = max(worst, s - mu[v]) if kind == "link" else max(worst, abs(s - mu[v]))
        if kind == "link":
            for k, (i, j) in enumerate(edges):
                worst = max(worst, abs(w[k] - w[index[(j, i)]]))
        assert b.violation(w) == pytest.approx(worst, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("kind", ["receiver", "sender"])
def test_auxiliary_gives_the_budget_left_after_omega_min_to_the_useful_links(kind):
    P = _pattern(5, n=8, p=0.6)
    mu = np.linspace(1.0, 3.0, 8)
    om = 0.04
    b = Budget.build(P, mu=mu, kind=kind, omega_min=om)
    x = np.array([1, 0, 1, 0, 0, 1, 0, 0], dtype=bool)
    W = b.to_matrix(b.auxiliary(x))
    even = b.to_matrix(b.even_split())
    edges = _edges(P)
    useful = {(i, j): bool(x[j] and not x[i]) for i, j in edges}
    for i, j in edges:
        v = _owner(kind, i, j)
        mine = [e for e in edges if _owner(kind, *e) == v]
        cnt = sum(useful[e] for e in mine)
        if cnt == 0:
            expect = even[i, j]
        elif useful[(i, j)]:
            expect = (mu[v] - om * (len(mine) - cnt)) / cnt
        else:
            expect = om
        assert W[i, j] == pytest.approx(expect, rel=1e-13)


def test_link_auxiliary_is_symmetric_and_spends_on_useful_pairs():
    # a path 0 - 1 - 2 - 3, node 1 informed: the pairs (1, 0) and (1, 2) are useful
    P = np.zeros((4, 4), dtype=bool)
    for a, c in ((0, 1), (1, 2), (2, 3)):
        P[a, c] = P[c, a] = True
    b = Budget.build(P, mu=np.array([1.0, 2.0, 1.0, 1.0]), kind="link", omega_min=0.1)
    W = b.to_matrix(b.auxiliary(np.array([0, 1, 0, 0], dtype=bool)))
    np.testing.assert_array_equal(W, W.T)
    # node 1 spends its budget 2 over both useful links; node 0's row (budget 1) caps (0, 1)
    # and node 2's row (budget 1) shares 1 between (2, 1) and the idle link (2, 3) at omega_min
    assert W[2, 3] == pytest.approx(0.1, rel=1e-12)
    assert W[0, 1] == pytest.approx(1.0, rel=1e-12) and W[2, 1] == pytest.approx(0.9, rel=1e-12)
    assert b.violation(b.to_matrix(b.auxiliary(np.array([0, 1, 0, 0], dtype=bool)))[P]) <= 1e-12


@pytest.mark.parametrize("kind", ["receiver", "sender"])
def test_repair_rescales_each_row_to_its_budget(kind):
    P = _pattern(6)
    mu = np.linspace(0.5, 1.5, 7)
    b = Budget.build(P, mu=mu, kind=kind)
    rng = np.random.default_rng(4)
    w = rng.uniform(0.01, 0.1, b.n_edges)  # small rates: the rescaled rows stay below mu_max
    W = b.to_matrix(b.repair(w))
    edges = _edges(P)
    for k, (i, j) in enumerate(edges):
        v = _owner(kind, i, j)
        s = sum(w[m] for m, e in enumerate(edges) if _owner(kind, *e) == v)
        assert W[i, j] == pytest.approx(w[k] * mu[v] / s, rel=1e-12)
    # a point of U is left alone, and rates are clipped to [omega_min, mu_max] first
    e = b.even_split()
    np.testing.assert_allclose(b.repair(e), e, rtol=1e-15)


def test_link_repair_symmetrises_and_shrinks_rows_over_budget():
    # one pair 0 <-> 1 and a pair 1 <-> 2; node 1 (budget 1) is asked for 0.8 + 0.6
    P = np.zeros((3, 3), dtype=bool)
    P[0, 1] = P[1, 0] = P[1, 2] = P[2, 1] = True
    b = Budget.build(P, mu=np.array([5.0, 1.0, 5.0]), kind="link", omega_min=0.1)
    rates = {(0, 1): 0.7, (1, 0): 0.9, (1, 2): 0.6, (2, 1): 0.6}
    w = np.array([rates[e] for e in _edges(P)])
    W = b.to_matrix(b.repair(w))
    np.testing.assert_array_equal(W, W.T)
    # symmetrised: 0.8 and 0.6; node 1's excess over omega_min is 0.7 + 0.5 = 1.2 against a
    # room of 1 - 2 * 0.1 = 0.8: each excess shrinks by 0.8 / 1.2
    f = 0.8 / 1.2
    assert W[0, 1] == pytest.approx(0.1 + 0.7 * f, rel=1e-12)
    assert W[1, 2] == pytest.approx(0.1 + 0.5 * f, rel=1e-12)
    assert W[1].sum() == pytest.approx(1.0, rel=1e-12)
    # within budget: only symmetrised
    ok = b.repair(np.array([0.2, 0.4, 0.3, 0.3]))
    np.testing.assert_allclose(b.to_matrix(ok)[[0, 1], [1, 0]], [0.3, 0.3], rtol=1e-14)


def test_incidence_and_constrained_nodes_follow_the_budget_owner():
    P = np.zeros((4, 4), dtype=bool)
    P[1, 0] = P[2, 0] = P[2, 1] = True  # 0 -> 1, 0 -> 2, 1 -> 2; node 3 is isolated
    for kind, owners, nodes in (("receiver", [1, 2, 2], [1, 2]), ("sender", [0, 0, 1], [0, 1])):
        b = Budget.build(P, mu=1.0, kind=kind)
        B = b.incidence().toarray()
        expect = np.zeros((4, 3))
        for e, v in enumerate(owners):
            expect[v, e] = 1.0
        np.testing.assert_array_equal(B, expect)
        np.testing.assert_array_equal(b.constrained_nodes(), nodes)


@pytest.mark.parametrize("kind", ["receiver", "sender", "link"])
def test_cvxpy_constraints_describe_U(kind):
    # the cheapest point of U under a linear cost, solved by cvxpy, is a point of U, and the
    # extreme points along each edge meet the bounds written out here
    P = _pattern(7, n=5, p=0.6, symmetric=kind == "link")
    mu = np.array([1.0, 2.0, 1.5, 0.8, 1.2])
    b = Budget.build(P, mu=mu, kind=kind, omega_min=0.02)
    rng = np.random.default_rng(0)
    omega = cp.Variable(b.n_edges)
    for _ in range(3):
        c = rng.standard_normal(b.n_edges)
        cp.Problem(cp.Minimize(c @ omega), b.cvxpy_constraints(omega)).solve(solver=cp.CLARABEL)
        assert b.violation(omega.value) <= 1e-7
    lo, hi = np.full(b.n_edges, 0.01), np.full(b.n_edges, 0.5)
    caps = b.cvxpy_constraints(omega, lower=lo, upper=hi)
    omega.value = np.full(b.n_edges, 0.6)
    assert caps[1].violation().max() == pytest.approx(0.1, abs=1e-12)
    omega.value = np.full(b.n_edges, 0.0)
    assert caps[0].violation().max() == pytest.approx(0.01, abs=1e-12)
    if kind != "link":
        nodes = b.constrained_nodes()
        tot = np.full(nodes.size, 0.3)
        eq = b.cvxpy_constraints(omega, total=tot)[2]
        omega.value = np.zeros(b.n_edges)
        np.testing.assert_allclose(eq.violation(), 0.3, atol=1e-12)
    else:
        cons = b.cvxpy_constraints(omega)
        assert len(cons) == 4
        w = b.even_split()
        w[0] += 0.1  # breaks the symmetry of one pair only
        omega.value = w
        assert np.max(cons[3].violation()) == pytest.approx(0.1, abs=1e-12)


def test_cvxpy_constraints_without_edges_are_the_bounds():
    b = Budget.build(np.zeros((3, 3)), mu=1.0)
    omega = cp.Variable(0)
    assert len(b.cvxpy_constraints(omega)) == 2
    assert b.n_edges == 0 and b.even_split().size == 0 and b.auxiliary(np.ones(3, bool)).size == 0
    assert b.violation(np.zeros(0)) == 0.0 and b.repair(np.zeros(0)).size == 0


def test_on_edges_equals_build_on_the_pattern():
    rows, cols = np.array([1, 2, 2, 0]), np.array([0, 0, 1, 0])  # (0, 0) is a self-loop: dropped
    P = np.zeros((3, 3), dtype=bool)
    P[[1, 2, 2], [0, 0, 1]] = True
    for kind in ("receiver", "sender"):
        a, c = Budget.on_edges(3, rows, cols, mu=2.0, kind=kind), Budget.build(P, mu=2.0, kind=kind)
        np.testing.assert_array_equal(a.rows, c.rows)
        np.testing.assert_array_equal(a.cols, c.cols)
        assert a.kind == kind and a.omega_min == 0.0
    link = Budget.on_edges(3, rows, cols, mu=2.0, kind="link")
    assert sorted(zip(link.rows.tolist(), link.cols.tolist())) == [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]
    for e in range(link.n_edges):
        p = link.pair[e]
        assert (link.rows[p], link.cols[p]) == (link.cols[e], link.rows[e])


@pytest.mark.parametrize("kind", ["receiver", "sender", "link"])
def test_capped_bounds_follow_their_definition(kind):
    P = _pattern(8, n=6, p=0.7, symmetric=kind == "link")
    mu = np.array([1.0, 2.0, 0.7, 1.5, 3.0, 0.9])
    b = Budget.build(P, mu=mu, kind=kind)
    rng = np.random.default_rng(3)
    edges = _edges(P)
    index = {e: k for k, e in enumerate(edges)}
    caps = rng.choice([np.inf, 2.5, 0.4, 0.05, 0.0], size=len(edges))
    om = 0.3
    cb = b.capped(caps, om)
    assert cb.is_capped and not b.is_capped
    ub = {}
    for k, (i, j) in enumerate(edges):
        u = min(caps[k], mu.max())
        if kind == "link":
            u = min(u, caps[index[(j, i)]])
        ub[(i, j)] = u
    on = {e: ub[e] > 0 for e in edges}
    deg, capsum = np.zeros(6), np.zeros(6)
    for e in edges:
        v = _owner(kind, *e)
        deg[v] += on[e]
        capsum[v] += ub[e]
    total = mu.copy() if kind == "link" else np.minimum(mu, capsum)
    for k, (i, j) in enumerate(edges):
        assert cb.upper[k] == ub[(i, j)]
        if not on[(i, j)]:
            assert cb.lower[k] == 0.0
            continue
        if kind == "link":
            room = min(mu[i] / max(deg[i], 1), mu[j] / max(deg[j], 1))
        else:
            v = _owner(kind, i, j)
            room = total[v] / max(deg[v], 1)
        assert cb.lower[k] == pytest.approx(min(om, ub[(i, j)], room), rel=1e-14)
    np.testing.assert_allclose(cb.total, total, rtol=1e-14)
    np.testing.assert_array_equal(cb.active, np.array([on[e] for e in edges]))
    assert b.active.all()


def test_capped_rejects_bad_caps_by_name():
    b = Budget.build(_pattern(1), mu=1.0)
    for caps in (np.ones(b.n_edges + 1), np.full(b.n_edges, -1.0), np.full(b.n_edges, np.nan)):
        with pytest.raises(ConfigError, match=f"caps must be {b.n_edges} non-negative numbers"):
            b.capped(caps)


def _level_by_bisection(caps, total):
    lo, hi = 0.0, float(np.max(np.where(np.isinf(caps), total, caps))) + total
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.minimum(caps, mid).sum() < total else (lo, mid)
    return 0.5 * (lo + hi)


def test_water_levels_spend_each_total_exactly():
    rng = np.random.default_rng(9)
    n = 5
    groups = rng.integers(0, n - 1, 30)  # the last group has no edge
    caps = rng.choice([0.1, 0.5, 1.0, 2.0, np.inf], size=30)
    capsum = np.bincount(groups, weights=np.minimum(caps, 1e6), minlength=n)
    totals = np.minimum(rng.uniform(0.2, 4.0, n), capsum)
    totals[1] = 0.0
    lam = _levels(groups, caps, totals, n)
    for v in range(n):
        c = caps[groups == v]
        if c.size == 0 or totals[v] == 0:
            assert lam[v] == 0.0
            continue
        assert lam[v] == pytest.approx(_level_by_bisection(c, totals[v]), rel=1e-9)
        assert np.minimum(c, lam[v]).sum() == pytest.approx(totals[v], rel=1e-12)
    # a total equal to the sum of the caps: every edge at its cap, the level is the largest cap
    g, c = np.zeros(3, dtype=np.int64), np.array([0.2, 0.7, 0.4])
    assert _levels(g, c, np.array([1.3]), 1)[0] == pytest.approx(0.7)


def test_capped_even_split_water_fills_each_row():
    # receiver 2 hears 0 (cap 0.1) and 1 (cap inf), budget 1: 0.1 and 0.9
    P = np.zeros((3, 3), dtype=bool)
    P[2, 0] = P[2, 1] = True
    b = Budget.build(P, mu=1.0)
    cb = b.capped(np.array([0.1, np.inf]))
    np.testing.assert_allclose(cb.even_split(), [0.1, 0.9], rtol=1e-14)
    sb = Budget.build(P, mu=1.0, kind="sender").capped(np.array([0.1, np.inf]))
    np.testing.assert_allclose(sb.even_split(), [0.1, 1.0], rtol=1e-14)  # one edge per sender


def test_capped_auxiliary_fills_useful_links_first():
    # receiver 3 hears 0 (informed), 1 (informed) and 2 (uninformed), budget 2, omega_min 0.1
    P = np.zeros((4, 4), dtype=bool)
    P[3, [0, 1, 2]] = True
    b = Budget.build(P, mu=2.0)
    x = np.array([1, 1, 0, 0], dtype=bool)
    # caps 1.0, 0.3, inf: lower bounds 0.1 each, the rest 1.7 fills both useful rooms (0.9 and
    # 0.2), and what they cannot carry, 0.6, goes to the idle link
    cb = b.capped(np.array([1.0, 0.3, np.inf]), 0.1)
    np.testing.assert_allclose(cb.auxiliary(x), [1.0, 0.3, 0.7], rtol=1e-13)
    # caps inf, inf, inf: the useful links share the rest 1.7 evenly, the idle one keeps 0.1
    cb = b.capped(np.full(3, np.inf), 0.1)
    np.testing.assert_allclose(cb.auxiliary(x), [0.95, 0.95, 0.1], rtol=1e-13)
    # one useful link with room 1.9 for a rest of 1.8: it takes all of it
    cb = b.capped(np.array([np.inf, 0.0, np.inf]), 0.1)
    np.testing.assert_allclose(cb.auxiliary(np.array([1, 0, 0, 0], bool)), [1.9, 0.0, 0.1], rtol=1e-13)
    # no useful link: the capped even split
    np.testing.assert_allclose(cb.auxiliary(np.array([0, 0, 0, 1], bool)), cb.even_split(), rtol=1e-14)


def _fill(caps, total):
    """``min(caps, lam)`` with ``sum min(caps, lam) = min(total, sum caps)`` (bisection)."""
    caps = np.asarray(caps, dtype=np.float64)
    want = min(total, float(caps.sum()))
    if caps.size == 0 or want <= 0:
        return np.zeros(caps.size)
    lo, hi = 0.0, float(caps.max())
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.minimum(caps, mid).sum() < want else (lo, mid)
    return np.minimum(caps, 0.5 * (lo + hi))


def _reference_capped(b: Budget, cb: Budget, x: np.ndarray):
    """The capped even split and auxiliary law of a receiver/sender budget, row by row."""
    edges = list(zip(b.rows.tolist(), b.cols.tolist()))
    even, aux = np.zeros(len(edges)), np.zeros(len(edges))
    for v in range(b.n):
        mine = [k for k, e in enumerate(edges) if _owner(b.kind, *e) == v]
        if not mine:
            continue
        ub, lb, T = cb.upper[mine], cb.lower[mine], cb.total[v]
        even[mine] = np.clip(_fill(ub, T), lb, ub)
        useful = np.array([bool(x[edges[k][1]] and not x[edges[k][0]] and cb.upper[k] > 0) for k in mine])
        if not useful.any():
            aux[mine] = even[mine]
            continue
        room = ub - lb
        rest = T - lb.sum()
        put = np.where(useful, _fill(np.where(useful, room, 0.0), rest), 0.0)
        left = max(rest - put.sum(), 0.0)
        put = put + np.where(useful, 0.0, _fill(np.where(useful, 0.0, room), left))
        aux[mine] = lb + put
    return even, aux


@pytest.mark.parametrize("kind", ["receiver", "sender"])
def test_capped_even_split_and_auxiliary_against_row_by_row_water_filling(kind):
    rng = np.random.default_rng(11)
    for _ in range(25):
        n = int(rng.integers(3, 8))
        P = rng.random((n, n)) < 0.6
        np.fill_diagonal(P, False)
        P[:, n - 1] = P[n - 1, :] = False  # the last node has no edge (rows shorter than n)
        if not P.any():
            continue
        mu = rng.uniform(0.5, 3.0, n)
        b = Budget.build(P, mu=mu, kind=kind)
        cb = b.capped(rng.choice([np.inf, 2.0, 0.4, 0.05, 0.0], size=b.n_edges), float(rng.choice([0.0, 0.2])))
        x = rng.random(n) < 0.5
        x[0] = True
        even, aux = _reference_capped(b, cb, x)
        np.testing.assert_allclose(cb.even_split(), even, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(cb.auxiliary(x), aux, rtol=1e-9, atol=1e-12)


def _reference_link_repair(b: Budget, lb, ub, w):
    """Clip, symmetrise, then shrink every over-budget node's excess over its lower bounds."""
    edges = list(zip(b.rows.tolist(), b.cols.tolist()))
    index = {e: k for k, e in enumerate(edges)}
    w = np.clip(w, lb, ub)
    w = np.array([0.5 * (w[k] + w[index[(j, i)]]) for k, (i, j) in enumerate(edges)])
    f = np.ones(b.n)
    for v in range(b.n):
        mine = [k for k, e in enumerate(edges) if e[0] == v]
        tot = sum(w[k] - lb[k] for k in mine)
        room = b.mu[v] - sum(lb[k] for k in mine)
        if tot > room:
            f[v] = max(room, 0.0) / tot
    return np.array([lb[k] + (w[k] - lb[k]) * min(f[i], f[j]) for k, (i, j) in enumerate(edges)])


def test_link_auxiliary_and_repair_against_the_reference():
    rng = np.random.default_rng(12)
    for _ in range(25):
        n = int(rng.integers(3, 8))
        P = np.triu(rng.random((n, n)) < 0.6, 1)
        P = P | P.T
        P[:, n - 1] = P[n - 1, :] = False
        if not P.any():
            continue
        mu = rng.uniform(0.2, 1.5, n)  # small budgets: excesses below 1
        b = Budget.build(P, mu=mu, kind="link")
        cb = b.capped(rng.choice([np.inf, 2.0, 0.4, 0.05, 0.0], size=b.n_edges), float(rng.choice([0.0, 0.05])))
        x = rng.random(n) < 0.5
        x[0] = True
        edges = list(zip(b.rows.tolist(), b.cols.tolist()))
        index = {e: k for k, e in enumerate(edges)}
        useful = np.array([bool((x[j] and not x[i]) or (x[i] and not x[j])) and cb.upper[k] > 0
                           for k, (i, j) in enumerate(edges)])
        del index
        start = np.where(useful, cb.upper, cb.lower)
        np.testing.assert_allclose(cb.auxiliary(x), _reference_link_repair(b, cb.lower, cb.upper, start),
                                   rtol=1e-12, atol=1e-14)
        w = rng.uniform(0.0, 1.0, b.n_edges)
        np.testing.assert_allclose(cb.repair(w), _reference_link_repair(b, cb.lower, cb.upper, w),
                                   rtol=1e-12, atol=1e-14)
        # uncapped: the same map with the scalar bounds
        lo, hi = np.zeros(b.n_edges), np.full(b.n_edges, mu.max())
        np.testing.assert_allclose(b.repair(w), _reference_link_repair(b, lo, hi, w), rtol=1e-12, atol=1e-14)


def test_violation_reads_the_lower_and_the_upper_bound():
    # receiver 3 hears 0, 1, 2 with budget 1 = mu_max: rows exact, one bound broken at a time
    P = np.zeros((4, 4), dtype=bool)
    P[3, [0, 1, 2]] = True
    b = Budget.build(P, mu=1.0)
    for bud in (b, b.capped(np.full(3, np.inf))):
        assert bud.violation(np.array([-0.5, -0.5, 2.0])) == pytest.approx(1.0)  # above mu_max by 1
        assert bud.violation(np.array([-0.2, 0.6, 0.6])) == pytest.approx(0.2)  # below 0 by 0.2
        assert bud.violation(np.array([0.2, 0.3, 0.6])) == pytest.approx(0.1)  # the row over by 0.1


def test_capped_repair_raises_and_lowers_rows_in_proportion_to_their_room():
    P = np.zeros((3, 3), dtype=bool)
    P[2, 0] = P[2, 1] = True
    cb = Budget.build(P, mu=1.0).capped(np.array([0.5, 1.0]), 0.1)  # bounds [0.1, 0.5], [0.1, 1]
    # short of 1 by 0.4; rooms up 0.3 and 0.6: raised by 0.4 / 0.9 of each
    np.testing.assert_allclose(cb.repair(np.array([0.2, 0.4])), [0.2 + 0.3 * 4 / 9, 0.4 + 0.6 * 4 / 9], rtol=1e-13)
    # over by 0.3; rooms down 0.3 and 0.8: lowered by 0.3 / 1.1 of each
    np.testing.assert_allclose(cb.repair(np.array([0.4, 0.9])), [0.4 - 0.3 * 3 / 11, 0.9 - 0.8 * 3 / 11], rtol=1e-13)
    assert cb.violation(np.array([0.4, 0.9])) == pytest.approx(0.3, rel=1e-13)
    assert cb.violation(np.array([0.05, 0.9])) == pytest.approx(0.05, rel=1e-13)


def test_capped_link_repair_and_violation():
    P = np.zeros((3, 3), dtype=bool)
    P[0, 1] = P[1, 0] = P[1, 2] = P[2, 1] = True
    b = Budget.build(P, mu=np.array([5.0, 1.0, 5.0]), kind="link")
    edges = _edges(P)  # (0, 1), (1, 0), (1, 2), (2, 1)
    cb = b.capped(np.array([0.9, 2.0, 2.0, 2.0]), 0.1)
    np.testing.assert_allclose(cb.upper, [0.9, 0.9, 2.0, 2.0])
    rates = {(0, 1): 0.7, (1, 0): 0.9, (1, 2): 0.6, (2, 1): 0.6}
    W = b.to_matrix(cb.repair(np.array([rates[e] for e in edges])))
    np.testing.assert_array_equal(W, W.T)
    f = (1.0 - 0.2) / (0.7 + 0.5)  # node 1's room over its lower bounds / its excess
    assert W[0, 1] == pytest.approx(0.1 + 0.7 * f, rel=1e-12)
    assert W[1, 2] == pytest.approx(0.1 + 0.5 * f, rel=1e-12)
    w = np.array([0.3, 0.2, 0.95, 0.95])
    # row 1 spends 0.2 + 0.95 = 1.15 > 1; the pair (0, 1) differs by 0.1; (1, 2) is within caps
    assert cb.violation(w) == pytest.approx(0.15, rel=1e-12)


@pytest.mark.parametrize("kwargs, match", [
    (dict(mu="lots"), "mu must be a number > 0 or a length-n vector of them; got 'lots'"),
    (dict(mu=np.nan), "mu must be finite and > 0 for every node"),
    (dict(omega_min=-0.1), "omega_min must be a finite number >= 0; got -0.1"),
    (dict(omega_min=np.inf), "omega_min must be a finite number >= 0"),
])
def test_more_bad_budgets_are_named(kwargs, match):
    args = dict(mu=2.0, kind="receiver", omega_min=0.0) | kwargs
    with pytest.raises(ConfigError, match=match):
        Budget.build(_pattern(0, n=4, p=0.9), **args)


def test_omega_min_up_to_mu_over_degree_is_feasible():
    P = np.zeros((3, 3), dtype=bool)
    P[2, 0] = P[2, 1] = True  # node 2 has two in-edges, budget 1: omega_min <= 0.5
    Budget.build(P, mu=1.0, omega_min=0.5)
    with pytest.raises(ConfigError, match=r"node 2 has 2 edges in its receiver budget mu = 1"):
        Budget.build(P, mu=1.0, omega_min=0.51)


def test_link_capped_even_split_against_the_water_levels():
    rng = np.random.default_rng(13)
    for _ in range(25):
        n = int(rng.integers(3, 8))
        P = np.triu(rng.random((n, n)) < 0.6, 1)
        P = P | P.T
        if not P.any():
            continue
        mu = rng.uniform(0.5, 3.0, n)
        b = Budget.build(P, mu=mu, kind="link")
        cb = b.capped(rng.choice([np.inf, 2.0, 0.4, 0.05, 0.0], size=b.n_edges), float(rng.choice([0.0, 0.05])))
        edges = list(zip(b.rows.tolist(), b.cols.tolist()))
        lam = np.zeros(n)
        for v in range(n):
            mine = [k for k, e in enumerate(edges) if e[0] == v]
            if mine:
                ub = cb.upper[mine]
                filled = _fill(ub, min(mu[v], ub.sum()))
                lam[v] = filled.max() if filled.size else 0.0
        expect = np.array([max(min(lam[i], lam[j], cb.upper[k]), cb.lower[k]) for k, (i, j) in enumerate(edges)])
        np.testing.assert_allclose(cb.even_split(), expect, rtol=1e-9, atol=1e-12)


def test_one_edge_and_no_edge_budgets():
    P = np.zeros((2, 2), dtype=bool)
    P[1, 0] = True  # a single link 0 -> 1
    b = Budget.build(P, mu=np.array([2.0, 1.0]))
    np.testing.assert_allclose(b.even_split(), [1.0])
    np.testing.assert_allclose(b.auxiliary(np.array([1, 0])), [1.0])  # 0/1 integers work as a state
    np.testing.assert_allclose(b.auxiliary(np.array([0, 1])), [1.0])
    np.testing.assert_allclose(b.repair(np.array([0.3])), [1.0])
    cb = b.capped(np.array([np.inf]))
    assert cb.lower[0] == 0.0  # omega_min defaults to 0
    np.testing.assert_allclose(cb.even_split(), [1.0])
    np.testing.assert_allclose(cb.auxiliary(np.array([1, 0])), [1.0])
    np.testing.assert_allclose(cb.repair(np.array([0.3])), [1.0])
    empty = Budget.build(np.zeros((3, 3)), mu=1.0).capped(np.zeros(0))
    assert empty.even_split().size == 0 and empty.auxiliary(np.ones(3, bool)).size == 0
    assert empty.repair(np.zeros(0)).size == 0 and empty.violation(np.zeros(0)) == 0.0
    assert Budget.on_edges(2, [1], [0], mu=1.0).kind == "receiver"


def test_capped_lower_bounds_of_single_link_nodes():
    # one link: the whole budget may sit on it, so omega_min 0.3 stays below mu = 0.4
    P = np.zeros((2, 2), dtype=bool)
    P[1, 0] = True
    rec = Budget.build(P, mu=np.array([2.0, 0.4])).capped(np.array([np.inf]), 0.3)
    assert rec.lower[0] == pytest.approx(0.3)
    P[0, 1] = True
    link = Budget.build(P, mu=np.array([0.4, 2.0]), kind="link").capped(np.array([np.inf, np.inf]), 0.3)
    np.testing.assert_allclose(link.lower, [0.3, 0.3])
    # uncapped link even split on a single pair: the smaller budget
    np.testing.assert_allclose(Budget.build(P, mu=np.array([0.4, 2.0]), kind="link").even_split(), [0.4, 0.4])


def test_one_edge_node_with_omega_min_above_its_budget_is_rejected():
    P = np.zeros((2, 2), dtype=bool)
    P[1, 0] = True
    with pytest.raises(ConfigError, match="node 1 has 1 edges in its receiver budget mu = 0.5"):
        Budget.build(P, mu=np.array([1.0, 0.5]), omega_min=0.6)


def test_zero_budget_and_messages_name_the_entries():
    P = _pattern(0, n=4, p=0.9)
    with pytest.raises(ConfigError, match=r"mu must be finite and > 0 for every node; got mu\[1\] = 0"):
        Budget.build(P, mu=[1.0, 0.0, 1.0, 1.0])
    with pytest.raises(ConfigError, match=r"^budget 'link' needs a symmetric adjacency \(omega_ij = omega_ji\)$"):
        Budget.build(np.array([[0, 1], [0, 0]]), mu=1.0, kind="link")


def test_uncapped_repair_clips_before_it_rescales():
    P = np.zeros((4, 4), dtype=bool)
    P[3, [0, 1, 2]] = True
    b = Budget.build(P, mu=np.array([2.0, 1.0, 1.0, 1.0]), omega_min=0.1)  # mu_max = 2
    # clipped to [0.1, 0.4, 0.4], then scaled to the row's budget 1
    np.testing.assert_allclose(b.repair(np.array([-0.2, 0.4, 0.4])), [1 / 9, 4 / 9, 4 / 9], rtol=1e-12)
    # omega_min = 0: clipped to [2, 0.1, 0.1], then scaled to 1
    b0 = Budget.build(P, mu=np.array([2.0, 1.0, 1.0, 1.0]))
    np.testing.assert_allclose(b0.repair(np.array([5.0, 0.1, 0.1])), [2 / 2.2, 0.1 / 2.2, 0.1 / 2.2], rtol=1e-12)
    # far from U, scaled below omega_min: three rounds of rescaling end on a clip, so the
    # bounds hold exactly while the row is only close (repair is meant for solver residuals)
    w = b.repair(np.array([0.1, 0.9, 0.9]))
    assert w.min() >= 0.1 and abs(w.sum() - 1.0) < 1e-3


def test_link_violation_reads_bounds_symmetry_and_rows():
    P = np.zeros((3, 3), dtype=bool)
    P[0, 1] = P[1, 0] = P[1, 2] = P[2, 1] = True  # edges (0, 1), (1, 0), (1, 2), (2, 1)
    b = Budget.build(P, mu=np.array([5.0, 1.0, 5.0]), kind="link")
    cb = b.capped(np.array([0.9, 2.0, 2.0, 2.0]), 0.1)
    for bud, lo in ((b, 0.0), (cb, 0.1)):
        assert bud.violation(np.array([-0.3, -0.3, 0.2, 0.2])) == pytest.approx(0.3 + lo)  # bounds only
        assert bud.violation(np.array([0.5, 0.2, 0.2, 0.2])) == pytest.approx(0.3)  # symmetry only
    assert cb.violation(np.array([0.3, 0.3, 0.95, 0.95])) == pytest.approx(0.25)  # row 1 only


def test_capped_auxiliary_water_fills_what_the_useful_links_leave():
    # receiver 3 (budget 5 = mu_max) hears 0 (informed, cap 0.2), 1 (cap inf) and 2 (cap 4.5):
    # the useful link takes 0.2, the other two share the 4.8 left evenly (both below their caps)
    P = np.zeros((4, 4), dtype=bool)
    P[3, [0, 1, 2]] = True
    cb = Budget.build(P, mu=np.array([1.0, 1.0, 1.0, 5.0])).capped(np.array([0.2, np.inf, 4.5]))
    np.testing.assert_allclose(cb.auxiliary(np.array([1, 0, 0, 0], bool)), [0.2, 2.4, 2.4], rtol=1e-13)
