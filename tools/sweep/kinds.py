"""Trial kinds: what one trial of a sweep is (its parameters, its outcomes, the function that runs it).

A :class:`TrialKind` declares every parameter (:class:`Param`: type, default, allowed values)
and every outcome column (:class:`Column`) of its trials, and the function that runs one
trial, ``run(params, seed, *, observers=()) -> {outcome: value}``: a pure function of the
parameters and the seed (the same arguments give the same outcomes, bit for bit, in any
process on any machine with the same code). Outcome names starting with ``wall_`` are
measurements of the machine (wall-clock and CPU seconds, host name) and are the only
columns that differ between two runs.

Kinds are found by name in :data:`KINDS` (imported on first use, so ``rhcast --help`` stays
quick), or given as ``"package.module:ATTRIBUTE"`` for a kind of one's own (its module must
be importable in the worker processes too, e.g. installed or on ``PYTHONPATH``).
"""

from __future__ import annotations

import hashlib
import importlib
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Mapping, Sequence

from rhcast.errors import ConfigError

__all__ = ["Param", "Column", "TrialKind", "KINDS", "get_kind", "kind_names", "code_digest", "COLUMN_TYPES",
           "BASE_COLUMNS", "PROVENANCE_COLUMNS", "table_columns"]

#: Column types of a sweep table (Parquet: double, int64, string, bool, list<double>, list<string>).
COLUMN_TYPES = ("float", "int", "str", "bool", "list[float]", "list[str]")

#: Parameter types by name.
_PY_TYPES: Mapping[str, type] = MappingProxyType({"float": float, "int": int, "str": str, "bool": bool})


def _fmt(x: Any) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


@dataclass(frozen=True)
class Param:
    """One parameter of a trial kind.

    Attributes:
        name: key in the spec and column of the table.
        type: ``"float"``, ``"int"``, ``"str"`` or ``"bool"``. A float parameter accepts
            integers (``mu = 2``); no other conversion is made (``"2"`` is not a number).
        default: value when the spec does not set it; ``None`` means "not set" (the trial
            then takes the value from elsewhere, e.g. the scenario file of a ``scenario``
            trial) and is stored as null.
        help: one line for ``docs/sweeps.md`` and error messages.
        choices: allowed values (strings), or ``None``.
        ge, gt, le: inclusive / exclusive lower and inclusive upper bound of a number.
    """

    name: str
    type: str
    default: Any
    help: str
    choices: tuple[str, ...] | None = None
    ge: float | None = None
    gt: float | None = None
    le: float | None = None

    def __post_init__(self) -> None:
        if self.type not in _PY_TYPES:
            raise ConfigError(f"parameter {self.name!r}: type must be one of {', '.join(_PY_TYPES)}; "
                              f"got {self.type!r}")

    def allowed(self) -> str:
        """What the parameter accepts, in words (for error messages and the docs)."""
        if self.choices is not None:
            return "one of " + ", ".join(self.choices)
        what = {"float": "a finite number", "int": "an integer", "str": "a string", "bool": "true or false"}[self.type]
        bounds = []
        if self.ge is not None:
            bounds.append(f">= {_fmt(self.ge)}")
        if self.gt is not None:
            bounds.append(f"> {_fmt(self.gt)}")
        if self.le is not None:
            bounds.append(f"<= {_fmt(self.le)}")
        return what + (" " + " and ".join(bounds) if bounds else "")

    def convert(self, value: Any, where: str) -> Any:
        """``value`` checked and in the parameter's type (floats for float parameters).

        Args:
            value: the value read from the spec.
            where: its place in the spec, for the message (``"grid.r[1]"``).

        Raises:
            ConfigError: ``<where>: must be <allowed>; got <value>``.
        """
        ok = True
        if self.type == "bool":
            ok = isinstance(value, bool)
        elif self.type == "str":
            ok = isinstance(value, str)
        elif self.type == "int":
            ok = isinstance(value, int) and not isinstance(value, bool)
        else:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            if ok:
                value = float(value)
        if ok and self.choices is not None:
            ok = value in self.choices
        if ok and self.type in ("int", "float"):
            ok = ((self.ge is None or value >= self.ge) and (self.gt is None or value > self.gt)
                  and (self.le is None or value <= self.le))
        if not ok:
            raise ConfigError(f"{where}: must be {self.allowed()}; got {value!r}")
        return value


