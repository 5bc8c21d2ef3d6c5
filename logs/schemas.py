"""JSON Schemas of the record channels, generated from the record dataclasses, and the
Foxglove well-known schemas shipped in ``schemas/foxglove/``.

Every rhcast channel carries one :mod:`rhcast.records` type as a JSON object whose keys are
the dataclass fields. The schema is built from the field type hints (``float`` -> number,
``int`` -> integer, ``np.ndarray`` -> nested arrays of the dtype in ``ARRAYS`` with the shape
in :data:`ARRAY_SHAPES`), with the descriptions taken from the class docstring, so that a
schema-aware viewer (Foxglove) lists the fields with their meaning.

Non-finite floats are not valid JSON; they are written as the strings ``"NaN"``,
``"Infinity"`` and ``"-Infinity"`` (see :mod:`rhcast.logs.codec`), and the schemas say so.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import re
import types
import typing
from importlib import resources
from typing import Any, Mapping

import numpy as np

from rhcast.records import RECORD_TYPES, SCHEMA_VERSION, Record, RunInfo

__all__ = ["ARRAY_SHAPES", "NON_FINITE", "record_schema", "foxglove_schema", "FOXGLOVE_SCHEMAS",
           "schema_name", "ENVIRONMENT_KEY"]

#: Shape of every array field, ``"Class.field" -> "(dim, ...)"``; letters are run sizes
#: (n robots, m trees, L candidate pairs, E decision edges, K constraint rows).
ARRAY_SHAPES: Mapping[str, str] = {
    "Forest.centers": "(m, 2)", "Forest.radii": "(m,)",
    "Poses.positions": "(n, 2)", "Poses.velocities": "(n, 2)",
    "Links.pairs": "(L, 2)", "Links.distance": "(L,)", "Links.in_range": "(L,)", "Links.los": "(L,)",
    "Links.rate": "(L,)",
    "Informed.informed": "(n,)",
    "DecisionRecord.edges": "(E, 2)", "DecisionRecord.omega": "(E,)", "DecisionRecord.q": "(n,)",
    "DecisionRecord.target": "(K,)", "DecisionRecord.informed_bounds": "(2,)",
    "Targets.targets": "(n, 2)",
    "IntervalRates.edges": "(E, 2)", "IntervalRates.desired": "(E,)", "IntervalRates.realised": "(E,)",
    "IntervalRates.q_pred": "(n,)", "IntervalRates.uninformed_at_start": "(n,)",
    "IntervalRates.uninformed_at_end": "(n,)",
}

#: JSON spellings of the non-finite floats.
NON_FINITE = ("NaN", "Infinity", "-Infinity")

#: Extra key of the ``/rhcast/run`` message: package versions, command line, git describe.
ENVIRONMENT_KEY = "environment"

_NUMBER = {"anyOf": [{"type": "number"}, {"enum": list(NON_FINITE)}]}
_DTYPE_ITEM = {"f": _NUMBER, "i": {"type": "integer"}, "u": {"type": "integer"}, "b": {"type": "boolean"}}
_SCALARS: Mapping[Any, Mapping[str, Any]] = {
    float: _NUMBER, int: {"type": "integer"}, str: {"type": "string"}, bool: {"type": "boolean"},
    dict: {"type": "object"}, list: {"type": "array"},
}


def schema_name(cls: type[Record]) -> str:
    """MCAP schema name of a record class, e.g. ``rhcast.Poses``."""
    return f"rhcast.{cls.__name__}"


def _docstring_fields(cls: type) -> tuple[str, dict[str, str]]:
    """First docstring line and the ``Attributes:`` entries (Google style) of ``cls``."""
    lines = inspect.cleandoc(cls.__doc__ or "").splitlines()
    title = lines[0].strip().replace("``", "") if lines else ""
    fields: dict[str, str] = {}
    current = None
    inside = False
    for line in lines[1:]:
        if line.strip() == "Attributes:":
            inside = True
            continue
        if not inside:
            continue
        indent = len(line) - len(line.lstrip())
        m = re.match(r"^(\w+):\s*(.*)$", line.strip())
        if m and indent == 4:
            current = m.group(1)
            fields[current] = m.group(2)
        elif line.strip() and indent > 4 and current is not None:
            fields[current] += " " + line.strip()
        elif indent < 4 and line.strip() or (not line.strip() and fields):
            inside = False
    return title, {k: v.replace("``", "").strip() for k, v in fields.items()}


def _array_schema(dtype: str, shape: str) -> dict[str, Any]:
    dims = [d.strip() for d in shape.strip("()").split(",") if d.strip()]
    node: dict[str, Any] = dict(_DTYPE_ITEM[np.dtype(dtype).kind])
    for d in reversed(dims):
        node = {"type": "array", "items": node}
        if d.isdigit():
            node["minItems"] = node["maxItems"] = int(d)
    return node


def _field_schema(cls: type[Record], name: str, hint: Any) -> dict[str, Any]:
    if name in cls.ARRAYS:
        key = f"{cls.__name__}.{name}"
        if key not in ARRAY_SHAPES:  # a new array field: extend ARRAY_SHAPES
            raise KeyError(f"no shape declared for array field {key}")
        node = _array_schema(cls.ARRAYS[name], ARRAY_SHAPES[key])
        node["description"] = f"shape {ARRAY_SHAPES[key]}, {cls.ARRAYS[name]}"
    else:
        args = typing.get_args(hint)
        base = next((a for a in args if a is not type(None)), hint) if args else hint
        node = dict(_SCALARS.get(typing.get_origin(base) or base, {}))
    optional = isinstance(hint, types.UnionType) and type(None) in typing.get_args(hint)
    if optional:
        node = {"anyOf": [node, {"type": "null"}], "description": node.pop("description", "")}
    return node


@functools.cache
def record_schema(cls: type[Record]) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of the messages of a record class's channel.

    Args:
        cls: a record class of :data:`rhcast.records.RECORD_TYPES`.

    Returns:
        The schema as a dict (``title`` is :func:`schema_name`); callers must not modify it.
    """
    hints = typing.get_type_hints(cls)
    title, docs = _docstring_fields(cls)
    props: dict[str, Any] = {}
    required = []
    for f in dataclasses.fields(cls):
        node = _field_schema(cls, f.name, hints[f.name])
        text = docs.get(f.name)
        if text:
            node["description"] = f"{text} ({node['description']})" if node.get("description") else text
        props[f.name] = node
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            required.append(f.name)
    if cls is RunInfo:
        props[ENVIRONMENT_KEY] = {
            "type": "object",
            "description": "where the log was written: package versions, command line, git describe, "
                           "Python, writer (not part of the record)",
        }
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": schema_name(cls),
        "description": f"{title} Topic {cls.TOPIC}; rhcast record schema version {SCHEMA_VERSION}. "
                       "Times in simulated seconds, positions in metres (forest frame); non-finite "
                       "floats as the strings NaN, Infinity, -Infinity.",
        "type": "object",
        "properties": props,
        "required": required,
    }


