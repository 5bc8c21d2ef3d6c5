"""Input checks shared by the policies: sample times, informed states, adjacency patterns.

Every message names the argument, says what is allowed and reports the offending values
(the entries themselves, not only a shape).
"""

from __future__ import annotations

import math
import sys
import warnings

import numpy as np
import scipy.sparse as sp

from rhcast.comms import _jit
from rhcast.errors import ConfigError, InputError, PatternWarning

__all__ = ["entries", "check_time", "check_state", "adjacency_pattern", "unreachable"]

#: Offending entries listed in a message before "and k more".
_SHOWN = 5


def _fmt(v) -> str:
    if isinstance(v, (float, np.floating)):
        return f"{float(v):g}"
    return repr(v.item() if isinstance(v, np.generic) else v)


def entries(name: str, a: np.ndarray, mask: np.ndarray) -> str:
    """``"x[2] = 2, x[5] = 0.5"`` for the entries of ``a`` where ``mask`` holds (first few)."""
    idx = np.argwhere(mask)
    shown = ", ".join(f"{name}[{', '.join(str(int(k)) for k in ix)}] = {_fmt(a[tuple(ix)])}"
                      for ix in idx[:_SHOWN])
    more = len(idx) - _SHOWN
    return shown + (f" and {more} more" if more > 0 else "")


def check_time(t) -> float:
    """A sample time: a finite real number >= 0.

    Raises:
        InputError: ``t`` is not a number, is NaN or infinite, or is negative.
    """
    try:
        tf = float(t)
    except (TypeError, ValueError) as exc:
        raise InputError(f"t must be a finite sample time >= 0 (seconds); got {t!r}") from exc
    if not (math.isfinite(tf) and tf >= 0.0):
        raise InputError(f"t must be a finite sample time >= 0 (seconds); got {tf!r}")
    return tf


def check_state(x, n: int, *, compiled: bool = False) -> np.ndarray:
    """An informed state: a 0/1 (or boolean) vector of length ``n`` with at least one 1.

    ``compiled=True`` checks an int64 vector by a compiled kernel when the kernels are on
    (for callers that load them anyway; the same result and errors).

    Returns:
        A boolean array of length ``n``.

    Raises:
        InputError: wrong type or length, entries other than 0 and 1 (listed), or no 1.
    """
    if compiled and type(x) is np.ndarray and x.dtype == np.int64 and x.shape == (n,):
        kern = _jit.kernel("state_i8")
        if kern is not None:  # the checks below in one compiled call (what a co-simulation passes)
            code, xb = kern(x)
            if code == 0:
                return xb
    if isinstance(x, (str, bytes)):
        raise InputError(f"x must be a 0/1 vector of length n = {n} (1 = informed); got {x!r}")
    try:
        xa = np.asarray(x)
    except (TypeError, ValueError) as exc:  # ragged lists
        raise InputError(f"x must be a 0/1 vector of length n = {n} (1 = informed); got {x!r}") from exc
    if xa.shape != (n,):
        raise InputError(f"x must be a 0/1 vector of length n = {n} (1 = informed); got shape {xa.shape}"
                         + (f": {xa.tolist()!r}" if xa.size <= 10 else ""))
    if xa.dtype != bool:
        if xa.dtype.kind not in "iufcm":  # np.issubdtype(dtype, np.number), without its cost
            raise InputError(f"x must hold only 0 and 1 (1 = informed); got dtype {xa.dtype}: {xa.tolist()!r}"[:300])
        ok = (xa == 0) | (xa == 1)
        if not ok.all():
            raise InputError(f"x must hold only 0 and 1 (1 = informed); got {entries('x', xa, ~ok)}")
    xb = xa.astype(bool)
    if not xb.any():
        raise InputError("x must have at least one informed node (a 1), the source of the broadcast; "
                         "got all zeros")
    return xb


def _is_networkx(obj) -> bool:
    return type(obj).__module__.split(".")[0] == "networkx"


def _caller_level() -> int:
    """``stacklevel`` for a warning issued by the function that calls this: the first frame
    outside the rhcast package, i.e. the user's line (however many rhcast calls lie between)."""
    frame = sys._getframe(1)
    level = 1
    while frame is not None and str(frame.f_globals.get("__name__", "")).split(".")[0] == "rhcast":
        frame = frame.f_back
        level += 1
    return level


def adjacency_pattern(adjacency, *, name: str = "adjacency") -> np.ndarray:
    """The boolean link pattern of an adjacency matrix (``[i, j]`` true when j can send to i).

    Any non-zero off-diagonal entry is a link; the diagonal (self-loops) is ignored. Entries
    other than 0 and 1 are allowed but only their pattern is used: the rates are what the
    policy decides. A :class:`~rhcast.errors.PatternWarning` is issued (once per call) when
    such weights are dropped.

    Raises:
        ConfigError: a networkx graph (name the conversion), not a square numeric matrix,
            or negative, NaN or infinite entries (listed).
    """
    if _is_networkx(adjacency):
        raise ConfigError(
            f"{name} must be an n x n numpy array or scipy.sparse matrix ({name}[i, j] = 1 when j can send "
            f"to i); got a networkx {type(adjacency).__name__}. Convert it with nx.to_numpy_array(G) "
            f"(for a DiGraph with edges sender -> receiver: nx.to_numpy_array(G).T)")
    try:
        A = adjacency.toarray() if sp.issparse(adjacency) else np.asarray(adjacency)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be an n x n numeric matrix; got {type(adjacency).__name__}") from exc
    if A.dtype != bool and not np.issubdtype(A.dtype, np.number):
        raise ConfigError(f"{name} must be an n x n numeric matrix; got dtype {A.dtype} "
                          f"({type(adjacency).__name__})")
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ConfigError(f"{name} must be a square n x n matrix; got shape {A.shape}")
    Ad = A.astype(np.float64)
    bad = ~np.isfinite(Ad) | (Ad < 0)
    if bad.any():
        raise ConfigError(f"{name} must hold finite, non-negative entries (0 = no link); got "
                          f"{entries(name, Ad, bad)}")
    off = ~np.eye(Ad.shape[0], dtype=bool)
    weighted = off & (Ad != 0) & (Ad != 1)
    if weighted.any():
        warnings.warn(f"{name} is a link pattern: entries other than 0 and 1 ({entries(name, Ad, weighted)}) "
                      "are read as links and their values dropped (the policy decides the rates)",
                      PatternWarning, stacklevel=_caller_level())
    P = Ad != 0
    np.fill_diagonal(P, False)
    return P


def unreachable(rows: np.ndarray, cols: np.ndarray, x: np.ndarray, *,
                active: np.ndarray | None = None) -> tuple[int, ...]:
    """Uninformed nodes with no path from the informed set along the edges ``cols[e] -> rows[e]``
    (only the edges where the boolean ``active`` is True, if given: then in one compiled call,
    ``unreached``, when the kernels are on)."""
    if active is not None:
        kern = _jit.kernel("unreached")
        if kern is not None:
            return tuple(kern(rows, cols, active, np.asarray(x, dtype=bool)).tolist())
        rows, cols = rows[active], cols[active]
    reached = np.asarray(x, dtype=bool).copy()
    while True:  # breadth-first, one hop per pass: at most the graph's depth in passes
        step = reached[cols] & ~reached[rows]
        if not step.any():
            break
        reached[rows[step]] = True
    return tuple(int(i) for i in np.flatnonzero(~reached))
