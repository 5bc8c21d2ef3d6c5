"""The shared input checks keep their documented contracts (found by mutation testing).

Each check returns a fresh float64 result and never edits its argument; every error names the
argument, states what is allowed and reports the offending value (docs/testing.md lists the
mutants these tests kill).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from rhcast.comms import exact
from rhcast.comms._validate import as_rng, check_edges, check_index, check_rates, check_real, check_times, check_x0
from rhcast.errors import InputError

# a valid rate matrix with a self-loop entry (ignored by contract) on the diagonal
W_LOOPS = np.array([[5.0, 0.0, 2.0], [1.0, 7.0, 0.0], [0.0, 3.0, 9.0]])
W_NO_LOOPS = W_LOOPS * (1.0 - np.eye(3))


@pytest.mark.parametrize("sparse_out", [False, True])
@pytest.mark.parametrize("kind", ["dense", "csr", "int-dense", "int-csr"])
def test_check_rates_returns_a_float_copy_with_the_diagonal_dropped(kind, sparse_out):
    W = {"dense": W_LOOPS.copy(), "csr": sp.csr_matrix(W_LOOPS), "int-dense": W_LOOPS.astype(int),
         "int-csr": sp.csr_matrix(W_LOOPS.astype(int))}[kind]
    before = W.toarray() if sp.issparse(W) else W.copy()
    M, n = check_rates(W, sparse=sparse_out)
    assert n == 3
    assert sp.issparse(M) == sparse_out
    assert M.dtype == np.float64
    dense = M.toarray() if sparse_out else M
    np.testing.assert_array_equal(dense, W_NO_LOOPS)
    if sparse_out:
        assert M.nnz == np.count_nonzero(W_NO_LOOPS)  # no stored zeros, no diagonal
    # the caller's matrix is untouched (a view would have had its diagonal zeroed)
    np.testing.assert_array_equal(W.toarray() if sp.issparse(W) else W, before)


def test_check_rates_default_is_dense():
    M, _ = check_rates(sp.csr_matrix(W_LOOPS))
    assert isinstance(M, np.ndarray)
    np.testing.assert_array_equal(M, W_NO_LOOPS)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: check_rates([[1.0, "x"], [0.0, 0.0]]), "W must be a numeric n x n array"),
        (lambda: check_rates(np.zeros((0, 0)), name="rates"), r"rates must have at least one node"),
        (lambda: check_x0([[1], [0, 1]], 2), "x0 must be a 0/1 vector of length 2"),
        (lambda: check_times([0.0, "soon"]), "t must be a 1-D array of times"),
        (lambda: check_index([[0], [0, 1]], "rows", 3), "rows must be a 1-D integer array"),
        (lambda: as_rng("seed"), "rng must be a numpy Generator.*; got str"),
        (lambda: as_rng(1.5), "got float"),
    ],
)
def test_rare_errors_name_the_argument(call, match):
    with pytest.raises(InputError, match=match):
        call()


def test_check_times_accepts_a_scalar_and_integers_as_floats():
    t = check_times(2)
    assert t.dtype == np.float64 and t.shape == (1,) and t[0] == 2.0
    assert check_times([0, 1, 1, 3]).dtype == np.float64
    np.testing.assert_array_equal(check_times(["0", "1.5"]), [0.0, 1.5])
    # a scalar time through a model: one row, equal to the row of the same time in a list
    W = np.array([[0.0, 0.0], [1.0, 0.0]])
    np.testing.assert_array_equal(exact.marginals(W, [1, 0], 0.7), exact.marginals(W, [1, 0], [0.7]))


def test_check_times_reports_the_first_decrease_past_repeated_times():
    with pytest.raises(InputError, match=r"t\[2\] = 2 > t\[3\] = 1$"):
        check_times([0.0, 0.0, 2.0, 1.0])


@pytest.mark.parametrize(
    "kw, value, message",
    [
        ({"low": 0, "high": 1}, 2, r"p must be a finite number in \[0, 1\]; got 2$"),
        ({"low": 0, "high": 1, "low_open": True}, 0.0, r"p must be a finite number in \(0, 1\]; got 0\.0$"),
        ({"low": 0, "high": 1, "high_open": True}, 1.0, r"p must be a finite number in \[0, 1\); got 1\.0$"),
        ({"high": 3, "high_open": True}, 3, r"p must be a finite number < 3; got 3$"),
        ({"high": 3}, 4, r"p must be a finite number <= 3; got 4$"),
        ({"low": 2}, 1, r"p must be a finite number >= 2; got 1$"),
        ({}, float("nan"), r"p must be a finite number; got nan$"),
        ({"finite": False}, float("nan"), r"p must be a number; got nan$"),
    ],
)
def test_check_real_message_states_the_allowed_interval(kw, value, message):
    with pytest.raises(InputError, match=message):
        check_real(value, "p", **kw)


def test_check_real_bounds_are_closed_by_default():
    assert check_real(0.0, "p", low=0.0) == 0.0
    assert check_real(1.0, "p", high=1.0) == 1.0
    assert check_real(np.array(2, dtype=np.uint8), "p", low=0) == 2.0


def test_check_index_accepts_indices_in_range_and_returns_int64():
    for given in ([2, 0, 1], np.array([0, 2], dtype=np.int8), np.array([1], dtype=np.uint16)):
        got = check_index(given, "nodes", 3)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, np.asarray(given, dtype=np.int64))
    np.testing.assert_array_equal(check_index([0, 2], "nodes", 3), [0, 2])  # both ends of [0, n)
    empty = check_index([], "nodes", 3)
    assert empty.dtype == np.int64 and empty.shape == (0,)


@pytest.mark.parametrize(
    "given, match",
    [
        (np.zeros((2, 2), dtype=int), r"nodes must be a 1-D integer array of node indices; got shape \(2, 2\)"),
        ([0.0, 1.0], "nodes must hold integer node indices; got dtype float64"),
        ([True, False], "nodes must hold integer node indices; got dtype bool"),
        ([-1, 2], r"nodes must hold node indices in \[0, n\) with n = 3; got values in \[-1, 2\]"),
        ([0, 3], r"nodes must hold node indices in \[0, n\) with n = 3; got values in \[0, 3\]"),
    ],
)
def test_check_index_rejects_what_is_not_a_node_index(given, match):
    with pytest.raises(InputError, match=match):
        check_index(given, "nodes", 3)


def test_check_edges_pairs_rows_with_cols_and_refuses_self_loops():
    r, c = check_edges([1, 2, 0], [0, 1, 2], 3)
    np.testing.assert_array_equal(r, [1, 2, 0])
    np.testing.assert_array_equal(c, [0, 1, 2])
    assert r.dtype == c.dtype == np.int64
    with pytest.raises(InputError, match="rows and cols must have the same length .*; got 2 and 1"):
        check_edges([1, 2], [0], 3)
    with pytest.raises(InputError, match=r"must not describe self-loops .*rows\[1\] = cols\[1\] = 2"):
        check_edges([1, 2, 2], [0, 2, 2], 3)
    with pytest.raises(InputError, match="cols must hold node indices"):
        check_edges([1], [5], 3)
    with pytest.raises(InputError, match="rows must hold node indices"):
        check_edges([5], [1], 3)


def test_as_rng_seeds_reproducibly():
    assert as_rng(5).random() == np.random.default_rng(5).random()
    seq = np.random.SeedSequence(11)
    assert as_rng(seq).random() == np.random.default_rng(np.random.SeedSequence(11)).random()
    g = np.random.default_rng(3)
    assert as_rng(g) is g
