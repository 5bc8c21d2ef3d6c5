"""Sweep specifications: a trial kind, a set of configurations and the seeds (docs/sweeps.md).

A spec is a TOML file (or the same structure as a dict)::

    [sweep]
    name = "r-sweep"                 # optional (default: the file name without .toml)
    kind = "network"                 # a built-in kind or "module:attribute"
    seeds = { start = 0, stop = 50 } # or a list: seeds = [0, 1, 2]
    description = "..."              # optional

    [parameters]                     # fixed for every trial (optional)
    n = 15
    p = 0.3

    [grid]                           # a cartesian product; a scalar is a one-value axis
    r = [0.1, 0.22, 0.4]
    method = ["ctmc", "rmc"]

    [[points]]                       # and/or an explicit list of configurations
    method = "open_loop"

    [report]                         # free-form; read by reporting commands, not by the runner

``grid`` may also be an array of tables (``[[grid]]``): the union of their products. The
configurations are the grid products and the points, in file order; every configuration is
run once per seed. A parameter missing everywhere takes the kind's default.

Everything is validated before anything runs, and every error names its place in the spec:
unknown tables, keys or parameters, ill-typed or out-of-range values, empty axes, repeated
values, repeated configurations and repeated seeds raise :class:`rhcast.ConfigError`.
"""

from __future__ import annotations

import itertools
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any, Iterable, Mapping, Sequence

from rhcast.errors import ConfigError
from rhcast.tools import io
from rhcast.tools.sweep.kinds import TrialKind, get_kind, kind_names

__all__ = ["Trial", "Block", "SweepSpec", "load_spec", "parse_spec", "spec_from_dict", "trial_key", "SPEC_TABLES"]

#: Top-level tables of a spec.
SPEC_TABLES = ("sweep", "parameters", "grid", "points", "report")

#: Keys of the ``[sweep]`` table.
SWEEP_KEYS = ("name", "kind", "seeds", "description")


def trial_key(kind: TrialKind, params: Mapping[str, Any], seed: int) -> str:
    """Key of a trial in a table: SHA-1 of the kind's name and version, every parameter and the seed."""
    return io.digest({"kind": kind.name, "version": kind.version, "params": dict(params), "seed": int(seed)})


@dataclass(frozen=True)
class Trial:
    """One trial: a configuration and a seed.

    Attributes:
        kind: the kind reference of the spec (a name of :data:`~rhcast.tools.sweep.kinds.KINDS`
            or ``"module:attribute"``), resolved again in the worker.
        params: every parameter of the kind (defaults filled in), in column order.
        seed: the seed.
        key: :func:`trial_key` of the trial.
        origin: where the configuration comes from in the spec (``"grid[1]"``, ``"points[0]"``).
    """

    kind: str
    params: Mapping[str, Any]
    seed: int
    key: str
    origin: str


