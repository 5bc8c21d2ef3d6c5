"""The in-place sparse products on every kind of input (found by mutation testing, docs/testing.md).

Each product is compared with dense algebra on inputs the compiled kernel cannot take in
place (mixed index dtypes, non-float64 data, non-contiguous operands and outputs), with the
compiled kernels on and off; the import-time probe accepts scipy's kernels exactly when
they reproduce the public product.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from rhcast.comms import _kernels
from tests.comms.test_kernels import _random_csr, kernels  # noqa: F401 - the fixture: both product paths


def _csr(rng, shape):
    return _random_csr(rng, shape, density=0.4)


def _variants(rng):
    """(indptr, indices, data, dense) of one matrix in the index and data dtypes scipy allows."""
    A = _csr(rng, (6, 4))
    D = A.toarray()
    yield A.indptr, A.indices, A.data, D
    yield A.indptr.astype(np.int64), A.indices.astype(np.int64), A.data, D
    yield A.indptr.astype(np.int64), A.indices, A.data, D  # mixed index dtypes
    yield A.indptr, A.indices.astype(np.int64), A.data, D
    data32 = A.data.astype(np.float32)
    yield A.indptr, A.indices, data32, sp.csr_matrix((data32, A.indices, A.indptr), shape=A.shape).toarray()


def test_products_on_every_input_layout_match_dense_algebra(kernels):
    rng = np.random.default_rng(7)
    for indptr, indices, data, D in _variants(rng):
        for X in (rng.random((4, 3)), np.asfortranarray(rng.random((4, 3))), rng.random((3, 4)).T,
                  rng.random((4, 6))[:, ::2], rng.random((4, 1))):
            for base in (rng.random((6, X.shape[1])), np.asfortranarray(rng.random((6, X.shape[1])))):
                out = base.copy(order="K")
                _kernels.spmm_add(indptr, indices, data, 4, X, out)
                np.testing.assert_allclose(out, base + D @ X, rtol=1e-6 if data.dtype == np.float32 else 1e-14)
                out = base.copy(order="K")
                _kernels.spmm_into(indptr, indices, data, 4, X, out)
                np.testing.assert_allclose(out, D @ X, rtol=1e-6 if data.dtype == np.float32 else 1e-14)
            # an output that is a strided view: the result must land in the caller's array
            big = rng.random((6, 2 * X.shape[1]))
            view = big[:, ::2]
            want = view + D @ X
            _kernels.spmm_add(indptr, indices, data, 4, X, view)
            np.testing.assert_allclose(big[:, ::2], want, rtol=1e-6 if data.dtype == np.float32 else 1e-14)


def test_products_into_int_and_float32_outputs_or_operands(kernels):
    rng = np.random.default_rng(8)
    A = _csr(rng, (5, 4))
    D = A.toarray()
    X32 = rng.random((4, 2)).astype(np.float32)
    out = np.zeros((5, 2))
    _kernels.spmm_into(A.indptr, A.indices, A.data, 4, X32, out)
    np.testing.assert_allclose(out, D @ X32.astype(np.float64), rtol=1e-6)
    out32 = np.ones((5, 2), dtype=np.float32)
    X = rng.random((4, 2))
    _kernels.spmm_add(A.indptr, A.indices, A.data, 4, X, out32)
    assert out32.dtype == np.float32
    np.testing.assert_allclose(out32, 1.0 + D @ X, rtol=1e-6)
    # both operands float32: no float64 array for the kernel to write into
    out32 = np.ones((5, 2), dtype=np.float32)
    _kernels.spmm_add(A.indptr, A.indices, A.data, 4, X32, out32)
    np.testing.assert_allclose(out32, 1.0 + D @ X32.astype(np.float64), rtol=1e-6)
    out32 = np.ones((5, 2), dtype=np.float32)
    _kernels.spmm_into(A.indptr, A.indices, A.data, 4, X32, out32)
    np.testing.assert_allclose(out32, D @ X32.astype(np.float64), rtol=1e-6)


def test_products_with_empty_trailing_columns_and_rows(kernels):
    # the matrix's shape comes from the caller, not from its largest stored index
    indptr = np.array([0, 2, 3, 3], dtype=np.int32)
    indices = np.array([0, 1, 1], dtype=np.int32)
    data = np.array([2.0, -1.0, 0.5])
    D = np.array([[2.0, -1.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    X = np.arange(8.0).reshape(4, 2)
    out = np.ones((3, 2))
    _kernels.spmm_add(indptr, indices, data, 4, X, out)
    np.testing.assert_array_equal(out, 1.0 + D @ X)
    _kernels.spmm_into(indptr, indices, data, 4, X, out)
    np.testing.assert_array_equal(out, D @ X)
    y = np.full(4, 7.0)
    _kernels.spmv_transpose_into(sp.csr_matrix((data, indices, indptr), shape=(3, 4)), np.array([1.0, 2.0, 3.0]), y)
    np.testing.assert_array_equal(y, D.T @ np.array([1.0, 2.0, 3.0]))


def test_transposed_product_on_every_input_layout(kernels):
    rng = np.random.default_rng(9)
    A = _csr(rng, (6, 4))
    D = A.toarray()
    for x in (rng.random(6), rng.random(12)[::2], rng.random(6).astype(np.float32)):
        for out in (np.full(4, 3.0), np.full(8, 3.0)[::2], np.full(4, 3.0, dtype=np.float32)):
            _kernels.spmv_transpose_into(A, x, out)
            np.testing.assert_allclose(out, D.T @ x.astype(np.float64),
                                       rtol=1e-6 if np.float32 in (x.dtype, out.dtype) else 1e-14)
    B = sp.csr_matrix((A.data, A.indices.astype(np.int64), A.indptr), shape=A.shape)  # mixed index dtypes
    out = np.full(4, 3.0)
    x = rng.random(6)
    _kernels.spmv_transpose_into(B, x, out)
    np.testing.assert_allclose(out, D.T @ x, rtol=1e-14)


def test_the_probe_refuses_kernels_that_do_not_reproduce_the_product(monkeypatch):
    from scipy.sparse import _sparsetools

    good_mm, good_tv = _sparsetools.csr_matvecs, _sparsetools.csc_matvec

    # scipy's public product calls these module attributes too, so a fake kernel must be
    # right on the zeroed output the public product gives it: this one assigns instead of
    # accumulating, which only an output that starts non-zero (the probe's) shows
    def assigns(n_row, n_col, n_vecs, indptr, indices, data, x, out):
        out[:] = 0.0
        good_mm(n_row, n_col, n_vecs, indptr, indices, data, x, out)

    def raises(*args):
        raise RuntimeError("no such kernel")

    monkeypatch.setattr(_sparsetools, "csr_matvecs", assigns)
    assert _kernels._probe() == (None, good_tv)
    monkeypatch.setattr(_sparsetools, "csr_matvecs", raises)
    monkeypatch.setattr(_sparsetools, "csc_matvec", raises)
    assert _kernels._probe() == (None, None)
    monkeypatch.setattr(_sparsetools, "csr_matvecs", good_mm)
    monkeypatch.setattr(_sparsetools, "csc_matvec", raises)
    probed = _kernels._probe()
    assert probed == (good_mm, None)
    monkeypatch.setattr(_sparsetools, "csc_matvec", good_tv)  # the public product needs it
    # one kernel refused: not "available", and every product is still right
    monkeypatch.setattr(_kernels, "_PROBED", probed)
    _kernels.use_compiled(True)
    try:
        assert not _kernels.compiled_available()
        rng = np.random.default_rng(3)
        A = _csr(rng, (5, 4))
        X, x = rng.random((4, 3)), rng.random(5)
        out, y = np.zeros((5, 3)), np.zeros(4)
        _kernels.spmm_into(A.indptr, A.indices, A.data, 4, X, out)
        _kernels.spmv_transpose_into(A, x, y)
        np.testing.assert_allclose(out, A.toarray() @ X, rtol=1e-14)
        np.testing.assert_allclose(y, A.toarray().T @ x, rtol=1e-14)
    finally:
        monkeypatch.undo()
        _kernels.use_compiled(True)
    assert _kernels.compiled_available() == all(k is not None for k in _kernels._probe())


def test_the_probe_accepts_scipys_kernels_exactly_when_they_reproduce_the_product():
    try:
        from scipy.sparse import _sparsetools
        found = (_sparsetools.csr_matvecs, _sparsetools.csc_matvec)
    except (ImportError, AttributeError):  # pragma: no cover - depends on the scipy build
        found = (None, None)
    mm, tv = _kernels._probe()
    assert mm is found[0] and tv is found[1]
    assert _kernels._PROBED == (mm, tv)
    assert _kernels.compiled_available() == (mm is not None and tv is not None)
    _kernels.use_compiled(False)
    try:
        assert not _kernels.compiled_available()
    finally:
        _kernels.use_compiled(True)
    assert _kernels.compiled_available() == (mm is not None and tv is not None)
