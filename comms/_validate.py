"""Input checks shared by the propagation models.

Every public model function calls these at its edge, so a bad argument fails early with a
message that names the argument and says what is allowed.
"""

from __future__ import annotations

import numbers

import numpy as np
import scipy.sparse as sp

from rhcast.errors import InputError

__all__ = [
    "check_rates", "check_x0", "check_times", "unique_times", "check_index", "check_edges", "check_real",
    "check_positive", "as_rng",
]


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
            np.fill_diagonal(M, 0.0)  # on the dense copy: CSR's setdiag costs ~0.5 ms
            M = sp.csr_matrix(M)
        else:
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
    """Validate output times: a 1-D, finite, non-decreasing array of times >= 0.

    Repeated (equal) times are allowed; see :func:`unique_times`.
    """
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
        k = int(np.flatnonzero(np.diff(tt) < 0)[0])
        raise InputError(
            f"{name} must be non-decreasing (repeated times are allowed); got {name}[{k}] = {tt[k]:g} "
            f"> {name}[{k + 1}] = {tt[k + 1]:g}"
        )
    return tt


def unique_times(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct values of validated (non-decreasing) times and where each time is among them.

    Models integrate once over the distinct times and scatter back, so repeated and equal
    times cost nothing and give identical rows: ``out = per_unique[inverse]``.

    Returns:
        ``(unique, inverse)`` with ``unique[inverse] == t``.
    """
    first = np.concatenate(([True], np.diff(t) > 0))
    return t[first], np.cumsum(first) - 1


def check_real(value, name: str, *, error: type[Exception] = InputError, low: float | None = None,
               high: float | None = None, low_open: bool = False, high_open: bool = False,
               finite: bool = True) -> float:
    """Validate a real number, optionally in a range, and return it as a float.

    Accepts Python and numpy real scalars (not bool, not strings) and 0-d real arrays.

    Args:
        value: the argument.
        name: its name, used in the message.
        error: exception class raised (``InputError`` for arguments, ``ConfigError`` for
            configuration fields).
        low, high: bounds (None: unbounded).
        low_open, high_open: exclude the bound itself.
        finite: reject NaN and infinities (NaN is always rejected).

    Raises:
        error: with a message that names the argument, states the allowed values and reports
            the value, e.g. ``dt must be a finite number >= 0; got -1.0``.
    """
    if low is not None and high is not None:
        cond = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    elif low is not None:
        cond = f"{'>' if low_open else '>='} {low:g}"
    elif high is not None:
        cond = f"{'<' if high_open else '<='} {high:g}"
    else:
        cond = ""
    what = f"{name} must be {'a finite' if finite else 'a'} number{' ' + cond if cond else ''}"
    ok_type = (isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))) or (
        isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf")
    if not ok_type:
        raise error(f"{what}; got {value!r} (a {type(value).__name__})")
    v = float(value)
    bad = np.isnan(v) or (finite and not np.isfinite(v))
    if not bad and low is not None:
        bad = v <= low if low_open else v < low
    if not bad and high is not None:
        bad = v >= high if high_open else v > high
    if bad:
        raise error(f"{what}; got {value!r}")
    return v


def check_positive(value, name: str, *, error: type[Exception] = InputError, allow_zero: bool = False,
                   finite: bool = True) -> float:
    """Validate a number ``> 0`` (``>= 0`` with ``allow_zero``) and return it as a float.

    The one check for rates, horizons, steps and tolerances; see :func:`check_real` for the
    accepted types and the message (``step must be a finite number > 0; got 0.0``).
    """
    return check_real(value, name, error=error, low=0.0, low_open=not allow_zero, finite=finite)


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
