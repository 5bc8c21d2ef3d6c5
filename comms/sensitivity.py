"""Exact derivatives of the uninformed probabilities of the SI chain (docs/models.md, docs/controller.md).

For constant rates ``W`` held over ``[0, dt]`` and a known initial state ``x0``,
:func:`uninformed_jacobian` returns ``q_i = Pr(X_i(dt) = 0 | X(0) = x0)`` and the Jacobian
``J[i, e] = d q_i / d W[rows[e], cols[e]]`` for a list of decision edges. It is the gradient
the sequential convex controller linearises its chance constraints with.

Derivation
----------
Work on the chain of :class:`rhcast.comms.exact.ReachableChain` (local states ``s`` over the
uninformed nodes ``free``; bit ``k`` of ``s`` set when ``free[k]`` is informed), generator
``Q``, initial distribution ``v0 = e_0`` and reward ``c_i(s) = 1[bit i of s clear]``, so
``q_i = v0^T expm(Q T) c_i`` with ``T = dt``. Differentiating the exponential,

    d q_i / d w_e = int_0^T v(tau)^T A_e expm(Q (T - tau)) c_i dtau,   A_e = dQ / d w_e.

For the edge ``e`` = (source ``k`` -> target ``t = free[mt]``), ``A_e`` has ``+1`` at
``(s, s + 2^mt)`` and ``-1`` at ``(s, s)`` for every state ``s`` with bit ``mt`` clear in which
``k`` is informed (always when ``k`` is initially informed, else when its bit is set); edges
into initially informed nodes have ``A_e = 0``. ``A_e`` does not depend on the value of
``W[t, k]``, so edges whose rate is currently zero get their derivative too.

Uniformization with any ``L >= max_s -Q[s, s]`` and ``P = I + Q / L`` gives
``v(tau) = sum_a Pois(a; L tau) u_a`` with ``u_a = (P^T)^a v0`` and
``expm(Q s) c = sum_b Pois(b; L s) P^b c``. The Beta integral

    int_0^T Pois(a; L tau) Pois(b; L (T - tau)) dtau = Pois(a + b + 1; L T) / L

removes the time integral exactly:

    d q_i / d w_e = sum_a u_a^T A_e z_a,
    z_a = sum_b beta_{a+b+1} P^b c_i,   beta_j = Pois(j; L T) / L = T Pois(j - 1; L T) / j,

with the backward recursion ``z_{a-1} = beta_a c + P z_a``. All constraints are handled at
once (``z_a`` is ``2^m x m``, one sparse-times-dense product per step), and
``u_a^T A_e z_a = sum_s u_a(s) (z_a(s + 2^mt) - z_a(s))`` over the states of the edge. Writing
``beta_j`` as ``T Pois(j - 1; L T) / j`` never divides by ``L``, so ``L = 0`` (no positive
rate into the uninformed set) is exact too: then ``P = I`` and ``J[i, e] = -dt`` when the
source is informed at 0 and the target is ``i``, else 0.

Truncation: pairs ``(a, b)`` with ``a + b + 1 > K`` are dropped. Each pair contributes at most
``beta_{a+b+1}`` in absolute value (``u_a`` is a distribution, ``z`` lies in ``[0, 1]``), so
the error of every ``J`` entry is at most ``sum_{j > K} j beta_j = T Pr(Pois(L T) >= K)``;
``K`` is the smallest index with that tail below ``tol`` (``dt * tol`` absolute error). ``q``
comes from the forward series ``v(dt) = sum_a Pois(a; L dt) u_a``, truncated where the tail is
below ``min(tol, 1e-14)`` (total-variation error).

Long horizons: when ``L dt`` exceeds ``_MAX_PIECE_MEAN`` (or the stored ``u_a`` would exceed
``_U_BUDGET_BYTES``), ``[0, dt]`` is cut into ``p`` equal pieces of length ``h``. On piece
``[t_p, t_p + h]`` the integrand is ``v(t_p) expm(Q sigma) A_e expm(Q (h - sigma)) lam_p``
with ``lam_p = expm(Q (dt - t_p - h)) c``, i.e. the same formula with ``v0 -> v(t_p)``,
``c -> lam_p`` and ``T -> h``; ``J`` is the sum over pieces. The pieces are processed from the
last to the first, and the recursion run one step further gives the next adjoint for free:
``L z_{-1} = Pois(0; L h) lam_p + L P z_0 = expm(Q h) lam_p`` (up to the Poisson tail). The
per-piece tail is ``tol / p``; with the truncation of the adjoints this bounds the error of
every ``J`` entry by ``2 dt tol``.

Cost: ``K ~ L dt + O(sqrt(L dt))`` steps, each one product ``P @ z`` (``2^m x m``) and, per
target node, a batched matrix product of the masked ``u_a`` (``deg x 2^(m-1)``) with the
shifted ``z_a``; the ``-1`` diagonal of every ``A_e`` is summed once at the end from
``H = sum_a u_a * z_a``. Memory: ``K 2^m`` for the stored ``u_a`` plus a few ``2^m x m``
arrays. Every BLAS product is kept small enough that OpenBLAS runs it on the calling thread
(its thread pool costs far more than it saves here, badly so on a loaded machine), and the
sparse products go straight to scipy's compiled kernel when it is available (it adds into a
preallocated output; the public ``P @ z`` is the fallback).
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import gammaln, pdtrc

from rhcast.comms._kernels import spmm_add, spmv_transpose_into
from rhcast.comms._validate import check_edges, check_index, check_positive, check_real
from rhcast.comms.exact import ReachableChain

if TYPE_CHECKING:
    import scipy.sparse as sp
    from numpy.typing import ArrayLike

__all__ = ["uninformed_jacobian"]

#: Largest uniformization mean ``L h`` of one piece of the horizon (keeps ``e^{-L h}`` > 0).
_MAX_PIECE_MEAN = 300.0

#: Memory budget for the stored forward vectors ``u_a`` of one piece (bytes).
_U_BUDGET_BYTES = 64 * 2**20

#: Largest ``m * n * k`` of one BLAS matrix product (OpenBLAS stays single-threaded up to 2^18).
_GEMM_MNK = 1 << 17

#: Masks and reward matrices are cached for chains with at most this many uninformed nodes
#: (64 targets of ``deg 2^(m-1)`` doubles: ~20 MB at m = 14, degree 5); larger ones are
#: rebuilt on every call.
_CACHE_MAX_M = 14

#: Size of a chunk of backward vectors ``z_a`` contracted together (bytes; the chunk is a power
#: of two, at least 2). Chunks save Python overhead and BLAS calls; large ones fall out of cache.
_CHUNK_BYTES = 1 * 2**20


# ---------------------------------------------------------------------------- input checks
def _check_dt(dt) -> float:
    return check_positive(dt, "dt", allow_zero=True)


def _check_tol(tol) -> float:
    return check_real(tol, "tol", low=0.0, high=1.0, low_open=True, high_open=True)


# ---------------------------------------------------------------------------- numerics helpers
def _poisson_pmf(mu: float, kmax: int) -> np.ndarray:
    """``Pois(j; mu)`` for ``j = 0..kmax`` (log-space, safe for large ``mu``)."""
    if mu <= 0.0:
        out = np.zeros(kmax + 1)
        out[0] = 1.0
        return out
    j = np.arange(kmax + 1, dtype=np.float64)
    return np.exp(j * math.log(mu) - mu - gammaln(j + 1.0))


def _truncation(mu: float, eps: float) -> int:
    """Smallest ``K >= 1`` with ``Pr(Pois(mu) >= K) <= eps``."""
    if mu <= 0.0:
        return 1
    hi = int(mu + 10.0 * math.sqrt(mu) + 60.0)
    while True:
        k = np.arange(1, hi + 1)
        ok = pdtrc(k - 1, mu) <= eps  # pdtrc(k, mu) = Pr(Pois(mu) > k)
        if ok.any():
            return int(k[np.argmax(ok)])
        hi *= 2


def _add_P_dot(P, x: np.ndarray, out: np.ndarray) -> None:
    """``out += P @ x`` for the CSR matrix ``P`` and ``x``, ``out`` of shape ``(N, m)``.

    ``out`` must not share memory with ``x``.
    """
    spmm_add(P.indptr, P.indices, P.data, P.shape[1], x, out)


def _PT_dot(P, x: np.ndarray, out: np.ndarray) -> None:
    """``out = P^T @ x`` for the CSR matrix ``P``."""
    spmv_transpose_into(P, x, out)


# ---------------------------------------------------------------------------- edge structure
def _pow2_floor(k: int) -> int:
    """Largest power of two ``<= k`` (``k >= 1``)."""
    return 1 << (k.bit_length() - 1)


def _pow2_divisor(k: int) -> int:
    """Largest power of two dividing ``k`` (``k >= 1``)."""
    return k & -k


def _chunk_size(K: int, zbytes: int) -> int:
    """Number of backward vectors ``z_a`` contracted together: a power of two, at least 2."""
    return min(K, _pow2_floor(max(2, _CHUNK_BYTES // zbytes)))


def _target_layout(bit: int, m: int, src_bits: tuple[int, ...], n_cons: int, mnk: int, chunk: int):
    """Batching mode and source masks of the edges into local node ``bit`` (see :class:`_Target`).

    Cached for small chains (:data:`_CACHE_MAX_M`): the controller asks for the same informed
    set and edges several times per step.

    Returns:
        ``(over_x, outer, inner, cap, masks)`` with ``masks`` read-only, of shape
        ``(R, outer, deg, inner)`` if ``over_x`` else ``(B, outer, deg, inner)``.
    """
    deg = len(src_bits)
    B = 1 << bit
    R = (1 << m) >> (bit + 1)
    cap = _pow2_floor(max(1, mnk // (deg * n_cons)))  # mnk is an argument so that it keys the cache
    # number of BLAS calls per chunk in either mode (see _Target.contract for the folding)
    if R <= cap:
        items_b = B * (chunk // min(_pow2_divisor(chunk), cap // R))
    else:
        items_b = chunk * B * (R // cap)
    items_x = chunk * R * max(1, B // cap)
    # batching over b reads rows at stride 2 B m; once that is >= 8 KB it is slower than more,
    # contiguous products (measured), hence the second condition
    over_x = items_x < items_b or (16 * B * n_cons >= 8192 and items_x <= 4 * items_b)
    length = B if over_x else R
    inner = min(length, cap)
    outer = length // inner
    s = np.arange(R, dtype=np.int64)[:, None] * (2 * B) + np.arange(B, dtype=np.int64)[None, :]
    masks = np.empty((deg, R, B))
    for j, kb in enumerate(src_bits):
        if kb < 0:  # source informed at 0: informed in every reachable state
            masks[j] = 1.0
        else:
            masks[j] = (s >> kb) & 1
    if over_x:  # (R, outer, deg, inner), b = b1 * inner + b2
        masks = masks.reshape(deg, R, outer, inner).transpose(1, 2, 0, 3)
    else:  # (B, outer, deg, inner), x = x1 * inner + x2
        masks = masks.reshape(deg, outer, inner, B).transpose(3, 1, 0, 2)
    masks = np.ascontiguousarray(masks)
    masks.setflags(write=False)
    return over_x, outer, inner, cap, masks


def _reward_matrix(m: int) -> np.ndarray:
    """``C[s, i] = 1[bit i of s clear]``: the columns are the rewards ``c_i`` (read-only)."""
    bits = (np.arange(1 << m)[:, None] >> np.arange(m)[None, :]) & 1
    C = 1.0 - bits
    C.setflags(write=False)
    return C


_target_layout_cached = functools.lru_cache(maxsize=64)(_target_layout)
_reward_matrix_cached = functools.lru_cache(maxsize=4)(_reward_matrix)


class _Target:
    """The decision edges into one uninformed node, with the source masks laid out for matmul.

    For local target bit ``t`` the states with bit ``t`` clear are ``s = x 2B + b`` with
    ``B = 2^t``, ``0 <= x < R = 2^m / (2B)``, ``0 <= b < B``. The contraction over them is a
    batched matrix product over regularly strided blocks, so nothing is copied: batched over
    ``(a, x)`` with ``b`` contracted (contiguous rows; "over x") or batched over ``b`` with
    ``x`` contracted (rows at stride ``2B m``). In the second mode the index ``(a, x)`` has a
    uniform stride too (``N = 2 B R``), so several ``a`` are contracted in one call
    ("folding"). The mode with fewer BLAS calls is used, and the contracted length of every
    call is capped so that ``deg * length * m <= _GEMM_MNK`` (single-threaded OpenBLAS).
    """

    __slots__ = ("bit", "edges", "over_x", "outer", "inner", "cap", "masks", "acc", "_mu")

    def __init__(self, bit: int, m: int, edges: np.ndarray, src_bits: np.ndarray, n_cons: int,
                 chunk: int):
        self.bit = bit
        self.edges = edges
        layout = _target_layout_cached if m <= _CACHE_MAX_M else _target_layout
        self.over_x, self.outer, self.inner, self.cap, self.masks = layout(
            bit, m, tuple(int(k) for k in src_bits), n_cons, _GEMM_MNK, chunk
        )
        self.acc = np.zeros((edges.size, n_cons))
        self._mu = np.empty(chunk * self.masks.size)  # masks * u_a, reused

    def contract(self, weights: np.ndarray | None, Z: np.ndarray, half: int) -> np.ndarray:
        """``sum_{a, s: bit t clear} masks[e, s] weights[a, s] Z[a, s + half * 2^t, :]``.

        Args:
            weights: ``(c, N)`` state weights (the ``u_a``), or ``None`` for all ones.
            Z: ``(c, N, m)`` stacked backward vectors (C-contiguous).
            half: 1 for the shifted term ``z(s + 2^t)``, 0 for ``z(s)``.

        Returns:
            Array ``(deg, m)``.
        """
        c, N, m = Z.shape
        B = 1 << self.bit
        R = N // (2 * B)
        o, i = self.outer, self.inner
        deg = self.masks.shape[2]
        if weights is None:  # the diagonal term, once per call: no multiply
            if self.over_x:
                Zh = Z.reshape(c, R, 2, o, i, m)[:, :, half]
            else:
                Zh = Z.reshape(c, o, i, 2, B, m)[:, :, :, half].transpose(0, 3, 1, 2, 4)
            return np.matmul(np.broadcast_to(self.masks, (c,) + self.masks.shape), Zh).sum(axis=(0, 1, 2))
        if self.over_x:
            Zh = Z.reshape(c, R, 2, o, i, m)[:, :, half]  # (c, R, o, i, m)
            w = weights.reshape(c, R, 2, o, 1, i)[:, :, 0]  # (c, R, o, 1, i)
            Mu = self._mu[: c * self.masks.size].reshape(c, R, o, deg, i)
            np.multiply(self.masks, w, out=Mu)
            return np.matmul(Mu, Zh).sum(axis=(0, 1, 2))
        g = min(_pow2_divisor(c), self.cap // R) if o == 1 else 1
        if g > 1:  # fold g consecutive a into the contracted index: (a, x) has stride 2 B m
            og = c // g
            Zh = Z.reshape(c, R, 2, B, m)[:, :, half].transpose(2, 0, 1, 3).reshape(B, og, g * R, m)
            w = weights.reshape(c, R, 2, B)[:, :, 0].transpose(2, 0, 1).reshape(B, og, 1, g, R)
            Mu = self._mu[: c * self.masks.size].reshape(B, og, deg, g, R)
            np.multiply(self.masks.reshape(B, 1, deg, 1, R), w, out=Mu)
            return np.matmul(Mu.reshape(B, og, deg, g * R), Zh).sum(axis=(0, 1))
        Zh = Z.reshape(c, o, i, 2, B, m)[:, :, :, half].transpose(0, 3, 1, 2, 4)  # (c, B, o, i, m)
        w = weights.reshape(c, o, i, 2, B)[:, :, :, 0].transpose(0, 3, 1, 2)[:, :, :, None, :]
        Mu = self._mu[: c * self.masks.size].reshape(c, B, o, deg, i)
        np.multiply(self.masks, w, out=Mu)  # w: (c, B, o, 1, i)
        return np.matmul(Mu, Zh).sum(axis=(0, 1, 2))


# ---------------------------------------------------------------------------- main entry point
def uninformed_jacobian(
    W: ArrayLike | sp.spmatrix,
    x0: ArrayLike,
    dt: float,
    rows: ArrayLike,
    cols: ArrayLike,
    *,
    tol: float = 1e-12,
    nodes: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact ``q_i = Pr(X_i(dt) = 0 | X(0) = x0)`` and ``dq_i / dW[rows[e], cols[e]]``.

    The rates ``W`` are held constant over ``[0, dt]``; the chain is the exact SI chain of
    :mod:`rhcast.comms.exact`. The derivative uses uniformization and a closed-form time
    integral (module docstring), so its only error is the Poisson truncation, bounded by
    ``dt * tol`` per entry (``2 dt tol`` when the horizon is split); there is no
    quadrature.

    Args:
        W: ``(n, n)`` rate matrix, ``W[i, j]`` = Poisson rate of j -> i (dense or sparse).
        x0: 0/1 vector of length ``n`` with at least one 1 (the informed nodes at t = 0).
        dt: horizon ``>= 0``.
        rows: integer array ``(E,)``; edge ``e`` is the entry ``W[rows[e], cols[e]]``, the
            transmission ``cols[e] -> rows[e]``. Entries that are currently 0 are allowed and
            get their (exact) derivative.
        cols: integer array ``(E,)``, same length as ``rows``.
        tol: bound on the Poisson tail mass dropped by every truncated series.
        nodes: optional node indices whose rows of ``J`` are wanted (e.g. the constraints that
            may bind); ``J`` then has one row per entry of ``nodes``, in that order. The
            backward pass carries one adjoint per wanted uninformed node, so its cost is
            proportional to their number; an empty list skips it (``q`` only). Default: every
            node.

    Returns:
        ``(q, J)``: ``q`` of shape ``(n,)`` (0 for informed nodes) and ``J`` of shape
        ``(n, E)`` (``(len(nodes), E)`` with ``nodes``) with
        ``J[i, e] = d q_i / d W[rows[e], cols[e]]``. Rows of informed nodes and columns of
        edges into informed nodes are 0. ``q`` does not depend on ``nodes``.

    Raises:
        InputError: bad ``W``, ``x0``, ``dt``, ``tol``, ``rows``, ``cols`` or ``nodes`` (wrong
            length, out of range, non-integer, self-loop); the message names the argument.
        ExactLimitError: more uninformed nodes than the exact chain accepts.

    Example:
        >>> import numpy as np
        >>> W = np.array([[0.0, 0.0], [2.0, 0.0]])  # 0 -> 1 at rate 2
        >>> q, J = uninformed_jacobian(W, [1, 0], 0.5, [1], [0])
        >>> bool(np.isclose(q[1], np.exp(-1.0))), bool(np.isclose(J[1, 0], -0.5 * np.exp(-1.0)))
        (True, True)
    """
    chain = ReachableChain.build(W, x0)  # validates W and x0 (check_rates, check_x0)
    n = chain.n
    T = _check_dt(dt)
    tol = _check_tol(tol)
    r, c = check_edges(rows, cols, n)
    out_nodes = np.arange(n) if nodes is None else check_index(nodes, "nodes", n)
    E = r.size
    free, m, N = chain.free, chain.m, chain.n_states
    q = np.zeros(n)
    J = np.zeros((out_nodes.size, E))
    if m == 0:
        return q, J
    if T == 0.0:
        q[free] = 1.0
        return q, J

    # ---- uniformization and pieces
    # the same rate as chain.P = I + Q / max(L, 1e-300) (the identity when L = 0, where any
    # positive rate is valid); the series below never divide by it
    L = max(chain.uniform_rate, 1e-300)
    mu = L * T
    steps = max(1, math.ceil(mu / _MAX_PIECE_MEAN))
    while True:
        K = _truncation(mu / steps, tol / steps)
        # the forward series for q runs a little further (q to ~1e-14 whatever tol; cheap)
        Kf = max(K, _truncation(mu / steps, min(tol, 1e-14) / steps))
        if Kf * N * 8 <= _U_BUDGET_BYTES or K <= 2:
            break
        steps *= 2
    h = T / steps
    mu_h = L * h
    pois = _poisson_pmf(mu_h, Kf)  # Pois(j; L h), j = 0..Kf
    beta = np.zeros(K + 1)  # beta_j = Pois(j; L h) / L = h Pois(j - 1; L h) / j
    beta[1:] = h * pois[:K] / np.arange(1, K + 1)
    P = chain.P if Kf > 1 else None  # not needed (nor built) when L = 0

    def forward(v: np.ndarray) -> np.ndarray:
        U = np.empty((Kf, N))
        U[0] = v
        for a in range(1, Kf):
            _PT_dot(P, U[a - 1], U[a])
        return U

    # ---- forward pass: v at the start of every piece, and v(dt) for q
    starts = []
    v = chain.initial()
    U = None
    for _ in range(steps):
        starts.append(v)
        U = forward(v)
        v = np.einsum("a,as->s", pois[:Kf], U)  # numpy loop, not a (threaded) BLAS gemv
    q[free] = np.clip([v.reshape(-1, 2, 1 << k)[:, 0, :].sum() for k in range(m)], 0.0, 1.0)

    # ---- edge structure: group the edges by (uninformed) target
    loc = np.full(n, -1, dtype=np.int64)
    loc[free] = np.arange(m)
    tgt = loc[r]
    src = loc[c]  # -1: source informed at 0 (its indicator is 1 in every state)
    out_loc = loc[out_nodes]
    want = np.flatnonzero(out_loc >= 0)  # rows of J that can be nonzero
    if not (tgt >= 0).any() or want.size == 0:
        return q, J
    # one adjoint column per wanted uninformed node (duplicates share a column)
    cons, col_of = np.unique(out_loc[want], return_inverse=True)
    k = cons.size
    zbytes = N * k * 8
    chunk = _chunk_size(K, zbytes)
    targets = []
    for t in np.unique(tgt[tgt >= 0]):
        idx = np.flatnonzero(tgt == t)
        targets.append(_Target(int(t), m, idx, src[idx], k, chunk))

    # ---- backward pass, pieces from last to first
    # lam starts as C: C[s, i] = 1[bit i of s clear], one column per constraint
    C = (_reward_matrix_cached if m <= _CACHE_MAX_M else _reward_matrix)(m)
    lam = C if k == m else np.ascontiguousarray(C[:, cons])
    H0 = np.zeros((N, k))  # sum over pieces and a of u_a(s) z_a(s, :) (the -1 diagonal of A_e)
    Zb = np.empty((chunk + 1, N, k))  # z_a for a in [lo, hi) at Zb[off + a - lo]
    tmp = np.empty((N, k))
    for p in range(steps - 1, -1, -1):
        if p != steps - 1:
            U = forward(starts[p])
        hi, off = K, 0
        while hi > 0:
            lo = max(0, hi - chunk)
            # the first row written (a = hi - 1) must not be the row holding z_hi
            off = 1 if (hi < K and off == hi - lo - 1) else 0
            blk = Zb[off : off + hi - lo]
            for a in range(hi - 1, lo - 1, -1):
                dst = blk[a - lo]
                if a == K - 1:
                    np.multiply(lam, beta[K], out=dst)
                else:  # z_a = beta_{a+1} lam + P z_{a+1}
                    np.multiply(lam, beta[a + 1], out=dst)
                    _add_P_dot(P, z, dst)
                z = dst
            Uc = U[lo:hi]
            if hi - lo == 1:
                np.multiply(blk[0], Uc[0][:, None], out=tmp)
                H0 += tmp
            else:
                H0 += np.einsum("as,asi->si", Uc, blk)
            for tg in targets:
                tg.acc += tg.contract(Uc, blk, 1)
            hi = lo
        if p > 0:  # next adjoint: expm(Q h) lam = Pois(0; L h) lam + L P z_0  (L > 0 here)
            lam_next = lam * (pois[0] / L)
            _add_P_dot(P, z, lam_next)
            lam_next *= L
            lam = lam_next

    Jc = np.zeros((k, E))  # one row per adjoint column
    for tg in targets:
        diag = tg.contract(None, H0[None], 0)
        Jc[:, tg.edges] = (tg.acc - diag).T
    J[want] = Jc[col_of]
    return q, J
