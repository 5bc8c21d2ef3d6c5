"""The in-place sparse products: compiled kernel and public fallback give the same results."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from rhcast.comms import _kernels
from rhcast.comms.closure_sensitivity import q_upper_jacobian
from tests.conftest import random_rates


@pytest.fixture(params=[True, False], ids=["compiled", "fallback"])
def kernels(request):
    _kernels.use_compiled(request.param)
    yield request.param
    _kernels.use_compiled(True)


def _random_csr(rng, shape, density=0.3):
    A = sp.random(*shape, density=density, random_state=rng, format="csr")
    A.sort_indices()
    return A


def test_products_match_dense_algebra(kernels):
    rng = np.random.default_rng(1)
    A = _random_csr(rng, (7, 5))
    D = A.toarray()
    X = rng.random((5, 3))
    out = rng.random((7, 3))
    expected = out + D @ X
    _kernels.spmm_add(A.indptr, A.indices, A.data, 5, X, out)
    np.testing.assert_allclose(out, expected, rtol=1e-14)
    _kernels.spmm_into(A.indptr, A.indices, A.data, 5, X, out)
    np.testing.assert_allclose(out, D @ X, rtol=1e-14)
    x = rng.random(7)
    y = rng.random(5)
    _kernels.spmv_transpose_into(A, x, y)
    np.testing.assert_allclose(y, D.T @ x, rtol=1e-14)
    assert _kernels.compiled_available() == kernels or not _kernels._PROBED[0]


def test_fallback_gives_the_closure_sensitivity_of_the_compiled_path():
    rng = np.random.default_rng(4)
    W = random_rates(rng, 25, 0.25)
    x0 = np.zeros(25, dtype=int)
    x0[[0, 7]] = 1
    rows, cols = np.nonzero(W)
    q1, J1 = q_upper_jacobian(W, x0, 0.6, rows, cols)
    _kernels.use_compiled(False)
    try:
        q2, J2 = q_upper_jacobian(W, x0, 0.6, rows, cols)
    finally:
        _kernels.use_compiled(True)
    np.testing.assert_array_equal(q2, q1)
    np.testing.assert_allclose(J2, J1, rtol=0, atol=1e-14)
