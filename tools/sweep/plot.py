"""The standard sweep figure: an outcome against a swept parameter, one curve per hue, with
95 % confidence bands (``rhcast sweep plot``).

Per hue value and x value, the points are the mean of the outcome over the trials (seeds)
with the t-based interval of :func:`rhcast.tools.stats.mean_ci` as a band. Only successful
trials with a value count (a null outcome, e.g. a stage never reached, is left out and
counted in :attr:`SweepCurves.missing`). Parameters other than ``x`` and ``hue`` must be the
same in every row used (select rows with ``where``), so a point never silently averages
different configurations. Drawn on a bare :class:`matplotlib.figure.Figure` with the Agg
canvas (headless, no pyplot state).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from rhcast.errors import ConfigError
from rhcast.tools.stats import MeanCI, mean_ci
from rhcast.tools.sweep.kinds import get_kind

__all__ = ["SweepCurves", "sweep_curves", "plot_sweep", "parse_where"]

_NUMERIC = (int, float)


@dataclass(frozen=True)
class SweepCurves:
    """What :func:`plot_sweep` draws.

    Attributes:
        x: the parameter on the x axis.
        y: the outcome.
        hue: the column of the curves, or ``None`` (one curve).
        curves: hue value -> ``[(x value, MeanCI), ...]`` sorted by x.
        missing: successful trials left out because their outcome is null.
        rows: rows used.
    """

    x: str
    y: str
    hue: str | None
    curves: Mapping[Any, list[tuple[Any, MeanCI]]]
    missing: int
    rows: int


def parse_where(items: Sequence[str], columns: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``["r=0.22", "method=rmc"]`` as ``{column: value}``, each value in the column's type.

    Raises:
        ConfigError: not ``NAME=VALUE``, an unknown column, or a value no row has.
    """
    out: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ConfigError(f"--where: must be NAME=VALUE; got {item!r}")
        if name not in columns:
            raise ConfigError(f"--where: {name!r} is not a column of the table; columns: {', '.join(columns)}")
        present = {r.get(name) for r in rows}
        value: Any = text
        for v in present:
            if isinstance(v, bool):
                value = {"true": True, "false": False}.get(text.lower(), text)
                break
            if isinstance(v, _NUMERIC):
                try:
                    value = float(text)
                except ValueError:
                    raise ConfigError(f"--where: {name} holds numbers; got {text!r}") from None
                break
        if not any(v == value for v in present):
            shown = ", ".join(sorted(map(repr, present))[:12])
            raise ConfigError(f"--where: no row has {name} = {text!r}; values: {shown}")
        out[name] = value
    return out


