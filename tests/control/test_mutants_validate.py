"""The policies' input checks (:mod:`rhcast.control._validate`) against their documented rules.

Prompted by mutation testing (docs/testing.md): the listing of offending entries (the first
five, then a count), the returned types, sparse and boolean adjacencies, and the
unreachable set against a graph search.
"""

from __future__ import annotations

import warnings

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp

from rhcast.control._validate import adjacency_pattern, check_state, check_time, entries, unreachable
from rhcast.errors import ConfigError, InputError, PatternWarning
from tests.conftest import random_pattern


def test_entries_lists_the_first_five_then_counts_the_rest():
    a = np.arange(8, dtype=float) / 2
    assert entries("x", a, a > 0) == "x[1] = 0.5, x[2] = 1, x[3] = 1.5, x[4] = 2, x[5] = 2.5 and 2 more"
    assert entries("x", a, a > 2.5) == "x[6] = 3, x[7] = 3.5"  # no count when all are shown
    assert entries("x", a, a > 1.5) == "x[4] = 2, x[5] = 2.5, x[6] = 3, x[7] = 3.5"
    five = np.arange(5)
    assert entries("v", five, five >= 0) == "v[0] = 0, v[1] = 1, v[2] = 2, v[3] = 3, v[4] = 4"
    M = np.array([[0, 7], [np.int64(3), 0]])
    assert entries("A", M, M != 0) == "A[0, 1] = 7, A[1, 0] = 3"  # numpy integers shown as Python ints


def test_state_with_many_bad_entries_names_five_and_counts_the_rest():
    x = [1, 2, 3, 4, 5, 6, 7, 8]
    with pytest.raises(InputError, match=r"got x\[1\] = 2, x\[2\] = 3, x\[3\] = 4, x\[4\] = 5, x\[5\] = 6 and 2 more$"):
        check_state(x, 8)


@pytest.mark.parametrize("t", [0, 0.0, 2, 3.5, np.float32(1.5), np.int64(4), True])
def test_sample_times_come_back_as_floats(t):
    out = check_time(t)
    assert type(out) is float and out == float(t)


@pytest.mark.parametrize("t", [-1e-300, float("nan"), float("inf"), None, "1.0x", [1.0]])
def test_bad_sample_times_are_refused(t):
    with pytest.raises(InputError, match="t must be a finite sample time >= 0"):
        check_time(t)


@pytest.mark.parametrize("x", [[1, 0, 1], np.array([1.0, 0.0, 1.0]), np.array([True, False, True]),
                               (1, 0, 1), np.array([1, 0, 1], dtype=np.uint8)])
def test_states_come_back_as_boolean_vectors(x):
    out = check_state(x, 3)
    assert out.dtype == bool and out.shape == (3,)
    np.testing.assert_array_equal(out, [True, False, True])


def test_a_state_of_complex_or_object_entries_is_refused_with_its_dtype():
    with pytest.raises(InputError, match=r"x must hold only 0 and 1 .*got dtype <U1"):
        check_state(np.array(["1", "0", "1"]), 3)
    with pytest.raises(InputError, match=r"got shape \(3, 1\): \[\[1\], \[0\], \[1\]\]"):
        check_state([[1], [0], [1]], 3)
    long = np.ones(11)
    with pytest.raises(InputError, match=r"got shape \(11,\)$"):  # long states are not printed
        check_state(long, 3)


@pytest.mark.parametrize("make", [np.asarray, sp.csr_matrix, sp.coo_matrix, lambda A: np.asarray(A, dtype=bool)])
def test_adjacency_pattern_reads_dense_sparse_and_boolean_matrices_alike(make):
    A = np.array([[1, 1, 0], [0, 0, 1], [1, 0, 1]], dtype=float)  # diagonal entries: self-loops
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # 0/1 entries: no warning
        P = adjacency_pattern(make(A))
    assert P.dtype == bool
    np.testing.assert_array_equal(P, [[False, True, False], [False, False, True], [True, False, False]])


