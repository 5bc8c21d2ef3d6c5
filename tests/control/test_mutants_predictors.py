"""The one-hop predictor (:mod:`rhcast.control.predictors`) against its formula.

Prompted by mutation testing (docs/testing.md): ``onehop_q`` with a 0/1 integer state, its
value at informed nodes, ``predict_q('onehop', ...)``, and the open-loop baseline, which
reports it as its ``q``.
"""

from __future__ import annotations

import numpy as np
import pytest

from rhcast.control import OpenLoop
from rhcast.control.predictors import onehop_q, predict_q


def _formula(W, x, dt):
    """``q_i = exp(-dt sum_{j informed} W_ij)`` for uninformed ``i``, 0 for informed ``i``."""
    n = len(x)
    return np.array([0.0 if x[i] else np.exp(-dt * sum(W[i, j] for j in range(n) if x[j])) for i in range(n)])


@pytest.mark.parametrize("x", [[1, 0, 0, 1], np.array([True, False, False, True]), np.array([1.0, 0.0, 0.0, 1.0])])
def test_onehop_q_is_its_formula_for_any_0_1_state(x):
    W = np.array([[0, 1.0, 0, 0.5], [2.0, 0, 0.3, 0], [0, 0.7, 0, 1.1], [0.4, 0, 0.9, 0]])
    want = _formula(W, np.asarray(x, dtype=bool), 0.8)
    np.testing.assert_allclose(onehop_q(W, x, 0.8), want, rtol=1e-15)
    np.testing.assert_allclose(predict_q("onehop", W, np.asarray(x, dtype=bool), 0.8), want, rtol=1e-15)


def test_the_open_loop_baseline_reports_the_onehop_q_of_its_rates():
    A = np.ones((4, 4)) - np.eye(4)
    ol = OpenLoop(A, mu=1.5, dt=0.5)
    x = np.array([1, 0, 1, 0], dtype=bool)
    d = ol.decide(0.0, x)
    np.testing.assert_allclose(d.q, _formula(d.W, x, 0.5), rtol=1e-15)
    assert np.all(d.q[x] == 0.0)


def test_the_onehop_jacobian_is_the_derivative_of_its_formula():
    from rhcast.control.predictors import PREDICTORS

    rng = np.random.default_rng(2)
    A = rng.random((5, 5)) < 0.6
    np.fill_diagonal(A, False)
    rows, cols = np.nonzero(A)
    omega = rng.uniform(0.1, 1.0, rows.size)
    x = np.array([1, 0, 1, 0, 0], dtype=bool)

    def W_of(w):
        W = np.zeros((5, 5))
        W[rows, cols] = w
        return W

    q, J = PREDICTORS["onehop"](W_of(omega), x, 0.7, rows, cols)
    np.testing.assert_allclose(q, _formula(W_of(omega), x, 0.7), rtol=1e-15)
    h = 1e-6
    fd = np.column_stack([(_formula(W_of(omega + h * e), x, 0.7) - _formula(W_of(omega - h * e), x, 0.7)) / (2 * h)
                          for e in np.eye(rows.size)])
    np.testing.assert_allclose(J, fd, atol=1e-8)
    _, J2 = PREDICTORS["onehop"](W_of(omega), x, 0.7, rows, cols, nodes=[3, 1])
    np.testing.assert_array_equal(J2, J[[3, 1]])


@pytest.mark.parametrize("name", ["exact", "rmc"])
def test_q_alone_is_the_predictors_q_bit_for_bit(name):
    # predict_q (what the controller's fast paths call) and the predictor with its Jacobian
    # must agree exactly, at the exact predictor's own truncation tolerance
    from rhcast.control.predictors import exact_predictor, rmc_predictor

    rng = np.random.default_rng(17)
    n = 6
    W = rng.uniform(0.1, 2.0, (n, n)) * (rng.random((n, n)) < 0.6)
    np.fill_diagonal(W, 0.0)
    rows, cols = np.nonzero(W)
    predictor = exact_predictor if name == "exact" else rmc_predictor
    for x, dt in (([1, 0, 0, 0, 0, 0], 0.7), ([1, 0, 1, 0, 0, 1], 2.5), ([0, 0, 0, 1, 0, 0], 0.05)):
        x = np.asarray(x, dtype=bool)
        q_full = predictor(W, x, dt, rows, cols)[0]
        np.testing.assert_array_equal(predict_q(name, W, x, dt), q_full)
        np.testing.assert_array_equal(predictor(W, x, dt, rows, cols, nodes=np.array([1, 4]))[0], q_full)
