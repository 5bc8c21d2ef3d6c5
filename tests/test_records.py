"""Record equality: what two runs of the same seed must compare equal on, and what they must not."""

import math

import numpy as np

from rhcast.records import Informed, Summary


def test_nan_in_metrics_equals_nan_of_the_same_run():
    # a level never reached is NaN in both runs of one seed: those runs are equal
    a = Summary(t=10.0, metrics={"t_inform": [1.0, math.nan], "rate_ratio": {"pooled": math.nan}})
    b = Summary(t=10.0, metrics={"t_inform": [1.0, math.nan], "rate_ratio": {"pooled": math.nan}})
    assert a == b


def test_records_differing_anywhere_are_unequal():
    base = {"t_inform": [1.0, math.nan], "rate_ratio": {"pooled": 0.9}}
    a = Summary(t=10.0, metrics=base)
    assert a != Summary(t=10.0, metrics={"t_inform": [1.0, 2.0], "rate_ratio": {"pooled": 0.9}})
    assert a != Summary(t=10.0, metrics={"t_inform": [1.0, math.nan], "rate_ratio": {"pooled": 0.91}})
    assert a != Summary(t=10.0, metrics={"t_inform": [1.0, math.nan]})
    assert a != Summary(t=10.0, metrics={"t_inform": (1.0, math.nan), "rate_ratio": {"pooled": 0.9}})
    assert a != Summary(t=10.5, metrics=base)


def test_array_fields_compare_by_value_and_shape():
    x = np.array([True, False, False])
    assert Informed(t=1.0, informed=x) == Informed(t=1.0, informed=x.copy())
    assert Informed(t=1.0, informed=x) != Informed(t=1.0, informed=np.array([True, True, False]))
    assert Informed(t=1.0, informed=x) != Informed(t=1.0, informed=np.array([True, False]))


def test_is_interrupt_follows_the_exception_chain():
    from rhcast.errors import is_interrupt

    assert is_interrupt(KeyboardInterrupt())
    assert not is_interrupt(None) and not is_interrupt(ValueError("x"))
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as ki:
            raise SystemError("returned a result with an exception set") from ki
    except SystemError as exc:
        assert is_interrupt(exc)  # by its cause
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise RuntimeError("while handling it")  # noqa: B904 - the implicit context is the point
    except RuntimeError as exc:
        assert is_interrupt(exc)  # by its context
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise RuntimeError("handled, its context suppressed") from None
    except RuntimeError as exc:
        assert not is_interrupt(exc)
    loop = ValueError("a")
    other = ValueError("b")
    loop.__context__, other.__context__ = other, loop  # a cycle ends the walk
    assert not is_interrupt(loop)