def test_weighted_adjacency_warns_once_with_the_weights_and_keeps_the_pattern():
    A = np.array([[0, 0.5, 0], [2, 0, 1], [0, 1, 3.0]])  # the 3 on the diagonal is ignored silently
    with pytest.warns(PatternWarning) as rec:
        P = adjacency_pattern(A, name="superset")
    assert len(rec) == 1
    assert str(rec[0].message).startswith("superset is a link pattern: entries other than 0 and 1 "
                                          "(superset[0, 1] = 0.5, superset[1, 0] = 2)")
    np.testing.assert_array_equal(P, A * (1 - np.eye(3)) != 0)
    with pytest.raises(ConfigError, match=r"superset must be a square n x n matrix; got shape \(3,\)"):
        adjacency_pattern(np.ones(3), name="superset")
    with pytest.raises(ConfigError, match=r"superset must be an n x n numeric matrix; got dtype object \(object\)"):
        adjacency_pattern(object(), name="superset")


@pytest.mark.parametrize("seed", range(4))
def test_unreachable_nodes_are_those_no_directed_path_reaches(seed):
    rng = np.random.default_rng(seed)
    n = 9
    A = random_pattern(rng, n, 0.15)
    rows, cols = np.nonzero(A)  # edge cols[e] -> rows[e]
    x = np.zeros(n, dtype=bool)
    x[rng.choice(n, size=2, replace=False)] = True
    G = nx.DiGraph()
    G.add_nodes_from(range(n))
    G.add_edges_from(zip(cols.tolist(), rows.tolist()))
    reached = set(np.flatnonzero(x).tolist())
    for s in np.flatnonzero(x):
        reached |= nx.descendants(G, int(s))
    want = tuple(i for i in range(n) if i not in reached)
    got = unreachable(rows, cols, x)
    assert got == want and all(type(i) is int for i in got)
    # a long directed path needs one pass per hop
    path_rows, path_cols = np.arange(1, n), np.arange(n - 1)
    assert unreachable(path_rows, path_cols, np.eye(n, dtype=bool)[0]) == ()
    assert unreachable(path_rows, path_cols, np.eye(n, dtype=bool)[3]) == (0, 1, 2)


def test_the_edge_cases_of_the_state_and_adjacency_messages():
    six = np.arange(6)
    assert entries("v", six, six >= 0).endswith("v[4] = 4 and 1 more")
    with pytest.raises(InputError, match=r"^x must be a 0/1 vector of length n = 2 \(1 = informed\); got \[\[1\], \[0, 1\]\]$"):
        check_state([[1], [0, 1]], 2)  # ragged
    with pytest.raises(InputError, match=r"got shape \(10,\): \[1\.0, 1\.0, 1\.0, 1\.0, 1\.0, 1\.0, 1\.0, 1\.0, 1\.0, 1\.0\]$"):
        check_state(np.ones(10), 3)  # ten entries are still printed
    with pytest.raises(InputError, match=r"^x must have at least one informed node \(a 1\), the source of the broadcast; "
                                         r"got all zeros$"):
        check_state([0, 0, 0], 3)
    with pytest.raises(InputError, match=r"^x must hold only 0 and 1 \(1 = informed\); got dtype <U1: \['1', '0'\]$"):
        check_state(np.array(["1", "0"]), 2)
    P = adjacency_pattern(np.array([[0, 1], [1, 0]], dtype=np.int64))  # an integer matrix is a pattern too
    np.testing.assert_array_equal(P, [[False, True], [True, False]])
    with pytest.warns(PatternWarning) as rec:
        adjacency_pattern(np.array([[0, 2.0], [1, 0]]))
    assert str(rec[0].message) == ("adjacency is a link pattern: entries other than 0 and 1 (adjacency[0, 1] = 2) "
                                   "are read as links and their values dropped (the policy decides the rates)")


def test_the_message_of_a_long_non_numeric_state_is_cut_at_300_characters():
    with pytest.raises(InputError) as exc:
        check_state(np.array(["1"] * 200), 200)
    msg = str(exc.value)
    assert len(msg) == 300
    assert msg.startswith("x must hold only 0 and 1 (1 = informed); got dtype <U1: ['1', '1'")
