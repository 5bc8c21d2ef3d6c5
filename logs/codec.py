"""Records to JSON message bytes and back, exactly.

A record is written as the compact JSON of :meth:`rhcast.records.Record.to_dict` (by orjson,
which writes numpy arrays directly). Floats are printed in their shortest round-trip form,
so every float comes back bit for bit.
JSON has no NaN or infinity: non-finite floats are written as the strings ``"NaN"``,
``"Infinity"`` and ``"-Infinity"`` and turned back into floats when read (in float fields,
float arrays, and anywhere inside ``dict`` fields such as ``RunInfo.config`` and
``Summary.metrics``), so a log stays valid JSON for other tools (Foxglove, ``jq``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from typing import Any, Mapping

import numpy as np
import orjson

from rhcast.errors import InputError
from rhcast.records import Record, from_dict

__all__ = ["encode_record", "decode_record", "encode_json", "restore_non_finite"]

_SPELLING = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def _finite(value: Any) -> bool:
    """True when ``value`` holds no NaN or infinity (arrays checked in one numpy call)."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, np.ndarray):
        return value.dtype.kind not in "fc" or bool(np.isfinite(value).all())
    if isinstance(value, dict):
        return all(_finite(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(_finite(v) for v in value)
    if isinstance(value, np.floating):
        return bool(np.isfinite(value))
    return True


def _sanitize(value: Any) -> Any:
    """Copy of a value with non-finite floats spelled as strings (only called when there are some)."""
    if isinstance(value, (float, np.floating)):
        if math.isfinite(value):
            return float(value)
        return "NaN" if value != value else ("Infinity" if value > 0 else "-Infinity")
    if isinstance(value, dict):
        return {k: _sanitize(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_sanitize(v) for v in value]
    if isinstance(value, np.ndarray):
        if value.dtype.kind != "f" or np.isfinite(value).all():
            return value
        out = value.astype(object)
        out[np.isnan(value)] = "NaN"
        out[value == np.inf] = "Infinity"
        out[value == -np.inf] = "-Infinity"
        return out.tolist()
    return value


def _default(value: Any) -> Any:
    """Serialiser hook for what orjson does not take natively (odd arrays, sets, tuples of arrays)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def encode_json(obj: Any, *, what: str = "value", exact: bool = True) -> bytes:
    """Compact, strict JSON of ``obj``, UTF-8.

    Args:
        obj: a JSON-ready value; numpy arrays and scalars are written directly.
        what: name used in the error message.
        exact: spell non-finite floats as strings (so they come back); ``False`` skips the
            check and lets them become ``null`` (for large display-only messages).

    Raises:
        InputError: ``obj`` holds something JSON cannot represent (the message names it).
    """
    if exact and not _finite(obj):
        obj = _sanitize(obj)
    try:
        return orjson.dumps(obj, option=_OPTIONS, default=_default)
    except (TypeError, orjson.JSONEncodeError) as exc:
        raise InputError(f"{what} cannot be written as JSON: {exc}") from None


def encode_record(record: Record, extra: Mapping[str, Any] | None = None) -> bytes:
    """JSON message bytes of a record: the same object as :meth:`~rhcast.records.Record.to_dict`.

    Args:
        record: any record.
        extra: additional top-level keys (the ``/rhcast/run`` message's ``environment``).

    Raises:
        InputError: a field cannot be written as JSON (the message names the record type).
    """
    d = {name: getattr(record, name) for name in _field_names(type(record))}
    if extra:
        d.update(extra)
    return encode_json(d, what=type(record).__name__)


@functools.cache
def _field_names(cls: type[Record]) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def restore_non_finite(value: Any) -> Any:
    """Inverse of the string spelling of non-finite floats, through dicts and lists."""
    if isinstance(value, str):
        return _SPELLING.get(value, value)
    if isinstance(value, dict):
        return {k: restore_non_finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [restore_non_finite(v) for v in value]
    return value


@functools.cache
def _restorable_fields(cls: type[Record]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Scalar float fields and dict fields of ``cls`` (where spelled non-finite floats may be)."""
    hints = typing.get_type_hints(cls)
    floats, dicts = [], []
    for name, hint in hints.items():
        if name in cls.ARRAYS or typing.get_origin(hint) is typing.ClassVar:
            continue
        if hint is float:
            floats.append(name)
        elif hint is dict or typing.get_origin(hint) is dict:
            dicts.append(name)
    return tuple(floats), tuple(dicts)


def decode_record(cls: type[Record], data: Mapping[str, Any]) -> Record:
    """Rebuild a record from its decoded JSON message (the inverse of :func:`encode_record`).

    Float arrays accept the spelled non-finite strings directly (numpy parses them).

    Raises:
        KeyError: a field is missing.
        TypeError: ``data`` has a key that ``cls`` does not declare.
        ValueError: a value does not fit its field's dtype.
    """
    floats, dicts = _restorable_fields(cls)
    if floats or dicts:
        data = dict(data)
        for name in floats:
            v = data.get(name)
            if isinstance(v, str):
                data[name] = _SPELLING.get(v, v)
        for name in dicts:
            if name in data:
                data[name] = restore_non_finite(data[name])
    return from_dict(cls, data)
