"""The tidy table of a sweep on disk: one row per trial, Parquet (with pyarrow) or CSV.

A table ``T`` (``results.parquet`` or ``results.csv``) lives beside two files while a sweep
writes to it:

- ``T.partial.jsonl``: the journal (:class:`rhcast.tools.io.Journal`). Every finished trial
  is appended and flushed as soon as its row arrives, so a killed sweep loses only the trials
  that were running. Opening the table reads the journal back and merges it.
- ``T.lock``: held (``flock``) while a sweep writes, so two sweeps never write one table.

The table file itself is rewritten atomically (a temporary file beside it, then a rename)
every minute, on Ctrl-C and at the end; then the journal is deleted. A kill between the two
leaves both, with the same rows, and the next open merges them without duplicates.

Rows are keyed by ``trial_key``. Rows of other trials (another spec that wrote to the same
table) are kept; the file is written with the current spec's trials first, in spec order.

Column types follow the trial kind (:func:`~rhcast.tools.sweep.kinds.table_columns`):
``float`` (double), ``int`` (int64), ``str``, ``bool``, ``list[float]`` and ``list[str]``;
every column is nullable. In CSV, null is an empty field (a string *parameter* is never null,
so an empty field there is the empty string), booleans are ``true``/``false``, floats are
written with all their digits (they read back exactly) and lists as JSON arrays.
"""

from __future__ import annotations

import contextlib
import csv
import json
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from rhcast.errors import ConfigError
from rhcast.tools.io import Journal, atomic_path
from rhcast.tools.sweep.kinds import Column, TrialKind, get_kind, table_columns

__all__ = ["TABLE_FORMATS", "pyarrow_available", "default_suffix", "table_format", "journal_path",
           "write_table", "read_table", "ResultTable"]

#: Table formats by file suffix.
TABLE_FORMATS = {".parquet": "parquet", ".csv": "csv"}

#: Version of the table layout (Parquet metadata ``rhcast_table``).
TABLE_FORMAT = 1


def pyarrow_available() -> bool:
    """True when pyarrow can be imported (Parquet tables); without it, tables are CSV."""
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def default_suffix() -> str:
    """``.parquet`` when pyarrow is installed, else ``.csv``."""
    return ".parquet" if pyarrow_available() else ".csv"


def table_format(path: Path | str) -> str:
    """``"parquet"`` or ``"csv"`` from the file suffix.

    Raises:
        ConfigError: another suffix, or ``.parquet`` without pyarrow.
    """
    suffix = Path(path).suffix.lower()
    fmt = TABLE_FORMATS.get(suffix)
    if fmt is None:
        raise ConfigError(f"table {str(path)!r}: the file name must end in .parquet or .csv; got {suffix or 'none'!r}")
    if fmt == "parquet" and not pyarrow_available():
        raise ConfigError(f"table {str(path)!r}: Parquet needs pyarrow (pip install 'rhcast[parquet]'); "
                          "or name the table .csv")
    return fmt


def journal_path(path: Path | str) -> Path:
    """``T.partial.jsonl``: the journal of table ``T``."""
    p = Path(path)
    return p.with_name(p.name + ".partial.jsonl")


# ---------------------------------------------------------------------- writing and reading


def _arrow_type(type_: str):
    import pyarrow as pa

    return {"float": pa.float64(), "int": pa.int64(), "str": pa.string(), "bool": pa.bool_(),
            "list[float]": pa.list_(pa.float64()), "list[str]": pa.list_(pa.string())}[type_]


def _csv_cell(value: Any, type_: str) -> str:
    if value is None:
        return ""
    if type_ == "bool":
        return "true" if value else "false"
    if type_ == "float":
        return repr(float(value))
    if type_.startswith("list"):
        return json.dumps(value, allow_nan=False)
    return str(value)


def _csv_value(text: str, type_: str, *, param: bool) -> Any:
    if text == "":
        return "" if (param and type_ == "str") else None
    if type_ == "float":
        return float(text)
    if type_ == "int":
        return int(text)
    if type_ == "bool":
        if text not in ("true", "false"):
            raise ValueError(f"not a boolean: {text!r}")
        return text == "true"
    if type_.startswith("list"):
        return json.loads(text)
    return text


