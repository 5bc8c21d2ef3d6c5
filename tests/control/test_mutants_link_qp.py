"""Cases of the ``link`` interior-point solver that a mutation run found unpinned.

Each runs on both paths (the compiled ``qp_link`` kernel and its numpy twin in
``control/_link_qp.py``): the numpy solver is also the fallback where numba is missing, so its
early exits must be right on their own, not only through the kernel.
"""

from __future__ import annotations

import numpy as np
import pytest

from rhcast.comms import _jit
from rhcast.control import _qp
from rhcast.control.budget import Budget
from tests.control.test_link_qp import _check_against_reference, _instance, _solve


@pytest.fixture(autouse=True)
def _kernels_on(kernels_on):
    """Every test here starts with the kernels on (``kernels_on`` in tests/conftest.py)."""


def _paths():
    return (True, False) if _jit.jit_available() else (False,)


def _on(path: bool, fn, *args, **kwargs):
    _jit.use_jit(path)
    try:
        return fn(*args, **kwargs)
    finally:
        _jit.use_jit(True)


def test_a_point_box_is_declined_on_both_paths():
    # a pair whose lower and upper bounds coincide has no interior: (None, 0) without a step
    A = np.ones((4, 4)) - np.eye(4)
    bud = Budget.build(A, mu=1.0, kind="link").capped(np.full(12, 1.0), omega_min=0.1)
    ub = bud.upper.copy()
    ub[0] = ub[bud.pair[0]] = bud.lower[0]
    bud = Budget(**{**bud.__dict__, "upper": ub})
    center = bud.repair(bud.even_split())
    for path in _paths():
        assert _on(path, _solve, bud, center, 0.5, -np.ones((1, bud.n_edges)), np.array([0.3]), 1e3) == (None, 0)


def test_a_looser_tolerance_stops_earlier_and_both_paths_honour_it():
    rng = np.random.default_rng(11)
    fewer = 0
    for trial in range(30):
        inst = _instance(rng, trial)
        w_tight, it_tight = _solve(*inst)
        outs = [_on(path, _solve, *inst, tol=1e-3) for path in _paths()]
        w, it = outs[0]
        for w2, it2 in outs[1:]:  # the numpy twin: the same iterations, the same bits
            assert it2 == it and (w2 is None) == (w is None)
            if w is not None:
                assert w2.tobytes() == w.tobytes()
        if w is not None and w_tight is not None:
            assert it <= it_tight
            fewer += it < it_tight
    assert fewer >= 3  # the tolerance is really used: some solves certify sooner


@pytest.mark.parametrize("rho", [1e300, 1e308, 1.7e308])
def test_a_slack_price_that_overflows_gives_no_answer_and_a_status(rho):
    # non-finite complementarity or a singular system ends the solve with None (Clarabel's
    # turn), never with an exception; both paths stop at the same step
    rng = np.random.default_rng(3)
    bud, center, radius, jac, off, _ = _instance(rng, 1)
    while jac.shape[0] == 0:
        bud, center, radius, jac, off, _ = _instance(rng, 1)
    with np.errstate(all="ignore"):
        outs = [_on(path, _solve, bud, center, radius, jac, off, rho) for path in _paths()]
        assert all(w is None for w, _ in outs)
        assert len({it for _, it in outs}) == 1
        w, status = _qp.solve_qp(bud, center, radius, jac, off, rho)
    assert isinstance(status, str) and status != "optimal"


def test_rows_with_entries_of_exactly_one_are_kept():
    # +1 entries (a rate that raises q one for one) are as much part of a row as any other
    A = np.ones((5, 5)) - np.eye(5)
    bud = Budget.build(A, mu=1.5, kind="link")
    E = bud.n_edges
    jac = np.where(np.arange(E) % 2 == 0, 1.0, -0.5)[None, :]
    jac = np.vstack([jac, np.where(np.arange(E) % 3 == 0, 1.0, 0.0)])
    center = bud.even_split()
    off = np.array([-0.2, -0.1]) - jac @ center
    for path in _paths():
        w, _ = _on(path, _solve, bud, center, 0.5, jac, off, 100.0)
        assert w is not None
        _check_against_reference(bud, center, 0.5, jac, off, 100.0, w)
