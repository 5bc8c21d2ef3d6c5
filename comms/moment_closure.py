"""Robust moment closure (RMC) of SI broadcast: 4n ODEs that bound every marginal.

SI case of Watkins, Nowzari and Pappas (CDC 2018), as written in docs/models.md (the
paper's Lemma 1). Four n-vectors are integrated from the known ``X(0)``: ``ui, li`` (upper
and lower bound on ``p_i = Pr(X_i = 1)``) and ``un, ln`` (upper and lower bound on
``q_i = Pr(X_i = 0)``)::

    d ui/dt =  sum_j W[i,j] * min( min(1 - ui_i, un_i), ui_j )
    d li/dt =  sum_j W[i,j] * max( 0, max(1 - li_i, ln_i) + li_j - 1 )
    d un/dt = -sum_j W[i,j] * max( 0, un_i + li_j - 1 )
    d ln/dt = -sum_j W[i,j] * min( ln_i, ui_j )

    E[X_i(t)] in [ max(li_i, 1 - un_i), min(ui_i, 1 - ln_i) ]            (Lemma 1)

Each right-hand side costs O(|E|) (edge gathers and one ``bincount`` per vector). The
right-hand side is Lipschitz but not smooth, and is evaluated on the state clipped to
[0, 1] (see :meth:`Closure.rhs`), so the integrators are explicit: an adaptive
Dormand-Prince 8(5,3) by default (tight tolerances, the bounds then hold to ~1e-10; the
kinks make it reject many steps, ~7 s at n = 10^4), or a fixed-step RK4 for speed (~0.4 s
at n = 10^4 with ``step=0.01``). RK4's error shrinks only like ``step^2`` across the kinks:
at ``step=0.01`` the upper bound can sit up to ~2e-5 below the accurate one, so use the
default wherever the bounds must hold to better than that.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from rhcast.comms._validate import check_rates, check_times, check_x0
from rhcast.errors import InputError

__all__ = ["METHODS", "RMCSolution", "Closure", "bounds", "solve", "expected_informed_bounds"]

#: Integrators accepted by ``method``.
METHODS = ("DOP853", "RK45", "rk4")


class Closure:
    """The RMC vector field for a fixed rate matrix, on the stacked state ``[ui, li, un, ln]``.

    Args:
        W: ``(n, n)`` rate matrix (``W[i, j]`` = rate j -> i), dense or sparse.
    """

    def __init__(self, W):
        Ws, n = check_rates(W, sparse=True)
        coo = Ws.tocoo()
        self.n = n
        self.rows = coo.row.astype(np.int64)
        self.cols = coo.col.astype(np.int64)
        self.w = coo.data.astype(np.float64)

    @staticmethod
    def initial(x0: np.ndarray) -> np.ndarray:
        """Stacked initial state ``[ui, li, un, ln]`` for a known 0/1 state ``x0``."""
        x = np.asarray(x0, dtype=np.float64)
        return np.concatenate([x, x, 1.0 - x, 1.0 - x])

    def rhs(self, t: float, y: np.ndarray) -> np.ndarray:
        """Right-hand side of the 4n ODEs at stacked state ``y``."""
        n, r, c, w = self.n, self.rows, self.cols, self.w
        # Every variable bounds a probability, so only its value in [0, 1] is meaningful.
        # Clipping here also removes an instability: a lower bound rounded above 1 (or an
        # upper bound below 0) would otherwise feed back on itself and grow exponentially.
        y = np.clip(y, 0.0, 1.0)
        ui, li, un, ln = y[:n], y[n : 2 * n], y[2 * n : 3 * n], y[3 * n :]
        out = np.empty(4 * n)
        out[:n] = np.bincount(r, w * np.minimum(np.minimum(1.0 - ui, un)[r], ui[c]), minlength=n)
        out[n : 2 * n] = np.bincount(
            r, w * np.maximum(0.0, np.maximum(1.0 - li, ln)[r] + li[c] - 1.0), minlength=n
        )
        out[2 * n : 3 * n] = -np.bincount(r, w * np.maximum(0.0, un[r] + li[c] - 1.0), minlength=n)
        out[3 * n :] = -np.bincount(r, w * np.minimum(ln[r], ui[c]), minlength=n)
        return out

    def integrate(self, y0: np.ndarray, t: np.ndarray, *, method: str = "DOP853", rtol: float = 1e-10,
                  atol: float = 1e-12, step: float = 0.01) -> tuple[np.ndarray, int]:
        """Integrate from ``y0`` at time 0 to every time in ``t``.

        Returns:
            ``(Y, nfev)`` with ``Y`` of shape ``(len(t), 4n)``, clipped to ``[0, 1]``.
        """
        if method not in METHODS:
            raise InputError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
        t = np.asarray(t, dtype=np.float64)
        T = float(t[-1])
        if T <= 0:
            return np.repeat(y0[None, :], t.size, axis=0), 0
        if method == "rk4":
            if not step > 0:
                raise InputError(f"step must be > 0 for method 'rk4'; got {step!r}")
            return _rk4(self.rhs, y0, t, step)
        sol = solve_ivp(self.rhs, (0.0, T), y0, method=method, t_eval=t, rtol=rtol, atol=atol)
        if not sol.success:  # pragma: no cover - explicit RK on a Lipschitz field does not fail
            raise RuntimeError(f"moment-closure integration failed: {sol.message}")
        return np.clip(sol.y.T, 0.0, 1.0), int(sol.nfev)


def _rk4(f, y0, t, h):
    """Classical RK4 with steps of at most ``h`` that land exactly on every output time."""
    Y = np.empty((t.size, y0.size))
    y, tc, nfev = y0.copy(), 0.0, 0
    for k, tk in enumerate(t):
        span = tk - tc
        if span > 0:
            steps = int(np.ceil(span / h - 1e-12))
            hh = span / steps
            for _ in range(steps):
                k1 = f(tc, y)
                k2 = f(tc + hh / 2, y + hh / 2 * k1)
                k3 = f(tc + hh / 2, y + hh / 2 * k2)
                k4 = f(tc + hh, y + hh * k3)
                y = y + hh / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                tc += hh
                nfev += 4
            tc = tk
        Y[k] = y
    return np.clip(Y, 0.0, 1.0), nfev


@dataclass(frozen=True)
class RMCSolution:
    """Robust moment-closure trajectories.

    Attributes:
        t: output times, shape ``(T,)``.
        ui, li: upper / lower bound on ``Pr(X_i = 1)``, shape ``(T, n)``.
        un, ln: upper / lower bound on ``Pr(X_i = 0)``, shape ``(T, n)``.
        lower, upper: Lemma 1 bounds on ``E[X_i(t)]``, shape ``(T, n)``.
        nfev: number of right-hand-side evaluations.
        method: integrator used.
    """

    t: np.ndarray
    ui: np.ndarray
    li: np.ndarray
    un: np.ndarray
    ln: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    nfev: int
    method: str

    @property
    def q_upper(self) -> np.ndarray:
        """Upper bound on ``q_i = Pr(X_i = 0)``: ``min(un_i, 1 - li_i)``."""
        return 1.0 - self.lower


def solve(W, x0, t, *, method: str = "DOP853", rtol: float = 1e-10, atol: float = 1e-12,
          step: float = 0.01) -> RMCSolution:
    """Integrate the robust moment closure and return all four bound vectors.

    Args:
        W: ``(n, n)`` rate matrix, ``W[i, j]`` = Poisson rate of j -> i (dense or sparse).
        x0: 0/1 vector of length ``n`` with at least one 1.
        t: non-decreasing 1-D array of times >= 0.
        method: ``"DOP853"`` (default, adaptive, accurate), ``"RK45"``, or ``"rk4"`` (fixed step).
        rtol, atol: tolerances of the adaptive methods.
        step: largest step of ``"rk4"``.

    Raises:
        InputError: bad ``W``, ``x0``, ``t`` or ``method``.
    """
    closure = Closure(W)
    x = check_x0(x0, closure.n)
    times = check_times(t)
    Y, nfev = closure.integrate(Closure.initial(x), times, method=method, rtol=rtol, atol=atol, step=step)
    n = closure.n
    ui, li, un, ln = Y[:, :n], Y[:, n : 2 * n], Y[:, 2 * n : 3 * n], Y[:, 3 * n :]
    lower = np.maximum(li, 1.0 - un)
    upper = np.minimum(ui, 1.0 - ln)
    return RMCSolution(t=times, ui=ui, li=li, un=un, ln=ln, lower=lower, upper=upper, nfev=nfev, method=method)


def bounds(W, x0, t, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """Lemma 1 bounds on every marginal: ``lower <= E[X_i(t)] <= upper``.

    Arguments as in :func:`solve`. Sums over nodes bound ``E[S(t)]``.

    Returns:
        ``(lower, upper)``, each of shape ``(len(t), n)``.

    Example:
        >>> import numpy as np
        >>> lo, up = bounds(np.array([[0.0, 0.0], [1.0, 0.0]]), [1, 0], [1.0])
        >>> bool(lo[0, 1] <= 1 - np.exp(-1.0) <= up[0, 1])
        True
    """
    sol = solve(W, x0, t, **kwargs)
    return sol.lower, sol.upper


def expected_informed_bounds(W, x0, t, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on ``E[S(t)]``, the expected number of informed nodes: ``(lower, upper)``, each ``(len(t),)``."""
    lo, up = bounds(W, x0, t, **kwargs)
    return lo.sum(axis=1), up.sum(axis=1)
