"""Seeded test graphs and rate matrices shared by the demo and the benchmarks.

Graphs come from networkx (building only); rate matrices are numpy or scipy.sparse with the
library convention ``W[i, j]`` = Poisson rate of the transmission j -> i. Every graph here is
undirected, so each edge carries both directions.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
import scipy.sparse as sp

from rhcast.errors import ConfigError

__all__ = ["connected_gnp", "mean_degree_gnp", "unit_rates", "receiver_split_rates"]

#: How many seeds ``seed, seed + 1, ...`` :func:`connected_gnp` tries before giving up.
MAX_TRIES = 1000


def connected_gnp(n: int, p: float, seed: int, *, max_tries: int = MAX_TRIES) -> tuple[nx.Graph, int]:
    """A connected Erdős–Rényi ``G(n, p)`` graph, resampled with seeds ``seed, seed + 1, ...``.

    Args:
        n: number of nodes (>= 1).
        p: edge probability in ``(0, 1]``.
        seed: first seed tried (networkx keeps its own ``random.Random(seed)``, no global state).
        max_tries: number of seeds tried before giving up.

    Returns:
        ``(G, seed_used)``: the first connected sample and the seed that produced it.

    Raises:
        ConfigError: no connected sample among ``max_tries`` seeds (``p`` too small for ``n``).
    """
    for k in range(max_tries):
        G = nx.erdos_renyi_graph(n, p, seed=seed + k)
        if nx.is_connected(G):
            return G, seed + k
    raise ConfigError(
        f"p = {p:g} gave no connected G(n={n}, p) graph in {max_tries} seeds from {seed}; "
        "use a larger p (connectivity needs roughly p > ln(n) / n)"
    )


def mean_degree_gnp(n: int, mean_degree: float, seed: int) -> nx.Graph:
    """Sparse Erdős–Rényi graph with expected degree ``mean_degree`` (may be disconnected).

    Uses ``nx.fast_gnp_random_graph(n, mean_degree / (n - 1), seed)``, O(n + |E|).
    """
    return nx.fast_gnp_random_graph(n, mean_degree / (n - 1), seed=seed)


def unit_rates(G: nx.Graph) -> sp.csr_array:
    """Rate 1 on every edge, both directions: the adjacency matrix as float64 CSR."""
    A = nx.to_scipy_sparse_array(G, nodelist=range(G.number_of_nodes()), dtype=np.float64, format="csr")
    return sp.csr_array(A)


def receiver_split_rates(G: nx.Graph, mu: float = 2.0) -> sp.csr_array:
    """Receiver-budget even split: ``W[i, j] = mu / deg_in(i)`` for every edge ``(j, i)``.

    Every node spends its budget ``mu`` evenly over its in-neighbours (the open-loop baseline
    of docs/controller.md, ``receiver`` budget). Isolated nodes get no rates.
    """
    A = unit_rates(G)
    deg = np.asarray(A.sum(axis=1)).ravel()
    scale = np.divide(mu, deg, out=np.zeros_like(deg), where=deg > 0)
    return sp.csr_array(sp.diags_array(scale) @ A)
