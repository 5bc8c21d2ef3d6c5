"""Plain records that runs emit and logs store: the data contract between simulation and logs.

A run (a co-simulation in :mod:`rhcast.sim`, or a network-only run of
:func:`rhcast.control.run_network`) emits a stream of these frozen dataclasses to its
observers, in time order. The MCAP writer of :mod:`rhcast.logs` is one observer, a test
recorder another. They live in the namespace root so that ``sim``/``control`` (which emit
them) and ``logs`` (which stores them) never import each other (see ``docs/architecture.md``).

Every record has a ``TOPIC`` (its MCAP channel) and converts to and from a JSON-ready dict
with :meth:`Record.to_dict` / :func:`from_dict`; arrays become nested lists and come back
as numpy arrays of the declared dtype, so ``from_dict(type(r), r.to_dict())`` equals ``r``
field for field. Times are simulated seconds; positions are metres in the forest frame;
``(i, j)`` edges mean the transmission ``j -> i`` (``W[i, j]``), as everywhere in rhcast.

Bump :data:`SCHEMA_VERSION` whenever a field is added, removed or changes meaning; readers
refuse logs written with a newer version.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import numpy as np

__all__ = [
    "SCHEMA_VERSION", "Record", "RunInfo", "Forest", "Poses", "Links", "Transmission", "Informed",
    "DecisionRecord", "Targets", "IntervalRates", "Summary", "RECORD_TYPES", "from_dict",
]

#: Version of the record layout; stored in every log's metadata.
SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Record:
    """Base of every record: a topic and a JSON round trip.

    Subclasses declare ``TOPIC`` and ``ARRAYS`` (field name -> numpy dtype string) for the
    fields that hold arrays; every other field is a JSON scalar, string, list or dict.
    """

    TOPIC: ClassVar[str] = ""
    ARRAYS: ClassVar[Mapping[str, str]] = {}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: arrays as nested lists, numpy scalars as Python numbers."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, np.generic):
                v = v.item()
            out[f.name] = v
        return out

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self))

    __hash__ = None  # type: ignore[assignment]  # records hold arrays: compare, don't hash


def _same(a: Any, b: Any) -> bool:
    """Equality for record fields: NaN equals NaN (a never-reached time is NaN in both runs of
    the same seed), arrays element by element, and dicts, lists and tuples recursively."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=a.dtype.kind in "fc" and b.dtype.kind in "fc"))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True
    return bool(a == b)


