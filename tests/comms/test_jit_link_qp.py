"""The compiled ``qp_link`` kernel computes the numpy solver of ``control/_link_qp.py`` bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from rhcast.comms import _jit
from rhcast.control import _link_qp
from tests.control.test_link_qp import _box, _instance


@pytest.fixture(autouse=True)
def _kernels_on(kernels_on):
    """Every test here starts with the kernels on (``kernels_on`` in tests/conftest.py)."""


def _both(bud, center, radius, jac, off, rho, **kw):
    lb, ub, _, _ = _box(bud, center, radius)
    args = (np.flatnonzero(bud.active), lb, ub, center, radius, bud.pair, bud.rows, bud.cols, jac, off, rho, bud.mu)
    _jit.use_jit(True)
    out_k = _link_qp.solve_link(*args, **kw)
    _jit.use_jit(False)
    out_n = _link_qp.solve_link(*args, **kw)
    _jit.use_jit(True)
    return out_k, out_n


def test_qp_link_matches_the_numpy_solver_bit_for_bit():
    if not _jit.jit_available():
        pytest.skip("numba unavailable")
    rng = np.random.default_rng(7)
    for trial in range(80):
        inst = _instance(rng, trial)
        # also the early stops: an iteration budget that cuts some solves short
        kw = {"max_iter": int(rng.integers(0, 6))} if trial % 5 == 4 else {}
        (wk, ik), (wn, i_n) = _both(*inst, **kw)
        assert ik == i_n, trial
        assert (wk is None) == (wn is None), trial
        if wk is not None:
            assert wk.tobytes() == wn.tobytes(), trial


def test_qp_link_matches_on_ties_and_degenerate_rows():
    # rows that are exactly 0 somewhere in the box, equal columns, budgets exactly met by the box
    if not _jit.jit_available():
        pytest.skip("numba unavailable")
    from rhcast.control.budget import Budget

    A = np.ones((5, 5)) - np.eye(5)
    bud = Budget.build(A, mu=1.0, kind="link")
    E = bud.n_edges
    center = bud.even_split()
    for jac, off in ((-np.ones((2, E)), np.array([1.0, 0.0])), (np.zeros((1, E)), np.array([0.0])),
                     (np.where(np.arange(E) % 3 == 0, -1.0, 0.0)[None, :], np.array([0.25]))):
        (wk, ik), (wn, i_n) = _both(bud, center, 0.25, jac, off, 1e3)
        assert ik == i_n and wk is not None and wk.tobytes() == wn.tobytes()
