"""Sparse products that write into a preallocated output: scipy's compiled kernel or the public one.

``A @ X`` allocates its result, and at the sizes of the sensitivity code (MB-sized dense
blocks, one product per stage or per Poisson term) the page faults of a fresh allocation
cost about as much as the product. The kernels behind ``A @ X`` in scipy
(``scipy.sparse._sparsetools.csr_matvecs`` and ``csc_matvec``, private) accumulate into a
given array instead. They are probed once at import, each on a small matrix against the
public product, and used only if they reproduce it exactly; otherwise (or with
:func:`use_compiled` ``(False)``) every function here falls back to the public operators,
with the same results up to rounding.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["compiled_available", "use_compiled", "spmm_add", "spmm_into", "spmv_transpose_into"]


def _probe():
    """The private kernels, each checked on a 2 x 3 product (None where it fails)."""
    try:
        from scipy.sparse import _sparsetools

        csr_matvecs = _sparsetools.csr_matvecs
        csc_matvec = _sparsetools.csc_matvec
    except (ImportError, AttributeError):  # pragma: no cover - depends on the scipy build
        return None, None
    indptr = np.array([0, 2, 3], dtype=np.int32)
    indices = np.array([0, 2, 1], dtype=np.int32)
    data = np.array([1.0, 2.0, 3.0])
    A = sp.csr_matrix((data, indices, indptr), shape=(2, 3))
    X = np.arange(6.0).reshape(3, 2)
    x = np.array([1.5, -2.0])
    good_mm = good_tv = None
    try:
        out = np.full((2, 2), 0.5)
        csr_matvecs(2, 3, 2, indptr, indices, data, X.ravel(), out.ravel())
        if np.array_equal(out, 0.5 + A @ X):
            good_mm = csr_matvecs
    except Exception:  # pragma: no cover - depends on the scipy build
        pass
    try:
        out = np.zeros(3)
        csc_matvec(3, 2, indptr, indices, data, x, out)  # the CSR arrays of A are the CSC arrays of A^T
        if np.array_equal(out, A.T @ x):
            good_tv = csc_matvec
    except Exception:  # pragma: no cover - depends on the scipy build
        pass
    return good_mm, good_tv


_PROBED = _probe()
_CSR_MATVECS, _CSC_MATVEC = _PROBED


def compiled_available() -> bool:
    """Whether both compiled kernels passed their check and are in use."""
    return _CSR_MATVECS is not None and _CSC_MATVEC is not None


def use_compiled(enabled: bool) -> None:
    """Use the probed compiled kernels (``True``, the default) or the public fallback only."""
    global _CSR_MATVECS, _CSC_MATVEC
    _CSR_MATVECS, _CSC_MATVEC = _PROBED if enabled else (None, None)


def _ok(indptr, indices, data, *arrays) -> bool:
    """Whether the kernel can run in place on these arrays (it writes through ``out.ravel()``)."""
    return (indptr.dtype == indices.dtype and data.dtype == np.float64
            and all(a.dtype == np.float64 and a.flags.c_contiguous for a in arrays))


def spmm_add(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, n_cols: int, X: np.ndarray,
             out: np.ndarray) -> None:
    """``out += A @ X`` for the CSR matrix ``A = (data, indices, indptr)`` with ``n_cols`` columns.

    ``X`` is ``(n_cols, k)`` and ``out`` ``(n_rows, k)``; ``out`` must not share memory with ``X``.
    """
    n_rows = indptr.size - 1
    if _CSR_MATVECS is not None and _ok(indptr, indices, data, X, out):
        _CSR_MATVECS(n_rows, n_cols, X.shape[1], indptr, indices, data, X.reshape(-1), out.reshape(-1))
    else:
        out += sp.csr_matrix((data, indices, indptr), shape=(n_rows, n_cols)) @ X


def spmm_into(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, n_cols: int, X: np.ndarray,
              out: np.ndarray) -> None:
    """``out[:] = A @ X`` (see :func:`spmm_add`)."""
    if _CSR_MATVECS is not None and _ok(indptr, indices, data, X, out):
        out.fill(0.0)
        spmm_add(indptr, indices, data, n_cols, X, out)
    else:
        out[...] = sp.csr_matrix((data, indices, indptr), shape=(indptr.size - 1, n_cols)) @ X


def spmv_transpose_into(A: sp.csr_matrix, x: np.ndarray, out: np.ndarray) -> None:
    """``out[:] = A.T @ x`` for a CSR matrix ``A`` (its arrays are the CSC arrays of ``A.T``)."""
    if _CSC_MATVEC is not None and _ok(A.indptr, A.indices, A.data, x, out):
        out.fill(0.0)
        _CSC_MATVEC(A.shape[1], A.shape[0], A.indptr, A.indices, A.data, x, out)
    else:
        out[...] = A.T @ x
