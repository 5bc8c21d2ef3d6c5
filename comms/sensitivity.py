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

Cost: ``K ~ L dt + O(sqrt(L dt))`` steps, each one product ``P @ z`` (``2^m x k`` for ``k``
wanted rows) and one contraction term. The masks of ``A_e`` do not depend on ``a``, so the
sum over ``a`` is taken first: per target bit ``t``,

    G_t(s, :) = sum_a u_a(s) z_a(s + 2^t, :)     (states s with bit t clear),
    H(s, :)   = sum_a u_a(s) z_a(s, :),

and at the end ``J[:, e] = sum_s mask_e(s) (G_t(s, :) - H(s, :))``, one small matrix product per
target. Each term costs ``(m / 2 + 1) 2^m k`` multiply-adds whatever the number of edges (a
compiled kernel, :mod:`rhcast.comms._jit`, adds a block of terms in one pass over the
accumulators; the numpy path adds them one by one in the same order, with the same result).
Memory: ``K 2^m`` for the stored ``u_a``, ``(targets / 2 + 1) 2^m k`` for the accumulators
(beyond :data:`_ACC_BUDGET_BYTES` the backward pass runs once per group of adjoint columns)
and a block of ``z_a``. Every BLAS product is kept small enough that OpenBLAS runs it on the
calling thread (its thread pool costs far more than it saves here, badly so on a loaded
machine), and the sparse products go straight to scipy's compiled kernel when it is available
(it adds into a preallocated output; the public ``P @ z`` is the fallback).
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import gammaln, pdtrc

from rhcast.comms import _jit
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

#: Size of the block of backward vectors ``z_a`` whose terms are added together (bytes): the
#: kernel then visits each accumulator row once per block, not once per ``a``.
_Z_BLOCK_BYTES = 8 * 2**20

#: Memory budget for the contraction's accumulators (bytes): ``(targets N / 2 + N) 8`` per
#: adjoint column; beyond it the backward pass runs once per group of columns.
_ACC_BUDGET_BYTES = 256 * 2**20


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
def _edge_masks(bit: int, m: int, src_bits: tuple[int, ...]) -> np.ndarray:
    """``M[j, c] = 1`` when source ``src_bits[j]`` is informed in the ``c``-th state with bit ``bit`` clear.

    The states with bit ``t`` clear, in increasing order, are ``s = x 2^(t+1) + b`` with
    ``0 <= b < 2^t``; their rank is ``c = x 2^t + b``. A source informed at 0 (bit ``-1``) is
    informed in every state. Cached for small chains (:data:`_CACHE_MAX_M`): the controller
    asks for the same informed set and edges several times per step.

    Returns:
        Read-only array ``(len(src_bits), 2^(m-1))``.
    """
    B = 1 << bit
    R = (1 << m) >> (bit + 1)
    s = (np.arange(R, dtype=np.int64)[:, None] * (2 * B) + np.arange(B, dtype=np.int64)[None, :]).ravel()
    masks = np.empty((len(src_bits), R * B))
    for j, kb in enumerate(src_bits):
        masks[j] = 1.0 if kb < 0 else (s >> kb) & 1
    masks.setflags(write=False)
    return masks


def _reward_matrix(m: int) -> np.ndarray:
    """``C[s, i] = 1[bit i of s clear]``: the columns are the rewards ``c_i`` (read-only)."""
    bits = (np.arange(1 << m)[:, None] >> np.arange(m)[None, :]) & 1
    C = 1.0 - bits
    C.setflags(write=False)
    return C


_edge_masks_cached = functools.lru_cache(maxsize=64)(_edge_masks)
_reward_matrix_cached = functools.lru_cache(maxsize=4)(_reward_matrix)