def write_table(rows: Iterable[Mapping[str, Any]], path: Path | str, kind: TrialKind) -> Path:
    """Write ``rows`` as the table ``path`` (format from its suffix), atomically.

    Args:
        rows: row dicts (missing columns are null).
        path: ``.parquet`` or ``.csv`` file; parents are created.
        kind: the trial kind (its columns and types).

    Returns:
        ``path`` as a Path.
    """
    path = Path(path)
    fmt = table_format(path)
    columns = table_columns(kind)
    rows = list(rows)
    with atomic_path(path) as tmp:
        if fmt == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            schema = pa.schema([pa.field(c.name, _arrow_type(c.type)) for c in columns],
                               metadata={"rhcast_table": str(TABLE_FORMAT), "rhcast_kind": kind.name})
            data = {c.name: [r.get(c.name) for r in rows] for c in columns}
            pq.write_table(pa.Table.from_pydict(data, schema=schema), tmp, compression="zstd")
        else:
            with open(tmp, "w", newline="", encoding="utf-8") as f:
                w = csv.writer(f, lineterminator="\n")
                w.writerow([c.name for c in columns])
                for r in rows:
                    w.writerow([_csv_cell(r.get(c.name), c.type) for c in columns])
    return path


def _columns_of(kind_name: str | None) -> tuple[Column, ...] | None:
    if not kind_name:
        return None
    try:
        return table_columns(get_kind(kind_name))
    except ConfigError:
        return None


def read_table(path: Path | str) -> tuple[list[str], list[dict[str, Any]]]:
    """Read a sweep table back: ``(column names, rows)``.

    Parquet keeps its types. A CSV table is typed by the columns of its trial kind (its
    ``kind`` column); for a kind that cannot be imported here, numbers are read as numbers
    and the rest as strings.

    Raises:
        ConfigError: the file is missing, unreadable or not a sweep table.
    """
    path = Path(path)
    fmt = table_format(path)
    if not path.is_file():
        raise ConfigError(f"table {str(path)!r} does not exist")
    try:
        if fmt == "parquet":
            import pyarrow.parquet as pq

            t = pq.read_table(path)
            return list(t.column_names), t.to_pylist()
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header is None:
                raise ConfigError(f"table {str(path)!r} is empty (no header line)")
            raw = [dict(zip(header, line)) for line in reader]
    except ConfigError:
        raise
    except Exception as exc:  # pyarrow and csv raise many types for a damaged file
        raise ConfigError(f"table {str(path)!r} cannot be read: {exc}") from None
    kinds = {r.get("kind") for r in raw}
    cols = _columns_of(next(iter(kinds))) if len(kinds) == 1 else None
    types = {c.name: c.type for c in cols} if cols else {}
    kind = get_kind(next(iter(kinds))) if cols else None
    # a string parameter that can be unset (default None) reads an empty field back as null
    params = {p.name for p in kind.params if p.default is not None} if kind else set()
    rows = []
    try:
        for r in raw:
            rows.append({k: (_csv_value(v, types[k], param=k in params) if k in types else _guess(v))
                         for k, v in r.items()})
    except ValueError as exc:
        raise ConfigError(f"table {str(path)!r}: a cell does not fit its column: {exc}") from None
    return header, rows


def _guess(text: str) -> Any:
    if text == "":
        return None
    for conv in (int, float):
        with contextlib.suppress(ValueError):
            return conv(text)
    return text


# ---------------------------------------------------------------------- the store


