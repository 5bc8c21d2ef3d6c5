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

Each right-hand side costs O(|E|) (edge gathers and one ``bincount`` per vector) and is
evaluated on the state clipped to [0, 1] (see :meth:`Closure.rhs`). It is Lipschitz and
piecewise linear: every edge term switches branch (a *kink*) at some time, a few kinks per
node while the information spreads, and a Runge-Kutta step across a kink is only
second-order accurate whatever its order.

Integrators (``method``; docs/models-closure-integrators.md has the derivations and numbers):

- ``"RK45-kinks"`` (default): adaptive Dormand-Prince 5(4) that locates the kinks of every
  step and re-integrates the few rows around them on sub-intervals split at the kinks
  (:mod:`rhcast.comms._closure_kinks`); its step control uses the largest scaled error,
  not scipy's RMS. Default ``rtol = 3e-8``, ``atol = 3e-10``.
- ``"DOP853"``, ``"RK45"``: scipy's adaptive methods (``solve_ivp``), stepping across the
  kinks, which makes them reject many steps. Default ``rtol = 1e-10``, ``atol = 1e-12``.
- ``"rk4"``: classical RK4 with largest step ``step`` (default 0.01); its error shrinks only
  like ``step^2`` across the kinks (~2e-5 at the default step).

Accuracy contract of the default: on ``G(n, 5 / (n - 1))`` with unit rates from one
informed node, ``t`` in [0, 1], the bounds are within 1e-7 (absolute) of converged values
(measured 9e-9 to 4.4e-8 for n = 10^2, 10^3, 10^4 against RK4 with step 1e-4, itself good
to ~3e-9; within 2e-8 of DOP853 with ``rtol = 1e-12`` at n = 10^3, 10^4), and they contain
the exact marginals of random small networks (``tests/comms/test_properties.py``).
Measured on a shared 2-core machine at n = 10^4 (25,066 edges, ``t = [1]``, 451
evaluations): ~2.2 times the cost of ``"rk4"`` with step 0.01 at equal load (1.1-1.5 s under
a load of 5-8, ~0.9 s expected at a load of 2) and 36-43 times faster than ``"DOP853"``
(6,485 evaluations).

Output times may repeat: every method integrates over the distinct times and copies the
rows back.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np
from scipy.integrate import solve_ivp

from rhcast.comms import _closure_kinks as _kinks
from rhcast.comms import _jit
from rhcast.comms._validate import check_positive, check_rates, check_times, check_x0, unique_times
from rhcast.errors import InputError

__all__ = [
    "METHODS", "DEFAULT_METHOD", "RMCSolution", "Closure", "bounds", "solve", "expected_informed_bounds",
    "edge_terms", "assemble_rhs", "rk4_step",
]

#: Integrators accepted by ``method``.
METHODS = ("RK45-kinks", "DOP853", "RK45", "rk4")

#: The integrator used when ``method`` is not given.
DEFAULT_METHOD = "RK45-kinks"

#: Default ``(rtol, atol)`` of the adaptive methods.
DEFAULT_TOLERANCES = {"RK45-kinks": (3e-8, 3e-10), "DOP853": (1e-10, 1e-12), "RK45": (1e-10, 1e-12)}
# (RK45-kinks bounds the largest scaled error per step, scipy's methods its RMS over 4n rows,
# so the same numbers mean different accuracies.)

#: Default largest step of ``"rk4"``.
DEFAULT_RK4_STEP = 0.01


class EdgeTerms(NamedTuple):
    """Per-edge values of one right-hand-side evaluation (edge ``e``: ``cols[e] -> rows[e]``).

    ``omu = 1 - ui`` and ``oml = 1 - li`` are per node; the rest per edge: ``a_in = min(1 - ui,
    un)[rows]``, ``a3 = ui[cols]``, ``ga = min(a_in, a3)``, ``lic = li[cols]``, ``xb = max(1 - li,
    ln)[rows] + lic - 1``, ``gb = max(0, xb)``, ``xc = un[rows] + li[cols] - 1``, ``gc = max(0, xc)``,
    ``d1 = ln[rows]``, ``gd = min(d1, a3)``.
    """

    omu: np.ndarray
    oml: np.ndarray
    a_in: np.ndarray
    a3: np.ndarray
    ga: np.ndarray
    lic: np.ndarray
    xb: np.ndarray
    gb: np.ndarray
    xc: np.ndarray
    gc: np.ndarray
    d1: np.ndarray
    gd: np.ndarray


