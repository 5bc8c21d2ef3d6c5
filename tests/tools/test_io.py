"""``rhcast.tools.io``: the one JSON writer of the tools and the journal of finished work."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from rhcast.tools import io


@dataclass(frozen=True)
class Row:
    n: int
    t: float


def test_write_json_plain_types(tmp_path):
    obj = {"i": np.int64(3), "f": np.float32(0.5), "b": np.bool_(True), "a": np.arange(3.0),
           "m": np.eye(2, dtype=int), "nan": float("nan"), "inf": np.inf, "neg": -math.inf,
           "nested": [(1, np.float64(2.25)), {"k": np.array([np.nan, 1.0])}], "row": Row(2, np.float64(0.1)),
           "path": Path("a/b"), 7: "int key", "s": {2, 1}}
    path = io.write_json(obj, tmp_path / "deep" / "er" / "x.json")
    assert path == tmp_path / "deep" / "er" / "x.json"
    text = path.read_text()
    assert text.endswith("}\n") and "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {
        "i": 3, "f": 0.5, "b": True, "a": [0.0, 1.0, 2.0], "m": [[1, 0], [0, 1]], "nan": None, "inf": None,
        "neg": None, "nested": [[1, 2.25], {"k": [None, 1.0]}], "row": {"n": 2, "t": 0.1}, "path": "a/b",
        "7": "int key", "s": [1, 2]}


def test_write_json_matches_json_dumps_for_plain_data(tmp_path):
    # the format the tools wrote before: indent 2, trailing newline, floats by repr
    obj = {"x": [0.1, 1e-300, 12345678.9], "y": {"z": None, "w": "é"}}
    assert io.write_json(obj, tmp_path / "a.json").read_text() == json.dumps(obj, indent=2) + "\n"


def test_failed_write_leaves_the_old_file(tmp_path):
    path = io.write_json({"ok": 1}, tmp_path / "a.json")
    with pytest.raises(TypeError, match="cannot write an object of type object"):
        io.write_json({"bad": object()}, path)
    assert json.loads(path.read_text()) == {"ok": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]  # no temporary file left behind


def test_digest_ignores_key_order():
    assert io.digest({"a": 1, "b": [1, 2]}) == io.digest({"b": [1, 2], "a": np.int64(1)})
    assert io.digest({"a": 1}) != io.digest({"a": 2})


def test_journal_keeps_items_across_runs(tmp_path):
    path = tmp_path / "w.partial.jsonl"
    with io.Journal(path, {"v": 1}) as j:
        assert len(j) == 0
        j.add("k1", {"x": np.float64(1.5), "t": np.inf})
        j.add("k2", [1, 2])
    j = io.Journal(path, {"v": 1})
    assert j.open() == 2 and j.discarded == 0
    assert j["k1"] == {"x": 1.5, "t": None} and "k2" in j and "k3" not in j
    j.close()
    j.remove()
    assert not path.exists()


def test_journal_with_another_header_starts_afresh(tmp_path):
    path = tmp_path / "w.partial.jsonl"
    with io.Journal(path, {"code": "aaa"}) as j:
        j.add("k1", 1)
    j = io.Journal(path, {"code": "bbb"})
    assert j.open() == 0 and j.discarded == 1
    j.close()
    assert json.loads(path.read_text().splitlines()[0])["header"] == {"code": "bbb"}


def test_journal_drops_a_line_cut_short(tmp_path):
    path = tmp_path / "w.partial.jsonl"
    with io.Journal(path, {"v": 1}) as j:
        j.add("k1", 1)
        j.add("k2", 2)
    text = path.read_text()
    path.write_text(text[:-5])  # the process died while writing k2
    with io.Journal(path, {"v": 1}) as j:
        assert len(j) == 1 and "k1" in j
        j.add("k3", 3)
    with io.Journal(path, {"v": 1}) as j:
        assert {k: j[k] for k in ("k1", "k3")} == {"k1": 1, "k3": 3} and len(j) == 2