def record_schema_bytes(cls: type[Record]) -> bytes:
    """:func:`record_schema` as compact UTF-8 JSON, ready for an MCAP schema record."""
    return json.dumps(record_schema(cls), separators=(",", ":")).encode()


#: Foxglove schemas shipped with rhcast: schema name -> file in ``schemas/foxglove``.
FOXGLOVE_SCHEMAS: Mapping[str, str] = {
    "foxglove.SceneUpdate": "SceneUpdate.json",
    "foxglove.FrameTransform": "FrameTransform.json",
    "foxglove.Log": "Log.json",
}


@functools.cache
def foxglove_schema(name: str) -> bytes:
    """The JSON Schema file of a Foxglove well-known schema, as shipped in the package.

    Args:
        name: one of :data:`FOXGLOVE_SCHEMAS` (``"foxglove.SceneUpdate"``, ...).

    Raises:
        KeyError: ``name`` is not a shipped schema.
    """
    path = resources.files("rhcast.logs").joinpath("schemas", "foxglove", FOXGLOVE_SCHEMAS[name])
    return path.read_bytes()


def all_record_schemas() -> dict[str, dict[str, Any]]:
    """Schema of every record topic, ``topic -> schema`` (for docs and tests)."""
    return {topic: record_schema(cls) for topic, cls in RECORD_TYPES.items()}