class ResultTable:
    """The rows of one sweep table on disk, read, merged and appended to by a running sweep.

    Example:
        >>> with ResultTable(Path("out/r.parquet"), kind) as table:  # doctest: +SKIP
        ...     if table.finished(key, digest) is None:
        ...         table.add(row)
        ...     table.write(order=[key])

    Attributes:
        path: the table file.
        kind: the trial kind of every row.
        journal: its journal (``T.partial.jsonl``).
        rows: every row by trial key (the table file's, then the journal's), insertion order.
        discarded: journal rows dropped because the journal was written for other columns.
    """

    def __init__(self, path: Path | str, kind: TrialKind) -> None:
        self.path = Path(path)
        self.format = table_format(self.path)
        self.kind = kind
        self.columns = table_columns(kind)
        names = [c.name for c in self.columns]
        self.journal = Journal(journal_path(self.path), header={"rhcast sweep table": TABLE_FORMAT,
                                                                 "kind": kind.name, "columns": names})
        self.rows: dict[str, dict[str, Any]] = {}
        self.discarded = 0
        self._lock: Any = None
        self._dirty = False

    # -- opening and closing
    def _acquire(self) -> None:
        try:
            import fcntl
        except ImportError:  # pragma: no cover (not POSIX): no lock
            return
        lock_path = self.path.with_name(self.path.name + ".lock")
        lock_path.parent.mkdir(parents=True, exist_ok=True)
        f = open(lock_path, "a+")  # noqa: SIM115 (held until close)
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            raise ConfigError(f"table {str(self.path)!r} is being written by another sweep (lock {lock_path}); "
                              "wait for it, or write to another table") from None
        self._lock = (f, lock_path)

    def _release(self) -> None:
        if self._lock is None:
            return
        f, lock_path = self._lock
        self._lock = None
        with contextlib.suppress(OSError):
            lock_path.unlink()
        f.close()

    def open(self) -> int:
        """Lock the table, read the table file (if any) and its journal; return the rows found.

        Raises:
            ConfigError: another sweep holds the table, or the file holds other trials
                (another kind, or columns of another version of this kind), or cannot be read.
        """
        self._acquire()
        try:
            self.rows = {}
            if self.path.exists():
                names, rows = read_table(self.path)
                want = [c.name for c in self.columns]
                kinds = sorted({str(r.get("kind")) for r in rows})
                if kinds and kinds != [self.kind.name]:
                    raise ConfigError(f"table {str(self.path)!r} holds {', '.join(kinds)} trials, not "
                                      f"{self.kind.name}; write to another table")
                if names != want:
                    missing = [n for n in want if n not in names]
                    extra = [n for n in names if n not in want]
                    raise ConfigError(f"table {str(self.path)!r} has other columns than {self.kind.name} trials now "
                                      f"(missing {missing}, extra {extra}): it was written by another version; "
                                      "write to another table")
                for r in rows:
                    self.rows[str(r["trial_key"])] = r
            self.journal.open()
            self.discarded = self.journal.discarded
            for key in self.journal.keys():
                self.rows.pop(key, None)
                self.rows[key] = self.journal[key]
                self._dirty = True
        except BaseException:
            self.journal.close()
            self._release()
            raise
        return len(self.rows)

    def close(self, *, order: Sequence[str] | None = None) -> None:
        """Write the table file (when rows were added), delete the journal and unlock."""
        try:
            if self._lock is not None:
                self.write(order=order)
                self.journal.remove()
        finally:
            self.journal.close()
            self._release()

    def __enter__(self) -> "ResultTable":
        self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- rows
    def __len__(self) -> int:
        return len(self.rows)

    def __contains__(self, key: str) -> bool:
        return key in self.rows

    def get(self, key: str) -> dict[str, Any] | None:
        """The row of trial ``key``, or ``None``."""
        return self.rows.get(key)

    def finished(self, key: str, code_digest: str) -> dict[str, Any] | None:
        """The row of trial ``key`` if it succeeded with this code (``code_digest``), else ``None``
        (missing, failed, or computed by other code: to be run)."""
        row = self.rows.get(key)
        if row is None or row.get("status") != "ok" or row.get("code_digest") != code_digest:
            return None
        return row

    def add(self, row: Mapping[str, Any]) -> None:
        """Record a finished trial: appended to the journal and flushed at once (replaces an older row)."""
        key = str(row["trial_key"])
        self.journal.add(key, dict(row))
        self.rows.pop(key, None)
        self.rows[key] = self.journal[key]
        self._dirty = True

    def ordered(self, order: Sequence[str] | None = None) -> list[dict[str, Any]]:
        """Every row: those of ``order`` first (in that order), then the others as read."""
        order = [k for k in (order or ()) if k in self.rows]
        first = set(order)
        return [self.rows[k] for k in order] + [r for k, r in self.rows.items() if k not in first]

    def write(self, *, order: Sequence[str] | None = None, force: bool = False) -> Path | None:
        """Rewrite the table file atomically with every row (see :meth:`ordered`), if anything
        changed since it was read or last written (or ``force``); a table that holds no row
        and never existed is not created."""
        if not (self._dirty or force):
            return None
        write_table(self.ordered(order), self.path, self.kind)
        self._dirty = False
        return self.path