@dataclass(frozen=True)
class Block:
    """One grid (a product of axes) or one point of a spec.

    Attributes:
        origin: ``"grid"``, ``"grid[k]"`` or ``"points[k]"``.
        axes: ``(name, values)`` pairs; a point has one value per axis.
    """

    origin: str
    axes: tuple[tuple[str, tuple[Any, ...]], ...]

    def configs(self) -> Iterable[dict[str, Any]]:
        """The block's configurations (its product), in order (the last axis varies fastest)."""
        names = [a for a, _ in self.axes]
        for values in itertools.product(*(v for _, v in self.axes)):
            yield dict(zip(names, values))


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: kind, configurations and seeds.

    Attributes:
        name: the sweep's name (file name by default).
        kind: kind reference (built-in name or ``"module:attribute"``).
        seeds: the seeds, in order, without repeats.
        parameters: fixed parameters (over the kind's defaults).
        blocks: grids and points, in spec order.
        description: free text.
        report: the free-form ``[report]`` table.
        source: the file the spec was read from, or ``"<dict>"``.
    """

    name: str
    kind: str
    seeds: tuple[int, ...]
    parameters: Mapping[str, Any] = field(default_factory=dict)
    blocks: tuple[Block, ...] = ()
    description: str = ""
    report: Mapping[str, Any] = field(default_factory=dict)
    source: str = "<dict>"

    @property
    def trial_kind(self) -> TrialKind:
        """The :class:`~rhcast.tools.sweep.kinds.TrialKind`."""
        return get_kind(self.kind)

    def configs(self) -> list[tuple[str, dict[str, Any]]]:
        """``(origin, params)`` of every configuration, defaults filled in, in spec order."""
        kind = self.trial_kind
        base = {**kind.defaults(), **self.parameters}
        out = []
        for block in self.blocks or (Block("parameters", ()),):
            for values in block.configs():
                out.append((block.origin, {p.name: values.get(p.name, base[p.name]) for p in kind.params}))
        return out

    def trials(self) -> list[Trial]:
        """Every trial, seed-major (all configurations of the first seed, then the second, ...),
        so a sweep stopped half-way holds about half the seeds of every configuration."""
        kind = self.trial_kind
        configs = [(o, MappingProxyType(p)) for o, p in self.configs()]
        return [Trial(self.kind, p, s, trial_key(kind, p, s), o) for s in self.seeds for o, p in configs]

    def with_seeds(self, seeds: Sequence[int]) -> "SweepSpec":
        """The same spec with other seeds (validated)."""
        return replace(self, seeds=_seeds(list(seeds), f"{self.source}: sweep.seeds"))

    def with_parameters(self, **values: Any) -> "SweepSpec":
        """The same spec with fixed parameters set or replaced (validated; a parameter that is
        also a grid axis or point key is an error)."""
        d = self.to_dict()
        d["parameters"] = {**d.get("parameters", {}), **values}
        return spec_from_dict(d, source=self.source)

    def to_dict(self) -> dict[str, Any]:
        """The spec as the dict :func:`spec_from_dict` reads (a TOML document's structure)."""
        sweep: dict[str, Any] = {"name": self.name, "kind": self.kind, "seeds": list(self.seeds)}
        if self.description:
            sweep["description"] = self.description
        d: dict[str, Any] = {"sweep": sweep}
        if self.parameters:
            d["parameters"] = dict(self.parameters)
        grids = [b for b in self.blocks if b.origin.startswith("grid")]
        points = [b for b in self.blocks if b.origin.startswith("points")]
        if len(grids) == 1 and grids[0].origin == "grid":
            d["grid"] = {a: list(v) for a, v in grids[0].axes}
        elif grids:
            d["grid"] = [{a: list(v) for a, v in b.axes} for b in grids]
        if points:
            d["points"] = [{a: v[0] for a, v in b.axes} for b in points]
        if self.report:
            d["report"] = dict(self.report)
        return d


def _seeds(value: Any, where: str) -> tuple[int, ...]:
    def is_int(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool)

    if isinstance(value, Mapping):
        unknown = sorted(set(value) - {"start", "stop"})
        if unknown or "stop" not in value:
            raise ConfigError(f"{where}: a seed range is {{ start = A, stop = B }} (B excluded, start optional); "
                              f"got {dict(value)!r}")
        start, stop = value.get("start", 0), value["stop"]
        if not (is_int(start) and is_int(stop) and 0 <= start < stop):
            raise ConfigError(f"{where}: start and stop must be integers with 0 <= start < stop; "
                              f"got start={start!r}, stop={stop!r}")
        return tuple(range(start, stop))
    if isinstance(value, list):
        if not value:
            raise ConfigError(f"{where}: the seed list is empty")
        seen: set[int] = set()
        for k, s in enumerate(value):
            if not (is_int(s) and s >= 0):
                raise ConfigError(f"{where}[{k}]: a seed must be an integer >= 0; got {s!r}")
            if s in seen:
                raise ConfigError(f"{where}: seed {s} is repeated (each seed is one trial of every configuration)")
            seen.add(s)
        return tuple(value)
    raise ConfigError(f"{where}: must be a list of integers >= 0 or {{ start = A, stop = B }}; got {value!r}")


def _known(kind: TrialKind, name: str, where: str) -> None:
    if kind.param(name) is None:
        import difflib

        names = [p.name for p in kind.params]
        close = difflib.get_close_matches(name, names, n=3, cutoff=0.6)
        hint = f"did you mean {' or '.join(close)}? " if close else ""
        raise ConfigError(f"{where}: unknown parameter of {kind.name} trials; {hint}known: {', '.join(names)}")


def _table(value: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: must be a table; got {value!r}")
    return value


def _flat(kind: TrialKind, table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``table`` with nested tables joined into dotted parameter names.

    TOML reads ``forest.density = 0.1`` (a dotted key) as ``{"forest": {"density": 0.1}}``;
    a kind whose parameters are dotted names (``forest.density``) takes both spellings, and
    ``"forest.density" = 0.1`` (a quoted key) too. No parameter takes a table, so every
    nested table is joined.
    """
    out: dict[str, Any] = {}
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flat(kind, value, f"{name}."))
        else:
            out[name] = value
    return out


def _block_grid(kind: TrialKind, table: Mapping[str, Any], origin: str, fixed: Mapping[str, Any],
                prefix: str) -> Block:
    if not table:
        raise ConfigError(f"{prefix}{origin}: empty grid (give at least one axis, or leave the grid out)")
    axes = []
    for name, raw in _flat(kind, table).items():
        where = f"{prefix}{origin}.{name}"
        _known(kind, name, where)
        if name in fixed:
            raise ConfigError(f"{where}: also set in [parameters]; set it in one place")
        values = raw if isinstance(raw, list) else [raw]
        if not values:
            raise ConfigError(f"{where}: empty axis (a grid axis needs at least one value)")
        param = kind.param(name)
        conv = [param.convert(v, f"{where}[{k}]" if isinstance(raw, list) else where) for k, v in enumerate(values)]
        for k, v in enumerate(conv):
            if v in conv[:k]:
                raise ConfigError(f"{where}: value {v!r} is repeated")
        axes.append((name, tuple(conv)))
    return Block(origin, tuple(axes))


def _block_point(kind: TrialKind, table: Mapping[str, Any], origin: str, fixed: Mapping[str, Any],
                 prefix: str) -> Block:
    axes = []
    for name, raw in _flat(kind, table).items():
        where = f"{prefix}{origin}.{name}"
        _known(kind, name, where)
        if name in fixed:
            raise ConfigError(f"{where}: also set in [parameters]; set it in one place")
        axes.append((name, (kind.param(name).convert(raw, where),)))
    return Block(origin, tuple(axes))


def spec_from_dict(d: Mapping[str, Any], *, source: str = "<dict>", name: str | None = None) -> SweepSpec:
    """Validate a spec given as a dict (a parsed TOML document) and build the :class:`SweepSpec`.

    Args:
        d: the document (see the module docstring).
        source: where it came from (prefixes every error message).
        name: the name when ``[sweep]`` has none (default ``"sweep"``).

    Raises:
        ConfigError: the first problem found, naming the field (``spec.toml: grid.r[1]: ...``).
    """
    pre = f"{source}: "
    d = _table(d, source)
    unknown = [k for k in d if k not in SPEC_TABLES]
    if unknown:
        raise ConfigError(f"{pre}unknown table {unknown[0]!r}; a spec has {', '.join(SPEC_TABLES)}")
    if "sweep" not in d:
        raise ConfigError(f"{pre}missing [sweep] table (with kind and seeds)")
    sw = _table(d["sweep"], f"{pre}sweep")
    unknown = [k for k in sw if k not in SWEEP_KEYS]
    if unknown:
        raise ConfigError(f"{pre}sweep.{unknown[0]}: unknown key; [sweep] has {', '.join(SWEEP_KEYS)}")
    for key in ("kind", "seeds"):
        if key not in sw:
            raise ConfigError(f"{pre}sweep.{key}: missing")
    kind_ref = sw["kind"]
    try:
        kind = get_kind(kind_ref)
    except ConfigError as exc:
        known = ", ".join(kind_names())
        detail = str(exc) if isinstance(kind_ref, str) and ":" in kind_ref else f"got {kind_ref!r}"
        raise ConfigError(f"{pre}sweep.kind: must be one of {known} or 'module:attribute'; {detail}") from None
    seeds = _seeds(sw["seeds"], f"{pre}sweep.seeds")
    spec_name = sw.get("name", name or "sweep")
    if not isinstance(spec_name, str) or not spec_name.strip():
        raise ConfigError(f"{pre}sweep.name: must be a non-empty string; got {spec_name!r}")
    desc = sw.get("description", "")
    if not isinstance(desc, str):
        raise ConfigError(f"{pre}sweep.description: must be a string; got {desc!r}")

    fixed = {}
    for pname, raw in _flat(kind, _table(d.get("parameters", {}), f"{pre}parameters")).items():
        _known(kind, pname, f"{pre}parameters.{pname}")
        fixed[pname] = kind.param(pname).convert(raw, f"{pre}parameters.{pname}")

    blocks: list[Block] = []
    if "grid" in d:
        g = d["grid"]
        if isinstance(g, list):
            if not g:
                raise ConfigError(f"{pre}grid: empty list of grids")
            for k, t in enumerate(g):
                blocks.append(_block_grid(kind, _table(t, f"{pre}grid[{k}]"), f"grid[{k}]", fixed, pre))
        else:
            blocks.append(_block_grid(kind, _table(g, f"{pre}grid"), "grid", fixed, pre))
    if "points" in d:
        pts = d["points"]
        if not isinstance(pts, list) or not pts:
            raise ConfigError(f"{pre}points: must be a non-empty array of tables ([[points]]); got {pts!r}")
        for k, t in enumerate(pts):
            blocks.append(_block_point(kind, _table(t, f"{pre}points[{k}]"), f"points[{k}]", fixed, pre))
    report = _table(d.get("report", {}), f"{pre}report")

    spec = SweepSpec(name=spec_name, kind=kind_ref, seeds=seeds, parameters=MappingProxyType(fixed),
                     blocks=tuple(blocks), description=desc, report=MappingProxyType(dict(report)), source=source)
    seen: dict[str, str] = {}
    for origin, params in spec.configs():
        if kind.check is not None:
            try:
                kind.check(params)
            except ConfigError as exc:
                raise ConfigError(f"{pre}{origin} ({_varying(spec, origin, params)}): {exc}") from None
        key = io.digest(params)
        if key in seen:
            raise ConfigError(f"{pre}{origin} repeats the configuration of {seen[key]} "
                              f"({_varying(spec, origin, params)})")
        seen[key] = origin
    return spec


def _varying(spec: SweepSpec, origin: str, params: Mapping[str, Any]) -> str:
    """The block's own values of a configuration, ``r=0.22, method='rmc'`` (for messages)."""
    names = [a for b in spec.blocks if b.origin == origin for a, _ in b.axes]
    return ", ".join(f"{a}={params[a]!r}" for a in names) or "the fixed parameters"


def parse_spec(text: str, *, source: str = "<string>", name: str | None = None) -> SweepSpec:
    """Validate a spec given as TOML text (see :func:`spec_from_dict`).

    Raises:
        ConfigError: not valid TOML, or an invalid spec.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    return spec_from_dict(doc, source=source, name=name)


def load_spec(path: Path | str) -> SweepSpec:
    """Read and validate the spec file ``path`` (its name defaults to the file name without ``.toml``).

    Raises:
        ConfigError: unreadable file, not valid TOML, or an invalid spec.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read spec {str(p)!r}: {exc.strerror or exc}") from None
    return parse_spec(text, source=str(p), name=p.stem)
