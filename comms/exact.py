"""Exact 2^n-state continuous-time Markov chain of SI broadcast (docs/models.md).

State ``s = sum_k X_k 2^k``. From ``s``, an uninformed node ``m`` becomes informed at rate
``lambda_m(s) = sum_k W[m, k] X_k``. Informed nodes stay informed, so from a known state
``X(0)`` only its supersets are reachable: with ``m_free`` uninformed nodes the chain has
``2^m_free`` states, indexed here by the bits of the uninformed nodes only.

The generator is never stored as a matrix: its action uses the bit structure (one strided
numpy operation per uninformed node), and transient distributions come from
uniformization with a stated truncation error, so the result is exact to ``tol`` in total
variation. :meth:`ReachableChain.generator` builds the sparse matrix for inspection.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from rhcast.comms._validate import check_rates, check_times, check_x0, unique_times
from rhcast.errors import ExactLimitError

__all__ = [
    "EXACT_MAX_UNINFORMED",
    "ReachableChain",
    "marginals",
    "broadcast_cdf",
    "expected_broadcast_time",
    "expected_informed",
    "reachable",
]

#: Largest number of uninformed nodes the exact chain accepts (2^22 = 4.2 M states, ~1 GB).
EXACT_MAX_UNINFORMED = 22

#: Default bound on the total-variation error added by each propagation (one per output time).
DEFAULT_TOL = 1e-13

# Largest uniformization horizon Lambda * h taken in one Poisson series (keeps e^-x > 0).
_MAX_POISSON_MEAN = 300.0


def reachable(W: sp.csr_matrix, informed: np.ndarray) -> np.ndarray:
    """Boolean mask of the nodes reachable from ``informed`` along positive rates."""
    # csgraph edge a -> b is A[a, b]; our edge j -> i is W[i, j] > 0, so traverse W^T.
    A = sp.csr_matrix(W.T != 0, dtype=np.float64)
    d = dijkstra(A, directed=True, indices=np.flatnonzero(informed), unweighted=True, min_only=True)
    return np.isfinite(d)


#: Chains with at most this many uninformed nodes keep their sparse pattern cached (a 2^16-state
#: pattern is ~8 MB); the controller assembles the same pattern at every prediction. Larger
#: chains are assembled without it.
_PATTERN_CACHE_MAX_M = 16


def _pattern(m: int, transpose: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR pattern of ``Q`` (or ``Q^T``) on ``2^m`` states, and where each entry's value comes from.

    Returns:
        ``(indptr, indices, gather)``, read-only: entry ``e`` of the matrix is entry
        ``gather[e]`` of ``[rates[0], ..., rates[m - 1], diagonal]`` (flattened, ``(m + 1) 2^m``).
        Rows are sorted by column (see :meth:`ReachableChain._assemble`).
    """
    N = 1 << m
    b = np.arange(N, dtype=np.int64)
    cols = np.empty((N, m + 1), dtype=np.int64)
    src = np.empty((N, m + 1), dtype=np.int64)
    keep = np.empty((N, m + 1), dtype=bool)
    diag = m * N + b
    if transpose:
        for j, k in enumerate(range(m - 1, -1, -1)):
            bit = 1 << k
            keep[:, j] = (b & bit) != 0
            cols[:, j] = b - bit
            src[:, j] = k * N + (b - bit) % N  # rates[k][b - 2^k]
        cols[:, m], src[:, m], keep[:, m] = b, diag, True
    else:
        cols[:, 0], src[:, 0], keep[:, 0] = b, diag, True
        for k in range(m):
            bit = 1 << k
            keep[:, k + 1] = (b & bit) == 0
            cols[:, k + 1] = b + bit
            src[:, k + 1] = k * N + b
    counts = keep.sum(axis=1)
    nnz = int(counts.sum())
    itype = np.int32 if nnz < 2**31 else np.int64
    indptr = np.zeros(N + 1, dtype=itype)
    np.cumsum(counts, out=indptr[1:])
    indices = cols[keep].astype(itype)
    gather = src[keep]
    for a in (indptr, indices, gather):
        a.setflags(write=False)
    return indptr, indices, gather


_pattern_cached = functools.lru_cache(maxsize=8)(_pattern)  # (m, transpose) keys


