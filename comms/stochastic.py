"""Exact stochastic simulation of SI broadcast.

With constant rates, the informed times of SI broadcast are first-passage times: once node
``j`` is informed at ``T_j``, the transmission ``j -> i`` completes after an independent
``Exp(W[i, j])`` delay (memorylessness), so ``T_i = min_j (T_j + E_ji)``, i.e. shortest-path
distances from the informed set with exponential edge weights. One sample therefore costs
one Dijkstra run (scipy's compiled csgraph), O(|E| log n): :func:`first_passage`.

With rates that change at sample times ``t_k = k dt`` the same holds inside every interval:
memorylessness lets each interval start with fresh exponential clocks, and a Dijkstra run
limited to ``dt`` gives the exact informed times inside it (:func:`simulate_sampled`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from rhcast.comms import _jit
from rhcast.comms._validate import as_rng, check_index, check_rates, check_x0
from rhcast.errors import InputError

__all__ = ["first_passage", "FirstPassage", "broadcast_times", "sample_broadcast_times", "simulate_sampled", "SampledRun", "informed_counts"]


@dataclass(frozen=True)
class FirstPassage:
    """Result of :func:`first_passage`.

    Attributes:
        times: ``(n,)`` first-passage time of every node from the sources: 0 at a source,
            ``inf`` when unreachable or later than ``limit``.
        predecessors: ``(n,)`` the node whose transmission reached each node first (the
            previous node on its shortest path); ``-1`` at sources and unreached nodes.
    """

    times: np.ndarray
    predecessors: np.ndarray


def first_passage(WT: sp.csr_matrix, sources, *, rng, limit: float = np.inf) -> FirstPassage:
    """One exact sample of SI informed times from ``sources`` under constant rates.

    Every stored entry ``WT[j, i] = w > 0`` is a transmission ``j -> i`` that completes after
    an independent ``Exp(w)`` delay once ``j`` is informed, so the informed times are the
    shortest-path distances from ``sources`` with these delays as edge weights (one Dijkstra
    run). By memorylessness the same holds on any interval over which the rates are held,
    starting from fresh clocks: that is how :func:`simulate_sampled` and the co-simulation's
    channel step through time.

    Random draws: exactly one standard exponential per stored entry of ``WT``, in storage
    order (``WT.data``), whatever the sources and the limit, so the number of draws is a
    function of the graph alone.

    Args:
        WT: ``(n, n)`` CSR matrix in csgraph orientation, ``WT[j, i]`` = rate of ``j -> i``
            (the transpose of the rate matrix ``W``); stored entries must be finite and > 0.
        sources: 1-D integer indices of the nodes informed at time 0 (may be empty).
        rng: numpy Generator, int seed or SeedSequence (keyword-only).
        limit: stop the search at this time (> 0, ``inf`` allowed); later nodes get ``inf``.

    Returns:
        A :class:`FirstPassage` with the times and the predecessor (sender) of every node.

    Raises:
        InputError: ``WT`` not a square sparse matrix with finite positive entries, sources
            out of range, or ``limit`` not > 0.

    Example:
        >>> import numpy as np, scipy.sparse as sp
        >>> fp = first_passage(sp.csr_matrix(np.array([[0, 2.0], [0, 0]])), [0], rng=0)
        >>> bool(fp.times[0] == 0 and fp.times[1] > 0), int(fp.predecessors[1])
        (True, 0)
    """
    if not sp.issparse(WT) or WT.ndim != 2 or WT.shape[0] != WT.shape[1]:
        raise InputError(f"WT must be a square scipy.sparse matrix (WT[j, i] = rate j -> i); "
                         f"got {type(WT).__name__} of shape {getattr(WT, 'shape', None)}")
    if WT.format != "csr":
        WT = WT.tocsr()
    n = WT.shape[0]
    if WT.data.size and not (np.all(np.isfinite(WT.data)) and WT.data.min() > 0):
        raise InputError(f"WT must store only finite rates > 0 (drop zero entries); "
                         f"found values in [{WT.data.min():g}, {WT.data.max():g}]")
    src = check_index(sources, "sources", n)
    if not (limit > 0):
        raise InputError(f"limit must be > 0 (inf for no limit); got {limit!r}")
    return _first_passage(WT.indptr, WT.indices, WT.data, n, src, as_rng(rng), float(limit))


_TINY = np.finfo(float).tiny


def _first_passage(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, n: int, src: np.ndarray,
                   gen: np.random.Generator, limit: float, senders: np.ndarray | None = None,
                   quick_none: bool = False, draws: np.ndarray | None = None) -> FirstPassage | None:
    """:func:`first_passage` on checked CSR arrays (``WT = (data, indices, indptr)``), sources
    ``src`` and a Generator; ``senders`` (optional) is the row of every stored entry, which
    callers that built the CSR arrays have at hand. The CSR matrix is only formed when the
    search runs. With ``quick_none``, a finite ``limit`` within which no edge out of a
    source fires (so nothing is reached) returns ``None`` instead of the (trivial) result:
    for callers that only want the nodes reached, at every physics step. ``draws`` are the
    standard exponentials of the edges when the caller already drew them from ``gen`` (one
    per stored entry, in storage order: what this function would draw).

    The delays and the quick test are one compiled call when the kernels are on
    (``fp_delays``, the same numbers), and so is the search (``fp_search``: csgraph's
    Dijkstra, the same distances and predecessors; csgraph itself in the rare case of an
    exact tie, whose predecessor depends on the heap)."""
    e = gen.standard_exponential(data.size) if draws is None else draws
    # Exp(rate) = standard exponential / rate; the clip keeps every weight strictly positive
    # (csgraph would read a weight of exactly 0 as a missing edge).
    kern = _jit.kernel("fp_delays")
    if kern is not None:
        delay, fires = kern(e, data, indptr, src, limit)
    else:
        delay = np.maximum(e / data, _TINY)
        fires = None
    if src.size == 0:
        return FirstPassage(np.full(n, np.inf), np.full(n, -1, dtype=np.int64))
    if math.isfinite(limit):
        # every path leaves a source first: when no edge out of a source fires within the
        # limit nothing does, and the search is not needed (the common case for short steps)
        if fires is None:
            is_src = np.zeros(n, dtype=bool)
            is_src[src] = True
            out_of_src = is_src[senders] if senders is not None else np.repeat(is_src, np.diff(indptr))
            fires = np.any(delay[out_of_src] <= limit)
        if not fires:
            if quick_none:
                return None
            times = np.full(n, np.inf)
            times[src] = 0.0
            return FirstPassage(times, np.full(n, -1, dtype=np.int64))
    if kern is not None:
        dist, pred, tie = _jit.kernel("fp_search")(indptr, indices, delay, n, src, limit)
        if not tie:  # the same distances and predecessors as csgraph's
            return FirstPassage(dist, pred)
    G = sp.csr_matrix((delay, indices, indptr), shape=(n, n))
    dist, pred, _ = dijkstra(G, directed=True, indices=src, min_only=True, limit=limit,
                             return_predecessors=True)
    pred = pred.astype(np.int64)
    pred[pred < 0] = -1
    return FirstPassage(dist, pred)


def broadcast_times(W, x0, *, rng) -> np.ndarray:
    """One exact sample of every node's informed time under constant rates.

    Args:
        W: ``(n, n)`` rate matrix, ``W[i, j]`` = Poisson rate of j -> i (dense or sparse).
        x0: 0/1 vector of length ``n`` with at least one 1 (informed at time 0).
        rng: numpy Generator or int seed (keyword-only; never the global state).

    Returns:
        Array ``(n,)`` of informed times: 0 for ``x0 == 1``, ``inf`` for nodes that are never
        informed (unreachable along positive rates).

    Example:
        >>> import numpy as np
        >>> T = broadcast_times(np.array([[0, 0], [1.0, 0]]), [1, 0], rng=0)
        >>> bool(T[0] == 0.0 and 0 < T[1] < np.inf)
        True
    """
    Ws, n = check_rates(W, sparse=True)
    x = check_x0(x0, n)
    gen = as_rng(rng)
    return first_passage(Ws.T.tocsr(), np.flatnonzero(x), rng=gen).times


def sample_broadcast_times(W, x0, size: int, *, rng) -> np.ndarray:
    """``size`` independent samples of :func:`broadcast_times`, shape ``(size, n)``."""
    if not isinstance(size, (int, np.integer)) or size < 1:
        raise InputError(f"size must be a positive integer; got {size!r}")
    Ws, n = check_rates(W, sparse=True)
    x = check_x0(x0, n)
    gen = as_rng(rng)
    WT = Ws.T.tocsr()
    src = np.flatnonzero(x)
    return np.array([first_passage(WT, src, rng=gen).times for _ in range(int(size))])


def informed_counts(times: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Number of informed nodes ``S(t)`` at each time in ``t`` from informed times.

    ``times`` is ``(n,)`` or ``(samples, n)``; the result is ``(len(t),)`` or ``(samples, len(t))``.
    """
    times = np.asarray(times, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    return (times[..., None, :] <= t[:, None]).sum(axis=-1)


@dataclass(frozen=True)
class SampledRun:
    """Result of :func:`simulate_sampled`.

    Attributes:
        informed_times: ``(n,)`` informed time of every node (``inf`` if never informed).
        sample_times: ``(K,)`` the decision times ``t_k = k dt`` at which the policy was called.
        decisions: what the policy returned at each sample time (a rate matrix or a decision
            object with a ``W`` attribute), in order.
        states: ``(K, n)`` boolean informed state seen by the policy at each sample time.
        n_events: number of transmissions that informed a node.
        n_decisions: number of policy calls (``K``).
        policy_seconds: total wall-clock time spent inside the policy.
        status: ``"complete"`` (every node informed) or ``"t_max"`` (stopped at ``t_max``).
    """

    informed_times: np.ndarray
    sample_times: np.ndarray
    decisions: list = field(repr=False)
    states: np.ndarray = field(repr=False)
    n_events: int
    n_decisions: int
    policy_seconds: float
    status: str

    @property
    def broadcast_time(self) -> float:
        """Time at which the last node was informed (``inf`` if some never was)."""
        return float(self.informed_times.max())


Policy = Callable[[float, np.ndarray], Any]


def _rates_of(decision) -> Any:
    return decision.W if hasattr(decision, "W") else decision


def simulate_sampled(policy: Policy, x0, *, dt: float, t_max: float, rng,
                     on_events: Callable[[np.ndarray, np.ndarray, np.ndarray], None] | None = None) -> SampledRun:
    """Exact SI simulation with rates chosen by ``policy`` at every ``t_k = k dt``.

    At each sample time the policy is called as ``policy(t_k, x)`` with ``x`` the boolean
    informed state (a copy); it returns the rate matrix ``W`` (``W[i, j]`` = rate j -> i) to
    hold on ``[t_k, t_k + dt)``, or an object with such a ``W`` attribute (e.g. a controller
    ``Decision``), which is recorded as is. Within the interval informed times are exact
    (first-passage with fresh exponential clocks, valid by memorylessness).

    Args:
        policy: callable ``(t_k: float, x: ndarray[bool]) -> W or decision``.
        x0: 0/1 initial state with at least one 1.
        dt: sample period (> 0).
        t_max: stop once every node is informed or at ``t_max`` (> 0).
        rng: numpy Generator or int seed (keyword-only).
        on_events: called after every interval in which someone was informed, as
            ``on_events(times, receivers, senders)`` (1-D arrays in time order: the exact
            time, the node informed and the node whose transmission informed it); the
            draws do not depend on it.

    Raises:
        InputError: bad ``x0``, ``dt``, ``t_max`` or a returned ``W`` of the wrong shape.
    """
    if not (np.isfinite(dt) and dt > 0):
        raise InputError(f"dt must be a finite number > 0; got {dt!r}")
    if not (np.isfinite(t_max) and t_max > 0):
        raise InputError(f"t_max must be a finite number > 0; got {t_max!r}")
    x0a = np.asarray(x0)
    if x0a.ndim != 1:
        raise InputError(f"x0 must be a 1-D 0/1 vector; got shape {x0a.shape}")
    n = x0a.shape[0]
    x = check_x0(x0a, n)
    gen = as_rng(rng)
    T = np.where(x, 0.0, np.inf)
    decisions, states, stimes = [], [], []
    n_events, policy_s, k = 0, 0.0, 0
    status = "t_max"
    while True:
        tk = k * dt
        if tk >= t_max - 1e-12 * dt:
            break
        informed = np.isfinite(T)
        if informed.all():
            status = "complete"
            break
        t0 = time.perf_counter()
        decision = policy(tk, informed.copy())
        policy_s += time.perf_counter() - t0
        Wk, nk = check_rates(_rates_of(decision), name="W returned by policy", sparse=True)
        if nk != n:
            raise InputError(f"W returned by policy must be {n} x {n}; got {nk} x {nk}")
        decisions.append(decision)
        states.append(informed)
        stimes.append(tk)
        horizon = min(dt, t_max - tk)
        fp = first_passage(Wk.T.tocsr(), np.flatnonzero(informed), rng=gen, limit=horizon)
        d = fp.times
        new = ~informed & (d < horizon)
        T[new] = tk + d[new]
        if on_events is not None and new.any():
            who = np.flatnonzero(new)
            who = who[np.argsort(T[who], kind="stable")]
            on_events(T[who], who, fp.predecessors[who])
        n_events += int(new.sum())
        k += 1
    if np.isfinite(T).all():
        status = "complete"
    return SampledRun(
        informed_times=T,
        sample_times=np.array(stimes),
        decisions=decisions,
        states=np.array(states, dtype=bool).reshape(len(states), n),
        n_events=n_events,
        n_decisions=len(decisions),
        policy_seconds=policy_s,
        status=status,
    )
