"""Figures of ``rhcast paper``: the paper's Figures 2-3 and the cost-versus-speed sweep.

Draws on bare :class:`matplotlib.figure.Figure` objects with the Agg canvas, never pyplot, so
it runs headless and leaves no global figure state behind. Informed counts on a time grid
come from the recorded informed times (:func:`rhcast.tools.paper_report.informed_curves`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rhcast.tools.paper_protocol import METHOD_LABELS, CellSpec
from rhcast.tools.paper_report import bar_grid, informed_curves
from rhcast.tools.paper_runner import TrialRecord

__all__ = ["COLORS", "plot_bars", "plot_diff", "plot_cost_speed"]

#: Bar colours per method (the paper's Fig. 3a: red open loop, blue RMC).
COLORS = {"ctmc": "tab:green", "rmc": "tab:blue", "open_loop": "tab:red"}

#: Difference-curve colours (the paper's Fig. 2b: red CTMC - open loop, black RMC - open loop).
DIFF_COLORS = {"ctmc": "red", "rmc": "black"}


def _figure(size: tuple[float, float] = (6.4, 4.2)) -> Figure:
    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path, dpi: int) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def plot_bars(cell: CellSpec, records: Sequence[TrialRecord], path: Path, *, dpi: int = 120) -> Path:
    """Mean informed robots at the end of each interval of ``cell.interval`` s, grouped per method.

    Error bars span the minimum and maximum over trials (the paper's Figs. 2a, 3a).

    Args:
        cell: the cell (methods, interval, n).
        records: its trials.
        path: PNG to write (parents created).
        dpi: resolution.

    Returns:
        ``path``.
    """
    t = bar_grid(cell, records)
    fig = _figure((max(6.4, 0.45 * t.size + 2.0), 4.2))
    ax = fig.subplots()
    k = len(cell.methods)
    width = 0.8 / k
    x = np.arange(t.size)
    for j, m in enumerate(cell.methods):
        c = informed_curves(records, m, t)
        err = np.vstack([c["mean"] - c["min"], c["max"] - c["mean"]])
        ax.bar(x + (j - (k - 1) / 2) * width, c["mean"], width, yerr=err, capsize=2.0, color=COLORS.get(m),
               edgecolor="black", linewidth=0.4, error_kw={"elinewidth": 0.8}, label=METHOD_LABELS.get(m, m))
    ax.set_xticks(x, [f"{v:.2f}" for v in t], rotation=45 if t.size > 10 else 0)
    ax.set(xlabel="time (s), end of each interval", ylabel="informed robots", ylim=(0, cell.n * 1.05))
    ax.set_title(f"{cell.n} nodes, {len(records)} trials: mean informed every {cell.interval:g} s "
                 "(error bars min/max)", fontsize="medium")
    fig.legend(loc="outside lower center", ncols=k, fontsize="small", frameon=False)
    return _save(fig, path, dpi)


def plot_diff(cell: CellSpec, records: Sequence[TrialRecord], path: Path, *, points: int = 600,
              dpi: int = 120) -> Path:
    """Difference of the mean informed count, each controller minus the open loop, against time.

    Red: CTMC - open loop, black: RMC - open loop (the paper's Figs. 2b, 3b); the faint band is
    the paired 95 % normal interval of the mean difference.

    Args:
        cell: the cell (must include ``open_loop``).
        records: its trials.
        path: PNG to write.
        points: time-grid points from 0 to the end of the bar chart.
        dpi: resolution.

    Returns:
        ``path``.
    """
    from rhcast.comms.stochastic import informed_counts

    t_end = float(bar_grid(cell, records)[-1])
    t = np.linspace(0.0, t_end, points)
    fig = _figure()
    ax = fig.subplots()
    base = informed_counts(np.array([r.methods["open_loop"].informed_times for r in records]), t)
    for m in cell.methods:
        if m == "open_loop":
            continue
        d = informed_counts(np.array([r.methods[m].informed_times for r in records]), t) - base
        mean = d.mean(axis=0)
        color = DIFF_COLORS.get(m, COLORS.get(m))
        if len(records) > 1:
            half = 1.959963984540054 * d.std(axis=0, ddof=1) / np.sqrt(len(records))
            ax.fill_between(t, mean - half, mean + half, color=color, alpha=0.12, linewidth=0)
        ax.plot(t, mean, color=color, lw=1.3, label=f"{METHOD_LABELS.get(m, m)} - Open-Loop")
    ax.axhline(0.0, color="gray", lw=0.6)
    ax.set(xlabel="time (s)", ylabel="difference in informed robots", xlim=(0, t_end))
    ax.set_title(f"{cell.n} nodes: controlled minus open loop ({len(records)} paired trials)", fontsize="medium")
    ax.legend(loc="upper right", fontsize="small")
    return _save(fig, path, dpi)


def plot_cost_speed(doc: Mapping[str, Any], path: Path, *, dpi: int = 120) -> Path:
    """Mean broadcast time (y) against mean control cost per decision (x), one curve per method over
    ``r``, the open loop as a single point; error bars are t-based 95 % half-widths of the time
    (the cost's between-graph spread is in the JSON; the paired cost excess over the open loop is
    much tighter, see ``cost_excess``).

    Args:
        doc: :func:`rhcast.tools.paper_report.sweep_summary` output.
        path: PNG to write.
        dpi: resolution.

    Returns:
        ``path``.
    """
    fig = _figure()
    ax = fig.subplots()

    def _nan(v):
        return np.nan if v is None else v

    for j, (m, pts) in enumerate(doc["methods"].items()):
        x = np.array([_nan(p["mean_cost"]) for p in pts], dtype=float)
        y = np.array([_nan(p["mean_broadcast"]) for p in pts], dtype=float)
        ye = np.array([_nan(p["broadcast_ci95"]) for p in pts], dtype=float)
        color = DIFF_COLORS.get(m, COLORS.get(m))
        ax.errorbar(x, y, yerr=np.nan_to_num(ye), fmt="o-", color=color, ms=4, capsize=2, lw=1.2,
                    label=METHOD_LABELS.get(m, m))
        above = j % 2 == 0  # alternate label sides so two curves' labels do not overlap
        for r, xi, yi in zip(doc["r"], x, y):
            ax.annotate(f"r={r:g}", (xi, yi), textcoords="offset points", xytext=(5, 6 if above else -12),
                        fontsize="x-small", color=color)
    o = doc["open_loop"]
    ax.errorbar([_nan(o["mean_cost"])], [_nan(o["mean_broadcast"])], yerr=[np.nan_to_num(_nan(o["broadcast_ci95"]))],
                fmt="s", color="tab:gray", ms=6, capsize=2, label="Open-Loop")
    ax.set(xlabel=r"mean control cost per decision, $\sum \omega_{ij}^2$", ylabel="mean broadcast time (s)")
    ax.set_title(f"Cost versus speed, 15 nodes ({doc['n_trials']} paired trials per r)", fontsize="medium")
    ax.legend(loc="upper right", fontsize="small")
    return _save(fig, path, dpi)