def edge_terms(yc: np.ndarray, n: int, rows: np.ndarray, cols: np.ndarray) -> EdgeTerms:
    """The edge terms of the closure at a clipped stacked state ``yc = [ui, li, un, ln]``.

    The one implementation of the right-hand side's arithmetic: :meth:`Closure.rhs` and the
    sensitivity code (:mod:`rhcast.comms.closure_sensitivity`) both call it.
    """
    ui, li, un, ln = yc[:n], yc[n : 2 * n], yc[2 * n : 3 * n], yc[3 * n :]
    omu = 1.0 - ui
    a_in = np.minimum(omu, un)[rows]
    a3 = ui[cols]
    ga = np.minimum(a_in, a3)
    oml = 1.0 - li
    lic = li[cols]
    xb = np.maximum(oml, ln)[rows] + lic - 1.0
    gb = np.maximum(0.0, xb)
    xc = un[rows] + lic - 1.0
    gc = np.maximum(0.0, xc)
    d1 = ln[rows]
    gd = np.minimum(d1, a3)
    return EdgeTerms(omu, oml, a_in, a3, ga, lic, xb, gb, xc, gc, d1, gd)


def assemble_rhs(n: int, rows: np.ndarray, w: np.ndarray | None, T: EdgeTerms) -> np.ndarray:
    """Sum the weighted edge terms into the right-hand side ``[ui', li', un', ln']``.

    ``w=None`` stands for unit rates (the products ``1.0 * g`` are ``g`` exactly, so this is
    the same result, one multiplication per term cheaper).
    """
    f = np.empty(4 * n)
    if w is None:
        ga, gb, gc, gd = T.ga, T.gb, T.gc, T.gd
    else:
        ga, gb, gc, gd = w * T.ga, w * T.gb, w * T.gc, w * T.gd
    f[:n] = np.bincount(rows, ga, minlength=n)
    f[n : 2 * n] = np.bincount(rows, gb, minlength=n)
    f[2 * n : 3 * n] = -np.bincount(rows, gc, minlength=n)
    f[3 * n :] = -np.bincount(rows, gd, minlength=n)
    return f


def _branch_codes(T: EdgeTerms, yc: np.ndarray, n: int, rows: np.ndarray) -> np.ndarray:
    """Branch code of every term of the edges of ``T`` (see :meth:`Closure.rhs_codes`)."""
    tol = _kinks.TIE_TOL
    li, un = yc[n : 2 * n], yc[2 * n : 3 * n]
    out = np.empty((4, rows.size), dtype=np.int8)
    lim = T.ga + tol
    # a: 0 if 1 - ui_i is optimal (within tol), else 1 if un_i is, else 2 (the sender's ui_j)
    np.multiply(T.omu[rows] > lim, np.add(un[rows] > lim, 1, dtype=np.int8), out=out[0])
    # b: 0 if 0 is optimal, else 1 if li_j - li_i is, else 2
    np.multiply(T.gb > tol, np.add(T.lic - li[rows] < T.gb - tol, 1, dtype=np.int8), out=out[1])
    out[2] = T.gc > tol
    out[3] = T.d1 > T.gd + tol
    return out


def rk4_step(f, y: np.ndarray, hh: float) -> np.ndarray:
    """One classical RK4 step of length ``hh`` for the autonomous field ``f(y)``.

    Shared by ``method="rk4"`` and the closure's sensitivity code, which differentiates
    exactly this map.
    """
    k1 = f(y)
    k2 = f(y + hh / 2 * k1)
    k3 = f(y + hh / 2 * k2)
    k4 = f(y + hh * k3)
    return y + hh / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


