"""``Topology``: what it accepts, what it stores, and where a pattern warning points.

Prompted by mutation testing (docs/testing.md, "Mutation testing"): the smallest valid
topology (one node), the first index out of range (``n`` itself), non-integer node counts,
the normalised fields (a Python ``int``, flat int64 and float64 arrays, whatever array-likes
came in), and the location a :class:`~rhcast.errors.PatternWarning` reports: the caller's
line, for ``Topology.from_adjacency``, ``Budget.build``, the controller and the open loop.
"""

from __future__ import annotations


import numpy as np
import pytest

from rhcast.control import Budget, Topology
from rhcast.errors import InputError, PatternWarning


def test_one_node_without_links_is_a_topology():
    T = Topology(n=1, rows=[], cols=[], omega_max=[])
    assert T.n == 1 and T.n_edges == 0
    assert Topology.from_adjacency(np.zeros((1, 1))).n == 1


@pytest.mark.parametrize("n", [0, -2, 2.5, 3.0, "3", None])
def test_the_node_count_must_be_an_integer_of_at_least_one(n):
    with pytest.raises(InputError, match=r"Topology.n must be an integer >= 1; got "):
        Topology(n=n, rows=[0], cols=[1], omega_max=[1.0])


def test_node_indices_stop_below_n():
    Topology(n=3, rows=[2, 0], cols=[0, 2], omega_max=[1.0, 1.0])  # n - 1 is the last node
    for rows, cols in (([3, 0], [0, 1]), ([0, 1], [1, 3])):
        with pytest.raises(InputError, match=r"node indices in \[0, 3\); got values in \[0, 3\]"):
            Topology(n=3, rows=rows, cols=cols, omega_max=[1.0, 1.0])


def test_fields_are_stored_as_an_int_and_flat_int64_and_float64_arrays():
    T = Topology(n=np.int64(3), rows=[[1], [2]], cols=np.array([[0], [1]], dtype=np.int32),
                 omega_max=[[2], [1]])
    assert type(T.n) is int and T.n == 3
    for name, dtype, want in (("rows", np.int64, [1, 2]), ("cols", np.int64, [0, 1]),
                              ("omega_max", np.float64, [2.0, 1.0])):
        got = getattr(T, name)
        assert isinstance(got, np.ndarray) and got.dtype == dtype and got.shape == (2,)
        np.testing.assert_array_equal(got, want)


def test_from_adjacency_reads_the_pattern_and_the_bounds_on_it():
    A = np.array([[0, 1, 0], [1, 0, 1], [0, 0, 0]])
    caps = np.arange(9.0).reshape(3, 3)
    T = Topology.from_adjacency(A, caps)
    assert T.n == 3
    np.testing.assert_array_equal(np.column_stack([T.rows, T.cols]), [[0, 1], [1, 0], [1, 2]])
    np.testing.assert_array_equal(T.omega_max, caps[T.rows, T.cols])
    # no bound: a large finite one, so the field stays finite
    assert np.all(Topology.from_adjacency(A).omega_max == 1e300)


def test_a_weighted_pattern_warning_points_at_the_callers_line():
    # the first frame outside rhcast, whatever the depth of rhcast calls in between
    from rhcast.control import OpenLoop, RecedingHorizonController

    weighted = np.array([[0, 0.5, 0], [1, 0, 2.0], [0, 1, 0]])
    # called directly from here (a lambda would add a frame of this file)
    with pytest.warns(PatternWarning) as rec:
        Topology.from_adjacency(weighted)
    assert len(rec) == 1 and rec[0].filename == __file__
    with pytest.warns(PatternWarning) as rec:
        Budget.build(weighted, mu=1.0)
    assert len(rec) == 1 and rec[0].filename == __file__
    with pytest.warns(PatternWarning) as rec:
        RecedingHorizonController(weighted, mu=1.0, r=0.3, dt=1.0, predictor="onehop")
    assert len(rec) == 1 and rec[0].filename == __file__
    with pytest.warns(PatternWarning) as rec:
        OpenLoop(weighted, mu=1.0)
    assert len(rec) == 1 and rec[0].filename == __file__