def _param_names(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    kinds = {r.get("kind") for r in rows}
    if len(kinds) != 1:
        return []
    try:
        return [p.name for p in get_kind(str(next(iter(kinds)))).params]
    except ConfigError:
        return []


def sweep_curves(columns: Sequence[str], rows: Sequence[Mapping[str, Any]], *, x: str, y: str,
                 hue: str | None = None, where: Mapping[str, Any] | None = None) -> SweepCurves:
    """Group the table's rows into curves of mean ``y`` against ``x`` per ``hue`` (see the module docstring).

    Raises:
        ConfigError: unknown or non-numeric columns, no successful rows, or parameters other
            than ``x`` and ``hue`` that vary (the message names them and how to fix it).
    """
    for opt, name in (("--x", x), ("--y", y), ("--hue", hue)):
        if name is not None and name not in columns:
            raise ConfigError(f"{opt}: {name!r} is not a column of the table; columns: {', '.join(columns)}")
    used = [r for r in rows if r.get("status") == "ok" and all(r.get(k) == v for k, v in (where or {}).items())]
    if not used:
        raise ConfigError("no successful trial in the table" + (" matches --where" if where else ""))
    bad = [r[y] for r in used if r.get(y) is not None and not isinstance(r[y], _NUMERIC)]
    if bad:
        raise ConfigError(f"--y: {y!r} is not a numeric outcome (e.g. {bad[0]!r})")
    params = [p for p in _param_names(used) if p not in (x, hue) and p not in (where or {})]
    varying = {p: sorted({repr(r.get(p)) for r in used}) for p in params}
    varying = {p: v for p, v in varying.items() if len(v) > 1}
    if varying:
        what = "; ".join(f"{p} ({', '.join(v[:6])}{', ...' if len(v) > 6 else ''})" for p, v in varying.items())
        first = next(iter(varying))
        raise ConfigError(f"parameters other than --x and --hue vary in the rows: {what}; select rows with "
                          f"--where {first}=VALUE, or plot {first} as --hue")
    groups: dict[Any, dict[Any, list[float]]] = {}
    missing = 0
    for r in used:
        if r.get(y) is None:
            missing += 1
            continue
        groups.setdefault(r.get(hue) if hue else None, {}).setdefault(r.get(x), []).append(float(r[y]))
    if not groups:
        raise ConfigError(f"--y: {y!r} is null in every successful trial")

    def order(v: Any) -> tuple:
        return (0, float(v), "") if isinstance(v, _NUMERIC) and not isinstance(v, bool) else (1, 0.0, str(v))

    curves = {h: [(xv, mean_ci(np.array(vals))) for xv, vals in sorted(by_x.items(), key=lambda kv: order(kv[0]))]
              for h, by_x in sorted(groups.items(), key=lambda kv: order(kv[0]))}
    return SweepCurves(x=x, y=y, hue=hue, curves=curves, missing=missing, rows=len(used))


def plot_sweep(curves: SweepCurves, path: Path | str, *, title: str | None = None, logx: bool = False,
               dpi: int = 120) -> Path:
    """Draw :func:`sweep_curves` output as a PNG: mean ``y`` against ``x`` per hue, 95 % bands.

    Numeric x values are placed by value; text values (a method name on the x axis) at equal
    spacing. A point from one trial has no band.

    Args:
        curves: the grouped data.
        path: PNG to write (parents created).
        title: figure title (default: ``y against x``, trial counts, the interval).
        logx: logarithmic x axis (numeric x only).
        dpi: resolution.

    Returns:
        ``path``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    xs_all = [xv for pts in curves.curves.values() for xv, _ in pts]
    numeric = all(isinstance(v, _NUMERIC) and not isinstance(v, bool) for v in xs_all)
    cats = list(dict.fromkeys(xs_all)) if not numeric else []
    counts = []
    for k, (h, pts) in enumerate(curves.curves.items()):
        xv = np.array([float(v) if numeric else cats.index(v) for v, _ in pts], dtype=float)
        m = np.array([c.mean for _, c in pts], dtype=float)
        lo = np.array([c.lo for _, c in pts], dtype=float)
        hi = np.array([c.hi for _, c in pts], dtype=float)
        counts += [c.n for _, c in pts]
        color = f"C{k % 10}"
        label = "all trials" if curves.hue is None else f"{curves.hue} = {h}"
        ax.plot(xv, m, "o-", color=color, ms=4, lw=1.4, label=label)
        ok = np.isfinite(lo) & np.isfinite(hi)
        if ok.any():
            ax.fill_between(xv[ok], lo[ok], hi[ok], color=color, alpha=0.18, linewidth=0)
    if not numeric:
        ax.set_xticks(range(len(cats)), [str(c) for c in cats])
    elif logx:
        ax.set_xscale("log")
    ax.set(xlabel=curves.x, ylabel=curves.y)
    n_lo, n_hi = min(counts), max(counts)
    trials = f"{n_lo}" if n_lo == n_hi else f"{n_lo}-{n_hi}"
    note = f"; {curves.missing} trials without a value left out" if curves.missing else ""
    ax.set_title(title or f"{curves.y} against {curves.x}: mean over {trials} trials per point, "
                          f"95 % t-interval{note}", fontsize="medium")
    if len(curves.curves) > 1 or curves.hue is not None:
        ax.legend(fontsize="small")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