@dataclass(frozen=True)
class ReachableChain:
    """The SI chain restricted to the supersets of an initial informed set.

    Local state ``b`` (``0 <= b < 2^m``) has bit ``k`` set when ``free[k]`` is informed.

    Attributes:
        n: number of nodes.
        informed: boolean mask of the initially informed nodes.
        free: indices of the initially uninformed nodes (length ``m``).
        rates: array ``(m, 2^m)``; ``rates[k, b]`` is the rate at which ``free[k]`` becomes
            informed from local state ``b`` (zero where it already is).
        total: array ``(2^m,)``; total exit rate of each state (``-Q[b, b]``).
    """

    n: int
    informed: np.ndarray
    free: np.ndarray
    rates: np.ndarray
    total: np.ndarray

    @classmethod
    def build(cls, W, x0, *, max_uninformed: int = EXACT_MAX_UNINFORMED) -> "ReachableChain":
        """Build the chain for rate matrix ``W`` (``W[i, j]`` = rate j -> i) from state ``x0``.

        Raises:
            InputError: bad ``W`` or ``x0``.
            ExactLimitError: more than ``max_uninformed`` uninformed nodes.
        """
        Ws, n = check_rates(W, sparse=True)
        x = check_x0(x0, n)
        free = np.flatnonzero(~x)
        m = free.size
        if m > max_uninformed:
            raise ExactLimitError(
                f"x0 leaves {m} of n = {n} nodes uninformed: the exact chain would have 2^{m} states, "
                f"beyond the limit of {max_uninformed} uninformed nodes (2^{max_uninformed} states). "
                "Use rhcast.comms.moment_closure.bounds (scales to 10^4+ nodes) or "
                "rhcast.comms.stochastic for Monte Carlo."
            )
        inf_idx = np.flatnonzero(x)
        base = np.asarray(Ws[free][:, inf_idx].sum(axis=1)).ravel() if m else np.zeros(0)
        Wff = Ws[free][:, free].toarray() if m else np.zeros((0, 0))
        rates = np.empty((m, 1 << m))
        for k in range(m):
            arr = np.array([base[k]])
            for l in range(m):
                arr = np.concatenate([arr, arr + Wff[k, l]])
            # zero the rate where free[k] is already informed (bit k set)
            arr.reshape(-1, 2, 1 << k)[:, 1, :] = 0.0
            rates[k] = arr
        total = rates.sum(axis=0) if m else np.zeros(1)
        for a in (x, free, rates, total):
            a.setflags(write=False)
        return cls(n=n, informed=x, free=free, rates=rates, total=total)

    # ------------------------------------------------------------------ structure
    @property
    def m(self) -> int:
        """Number of initially uninformed nodes."""
        return int(self.free.size)

    @property
    def n_states(self) -> int:
        """Number of reachable states, ``2^m``."""
        return 1 << self.m

    @property
    def full(self) -> int:
        """Local index of the all-informed (absorbing) state."""
        return self.n_states - 1

    def initial(self) -> np.ndarray:
        """Probability vector concentrated on the initial state (local index 0)."""
        v = np.zeros(self.n_states)
        v[0] = 1.0
        return v

    def generator(self) -> sp.csr_matrix:
        """The generator ``Q`` as a sparse CSR matrix, rows = from, over the reachable states.

        Row ``b`` holds the diagonal ``-total[b]`` and one entry per uninformed bit ``k`` of
        ``b`` (column ``b + 2^k``, possibly an explicit zero), in increasing column order.
        """
        return self._assemble(transpose=False, uniformized=False)

    @cached_property
    def uniform_rate(self) -> float:
        """Uniformization rate ``Lambda``: the largest total exit rate of any state."""
        return float(self.total.max())

    def _assemble(self, *, transpose: bool, uniformized: bool) -> sp.csr_matrix:
        """``Q`` or the jump matrix ``P = I + Q / Lambda`` (``^T`` if ``transpose``), as CSR.

        Sorted column indices: the ``Q`` / ``P`` row ``b`` holds ``b`` then ``b + 2^k`` (bit
        ``k`` clear, increasing ``k``); the transposed row ``b`` holds ``b - 2^k`` (bit ``k``
        set, decreasing ``k``) then ``b``. The pattern depends on ``m`` alone: up to
        :data:`_PATTERN_CACHE_MAX_M` uninformed nodes it is cached (:func:`_pattern`) and the
        values are one gather from ``rates / Lambda`` and the diagonal; larger chains are
        built in one pass (a cached pattern would be too large, and the series dominate).
        Both give the same matrix bit for bit.
        """
        N, m = self.n_states, self.m
        lam = max(self.uniform_rate, 1e-300) if uniformized else 1.0
        M = sp.csr_matrix((N, N))
        if m <= _PATTERN_CACHE_MAX_M:
            indptr, indices, gather = _pattern_cached(m, transpose)
            ext = np.empty((m + 1) * N)
            np.divide(self.rates.ravel(), lam, out=ext[: m * N])
            np.subtract(1.0 if uniformized else 0.0, self.total / lam, out=ext[m * N :])
            M.indptr, M.indices, M.data = indptr, indices, ext[gather]
            M.has_sorted_indices = True
            return M
        b = np.arange(N, dtype=np.int64)
        cols = np.empty((N, m + 1), dtype=np.int32)
        vals = np.empty((N, m + 1))
        keep = np.empty((N, m + 1), dtype=bool)
        diag = (1.0 if uniformized else 0.0) - self.total / lam
        if transpose:
            for j, k in enumerate(range(m - 1, -1, -1)):
                bit = 1 << k
                keep[:, j] = (b & bit) != 0
                cols[:, j] = b - bit
                vals[:, j] = np.roll(self.rates[k], bit) / lam  # rates[k][b - 2^k]
            cols[:, m], vals[:, m], keep[:, m] = b, diag, True
        else:
            cols[:, 0], vals[:, 0], keep[:, 0] = b, diag, True
            for k in range(m):
                bit = 1 << k
                keep[:, k + 1] = (b & bit) == 0
                cols[:, k + 1] = b + bit
                vals[:, k + 1] = self.rates[k] / lam
        indptr = np.zeros(N + 1, dtype=np.int64)
        np.cumsum(keep.sum(axis=1), out=indptr[1:])
        M.indptr = indptr.astype(np.int32) if indptr[-1] < 2**31 else indptr
        M.indices = cols[keep] if indptr[-1] < 2**31 else cols[keep].astype(np.int64)
        M.data = vals[keep]
        M.has_sorted_indices = True
        return M

    @cached_property
    def P(self) -> sp.csr_matrix:
        """Uniformized jump matrix ``P = I + Q / Lambda`` (rows = from), built once."""
        return self._assemble(transpose=False, uniformized=True)

    @cached_property
    def PT(self) -> sp.csr_matrix:
        """``P^T`` as CSR (the forward propagation operator), built once."""
        return self._assemble(transpose=True, uniformized=True)

    # ------------------------------------------------------------------ operators
    def forward(self, v: np.ndarray) -> np.ndarray:
        """``Q^T v``: the time derivative of a distribution ``v`` (Kolmogorov forward)."""
        out = -self.total * v
        for k in range(self.m):
            B = 1 << k
            flow = (self.rates[k] * v).reshape(-1, 2, B)[:, 0, :]
            out.reshape(-1, 2, B)[:, 1, :] += flow
        return out

    def backward(self, c: np.ndarray) -> np.ndarray:
        """``Q c``: the time derivative of an expected reward ``c`` (Kolmogorov backward)."""
        out = -self.total * c
        for k in range(self.m):
            B = 1 << k
            out.reshape(-1, 2, B)[:, 0, :] += (
                self.rates[k].reshape(-1, 2, B)[:, 0, :] * c.reshape(-1, 2, B)[:, 1, :]
            )
        return out

    def _uniformize(self, v: np.ndarray, h: float, P: sp.csr_matrix, tol: float) -> np.ndarray:
        lam = self.uniform_rate
        if h <= 0 or lam <= 0:
            return v.copy()
        steps = max(1, int(np.ceil(lam * h / _MAX_POISSON_MEAN)))
        a = lam * h / steps
        tol = tol / steps  # keep the summed truncation error of all series below tol
        for _ in range(steps):
            term = v
            w = np.exp(-a)
            acc = w * term
            cum = w
            k = 0
            # stop once the Poisson mass left out is below tol (the TV error bound)
            while 1.0 - cum > tol and k < 10_000:
                k += 1
                term = P @ term
                w *= a / k
                acc += w * term
                cum += w
            v = acc
        return v

    def propagate(self, v: np.ndarray, h: float, *, tol: float = DEFAULT_TOL) -> np.ndarray:
        """Distribution after time ``h`` from distribution ``v``: ``v expm(Q h)``."""
        return self._uniformize(np.asarray(v, dtype=np.float64), float(h), self.PT, tol)

    def propagate_back(self, c: np.ndarray, h: float, *, tol: float = DEFAULT_TOL) -> np.ndarray:
        """Expected reward ``expm(Q h) c`` (``c`` indexed by the final state)."""
        return self._uniformize(np.asarray(c, dtype=np.float64), float(h), self.P, tol)

    def node_marginals(self, v: np.ndarray) -> np.ndarray:
        """``E[X_i]`` for every node ``i`` (length ``n``) under the distribution ``v``."""
        out = self.informed.astype(np.float64)
        for k, node in enumerate(self.free):
            out[node] = v.reshape(-1, 2, 1 << k)[:, 1, :].sum()
        return np.clip(out, 0.0, 1.0)

    def hitting_time(self) -> np.ndarray:
        """Expected time to the all-informed state from every local state.

        Solves ``(-Q_TT) h = 1`` on the transient states. Transitions only add bits, so the
        system is triangular and is solved level by level (decreasing number of set bits).
        Entries are ``inf`` where the full state cannot be reached.
        """
        N, m = self.n_states, self.m
        h = np.zeros(N)
        if m == 0:
            return h
        b = np.arange(N)
        pop = np.zeros(N, dtype=np.int64)
        for k in range(m):
            pop += (b >> k) & 1
        order = np.argsort(pop, kind="stable")
        bounds_ = np.searchsorted(pop[order], np.arange(m + 2))
        with np.errstate(divide="ignore", invalid="ignore"):
            for level in range(m - 1, -1, -1):
                idx = order[bounds_[level] : bounds_[level + 1]]
                acc = np.ones(idx.size)
                for k in range(m):
                    r = self.rates[k, idx]
                    nz = r > 0
                    acc[nz] += r[nz] * h[idx[nz] | (1 << k)]
                tot = self.total[idx]
                h[idx] = np.where(tot > 0, acc / tot, np.inf)
        return h


