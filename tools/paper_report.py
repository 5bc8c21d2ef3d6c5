"""The paper's report: ``table1.json``, ``table1.md``, ``timing.json``, ``trials.json`` and the
cost-versus-speed summary, computed from the paired trial records (docs/paper.md).

:func:`summarize` turns the records of :func:`rhcast.tools.paper_runner.run_paper` into the
``table1.json`` document (means and t-based 95 % intervals of the stage times, paired-bootstrap
gains, the expected-broadcast-time bound, status shares, the bar-chart data), in either time
convention (:data:`~rhcast.tools.paper_protocol.TIME_CONVENTIONS`): ``continuous``, the time
each stage was reached, or ``sampled``, the paper's ``dt * (ceil(T / dt) + 1)``. Both
conventions' Table 1 are in the document's ``conventions`` block and in ``table1.md``
(:func:`table1_markdown`). :func:`write_outputs` writes every file, and the figures of
:mod:`rhcast.tools.paper_plots`. Statistics come from :mod:`rhcast.tools.stats`.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from rhcast import __version__
from rhcast.comms.stochastic import informed_counts
from rhcast.control import STATUSES, expected_broadcast_time_bound
from rhcast.errors import ConfigError
from rhcast.tools import io
from rhcast.tools.paper_protocol import (BOOTSTRAP_RESAMPLES, BOOTSTRAP_STREAM, FRACTIONS, METHOD_LABELS, METHODS,
                                         PAPER_GAINS, PAPER_TABLE1, SEMANTICS, TIME_CONVENTIONS, CellSpec,
                                         controller_settings, sampled_times)
from rhcast.tools.paper_runner import PaperResult, SweepResult, TrialRecord
from rhcast.tools.stats import mean_ci, paired_bootstrap, paired_t

__all__ = ["informed_curves", "bar_grid", "convention_times", "summarize", "timing", "table1_markdown",
           "write_outputs", "sweep_summary", "write_sweep"]


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _mean_ci(x: np.ndarray) -> tuple[float, float]:
    """Mean and half-width of the t-based 95 % interval (NaN half-width for one sample)."""
    est = mean_ci(np.asarray(x, dtype=np.float64))
    return est.mean, est.half_width


def _gain(open_t: np.ndarray, ctrl_t: np.ndarray, rng: np.random.Generator) -> dict[str, Any]:
    """Relative gain ``(mean open - mean ctrl) / mean ctrl`` with a paired-bootstrap 95 % interval,
    and the mean paired difference ``open - ctrl`` with its t interval."""
    boot = paired_bootstrap(open_t, ctrl_t, rng=rng, resamples=BOOTSTRAP_RESAMPLES)
    d = paired_t(open_t, ctrl_t)
    return {"gain": boot.value, "ci95": [_finite(boot.lo), _finite(boot.hi)], "mean_diff": d.diff,
            "mean_diff_ci95": _finite(d.half_width)}


def informed_curves(records: Sequence[TrialRecord], method: str, t: np.ndarray) -> dict[str, np.ndarray]:
    """Informed count on the grid ``t`` over trials: ``mean``, ``min``, ``max`` (each ``(len(t),)``)."""
    times = np.array([r.methods[method].informed_times for r in records])
    counts = informed_counts(times, np.asarray(t, dtype=np.float64))
    return {"mean": counts.mean(axis=0), "min": counts.min(axis=0), "max": counts.max(axis=0)}


def bar_grid(cell: CellSpec, records: Sequence[TrialRecord], *, quantile: float = 0.9,
             max_bars: int = 30) -> np.ndarray:
    """Ends of the bar-chart intervals ``k * cell.interval``, far enough to show every method finish.

    The last bar is the first interval end at or after the largest per-method ``quantile`` of
    the broadcast times (at least 4 bars, at most ``max_bars``).
    """
    tb = max(float(np.quantile([r.methods[m].broadcast_time for r in records], quantile)) for m in cell.methods)
    k = int(np.clip(math.ceil(tb / cell.interval) if math.isfinite(tb) else max_bars, 4, max_bars))
    return cell.interval * np.arange(1, k + 1)


def convention_times(cell: CellSpec, records: Sequence[TrialRecord], method: str,
                     time_convention: str = "continuous") -> np.ndarray:
    """``(trials, 5)`` stage times of ``method`` in ``time_convention``: as reached (``continuous``)
    or on the sample grid, ``dt * (ceil(T / dt) + 1)`` (``sampled``)."""
    _check_convention(time_convention)
    st = np.array([r.methods[method].stage_times for r in records])
    return st if time_convention == "continuous" else sampled_times(st, cell.dt)


def _check_convention(time_convention: str) -> None:
    if time_convention not in TIME_CONVENTIONS:
        raise ConfigError(f"time_convention must be one of {', '.join(TIME_CONVENTIONS)}; got {time_convention!r}")


def summarize(result: PaperResult, *, time_convention: str = "continuous") -> dict[str, Any]:
    """The ``table1.json`` document of a run (reproducible: no wall-clock numbers).

    The stage times of the top-level rows, ``ci95`` and ``gains`` are in ``time_convention``;
    ``conventions`` holds Table 1 (means and half-widths) in both.

    Top level: one key per cell, ``{method: [t20, t40, t60, t80, t100]}`` (mean seconds),
    plus ``ci95`` (same shape, t-based half-widths), ``n_trials``, ``gains`` (relative gain at
    each stage with paired-bootstrap 95 % intervals; ``"100"`` is the headline), ``bound``,
    ``status_share`` (pooled over decisions), ``decisions``, ``control_cost``, ``incomplete``,
    ``relaxed`` (where the non-optimal steps are: first step, runs, mean slack), ``figures``
    (bar-chart data), ``paper``, ``semantics``, ``config``, ``time_convention``, ``conventions``.

    Raises:
        ConfigError: an unknown ``time_convention``.
    """
    _check_convention(time_convention)
    cfg = result.config
    conventions: dict[str, Any] = {tc: {} for tc in TIME_CONVENTIONS}
    doc: dict[str, Any] = {}
    ci: dict[str, Any] = {}
    gains: dict[str, Any] = {}
    bound: dict[str, Any] = {}
    share: dict[str, Any] = {}
    decisions: dict[str, Any] = {}
    cost: dict[str, Any] = {}
    incomplete: dict[str, Any] = {}
    relaxed: dict[str, Any] = {}
    figures: dict[str, Any] = {}
    for cell in cfg.cells:
        recs = result.trials[cell.name]
        doc[cell.name], ci[cell.name] = {}, {}
        share[cell.name], decisions[cell.name], cost[cell.name], incomplete[cell.name] = {}, {}, {}, {}
        for tc in TIME_CONVENTIONS:
            conventions[tc][cell.name] = {}
            for m in cell.methods:
                pairs = [_mean_ci(col) for col in convention_times(cell, recs, m, tc).T]
                conventions[tc][cell.name][m] = {"mean": [_finite(p[0]) for p in pairs],
                                                 "ci95": [_finite(p[1]) for p in pairs]}
        st = {m: convention_times(cell, recs, m, time_convention) for m in cell.methods}
        for m in cell.methods:
            pairs = [_mean_ci(st[m][:, j]) for j in range(len(FRACTIONS))]
            doc[cell.name][m] = [_finite(p[0]) for p in pairs]
            ci[cell.name][m] = [_finite(p[1]) for p in pairs]
            statuses = [s for r in recs for s in r.methods[m].statuses]
            share[cell.name][m] = {s: statuses.count(s) / max(len(statuses), 1) for s in STATUSES}
            decisions[cell.name][m] = float(np.mean([r.methods[m].n_decisions for r in recs]))
            cost_m, cost_h = _mean_ci(np.array([r.methods[m].mean_cost for r in recs]))
            cost[cell.name][m] = {"mean": cost_m, "ci95": _finite(cost_h)}
            incomplete[cell.name][m] = sum(not r.methods[m].complete for r in recs)
            if METHODS[m] is not None:
                slacks = np.concatenate([r.methods[m].slacks[np.array(r.methods[m].statuses) != "optimal"]
                                         for r in recs])
                relaxed.setdefault(cell.name, {})[m] = {
                    "first_step_share": float(np.mean([r.methods[m].statuses[0] != "optimal" for r in recs])),
                    "runs_with_relaxed_share": float(np.mean([not r.methods[m].all_optimal for r in recs])),
                    "mean_slack_when_relaxed": _finite(float(slacks.mean())) if slacks.size else None,
                }
        if "open_loop" in cell.methods:
            gains[cell.name] = {}
            for m in cell.methods:
                if m == "open_loop":
                    continue
                rng = np.random.default_rng(np.random.SeedSequence(
                    cfg.seed, spawn_key=(BOOTSTRAP_STREAM, cell.stream, list(METHODS).index(m))))
                gains[cell.name][m] = {
                    f"{f}%": _gain(st["open_loop"][:, j], st[m][:, j], rng) for j, f in enumerate(FRACTIONS)
                }
        b = expected_broadcast_time_bound(cell.n - 1, cell.r, cell.dt)
        bound[cell.name] = {"bound": b, "N0": cell.n - 1}
        for m in cell.methods:
            if METHODS[m] is None:
                continue
            tb = np.array([r.methods[m].broadcast_time for r in recs])
            opt = np.array([r.methods[m].all_optimal for r in recs])
            mean_tb, half = _mean_ci(tb)
            bound[cell.name][m] = {
                "mean_broadcast": _finite(mean_tb), "ci95": _finite(half), "share_all_optimal": float(opt.mean()),
                "mean_broadcast_all_optimal": _finite(float(tb[opt].mean())) if opt.any() else None,
            }
        t_bar = bar_grid(cell, recs)
        figures[cell.name] = {"interval": cell.interval, "t": t_bar.tolist()}
        for m in cell.methods:
            curves = informed_curves(recs, m, t_bar)
            figures[cell.name][m] = {k: v.tolist() for k, v in curves.items()}
    doc.update({
        "ci95": ci,
        "n_trials": {c.name: len(result.trials[c.name]) for c in cfg.cells},
        "units": "seconds; columns are the times to inform 20/40/60/80/100 % of the nodes",
        "time_convention": time_convention,
        "conventions": conventions,
        "gains": gains,
        "bound": bound,
        "status_share": share,
        "decisions": decisions,
        "control_cost": cost,
        "incomplete": incomplete,
        "relaxed": relaxed,
        "figures": figures,
        "paper": {"table1": {c.name: {m: list(v) for m, v in PAPER_TABLE1.get(c.name, {}).items()}
                             for c in cfg.cells},
                  "gains": {c.name: dict(PAPER_GAINS.get(c.name, {})) for c in cfg.cells}, "trials": 10},
        "semantics": SEMANTICS,
        "config": {"trials": cfg.trials, "seed": cfg.seed, "cells": [asdict(c) for c in cfg.cells],
                   "controller": controller_settings(), "predictors": dict(METHODS),
                   "bootstrap_resamples": BOOTSTRAP_RESAMPLES},
        "rhcast_version": __version__,
    })
    return doc


def timing(result: PaperResult) -> dict[str, Any]:
    """Wall-clock numbers of a run (``timing.json``; not reproducible, kept out of ``table1.json``)."""
    cpu = float(sum(r.cpu_seconds for recs in result.trials.values() for r in recs))
    out: dict[str, Any] = {"wall_seconds": _finite(result.wall_seconds), "workers": result.workers,
                           "solve_time_median": {}, "trial_seconds_mean": {}, "trial_cpu_seconds_mean": {},
                           "cpu_seconds_total": _finite(cpu)}
    for cell in result.config.cells:
        recs = result.trials[cell.name]
        out["trial_seconds_mean"][cell.name] = float(np.mean([r.seconds for r in recs]))
        out["trial_cpu_seconds_mean"][cell.name] = _finite(float(np.mean([r.cpu_seconds for r in recs])))
        out["solve_time_median"][cell.name] = {
            m: float(np.median(np.concatenate([r.methods[m].solve_times for r in recs]) if recs else [0.0]))
            for m in cell.methods
        }
    return out


# ---------------------------------------------------------------------- markdown


def _num(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _pm(m: float | None, h: float | None, digits: int = 2) -> str:
    return _num(m, digits) if h is None else f"{_num(m, digits)} ± {_num(h, digits)}"


def _pct(x: float | None) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.1f} %"


_CONVENTION_TITLES = {"continuous": "Continuous time: when the stage was reached",
                      "sampled": "Sampled (the paper's convention): dt * (ceil(T / dt) + 1)"}


def _rel_error(ours: Sequence[float | None], paper: Sequence[float] | None) -> float | None:
    """Mean of ``|ours - paper| / paper`` over the stages (``None`` without the paper's row)."""
    if not paper or any(v is None for v in ours):
        return None
    return float(np.mean([abs(o - p) / p for o, p in zip(ours, paper)]))


def table1_markdown(doc: Mapping[str, Any], times: Mapping[str, Any] | None = None) -> str:
    """``table1.md``: the paper's Table 1 layout with ours beside the paper's numbers, in both time
    conventions (the document's first), then the gains, the bound, status shares and solve times.

    Args:
        doc: :func:`summarize` output.
        times: :func:`timing` output (adds the median solve time and wall time), optional.
    """
    cells = [c["name"] for c in doc["config"]["cells"]]
    methods = {c["name"]: c["methods"] for c in doc["config"]["cells"]}
    n_nodes = {c["name"]: c["n"] for c in doc["config"]["cells"]}
    chosen = doc.get("time_convention", "continuous")
    order = [chosen] + [tc for tc in TIME_CONVENTIONS if tc != chosen and tc in doc.get("conventions", {})]
    lines = ["# Table 1: average completion time at each propagation stage (s)", "",
             "Ours: mean ± 95 % CI half-width (t-distribution) over paired trials; "
             "the paper's value (10 trials) in brackets. Two time conventions: "
             "*continuous*, the time the stage was reached, and *sampled* (the paper's), "
             "dt * (ceil(T / dt) + 1), the sample after the interval in which it was reached.", ""]
    for tc in order:
        table = doc.get("conventions", {}).get(tc)
        if table is None:  # a document without the conventions block: its rows
            table = {c: {m: {"mean": doc[c][m], "ci95": doc["ci95"][c][m]} for m in methods[c]} for c in cells}
        title = _CONVENTION_TITLES[tc] + (" (the statistics below use it)" if tc == chosen else "")
        lines += [f"### {title}", "",
                  "| Topology | Model | " + " | ".join(f"{f}%" for f in FRACTIONS) + " |",
                  "|---|---|" + "---|" * len(FRACTIONS)]
        for c in cells:
            for m in methods[c]:
                paper = doc["paper"]["table1"].get(c, {}).get(m)
                cols = []
                for j in range(len(FRACTIONS)):
                    cell = _pm(table[c][m]["mean"][j], table[c][m]["ci95"][j])
                    cols.append(cell + (f" [{paper[j]:.2f}]" if paper else ""))
                lines.append(f"| {n_nodes[c]} nodes ({doc['n_trials'][c]} trials) | {METHOD_LABELS[m]} | "
                             + " | ".join(cols) + " |")
        errors = []
        for c in cells:
            for m in methods[c]:
                err = _rel_error(table[c][m]["mean"], doc["paper"]["table1"].get(c, {}).get(m))
                if err is not None:
                    errors.append(f"{n_nodes[c]} nodes {METHOD_LABELS[m]} {_pct(err)}")
        if errors:
            lines += ["", "Mean relative error against the paper over the five stages: " + "; ".join(errors) + "."]
        lines.append("")
    lines += ["", "## Relative gain over open loop at 100 %: (open - ctrl) / ctrl", "",
              f"In the {chosen} convention. Ratio of mean broadcast times; 95 % CI from a paired bootstrap over trials; "
              "mean paired difference open - ctrl with its t-based CI.", "",
              "| Topology | Model | ours | 95 % CI | open - ctrl (s) | paper |", "|---|---|---|---|---|---|"]
    for c in cells:
        for m, g in doc["gains"].get(c, {}).items():
            h = g["100%"]
            lo, hi = h["ci95"]
            paper = doc["paper"]["gains"].get(c, {}).get(m)
            lines.append(f"| {n_nodes[c]} nodes | {METHOD_LABELS[m]} | {_pct(h['gain'])} | "
                         f"[{_pct(lo)}, {_pct(hi)}] | {_pm(h['mean_diff'], h['mean_diff_ci95'], 3)} | "
                         f"{_pct(paper)} |")
    lines += ["", "## Expected broadcast time bound (paper Sec. 3.2) vs measured", "",
              "The bound holds when every step meets its constraint (status optimal); runs with "
              "relaxed or fallback steps are not covered by it.", "",
              "| Topology | Model | bound E[t_b] (s) | measured mean t_b (s) | runs all-optimal | "
              "mean t_b of all-optimal runs (s) |", "|---|---|---|---|---|---|"]
    for c in cells:
        b = doc["bound"][c]
        for m in methods[c]:
            if m not in b:
                continue
            bm = b[m]
            lines.append(f"| {n_nodes[c]} nodes | {METHOD_LABELS[m]} | {_num(b['bound'], 3)} | "
                         f"{_pm(bm['mean_broadcast'], bm['ci95'], 3)} | {_pct(bm['share_all_optimal'])} | "
                         f"{_num(bm['mean_broadcast_all_optimal'], 3)} |")
    solve = (times or {}).get("solve_time_median", {})
    lines += ["", "## Decisions: status shares (pooled over steps), cost and solve time", "",
              "| Topology | Model | decisions / run | optimal | relaxed | fallback | first step not optimal | "
              "mean cost / step | median solve s / step | runs not complete |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for c in cells:
        for m in methods[c]:
            s = doc["status_share"][c][m]
            cst = doc["control_cost"][c][m]
            sv = solve.get(c, {}).get(m)
            first = doc["relaxed"].get(c, {}).get(m, {}).get("first_step_share")
            lines.append(f"| {n_nodes[c]} nodes | {METHOD_LABELS[m]} | {_num(doc['decisions'][c][m], 1)} | "
                         f"{_pct(s['optimal'])} | {_pct(s['relaxed'])} | {_pct(s['fallback'])} | {_pct(first)} | "
                         f"{_pm(cst['mean'], cst['ci95'], 3)} | {'-' if sv is None else f'{sv:.3g}'} | "
                         f"{doc['incomplete'][c][m]} |")
    lines += ["", "## Semantics", "", doc["semantics"], "",
              "The paper's absolute times cannot be reproduced from its text (its prose reads like a "
              "sender budget, its equations say receiver); compare the relative gains.", ""]
    if times and times.get("wall_seconds") is not None:
        lines += [f"Wall time {times['wall_seconds']:.0f} s with {times['workers']} worker(s).", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------- outputs


def write_outputs(result: PaperResult, out: Path, *, figures: bool = True,
                  time_convention: str = "continuous") -> dict[str, Path]:
    """Write ``table1.json``, ``table1.md``, ``timing.json``, ``trials.json`` and the figures.

    Figures: ``fig2a_15_bar.png``, ``fig2b_15_diff.png`` (cell ``"15"``), ``fig3a_100_bar.png``,
    ``fig3b_100_diff.png`` (cell ``"100"``), for the cells that were run.

    Args:
        result: the records.
        out: output folder.
        figures: also draw the figures.
        time_convention: of ``table1.json`` (``table1.md`` shows both).

    Returns:
        Output name -> path.
    """
    out = Path(out)
    doc = summarize(result, time_convention=time_convention)
    times = timing(result)
    paths = {
        "table1.json": io.write_json(doc, out / "table1.json"),
        "timing.json": io.write_json(times, out / "timing.json"),
        "trials.json": io.write_json({c: [r.to_json() for r in recs] for c, recs in result.trials.items()},
                                     out / "trials.json"),
    }
    paths["table1.md"] = io.write_text(table1_markdown(doc, times), out / "table1.md")
    if figures:
        from rhcast.tools.paper_plots import plot_bars, plot_diff  # matplotlib only when drawing

        names = {"15": ("fig2a_15_bar.png", "fig2b_15_diff.png"), "100": ("fig3a_100_bar.png", "fig3b_100_diff.png")}
        for cell in result.config.cells:
            bar, diff = names.get(cell.name, (f"fig_{cell.name}_bar.png", f"fig_{cell.name}_diff.png"))
            recs = result.trials[cell.name]
            paths[bar] = plot_bars(cell, recs, out / bar)
            paths[diff] = plot_diff(cell, recs, out / diff)
    return paths


# ---------------------------------------------------------------------- cost versus speed


def _point(recs: Sequence[TrialRecord], m: str, base: Sequence[TrialRecord] | None = None) -> dict[str, Any]:
    tb, tb_h = _mean_ci(np.array([r.methods[m].broadcast_time for r in recs]))
    cost = np.array([r.methods[m].mean_cost for r in recs])
    c, c_h = _mean_ci(cost)
    statuses = [s for r in recs for s in r.methods[m].statuses]
    out = {"mean_broadcast": _finite(tb), "broadcast_ci95": _finite(tb_h), "mean_cost": _finite(c),
           "cost_ci95": _finite(c_h), "relaxed_share": statuses.count("relaxed") / max(len(statuses), 1),
           "share_all_optimal": float(np.mean([r.methods[m].all_optimal for r in recs]))}
    if base is not None:  # paired against the open loop on the same graphs
        ex, ex_h = _mean_ci(cost - np.array([r.methods["open_loop"].mean_cost for r in base]))
        out["cost_excess"], out["cost_excess_ci95"] = _finite(ex), _finite(ex_h)
    return out


def sweep_summary(result: SweepResult) -> dict[str, Any]:
    """``cost_speed.json``: per method, per ``r``, mean broadcast time and mean cost per decision (with
    t-based 95 % half-widths; ``cost_excess``: mean paired excess over the open-loop cost of the same
    graph), and the open-loop point."""
    cfg = result.config
    return {
        "r": list(cfg.r_values),
        "n_trials": cfg.trials,
        "methods": {m: [_point(recs, m, result.open_loop) for recs in result.by_r] for m in cfg.methods},
        "open_loop": _point(result.open_loop, "open_loop"),
        "bound": [expected_broadcast_time_bound(cfg.cell.n - 1, r, cfg.cell.dt) for r in cfg.r_values],
        "semantics": SEMANTICS + " x: mean control cost sum omega^2 per decision; y: mean broadcast time.",
        "config": {"trials": cfg.trials, "seed": cfg.seed, "cell": asdict(cfg.cell),
                   "controller": controller_settings(), "r_values": list(cfg.r_values),
                   "methods": list(cfg.methods)},
        "rhcast_version": __version__,
    }


def write_sweep(result: SweepResult, out: Path) -> dict[str, Path]:
    """Write ``cost_speed.json`` and ``cost_speed.png`` into ``out``."""
    from rhcast.tools.paper_plots import plot_cost_speed

    out = Path(out)
    doc = sweep_summary(result)
    return {"cost_speed.json": io.write_json(doc, out / "cost_speed.json"),
            "cost_speed.png": plot_cost_speed(doc, out / "cost_speed.png")}
