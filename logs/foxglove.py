"""Foxglove well-known messages built from records, so a log opens in Foxglove's 3D panel.

The forest frame is rhcast's frame (origin at a corner of the ``width x height`` box, metres);
``/tf`` places it in Foxglove's ``world`` frame with the box centred on the origin, so the
default 3D view looks at the middle of the forest. Entities (all in frame ``forest``):

- ``/scene/forest``: the trees as cylinders and the box outline (once);
- ``/scene/robots``: one sphere per robot, orange when informed, blue when not (every ``Poses``);
- ``/scene/links``: candidate links in range, green with opacity growing with the rate when in
  line of sight, thin red when blocked (every ``Links``);
- ``/scene/targets``: the motion targets as small grey cubes with a line from each robot
  (every ``Targets``);
- ``/log``: ``foxglove.Log`` lines (run start and end, controller steps that were not
  optimal, and anything the caller adds).

The messages are plain dicts in the Foxglove JSON layout; :mod:`rhcast.logs.codec` writes them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson

__all__ = ["TOPICS", "stamp", "frame_transform", "forest_scene", "robots_scene", "links_scene",
           "targets_scene", "log_message", "LEVELS", "FRAME", "WORLD_FRAME"]

FRAME = "forest"
WORLD_FRAME = "world"

#: Foxglove topic -> schema name.
TOPICS = {
    "/tf": "foxglove.FrameTransform",
    "/scene/forest": "foxglove.SceneUpdate",
    "/scene/robots": "foxglove.SceneUpdate",
    "/scene/links": "foxglove.SceneUpdate",
    "/scene/targets": "foxglove.SceneUpdate",
    "/log": "foxglove.Log",
}

#: ``foxglove.LogLevel`` values by name.
LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}

TREE = {"r": 0.30, "g": 0.55, "b": 0.25, "a": 1.0}
INFORMED = {"r": 1.0, "g": 0.55, "b": 0.1, "a": 1.0}
UNINFORMED = {"r": 0.25, "g": 0.5, "b": 0.95, "a": 1.0}
BLOCKED = {"r": 0.9, "g": 0.2, "b": 0.2, "a": 0.6}
TARGET = {"r": 0.75, "g": 0.75, "b": 0.75, "a": 0.8}
BOUNDS = {"r": 0.6, "g": 0.6, "b": 0.6, "a": 1.0}
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_ORIGIN = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _IDENTITY}
TREE_HEIGHT = 2.0


def stamp(t: float) -> dict[str, int]:
    """``{"sec", "nsec"}`` of a simulated time in seconds."""
    ns = int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _entity(t: float, entity_id: str, **primitives: list) -> dict[str, Any]:
    ent: dict[str, Any] = {
        "timestamp": stamp(t), "frame_id": FRAME, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": True, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
        "lines": [], "triangles": [], "texts": [], "models": [],
    }
    ent.update(primitives)
    return ent


def _line(points: Any, *, kind: int, thickness: float, color: dict, colors: Any = None) -> dict:
    return {"type": kind, "pose": _ORIGIN, "thickness": thickness, "scale_invariant": False,
            "points": points, "color": color, "colors": colors or [], "indices": []}


def _objects(p: np.ndarray, head: bytes, mid: bytes, tail: bytes) -> bytes:
    """JSON list ``[head x mid y tail, ...]`` for the rows ``(x, y)`` of ``p``, built in C.

    orjson writes ``p`` as ``[[x,y],[x,y],...]``; three byte replacements turn that into the
    list of objects. This is ~10x faster than building one dict per point, which matters at
    pose rate with hundreds of links.
    """
    p = np.ascontiguousarray(np.asarray(p, dtype=float).reshape(-1, 2))
    if len(p) == 0:
        return b"[]"
    s = orjson.dumps(p, option=orjson.OPT_SERIALIZE_NUMPY)[2:-2]  # x,y],[x,y
    s = s.replace(b"],[", b"\x00").replace(b",", mid).replace(b"\x00", tail + b"," + head)
    return b"[" + head + s + tail + b"]"


def _values(v: np.ndarray, head: bytes, tail: bytes) -> bytes:
    """JSON list ``[head v tail, ...]`` for the values of a 1-D array (see :func:`_objects`)."""
    v = np.ascontiguousarray(np.asarray(v, dtype=float).reshape(-1))
    if len(v) == 0:
        return b"[]"
    s = orjson.dumps(v, option=orjson.OPT_SERIALIZE_NUMPY)[1:-1].replace(b",", tail + b"," + head)
    return b"[" + head + s + tail + b"]"


def _xyz(p: np.ndarray, z: float = 0.0) -> orjson.Fragment:
    return orjson.Fragment(_objects(p, b'{"x":', b',"y":', b',"z":' + orjson.dumps(float(z)) + b"}"))


def _boxes(p: np.ndarray, z: float, size: dict, color: dict, flags: np.ndarray | None = None,
           flagged: dict | None = None) -> bytes:
    """Spheres or cubes (same layout) at the rows of ``p``, in order, all of one size.

    Each gets ``color``, or ``flagged`` where ``flags`` is true. Built like :func:`_objects`
    from orjson's output of the rows ``[x, y, flag]``; the flag (written ``0.0``/``1.0``
    right before a row end) picks the closing bytes with the colour.
    """
    p = np.asarray(p, dtype=float).reshape(-1, 2)
    if len(p) == 0:
        return b"[]"
    f = np.zeros(len(p)) if flags is None else np.asarray(flags, dtype=float)
    rows = np.ascontiguousarray(np.column_stack([p, f]))
    head = b'{"pose":{"position":{"x":'
    close = b',"z":' + orjson.dumps(float(z)) + b'},"orientation":' + orjson.dumps(_IDENTITY) + b'},"size":' \
        + orjson.dumps(size) + b',"color":'
    s = orjson.dumps(rows, option=orjson.OPT_SERIALIZE_NUMPY)[2:-2] + b"\x00"
    s = s.replace(b"],[", b"\x00").replace(b",1.0\x00", b"\x01").replace(b",0.0\x00", b"\x02")
    s = s.replace(b",", b',"y":')
    s = s.replace(b"\x01", close + orjson.dumps(flagged or color) + b"}\x00")
    s = s.replace(b"\x02", close + orjson.dumps(color) + b"}\x00")
    s = s[:-1].replace(b"\x00", b"," + head)
    return b"[" + head + s + b"]"


def frame_transform(width: float, height: float) -> dict[str, Any]:
    """``world -> forest`` transform that centres the forest box on the world origin."""
    return {"timestamp": stamp(0.0), "parent_frame_id": WORLD_FRAME, "child_frame_id": FRAME,
            "translation": {"x": -width / 2, "y": -height / 2, "z": 0.0}, "rotation": _IDENTITY}


def forest_scene(width: float, height: float, centers: np.ndarray, radii: np.ndarray) -> dict[str, Any]:
    """Trees as cylinders of height :data:`TREE_HEIGHT` and the box outline."""
    cylinders = [
        {"pose": {"position": {"x": x, "y": y, "z": TREE_HEIGHT / 2}, "orientation": _IDENTITY},
         "size": {"x": 2 * r, "y": 2 * r, "z": TREE_HEIGHT}, "bottom_scale": 1.0, "top_scale": 1.0,
         "color": TREE}
        for (x, y), r in zip(np.asarray(centers).tolist(), np.asarray(radii).tolist())
    ]
    box = _xyz(np.array([[0, 0], [width, 0], [width, height], [0, height]], dtype=float))
    return {"deletions": [], "entities": [
        _entity(0.0, "trees", cylinders=cylinders),
        _entity(0.0, "bounds", lines=[_line(box, kind=1, thickness=0.1, color=BOUNDS)]),
    ]}


def robots_scene(t: float, positions: np.ndarray, informed: np.ndarray | None, radius: float) -> dict[str, Any]:
    """One sphere per robot, coloured by informed state (``None``: all uninformed)."""
    d = 2 * radius
    size = {"x": d, "y": d, "z": d}
    pos = np.asarray(positions, dtype=float).reshape(-1, 2)
    flags = np.zeros(len(pos), dtype=bool) if informed is None else np.asarray(informed, dtype=bool)
    if len(flags) != len(pos):
        flags = np.zeros(len(pos), dtype=bool)
    spheres = orjson.Fragment(_boxes(pos, radius, size, UNINFORMED, flags, INFORMED))
    return {"deletions": [], "entities": [_entity(t, "robots", spheres=spheres)]}


def links_scene(t: float, positions: np.ndarray, pairs: np.ndarray, in_range: np.ndarray, los: np.ndarray,
                rate: np.ndarray, z: float) -> dict[str, Any]:
    """Links in range at height ``z``: clear ones green (opacity by rate), blocked ones red."""
    pos = np.asarray(positions, dtype=float)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    up = np.asarray(in_range, dtype=bool)
    clear = up & np.asarray(los, dtype=bool)
    blocked = up & ~clear
    rate = np.asarray(rate, dtype=float)
    lines = []
    if clear.any():
        seg = pos[pairs[clear]].reshape(-1, 2)
        top = float(np.max(rate[clear])) if np.isfinite(rate[clear]).all() else 0.0
        alpha = np.repeat(0.25 + 0.75 * (rate[clear] / top if top > 0 else np.ones(clear.sum())), 2)
        colors = orjson.Fragment(_values(alpha, b'{"r":0.2,"g":0.8,"b":0.3,"a":', b"}"))
        lines.append(_line(_xyz(seg, z), kind=2, thickness=0.12, color={"r": 0.2, "g": 0.8, "b": 0.3, "a": 1.0},
                           colors=colors))
    if blocked.any():
        seg = pos[pairs[blocked]].reshape(-1, 2)
        lines.append(_line(_xyz(seg, z), kind=2, thickness=0.04, color=BLOCKED))
    return {"deletions": [], "entities": [_entity(t, "links", lines=lines)]}


def targets_scene(t: float, targets: np.ndarray, positions: np.ndarray | None, size: float) -> dict[str, Any]:
    """Targets as cubes, and a line from each robot's last position to its target."""
    tg = np.asarray(targets, dtype=float).reshape(-1, 2)
    cubes = orjson.Fragment(_boxes(tg, size / 2, {"x": size, "y": size, "z": size}, TARGET))
    lines = []
    if positions is not None and len(positions) == len(tg):
        seg = np.stack([np.asarray(positions, dtype=float), tg], axis=1).reshape(-1, 2)
        lines.append(_line(_xyz(seg, size / 2), kind=2, thickness=0.03, color=TARGET))
    return {"deletions": [], "entities": [_entity(t, "targets", cubes=cubes, lines=lines)]}


def log_message(t: float, message: str, *, level: str = "info", name: str = "rhcast") -> dict[str, Any]:
    """A ``foxglove.Log`` message; ``level`` is a key of :data:`LEVELS`."""
    return {"timestamp": stamp(t), "level": LEVELS[level], "message": message, "name": name, "file": "",
            "line": 0}