def _accumulate(U: np.ndarray, rows: np.ndarray, Z: np.ndarray, tbits: np.ndarray, G: np.ndarray,
                H0: np.ndarray) -> None:
    """Add the terms of ``a = rows[0], rows[1], ...`` (in this order) to the contraction sums.

    With ``u = U[rows[r]]`` and ``z = Z[r]``: ``H0 += u * z`` and, for every target bit
    ``t = tbits[j]``, ``G[j] += u(s) z(s + 2^t)`` over the states with bit ``t`` clear, ranked
    as in :func:`_edge_masks` (module docstring, "Cost"). The compiled kernel
    (:mod:`rhcast.comms._jit`) performs the same operations in the same order and is equal
    bit for bit; it visits each accumulator row once for all the terms, which is where its
    speed comes from.

    Args:
        U: ``(Kf, N)`` the forward vectors ``u_a``.
        rows: the ``a`` of the terms, ``int64``.
        Z: ``(len(rows), N, k)`` the backward vectors ``z_a``, one column per adjoint.
        tbits: local bits of the targets, ``int64``.
        G: ``(len(tbits), N / 2, k)`` accumulators, updated in place.
        H0: ``(N, k)`` accumulator, updated in place.
    """
    kern = _jit.kernel("jac_accumulate")
    if kern is not None:
        kern(U, rows, Z, tbits, G, H0)
        return
    _, N, k = Z.shape
    for r, a in enumerate(rows):
        u, z = U[a], Z[r]
        H0 += u[:, None] * z
        for j, t in enumerate(tbits):
            B = 1 << int(t)
            R = N // (2 * B)
            Gj = G[j].reshape(R, B, k)
            Gj += u.reshape(R, 2, B)[:, 0, :, None] * z.reshape(R, 2, B, k)[:, 1]


def _masked_sum(masks: np.ndarray, D: np.ndarray) -> np.ndarray:
    """``masks @ D`` in blocks of rows of ``D`` small enough for single-threaded OpenBLAS."""
    deg, L = masks.shape
    step = max(1, _GEMM_MNK // (deg * D.shape[1]))
    out = masks[:, :step] @ D[:step]
    for lo in range(step, L, step):
        out += masks[:, lo : lo + step] @ D[lo : lo + step]
    return out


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
    masks_of = _edge_masks_cached if m <= _CACHE_MAX_M else _edge_masks
    targets = []  # (local bit, edge indices, source masks)
    for t in np.unique(tgt[tgt >= 0]):
        idx = np.flatnonzero(tgt == t)
        targets.append((int(t), idx, masks_of(int(t), m, tuple(int(b) for b in src[idx]))))
    tbits = np.array([t for t, _, _ in targets], dtype=np.int64)
    half = N // 2

    # ---- backward pass, pieces from last to first, for groups of adjoint columns whose
    # accumulators fit the budget (columns are independent: any grouping is the same sum)
    C = (_reward_matrix_cached if m <= _CACHE_MAX_M else _reward_matrix)(m)
    width = max(1, min(k, _ACC_BUDGET_BYTES // (8 * (len(targets) * half + N))))
    U_last = U
    Jc = np.zeros((k, E))  # one row per adjoint column
    for g0 in range(0, k, width):
        gk = min(width, k - g0)
        lam = C if gk == m else np.ascontiguousarray(C[:, cons[g0 : g0 + gk]])
        G = np.zeros((len(targets), half, gk))  # sum over pieces and a of u_a(s) z_a(s + 2^t, :)
        H0 = np.zeros((N, gk))  # ... of u_a(s) z_a(s, :) (the -1 diagonal of A_e)
        # z_a of the terms not yet added, a decreasing; at least two, so that a block's first
        # z_a is never written over the previous block's last (which it is computed from)
        depth = max(2, min(K, _Z_BLOCK_BYTES // (8 * N * gk)))
        Zb = np.empty((depth, N, gk))
        ab = np.empty(depth, dtype=np.int64)
        for p in range(steps - 1, -1, -1):
            U = U_last if p == steps - 1 else forward(starts[p])
            r = 0
            for a in range(K - 1, -1, -1):
                if a == K - 1:  # z_{K-1} = beta_K lam
                    np.multiply(lam, beta[K], out=Zb[0])
                else:  # z_a = beta_{a+1} lam + P z_{a+1} (at r = 0: Zb[-1], the previous block's last)
                    np.multiply(lam, beta[a + 1], out=Zb[r])
                    _add_P_dot(P, Zb[r - 1], Zb[r])
                ab[r] = a
                r += 1
                if r == depth or a == 0:
                    _accumulate(U, ab[:r], Zb[:r], tbits, G, H0)
                    last = r - 1
                    r = 0
            z = Zb[last]
            if p > 0:  # next adjoint: expm(Q h) lam = Pois(0; L h) lam + L P z_0  (L > 0 here)
                lam_next = lam * (pois[0] / L)
                _add_P_dot(P, z, lam_next)
                lam_next *= L
                lam = lam_next
        for j, (t, edges, masks) in enumerate(targets):
            B = 1 << t
            D = G[j] - H0.reshape(N // (2 * B), 2, B, gk)[:, 0].reshape(half, gk)
            Jc[g0 : g0 + gk, edges] = _masked_sum(masks, D).T
    J[want] = Jc[col_of]
    return q, J
