"""``Decision.to_record``: what the logs store of a decision (docs/logs.md).

Prompted by mutation testing (docs/testing.md): every field of the record against the
decision it came from, with the documented types.
"""

from __future__ import annotations

import numpy as np

from rhcast.control import RecedingHorizonController

A = np.zeros((4, 4))
for _i, _j in [(0, 1), (1, 2), (2, 3)]:
    A[_i, _j] = A[_j, _i] = 1.0


def test_a_record_holds_every_field_of_its_decision_with_the_documented_types():
    ctrl = RecedingHorizonController(A, mu=np.array([2, 2, 2, 2]), r=0.3, dt=1.0, predictor="exact")
    d = ctrl.decide(np.int64(2), [1, 0, 0, 0])
    rec = d.to_record()
    assert rec.t == 2.0 and type(rec.t) is float
    assert rec.edges.dtype == np.int64 and rec.edges.shape == (len(d.omega), 2)
    np.testing.assert_array_equal(rec.edges, d.edges)
    for name in ("omega", "q", "target"):
        got, want = getattr(rec, name), getattr(d, name)
        assert isinstance(got, np.ndarray) and got.dtype == np.float64
        np.testing.assert_array_equal(got, want)
    assert (rec.status, rec.message) == (d.status, d.message) and isinstance(rec.message, str)
    for name in ("slack", "cost", "solve_time"):
        assert type(getattr(rec, name)) is float and getattr(rec, name) == getattr(d, name)
    assert type(rec.iterations) is int and rec.iterations == d.iterations