@dataclass(frozen=True)
class Column:
    """One outcome column of a trial kind.

    Attributes:
        name: column name (``wall_`` first for machine measurements, which differ between runs).
        type: one of :data:`COLUMN_TYPES`; every column may be null (not reached, not defined).
        help: one line for ``docs/sweeps.md``.
    """

    name: str
    type: str
    help: str

    def __post_init__(self) -> None:
        if self.type not in COLUMN_TYPES:
            raise ConfigError(f"column {self.name!r}: type must be one of {', '.join(COLUMN_TYPES)}; got {self.type!r}")

    @property
    def wall(self) -> bool:
        """A machine measurement (wall-clock, CPU time, host): differs between any two runs."""
        return self.name.startswith("wall_")


#: Columns every table starts with.
BASE_COLUMNS = (
    Column("trial_key", "str", "SHA-1 of the trial: kind, its version, every parameter and the seed"),
    Column("kind", "str", "trial kind"),
    Column("status", "str", "ok, or error (the trial raised; re-run on resume)"),
    Column("error", "str", "the exception of a failed trial, type: message"),
    Column("traceback", "str", "the traceback of a failed trial"),
    Column("seed", "int", "the trial's seed"),
)

#: Columns every table ends with (before the kind's ``wall_`` columns).
PROVENANCE_COLUMNS = (
    Column("rhcast_version", "str", "rhcast version that ran the trial"),
    Column("code_digest", "str", "SHA-1 of the source files the trial's results depend on"),
    Column("wall_seconds", "float", "wall-clock seconds of the trial"),
    Column("wall_cpu_seconds", "float", "CPU seconds of the worker process for the trial"),
    Column("wall_host", "str", "host name of the worker"),
)

_RESERVED = {c.name for c in BASE_COLUMNS + PROVENANCE_COLUMNS}

RunFn = Callable[..., Mapping[str, Any]]


@dataclass(frozen=True)
class TrialKind:
    """What one trial of a sweep is.

    Attributes:
        name: the kind's name in specs (``kind = "network"``).
        version: bumped when the outcomes of the same parameters change meaning; part of the
            trial key, so a table never mixes two versions' rows.
        params: every parameter, in column order.
        outcomes: every outcome column, in column order.
        run: ``run(params: dict, seed: int, *, observers=()) -> {outcome: value}``; ``params``
            holds every parameter (defaults filled in); ``observers`` are callables taking
            :mod:`rhcast.records` records (an MCAP logger with ``--log-dir``). Returned keys
            must be outcome names; missing outcomes are null. Raising marks the trial failed.
        help: one paragraph for the docs.
        check: cross-parameter rule ``check(params) -> None`` raising :class:`ConfigError`
            (e.g. the exact predictor needs few nodes); run on every configuration before
            anything runs.
        code: modules (or packages: all their ``.py`` files) whose source the outcomes depend
            on, or data files as ``"package:GLOB"`` (``"rhcast.sim:scenarios/*.toml"``); their
            digest (with ``libraries``' versions) is stored per row, and rows of other code are
            re-run on resume.
        libraries: distributions whose versions the outcomes depend on (``"numpy"``, ...).
        logs: ``logs() -> str | None``: why per-trial logs cannot be written (``None``: they can).
        log_options: ``log_options(params) -> dict``: keyword arguments of the trial's
            :class:`~rhcast.logs.McapLogger` (e.g. ``robot_radius`` for the Foxglove scene).
        seed_help: what the seed selects, for the docs.
        summary: outcomes the command line summarises per configuration at the end of a sweep.
    """

    name: str
    version: int
    params: tuple[Param, ...]
    outcomes: tuple[Column, ...]
    run: RunFn
    help: str
    check: Callable[[Mapping[str, Any]], None] | None = None
    code: tuple[str, ...] = ()
    libraries: tuple[str, ...] = ()
    logs: Callable[[], str | None] | None = None
    log_options: Callable[[Mapping[str, Any]], Mapping[str, Any]] | None = None
    seed_help: str = "the trial's random streams"
    summary: tuple[str, ...] = ()
    _by_name: Mapping[str, Param] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        names = [p.name for p in self.params] + [c.name for c in self.outcomes]
        dup = sorted({n for n in names if names.count(n) > 1})
        clash = sorted(set(names) & _RESERVED)
        if dup or clash:
            raise ConfigError(f"trial kind {self.name!r}: column names must be distinct and not reserved "
                              f"({', '.join(sorted(_RESERVED))}); repeated: {dup}, reserved: {clash}")
        for p in self.params:
            if p.name.startswith("wall_"):
                raise ConfigError(f"trial kind {self.name!r}: parameter {p.name!r} must not start with wall_")
            if p.default is not None:  # None: unset, the trial takes its value from elsewhere
                p.convert(p.default, f"default of {self.name} parameter {p.name}")
        outcomes = {c.name for c in self.outcomes}
        if not set(self.summary) <= outcomes:
            raise ConfigError(f"trial kind {self.name!r}: summary names unknown outcomes "
                              f"{sorted(set(self.summary) - outcomes)}")
        object.__setattr__(self, "_by_name", MappingProxyType({p.name: p for p in self.params}))

    def param(self, name: str) -> Param | None:
        """The parameter called ``name``, or ``None``."""
        return self._by_name.get(name)

    def defaults(self) -> dict[str, Any]:
        """Every parameter at its default, in column order."""
        return {p.name: p.default for p in self.params}

    def log_problem(self) -> str | None:
        """Why ``--log-dir`` cannot be used with this kind, or ``None`` when it can."""
        if self.logs is None:
            return f"{self.name} trials do not write logs"
        return self.logs()