def from_dict(cls: type[Record], data: Mapping[str, Any]) -> Record:
    """Rebuild a record of type ``cls`` from :meth:`Record.to_dict` output.

    Raises:
        KeyError: a field of ``cls`` is missing from ``data``.
        TypeError: ``data`` has a key that ``cls`` does not declare.
    """
    names = {f.name for f in dataclasses.fields(cls)}
    extra = set(data) - names
    if extra:
        raise TypeError(f"{cls.__name__} has no field(s) {sorted(extra)}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        v = data[f.name] if f.name in data else f.default
        if v is dataclasses.MISSING:
            raise KeyError(f"{cls.__name__}.{f.name} is missing")
        if f.name in cls.ARRAYS and v is not None:
            v = np.asarray(v, dtype=cls.ARRAYS[f.name])
        kwargs[f.name] = v
    return cls(**kwargs)


@dataclass(frozen=True, eq=False)
class RunInfo(Record):
    """Emitted once, first: what was run.

    Attributes:
        kind: ``"cosim"`` or ``"network"``.
        scenario: scenario name (``"network"`` for network-only runs).
        seed: the run's root seed.
        config: the full configuration as a JSON-ready dict (enough to re-run).
        n: number of robots / nodes.
        policy: policy name (``"rhc"``, ``"open-loop"``, ``"coverage"``, ...).
        schema_version: :data:`SCHEMA_VERSION` of the emitter.
    """

    TOPIC: ClassVar[str] = "/rhcast/run"
    kind: str
    scenario: str
    seed: int
    config: dict
    n: int
    policy: str
    schema_version: int = SCHEMA_VERSION


@dataclass(frozen=True, eq=False)
class Forest(Record):
    """The static world: a ``width x height`` box (origin at a corner) and disc trees."""

    TOPIC: ClassVar[str] = "/rhcast/forest"
    ARRAYS: ClassVar[Mapping[str, str]] = {"centers": "float64", "radii": "float64"}
    width: float
    height: float
    centers: np.ndarray  # (m, 2)
    radii: np.ndarray  # (m,)


@dataclass(frozen=True, eq=False)
class Poses(Record):
    """Robot positions and velocities at time ``t`` (emitted at the run's record rate)."""

    TOPIC: ClassVar[str] = "/rhcast/poses"
    ARRAYS: ClassVar[Mapping[str, str]] = {"positions": "float64", "velocities": "float64"}
    t: float
    positions: np.ndarray  # (n, 2)
    velocities: np.ndarray  # (n, 2)


@dataclass(frozen=True, eq=False)
class Links(Record):
    """Candidate robot pairs at time ``t`` and their channel state.

    Attributes:
        pairs: ``(L, 2)`` unordered pairs ``i < j`` (within the planning range).
        distance: ``(L,)`` centre distance, m.
        in_range: ``(L,)`` ``distance <= R``.
        los: ``(L,)`` clear line of sight (no tree between the centres); evaluated only for
            in-range pairs, ``False`` beyond ``R``.
        rate: ``(L,)`` instantaneous transmission rate ``beta(d) * los * in_range``, 1/s,
            the same in both directions.
    """

    TOPIC: ClassVar[str] = "/rhcast/links"
    ARRAYS: ClassVar[Mapping[str, str]] = {"pairs": "int64", "distance": "float64", "in_range": "bool",
                                           "los": "bool", "rate": "float64"}
    t: float
    pairs: np.ndarray
    distance: np.ndarray
    in_range: np.ndarray
    los: np.ndarray
    rate: np.ndarray


@dataclass(frozen=True, eq=False)
class Transmission(Record):
    """A transmission that informed ``receiver`` from ``sender`` at exact time ``t``."""

    TOPIC: ClassVar[str] = "/rhcast/transmissions"
    t: float
    receiver: int
    sender: int


@dataclass(frozen=True, eq=False)
class Informed(Record):
    """The informed state seen at sample time ``t`` (what the policy observes)."""

    TOPIC: ClassVar[str] = "/rhcast/informed"
    ARRAYS: ClassVar[Mapping[str, str]] = {"informed": "bool"}
    t: float
    informed: np.ndarray  # (n,)


@dataclass(frozen=True, eq=False)
class DecisionRecord(Record):
    """One policy decision (a :class:`rhcast.control.Decision` in plain form).

    Attributes:
        edges: ``(E, 2)`` decision edges ``(i, j)`` (rate ``j -> i``).
        omega: ``(E,)`` desired rates held on ``[t, t + dt)``.
        q: ``(n,)`` predicted ``Pr(X_i(t + dt) = 0 | X(t))``.
        target: constraint right-hand side (``(n,)`` per-node, ``(1,)`` network).
        informed_bounds: ``(2,)`` moment-closure bounds on ``E[S(t + dt)]`` at ``omega``, or
            ``None`` when the run does not compute them.
    """

    TOPIC: ClassVar[str] = "/rhcast/decisions"
    ARRAYS: ClassVar[Mapping[str, str]] = {"edges": "int64", "omega": "float64", "q": "float64",
                                           "target": "float64", "informed_bounds": "float64"}
    t: float
    edges: np.ndarray
    omega: np.ndarray
    status: str
    slack: float
    cost: float
    iterations: int
    solve_time: float
    q: np.ndarray
    target: np.ndarray
    message: str = ""
    informed_bounds: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Targets(Record):
    """Motion targets set by the mapping at time ``t``.

    Attributes:
        targets: ``(n, 2)`` target point of every robot.
        mode: ``(n,)`` what each robot is doing (``"anchor"``, ``"formation"``, ``"visit:j"``,
            ``"home"``, ...), free text for viewers.
    """

    TOPIC: ClassVar[str] = "/rhcast/targets"
    ARRAYS: ClassVar[Mapping[str, str]] = {"targets": "float64"}
    t: float
    targets: np.ndarray
    mode: list = field(default_factory=list)


@dataclass(frozen=True, eq=False)
class IntervalRates(Record):
    """Desired against realised rates over one control interval ``[t0, t1)``.

    Attributes:
        edges: ``(E, 2)`` edges ``(i, j)`` (rate ``j -> i``).
        desired: ``(E,)`` integral of the desired ``omega_ij`` over the interval.
        realised: ``(E,)`` integral of the instantaneous hazard ``beta(d) * LOS * in_range``.
        q_pred: ``(n,)`` predicted probability of being uninformed at ``t1`` (nan if none).
        uninformed_at_start: ``(n,)`` uninformed at ``t0``.
        uninformed_at_end: ``(n,)`` uninformed at ``t1``.
    """

    TOPIC: ClassVar[str] = "/rhcast/interval_rates"
    ARRAYS: ClassVar[Mapping[str, str]] = {"edges": "int64", "desired": "float64", "realised": "float64",
                                           "q_pred": "float64", "uninformed_at_start": "bool",
                                           "uninformed_at_end": "bool"}
    t0: float
    t1: float
    edges: np.ndarray
    desired: np.ndarray
    realised: np.ndarray
    q_pred: np.ndarray
    uninformed_at_start: np.ndarray
    uninformed_at_end: np.ndarray


@dataclass(frozen=True, eq=False)
class Summary(Record):
    """Emitted once, last: the run's outcome (``metrics`` is a JSON-ready dict)."""

    TOPIC: ClassVar[str] = "/rhcast/summary"
    t: float
    metrics: dict


#: Record classes by topic.
RECORD_TYPES: Mapping[str, type[Record]] = {
    c.TOPIC: c for c in (RunInfo, Forest, Poses, Links, Transmission, Informed, DecisionRecord, Targets,
                         IntervalRates, Summary)
}
