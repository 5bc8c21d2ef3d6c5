"""The JSON codec of log messages (``logs/codec.py``) on the cases a mutation run found unpinned.

Every expectation is written out here: the exact JSON text for small values (strict JSON, the
non-finite floats spelled ``"NaN"``, ``"Infinity"``, ``"-Infinity"``), the values that come
back, and the errors that name what could not be written.
"""

from __future__ import annotations

import math

import numpy as np
import orjson
import pytest

from rhcast.errors import InputError
from rhcast.logs import codec
from rhcast.records import DecisionRecord, RunInfo, Summary, Transmission


def _same(a, b) -> bool:
    """Equal, with NaN equal to NaN, through dicts, lists and floats."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    return type(a) is type(b) and a == b


def test_non_finite_floats_are_spelled_as_strings_in_every_container():
    value = {"x": math.nan, "p": math.inf, "m": -math.inf, "s": np.float64(-np.inf), "f": 1.5,
             "a": np.array([1.0, np.nan, np.inf, -np.inf]), "l": [math.inf, 2.0], "t": (-math.inf,),
             "d": {"deep": [np.float32(np.nan)]}, "i": np.array([1, 2])}
    text = codec.encode_json(value)
    assert text == (b'{"x":"NaN","p":"Infinity","m":"-Infinity","s":"-Infinity","f":1.5,'
                    b'"a":[1.0,"NaN","Infinity","-Infinity"],"l":["Infinity",2.0],"t":["-Infinity"],'
                    b'"d":{"deep":["NaN"]},"i":[1,2]}')
    back = codec.restore_non_finite(orjson.loads(text))
    assert _same(back, {"x": math.nan, "p": math.inf, "m": -math.inf, "s": -math.inf, "f": 1.5,
                        "a": [1.0, math.nan, math.inf, -math.inf], "l": [math.inf, 2.0], "t": [-math.inf],
                        "d": {"deep": [math.nan]}, "i": [1, 2]})


def test_finite_values_are_written_as_numbers_and_the_default_is_exact():
    assert codec.encode_json({"a": np.array([0.1, 2.0]), "b": 3, "c": "NaN-free"}) == \
        b'{"a":[0.1,2.0],"b":3,"c":"NaN-free"}'
    # exact is the default: a NaN comes back; exact=False lets JSON's null stand in for it
    assert codec.encode_json([math.nan]) == b'["NaN"]'
    assert codec.encode_json([math.nan, np.array([np.inf])], exact=False) == b"[null,[null]]"


@pytest.mark.parametrize(("value", "finite"), [
    (1.0, True), (math.nan, False), (-math.inf, False), (np.float64(2.0), True), (np.float32(1.0), True),
    (np.float32(np.inf), False),
    (np.array([1.0, 2.0]), True), (np.array([1.0, np.nan]), False), (np.array([1 + 2j, np.inf + 0j]), False),
    (np.array([1, 2]), True), (np.array(["NaN"]), True), ({"a": [1.0, {"b": math.inf}]}, False),
    ({"a": (1.0, 2)}, True), ([np.array([np.inf])], False), ("Infinity", True), (None, True), (3, True)])
def test_finite_is_true_exactly_when_no_nan_or_infinity_is_held(value, finite):
    assert codec._finite(value) is finite


def test_keys_that_are_not_strings_sets_and_strided_arrays_are_written():
    assert codec.encode_json({1: 2.0, 3: "x"}) == b'{"1":2.0,"3":"x"}'
    assert codec.encode_json({"s": {3, 1, 2}}) == b'{"s":[1,2,3]}'
    assert codec.encode_json(np.arange(6.0)[::2]) == b"[0.0,2.0,4.0]"  # not C-contiguous
    assert codec.encode_json(np.array([[1, 2], [3, 4]], dtype=np.int32).T) == b"[[1,3],[2,4]]"


def test_what_cannot_be_written_is_named():
    with pytest.raises(InputError, match=r"^value cannot be written as JSON: "):
        codec.encode_json({"a": object()})
    with pytest.raises(InputError, match=r"^the config cannot be written as JSON: .*object"):
        codec.encode_json([object()], what="the config")
    record = RunInfo(kind="cosim", scenario="s", seed=0, config={"bad": object()}, n=2, policy="rhc")
    with pytest.raises(InputError, match=r"^RunInfo cannot be written as JSON: "):
        codec.encode_record(record)


def test_records_with_non_finite_floats_come_back_exactly():
    rec = DecisionRecord(t=1.0, edges=np.array([[0, 1]]), omega=np.array([np.inf]), status="relaxed",
                         slack=math.inf, cost=math.nan, iterations=0, solve_time=-math.inf,
                         q=np.array([np.nan, 0.5]), target=np.array([-np.inf]))
    back = codec.decode_record(DecisionRecord, orjson.loads(codec.encode_record(rec)))
    assert math.isinf(back.slack) and back.slack > 0 and math.isnan(back.cost)
    assert math.isinf(back.solve_time) and back.solve_time < 0
    np.testing.assert_array_equal(back.omega, [np.inf])
    np.testing.assert_array_equal(back.q, [np.nan, 0.5])
    np.testing.assert_array_equal(back.target, [-np.inf])
    summary = Summary(t=2.0, metrics={"t": [math.inf, 1.0], "x": {"y": math.nan}, "name": "Infinity-free"})
    back = codec.decode_record(Summary, orjson.loads(codec.encode_record(summary)))
    assert _same(back.metrics, {"t": [math.inf, 1.0], "x": {"y": math.nan}, "name": "Infinity-free"})


def test_a_string_in_a_float_field_that_is_no_spelling_is_passed_through_as_written():
    # only the three spellings are turned back into floats; anything else is left for the
    # reader's own checks to see as it was written (never replaced by a value)
    data = orjson.loads(codec.encode_record(Transmission(t=0.5, receiver=1, sender=0)))
    data["t"] = "soon"
    assert codec.decode_record(Transmission, data).t == "soon"
    data["t"] = "Infinity"
    assert codec.decode_record(Transmission, data).t == math.inf