def table_columns(kind: TrialKind) -> tuple[Column, ...]:
    """Every column of a table of ``kind`` trials, in order: base, parameters, outcomes (the
    ``wall_`` outcomes last), provenance."""
    params = tuple(Column(p.name, p.type, p.help) for p in kind.params)
    plain = tuple(c for c in kind.outcomes if not c.wall)
    wall = tuple(c for c in kind.outcomes if c.wall)
    prov = tuple(c for c in PROVENANCE_COLUMNS if not c.wall)
    prov_wall = tuple(c for c in PROVENANCE_COLUMNS if c.wall)
    return BASE_COLUMNS + params + plain + prov + prov_wall + wall


#: Built-in kinds: name -> ``"module:attribute"`` (imported on first use).
KINDS: Mapping[str, str] = MappingProxyType({
    "network": "rhcast.tools.sweep.network:KIND",
    "calibration": "rhcast.tools.sweep.calibration:KIND",
    "scenario": "rhcast.tools.sweep.scenario:KIND",
})


def kind_names() -> tuple[str, ...]:
    """Names of the built-in kinds."""
    return tuple(KINDS)


def get_kind(ref: str) -> TrialKind:
    """The kind called ``ref`` in :data:`KINDS`, or the object at ``"module:attribute"``.

    Raises:
        ConfigError: unknown name, module not importable, or not a :class:`TrialKind`.
    """
    if not isinstance(ref, str) or not ref:
        raise ConfigError(f"kind must be one of {', '.join(KINDS)} or 'module:attribute'; got {ref!r}")
    return _load_kind(ref)


@lru_cache(maxsize=None)
def _load_kind(ref: str) -> TrialKind:
    target = KINDS.get(ref, ref)
    if ":" not in target:
        raise ConfigError(f"kind must be one of {', '.join(KINDS)} or 'module:attribute'; got {ref!r}")
    mod_name, _, attr = target.partition(":")
    try:
        obj = getattr(importlib.import_module(mod_name), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"kind {ref!r}: cannot load {target} ({exc})") from None
    if not isinstance(obj, TrialKind):
        raise ConfigError(f"kind {ref!r}: {target} is a {type(obj).__name__}, not a TrialKind")
    return obj


def _files(name: str) -> list[tuple[str, Path]]:
    """``(label, path)`` of module ``name``'s source, or of every module of package ``name``;
    labels are module-qualified (``rhcast.comms/exact.py``), so the digest does not depend on
    where the code is installed."""
    if ":" in name:  # data files of a package: "package:GLOB"
        pkg, _, pattern = name.partition(":")
        root = Path(importlib.import_module(pkg).__file__).parent
        return [(f"{pkg}/{f.relative_to(root).as_posix()}", f) for f in sorted(root.glob(pattern)) if f.is_file()]
    mod = importlib.import_module(name)
    path = Path(mod.__file__)
    if path.name == "__init__.py":
        return [(f"{name}/{f.name}", f) for f in sorted(path.parent.glob("*.py"))]
    return [(f"{name}.py", path)]


@lru_cache(maxsize=None)
def code_digest(ref: str) -> str:
    """SHA-1 of what kind ``ref``'s results depend on besides the trial: the source files of
    its :attr:`TrialKind.code` and of its own module, and the versions of its
    :attr:`TrialKind.libraries` (cached per process)."""
    from importlib.metadata import PackageNotFoundError, version

    kind = get_kind(ref)
    names = list(kind.code) + [kind.run.__module__]
    files: dict[str, Path] = {}
    for name in names:
        for label, f in _files(name):
            files.setdefault(label, f)
    h = hashlib.sha1()
    for lib in kind.libraries:
        try:
            h.update(f"{lib}=={version(lib)}\0".encode())
        except PackageNotFoundError:
            h.update(f"{lib} missing\0".encode())
    for label, f in files.items():
        h.update(label.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def outcome_names(kind: TrialKind) -> Sequence[str]:
    """Names of the kind's outcome columns."""
    return [c.name for c in kind.outcomes]