def _transients(W, x0, t, tol):
    """The chain and its transient distribution at every time in ``t``.

    Propagates over the distinct times only and repeats the result for equal ones (as every
    model does with repeated output times).
    """
    chain = ReachableChain.build(W, x0)
    times, inverse = unique_times(check_times(t))
    v, prev, dists = chain.initial(), 0.0, []
    for tk in times:
        v = chain.propagate(v, tk - prev, tol=tol)
        prev = tk
        dists.append(v)
    return chain, [dists[k] for k in inverse]


def marginals(W, x0, t, *, tol: float = DEFAULT_TOL) -> np.ndarray:
    """Exact ``E[X_i(t) | X(0) = x0]`` from the 2^n-state chain.

    Args:
        W: ``(n, n)`` rate matrix, ``W[i, j]`` = Poisson rate of j -> i (dense or sparse).
        x0: 0/1 vector of length ``n`` with at least one 1 (the informed nodes at t = 0).
        t: non-decreasing 1-D array of times >= 0 (repeats allowed: equal times give equal rows).
        tol: bound on the total-variation error added from one output time to the next (the
            distribution at the ``k``-th distinct time is within ``k * tol``; docs/models.md).

    Returns:
        Array ``(len(t), n)``; row ``k`` holds ``Pr(X_i(t_k) = 1)``.

    Raises:
        InputError: bad ``W``, ``x0`` or ``t``.
        ExactLimitError: more than :data:`EXACT_MAX_UNINFORMED` uninformed nodes.

    Example:
        >>> import numpy as np
        >>> W = np.array([[0.0, 0.0], [2.0, 0.0]])  # 0 -> 1 at rate 2
        >>> p = marginals(W, [1, 0], [0.0, 0.5])
        >>> bool(np.isclose(p[1, 1], 1 - np.exp(-1.0)))
        True
    """
    chain, dists = _transients(W, x0, t, tol)
    return np.array([chain.node_marginals(v) for v in dists])


