"""Rich tables of ``rhcast paper`` for the terminal (presentation only, no computing).

The full report is ``table1.md`` (:func:`rhcast.tools.paper_report.table1_markdown`); these are the
compact versions printed by the command.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

from rich.table import Table

from rhcast.tools.paper_protocol import FRACTIONS, METHOD_LABELS

__all__ = ["table1_table", "gains_table", "sweep_table"]


def _f(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _p(x: float | None) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.1f}%"


def table1_table(doc: Mapping[str, Any]) -> Table:
    """Table 1: ours (mean ± 95 % half-width) above the paper's value, per stage."""
    convention = doc.get("time_convention", "continuous")
    table = Table(title=f"Table 1: mean time to inform 20..100 % (s, {convention} time); ours ± 95% CI / paper",
                  caption=f"trials: {', '.join(f'{c}: {n}' for c, n in doc['n_trials'].items())}")
    table.add_column("cell")
    table.add_column("model")
    for f in FRACTIONS:
        table.add_column(f"{f}%", justify="right")
    table.add_column("relaxed", justify="right")
    for c in doc["n_trials"]:
        for m, means in doc[c].items():
            paper = doc["paper"]["table1"].get(c, {}).get(m)
            cols = []
            for j, mean in enumerate(means):
                h = doc["ci95"][c][m][j]
                ours = _f(mean) + ("" if h is None else f"±{_f(h)}")
                cols.append(ours + (f"\n[dim]{paper[j]:.2f}[/]" if paper else ""))
            table.add_row(c, METHOD_LABELS.get(m, m), *cols, _p(doc["status_share"][c][m]["relaxed"]))
    return table


def gains_table(doc: Mapping[str, Any]) -> Table:
    """Relative gains ``(open - ctrl) / ctrl`` at 100 %: ours with the paired-bootstrap CI, the paper's."""
    table = Table(title="Gain over open loop at 100 %: (open - ctrl) / ctrl")
    for name in ("cell", "model", "ours", "95% CI", "paper"):
        table.add_column(name, justify="left" if name in ("cell", "model") else "right")
    for c, by_m in doc["gains"].items():
        for m, g in by_m.items():
            h = g["100%"]
            lo, hi = h["ci95"]
            table.add_row(c, METHOD_LABELS.get(m, m), _p(h["gain"]), f"[{_p(lo)}, {_p(hi)}]",
                          _p(doc["paper"]["gains"].get(c, {}).get(m)))
    return table


def sweep_table(doc: Mapping[str, Any]) -> Table:
    """Cost-versus-speed sweep: mean broadcast time and mean cost per decision for every ``r``."""
    table = Table(title=f"Cost versus speed, 15 nodes ({doc['n_trials']} trials per r)")
    for name in ("model", "r", "mean t_b (s)", "mean cost / step", "relaxed", "bound (s)"):
        table.add_column(name, justify="left" if name == "model" else "right")
    for m, pts in doc["methods"].items():
        for r, p, b in zip(doc["r"], pts, doc["bound"]):
            table.add_row(METHOD_LABELS.get(m, m), f"{r:g}",
                          f"{_f(p['mean_broadcast'], 3)}±{_f(p['broadcast_ci95'], 3)}",
                          f"{_f(p['mean_cost'], 2)}±{_f(p['cost_ci95'], 2)}", _p(p["relaxed_share"]), _f(b, 2))
    o = doc["open_loop"]
    table.add_row("Open-Loop", "-", f"{_f(o['mean_broadcast'], 3)}±{_f(o['broadcast_ci95'], 3)}",
                  f"{_f(o['mean_cost'], 2)}±{_f(o['cost_ci95'], 2)}", "-", "-")
    return table