_NO_CODES = np.empty((4, 0), dtype=np.int8)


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
        self._w = None if np.all(self.w == 1.0) else self.w  # unit rates: skip the products
        # the compiled right-hand side always multiplies (by exactly 1.0 for unit rates: the same bits)
        self._w_or_ones = np.ascontiguousarray(self.w)

    @cached_property
    def _incidence(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Edges by receiver (their order: ``indptr``) and by sender (``order``, ``indptr``)."""
        n = self.n
        in_indptr = np.concatenate(([0], np.cumsum(np.bincount(self.rows, minlength=n))))
        out_order = np.argsort(self.cols, kind="stable")
        out_indptr = np.concatenate(([0], np.cumsum(np.bincount(self.cols, minlength=n))))
        return in_indptr, out_order, out_indptr

    @staticmethod
    def initial(x0: np.ndarray) -> np.ndarray:
        """Stacked initial state ``[ui, li, un, ln]`` for a known 0/1 state ``x0``."""
        x = np.asarray(x0, dtype=np.float64)
        return np.concatenate([x, x, 1.0 - x, 1.0 - x])

    def rhs(self, t: float, y: np.ndarray) -> np.ndarray:
        """Right-hand side of the 4n ODEs at stacked state ``y``."""
        # Every variable bounds a probability, so only its value in [0, 1] is meaningful.
        # Clipping here also removes an instability: a lower bound rounded above 1 (or an
        # upper bound below 0) would otherwise feed back on itself and grow exponentially.
        kern = _jit.kernel("closure_rhs_codes")
        if kern is not None:
            f = np.empty(4 * self.n)
            kern(y, self.n, self.rows, self.cols, self._w_or_ones, 0.0, False, f, _NO_CODES)
            return f
        yc = np.clip(y, 0.0, 1.0)
        return assemble_rhs(self.n, self.rows, self._w, edge_terms(yc, self.n, self.rows, self.cols))

    def rhs_codes(self, y: np.ndarray, codes: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """The right-hand side and, if ``codes``, the branch code of every edge term.

        Returns:
            ``(f, codes)``: ``f`` as :meth:`rhs`; ``codes`` of shape ``(4, E)`` (int8), row
            ``k`` for the ``ui, li, un, ln`` equation, the index of the optimal candidate of
            each term (see :mod:`rhcast.comms._closure_kinks`; ties within
            ``TIE_TOL`` go to the lower index), or None.
        """
        n, r, c = self.n, self.rows, self.cols
        kern = _jit.kernel("closure_rhs_codes")
        if kern is not None:
            f = np.empty(4 * n)
            out = np.empty((4, r.size), dtype=np.int8) if codes else np.empty((4, 0), dtype=np.int8)
            kern(y, n, r, c, self._w_or_ones, _kinks.TIE_TOL, bool(codes), f, out)
            return f, (out if codes else None)
        yc = np.clip(y, 0.0, 1.0)
        T = edge_terms(yc, n, r, c)
        f = assemble_rhs(n, r, self._w, T)
        return f, (_branch_codes(T, yc, n, r) if codes else None)

    def rhs_codes_update(self, y: np.ndarray, f: np.ndarray, codes: np.ndarray, changed: np.ndarray) -> None:
        """Update ``f`` and ``codes`` in place after the state entries ``changed`` of ``y`` moved.

        Only the edges into the nodes that read a changed entry are recomputed, with the
        arithmetic of :meth:`rhs_codes`, so the result is the full evaluation's bit for bit.
        """
        n, r = self.n, self.rows
        nodes = np.unique(changed % n)
        in_indptr, out_order, out_indptr = self._incidence
        out_edges = out_order[_kinks._gather_range(out_indptr, nodes)]
        readers = np.unique(np.concatenate([nodes, r[out_edges]]))
        e = _kinks._gather_range(in_indptr, readers)  # every edge into those nodes, in order
        if e.size == 0:
            return
        re, ce = r[e], self.cols[e]
        kern = _jit.kernel("closure_rhs_codes")
        if kern is not None:
            fs = np.empty(4 * n)
            cs = np.empty((4, e.size), dtype=np.int8)
            kern(y, n, re, ce, self._w_or_ones[e], _kinks.TIE_TOL, True, fs, cs)
        else:
            yc = np.clip(y, 0.0, 1.0)
            T = edge_terms(yc, n, re, ce)
            fs = assemble_rhs(n, re, None if self._w is None else self._w[e], T)
            cs = _branch_codes(T, yc, n, re)
        for k in range(4):
            f[k * n + readers] = fs[k * n + readers]
        codes[:, e] = cs

    def integrate(self, y0: np.ndarray, t: np.ndarray, *, method: str = DEFAULT_METHOD,
                  rtol: float | None = None, atol: float | None = None, step: float | None = None
                  ) -> tuple[np.ndarray, int, int]:
        """Integrate from ``y0`` at time 0 to every time in the non-decreasing ``t``.

        Returns:
            ``(Y, nfev, nlocal)``: ``Y`` of shape ``(len(t), 4n)``, clipped to ``[0, 1]``;
            full right-hand-side evaluations; local-subsystem evaluations (``"RK45-kinks"``
            only, else 0).
        """
        if method not in METHODS:
            raise InputError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
        t = np.asarray(t, dtype=np.float64)
        times, inverse = unique_times(t)
        if method == "rk4":
            h = DEFAULT_RK4_STEP if step is None else check_positive(step, "step")
            kernel = functools.partial(_jit.closure_rk4, n=self.n, rows=self.rows, cols=self.cols, w=self._w)
            Y, nfev = _rk4(lambda y: self.rhs(0.0, y), y0, times, h, kernel=kernel)
            return Y[inverse], nfev, 0
        d_rtol, d_atol = DEFAULT_TOLERANCES[method]
        rtol = d_rtol if rtol is None else check_positive(rtol, "rtol")
        atol = d_atol if atol is None else check_positive(atol, "atol", allow_zero=True)
        if float(times[-1]) <= 0.0:
            return np.repeat(np.clip(y0, 0.0, 1.0)[None, :], t.size, axis=0), 0, 0
        if method == "RK45-kinks":
            integ = _kinks.KinkRK45(self.n, self.rows, self.cols, self.w, self.rhs_codes, self.rhs_codes_update)
            Y, stats = integ.integrate(y0, times, rtol=rtol, atol=atol,
                                       max_step=MAX_STEP_RATE / integ.lam if integ.lam > 0 else np.inf)
            return np.clip(Y[inverse], 0.0, 1.0), stats.nfev, stats.nlocal
        sol = solve_ivp(self.rhs, (0.0, float(times[-1])), y0, method=method, t_eval=times, rtol=rtol, atol=atol)
        if not sol.success:  # pragma: no cover - explicit RK on a Lipschitz field does not fail
            raise RuntimeError(f"moment-closure integration failed: {sol.message}")
        return np.clip(sol.y.T[inverse], 0.0, 1.0), int(sol.nfev), 0


#: ``"RK45-kinks"`` takes steps of at most ``MAX_STEP_RATE / lam`` (``lam``: the largest
#: total in-rate of a node), which keeps the switching times per step and cluster few.
MAX_STEP_RATE = 1.0


def _rk4(f, y0, t, h, kernel=None):
    """Classical RK4 with steps of at most ``h`` that land exactly on every (distinct) output time.

    ``kernel(y, hh=..., steps=...)``: the same steps compiled (:func:`rhcast.comms._jit.closure_rk4`),
    or ``None`` where it is unavailable; the numpy loop over ``rk4_step`` otherwise.
    """
    Y = np.empty((t.size, y0.size))
    y, tc, nfev = y0.copy(), 0.0, 0
    for k, tk in enumerate(t):
        span = tk - tc
        if span > 0:
            steps = int(np.ceil(span / h - 1e-12))
            hh = span / steps
            fast = None if kernel is None else kernel(y, hh=hh, steps=steps)
            if fast is not None:
                y = fast
                nfev += 4 * steps
            else:
                for _ in range(steps):
                    y = rk4_step(f, y, hh)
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
        nfev: number of evaluations of the full right-hand side.
        method: integrator used.
        nlocal: evaluations of a local subsystem's right-hand side (``"RK45-kinks"``;
            each covers the few rows around the switching terms of one step).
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
    nlocal: int = 0

    @property
    def q_upper(self) -> np.ndarray:
        """Upper bound on ``q_i = Pr(X_i = 0)``: ``min(un_i, 1 - li_i)``."""
        return 1.0 - self.lower


def solve(W, x0, t, *, method: str = DEFAULT_METHOD, rtol: float | None = None, atol: float | None = None,
          step: float | None = None) -> RMCSolution:
    """Integrate the robust moment closure and return all four bound vectors.

    Args:
        W: ``(n, n)`` rate matrix, ``W[i, j]`` = Poisson rate of j -> i (dense or sparse).
        x0: 0/1 vector of length ``n`` with at least one 1.
        t: non-decreasing 1-D array of times >= 0 (repeats allowed).
        method: one of :data:`METHODS`: ``"RK45-kinks"`` (default: adaptive, resolves the
            kinks locally), ``"DOP853"`` and ``"RK45"`` (scipy, adaptive), ``"rk4"`` (fixed step).
        rtol, atol: tolerances of the adaptive methods (None: :data:`DEFAULT_TOLERANCES`).
        step: largest step of ``"rk4"`` (None: :data:`DEFAULT_RK4_STEP`).

    Raises:
        InputError: bad ``W``, ``x0``, ``t``, ``method``, ``rtol``, ``atol`` or ``step``.
    """
    closure = Closure(W)
    x = check_x0(x0, closure.n)
    times = check_times(t)
    Y, nfev, nlocal = closure.integrate(Closure.initial(x), times, method=method, rtol=rtol, atol=atol,
                                        step=step)
    n = closure.n
    ui, li, un, ln = Y[:, :n], Y[:, n : 2 * n], Y[:, 2 * n : 3 * n], Y[:, 3 * n :]
    lower = np.maximum(li, 1.0 - un)
    upper = np.minimum(ui, 1.0 - ln)
    return RMCSolution(t=times, ui=ui, li=li, un=un, ln=ln, lower=lower, upper=upper, nfev=nfev, method=method,
                       nlocal=nlocal)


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
