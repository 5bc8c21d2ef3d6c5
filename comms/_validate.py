"""Input checks shared by the propagation models.

Every public model function calls these at its edge, so a bad argument fails early with a
message that names the argument and says what is allowed.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from rhcast.errors import InputError

__all__ = ["check_rates", "check_x0", "check_times", "check_index", "check_edges", "as_rng"]


def check_rates(W, *, name: str = "W", sparse: bool = False):
    """Validate a rate matrix ``W[i, j]`` = rate of the transmission j -> i.

    Args:
        W: square numpy array or scipy.sparse matrix of finite non-negative rates.
        name: argument name used in error messages.
        sparse: return a CSR matrix (explicit zeros and the diagonal removed) instead of a
            dense float array.

    Returns:
        ``(W, n)`` with ``W`` as float64 CSR (``sparse=True``) or dense ndarray, diagonal zeroed.

    Raises:
        InputError: when ``W`` is not square and 2-D, or holds negative, NaN or infinite values.
    """
    if sp.issparse(W):
        M = sp.csr_matrix(W, dtype=np.float64, copy=True)
        data = M.data
    else:
        try:
            M = np.array(W, dtype=np.float64, copy=True)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{name} must be a numeric n x n array or scipy.sparse matrix") from exc
        data = M
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise InputError(f"{name} must be a square n x n matrix (W[i, j] = rate j -> i); got shape {M.shape}")
    n = M.shape[0]
    if n == 0:
        raise InputError(f"{name} must have at least one node; got shape {M.shape}")
    if not np.all(np.isfinite(data)):
        raise InputError(f"{name} must hold finite rates; found NaN or inf")
    if np.any(data < 0):
        raise InputError(f"{name} must hold non-negative rates (W[i, j] >= 0); found min {data.min():g}")
    if sparse:
        if not sp.issparse(M):
            M = sp.csr_matrix(M)
        M.setdiag(0.0)
        M.eliminate_zeros()
        M.sort_indices()
        return M, n
    if sp.issparse(M):
        M = M.toarray()
    np.fill_diagonal(M, 0.0)
    return M, n


def check_x0(x0, n: int, *, name: str = "x0") -> np.ndarray:
    """Validate an initial state: a 0/1 vector of length ``n`` with at least one 1.

    Returns:
        A boolean array of length ``n``.
    """
    try:
        x = np.asarray(x0)
    except (TypeError, ValueError) as exc:  # pragma: no cover - numpy accepts almost anything
        raise InputError(f"{name} must be a 0/1 vector of length {n}") from exc
    if x.ndim != 1 or x.shape[0] != n:
        raise InputError(f"{name} must be a 0/1 vector of length n = {n}; got shape {x.shape}")
    if x.dtype != bool:
        if not np.issubdtype(x.dtype, np.number) or not np.all((x == 0) | (x == 1)):
            raise InputError(f"{name} must hold only 0 and 1 (1 = informed)")
    xb = x.astype(bool)
    if not xb.any():
        raise InputError(f"{name} must have at least one informed node (a 1); got all zeros")
    return xb


def check_times(t, *, name: str = "t") -> np.ndarray:
    """Validate output times: a 1-D, finite, non-decreasing array of times >= 0."""
    try:
        tt = np.asarray(t, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a 1-D array of times >= 0") from exc
    if tt.ndim == 0:
        tt = tt.reshape(1)
    if tt.ndim != 1 or tt.size == 0:
        raise InputError(f"{name} must be a non-empty 1-D array of times; got shape {tt.shape}")
    if not np.all(np.isfinite(tt)):
        raise InputError(f"{name} must be finite")
    if tt[0] < 0:
        raise InputError(f"{name} must be >= 0; got {tt[0]:g}")
    if np.any(np.diff(tt) < 0):
        raise InputError(f"{name} must be non-decreasing (increasing times)")
    return tt


def check_index(a, name: str, n: int) -> np.ndarray:
    """Validate a 1-D integer array of node indices in ``[0, n)``; returns it as int64."""
    try:
        arr = np.asarray(a)
    except (TypeError, ValueError) as exc:  # pragma: no cover - numpy accepts almost anything
        raise InputError(f"{name} must be a 1-D integer array of node indices") from exc
    if arr.ndim != 1:
        raise InputError(f"{name} must be a 1-D integer array of node indices; got shape {arr.shape}")
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"{name} must hold integer node indices; got dtype {arr.dtype}")
    if arr.min() < 0 or arr.max() >= n:
        raise InputError(
            f"{name} must hold node indices in [0, n) with n = {n}; got values in [{arr.min()}, {arr.max()}]"
        )
    return arr.astype(np.int64)


def check_edges(rows, cols, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate an edge list: edge ``e`` is the rate ``W[rows[e], cols[e]]`` (cols[e] -> rows[e])."""
    r = check_index(rows, "rows", n)
    c = check_index(cols, "cols", n)
    if r.size != c.size:
        raise InputError(
            f"rows and cols must have the same length (one entry per edge); got {r.size} and {c.size}"
        )
    loops = np.flatnonzero(r == c)
    if loops.size:
        e = int(loops[0])
        raise InputError(
            f"rows and cols must not describe self-loops (W[i, i] is not a rate); "
            f"rows[{e}] = cols[{e}] = {int(r[e])}"
        )
    return r, c


def as_rng(rng) -> np.random.Generator:
    """Normalise ``rng`` (a Generator, an int seed, a SeedSequence or None) to a Generator.

    ``None`` draws fresh OS entropy (never numpy's global state); pass a seed to reproduce.
    """
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or (isinstance(rng, (int, np.integer, np.random.SeedSequence)) and not isinstance(rng, bool)):
        return np.random.default_rng(rng)
    raise InputError(f"rng must be a numpy Generator, an int seed or a SeedSequence; got {type(rng).__name__}")