def expected_informed(W, x0, t, *, tol: float = DEFAULT_TOL) -> np.ndarray:
    """Exact ``E[S(t)]``, the expected number of informed nodes, shape ``(len(t),)``."""
    return marginals(W, x0, t, tol=tol).sum(axis=1)


def broadcast_cdf(W, x0, t, *, tol: float = DEFAULT_TOL) -> np.ndarray:
    """Exact ``Pr(t_b <= t)``: the probability that every node is informed by time ``t``.

    Arguments as in :func:`marginals`. Returns an array of shape ``(len(t),)``.
    """
    chain, dists = _transients(W, x0, t, tol)
    return np.clip(np.array([v[chain.full] for v in dists]), 0.0, 1.0)


def expected_broadcast_time(W, x0) -> float:
    """Exact ``E[t_b]`` for constant rates, from the hitting-time linear system.

    Returns ``inf`` when some node cannot be reached from the informed set along positive
    rates, and ``0.0`` when every node is informed already.

    Raises:
        InputError: bad ``W`` or ``x0``.
        ExactLimitError: more than :data:`EXACT_MAX_UNINFORMED` uninformed nodes.
    """
    Ws, n = check_rates(W, sparse=True)
    x = check_x0(x0, n)
    if not reachable(Ws, x).all():
        return float("inf")
    chain = ReachableChain.build(Ws, x)
    return float(chain.hitting_time()[0])
