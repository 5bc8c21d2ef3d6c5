"""Files the tools write: one JSON writer and an append-only journal of finished work.

:func:`write_json` is the only way the commands write JSON: numpy scalars and arrays become
plain numbers and lists, ``NaN`` and ``inf`` become ``null`` (JSON has neither), parent
folders are created, and the file is replaced atomically (written to a temporary file in the
same folder, then renamed), so an interrupted or failed write never leaves half a file.

:class:`Journal` is what makes a long command resumable (``rhcast paper``, and ``run`` and
``sweep`` later): every finished work item is appended to ``*.partial.jsonl`` as it completes;
a re-run with the same code and settings reads the finished items back and computes only the
rest. The format is documented in ``docs/cli.md``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any, Iterator

import numpy as np

__all__ = ["to_plain", "dumps", "write_json", "write_text", "digest", "atomic_path", "Journal"]

#: Version of the journal layout (first line ``{"journal": JOURNAL_FORMAT, "header": {...}}``).
JOURNAL_FORMAT = 1


def to_plain(obj: Any) -> Any:
    """``obj`` as plain JSON types.

    Dicts (keys made strings), lists, tuples, sets (sorted), dataclasses, numpy scalars and
    arrays, :class:`~pathlib.Path` (as a string); non-finite floats become ``None``.

    Raises:
        TypeError: an object of another type (names the type).
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)) and not isinstance(obj, np.bool_):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, np.ndarray):
        return [to_plain(v) for v in obj.tolist()] if obj.ndim else to_plain(obj.item())
    if isinstance(obj, Mapping):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, (set, frozenset)):
        return [to_plain(v) for v in sorted(obj)]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_plain(dataclasses.asdict(obj))
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write an object of type {type(obj).__name__} as JSON: {obj!r}")


def dumps(obj: Any, *, indent: int | None = None, sort_keys: bool = False) -> str:
    """:func:`to_plain` of ``obj`` as a JSON string (``indent=None``: one line)."""
    separators = (",", ":") if indent is None else None
    return json.dumps(to_plain(obj), indent=indent, sort_keys=sort_keys, allow_nan=False, separators=separators)


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` (parents created), fsynced and renamed onto ``path``
    when the block succeeds and removed when it fails: readers never see a partial file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def _atomic(path: Path, mode: str) -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; on success rename it onto ``path``."""
    with atomic_path(path) as tmp, open(tmp, mode) as f:
        yield f


def write_text(text: str, path: Path | str) -> Path:
    """Write ``text`` to ``path`` atomically (parents created); returns ``path`` as a Path."""
    path = Path(path)
    with _atomic(path, "w") as f:
        f.write(text)
    return path


def write_json(obj: Any, path: Path | str, *, indent: int = 2) -> Path:
    """Write ``obj`` as JSON to ``path`` (see the module docstring); returns ``path`` as a Path.

    Args:
        obj: anything :func:`to_plain` accepts.
        path: the file; its parent folders are created.
        indent: JSON indentation.

    Raises:
        TypeError: ``obj`` holds a type JSON cannot represent (the file is not touched).
    """
    return write_text(dumps(obj, indent=indent) + "\n", path)


def digest(obj: Any) -> str:
    """SHA-1 of the canonical JSON of ``obj`` (sorted keys): a stable key for a work item."""
    return hashlib.sha1(dumps(obj, sort_keys=True).encode()).hexdigest()


class Journal:
    """Append-only JSON-lines record of finished work items, for resuming an interrupted run.

    The first line holds a header describing what produced the items (code and settings that
    change the results); every further line is ``{"key": ..., "value": ...}``, one finished
    item, written and flushed as soon as the item is done. :meth:`open` reads an existing file
    back: when its header equals this run's header the items are kept (a truncated last line,
    from a killed process, is dropped), otherwise the file is started afresh
    (:attr:`discarded` tells). Keys are chosen by the caller, typically :func:`digest` of the
    item's full description, so one journal serves runs that share some items.

    Example:
        >>> j = Journal(Path("out/x.partial.jsonl"), header={"version": 1})  # doctest: +SKIP
        >>> j.open()  # number of finished items found  # doctest: +SKIP
        >>> if "k1" not in j: j.add("k1", {"result": 3.0})  # doctest: +SKIP
        >>> j.close(); j.remove()  # after the final outputs are written  # doctest: +SKIP

    Attributes:
        path: the ``.jsonl`` file.
        header: what produced the items (plain JSON types).
        discarded: items dropped by :meth:`open` because the file had another header.
    """

    def __init__(self, path: Path | str, header: Mapping[str, Any]) -> None:
        self.path = Path(path)
        self.header = to_plain(dict(header))
        self.discarded = 0
        self._items: dict[str, Any] = {}
        self._file: IO[str] | None = None

    def __contains__(self, key: str) -> bool:
        return key in self._items

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, key: str) -> Any:
        return self._items[key]

    def keys(self) -> list[str]:
        """Keys of the finished items, in the order they were written."""
        return list(self._items)

    def _read(self) -> tuple[Any, dict[str, Any]]:
        head, items = None, {}
        with self.path.open() as f:
            for k, line in enumerate(f):
                try:
                    rec = json.loads(line)
                except ValueError:  # a line cut short when the process was killed
                    continue
                if k == 0:
                    head = rec
                elif isinstance(rec, dict) and "key" in rec and "value" in rec:
                    items[str(rec["key"])] = rec["value"]
        return head, items

    def open(self) -> int:
        """Read the finished items of an earlier run (if the file exists) and open for appending.

        The file is rewritten once, header and kept items only, so a line cut short by a
        killed process cannot merge with the next one.

        Returns:
            The number of finished items kept.
        """
        if self._file is not None:
            return len(self._items)
        self._items = {}
        self.discarded = 0
        if self.path.exists():
            head, items = self._read()
            if head == {"journal": JOURNAL_FORMAT, "header": self.header}:
                self._items = items
            else:
                self.discarded = len(items)
        lines = [dumps({"journal": JOURNAL_FORMAT, "header": self.header})]
        lines += [dumps({"key": k, "value": v}) for k, v in self._items.items()]
        write_text("\n".join(lines) + "\n", self.path)
        self._file = self.path.open("a")
        return len(self._items)

    def add(self, key: str, value: Any) -> None:
        """Append one finished item and flush it to the file."""
        if self._file is None:
            raise RuntimeError("Journal.add before Journal.open")
        plain = to_plain(value)
        self._file.write(dumps({"key": key, "value": plain}) + "\n")
        self._file.flush()
        self._items[key] = plain

    def close(self) -> None:
        """Close the file (the items stay on disk for a later :meth:`open`)."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def remove(self) -> None:
        """Close and delete the file (once the final outputs hold every item)."""
        self.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def __enter__(self) -> "Journal":
        self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
