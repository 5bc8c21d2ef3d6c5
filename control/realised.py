"""Realised against desired rates, and the reliability of the controller's predictions.

The controller asks for rates; physics and the channel decide what happens. Two summaries
of a run's :class:`rhcast.records.IntervalRates` records (docs/cosim.md, "Realised against
desired"):

- :func:`rate_ratio`: per decision edge, the integral of the instantaneous hazard
  ``beta(d) * LOS * 1[d <= R]`` over the run against the integral of the desired rate over
  the same intervals; the pooled ratio (all edges, all intervals) and the spread of the
  per-edge ratios.
- :func:`reliability_table`: per interval and node uninformed at its start, the predicted
  probability ``q_i`` of still being uninformed at its end against what happened, binned,
  with counts and Wilson score intervals on the observed frequency.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import numpy as np
from scipy.stats import norm

from rhcast.errors import InputError

__all__ = ["RateRatio", "rate_ratio", "RECEIVERS", "ReliabilityTable", "reliability_table", "reliability_from_intervals",
           "wilson_interval"]


@dataclass(frozen=True)
class RateRatio:
    """Realised against desired rate integrals.

    Attributes:
        pooled: ``sum realised / sum desired`` over every edge and interval (``nan`` when
            nothing was desired).
        desired: total desired integral (expected transmissions asked for).
        realised: total realised hazard integral.
        n_links: edges whose desired integral reached ``min_desired`` (the spread's sample).
        p10, median, p90: quantiles of the per-edge ratios over those edges (``nan`` if none).
        edges: ``(m, 2)`` those edges ``(i, j)``; ``ratios``: ``(m,)`` their ratios.
    """

    pooled: float
    desired: float
    realised: float
    n_links: int
    p10: float
    median: float
    p90: float
    edges: np.ndarray = field(repr=False)
    ratios: np.ndarray = field(repr=False)


#: Which edges :func:`rate_ratio` counts.
RECEIVERS = ("uninformed", "all")


def rate_ratio(intervals: Iterable, *, min_desired: float = 0.5, receivers: str = "uninformed") -> RateRatio:
    """Pool :class:`~rhcast.records.IntervalRates` records into realised/desired ratios.

    By default an edge ``(i, j)`` counts in an interval only if its receiver ``i`` was
    uninformed at the interval's start: a rate into an informed robot has no effect (it
    stays informed), and the physical hazard on such links, which nobody asked for, would
    otherwise swamp the sum.

    Args:
        intervals: records with ``edges`` ``(E, 2)``, ``desired`` and ``realised`` ``(E,)``
            (and ``uninformed_at_start`` ``(n,)``).
        min_desired: an edge enters the per-edge spread only if the run asked it for at
            least this many expected transmissions (a ratio of two tiny integrals is noise).
        receivers: ``"uninformed"`` (default) or ``"all"`` edges.

    Returns:
        A :class:`RateRatio`.
    """
    if not (np.isfinite(min_desired) and min_desired >= 0):
        raise InputError(f"min_desired must be a finite number >= 0; got {min_desired!r}")
    if receivers not in RECEIVERS:
        raise InputError(f"receivers must be one of {', '.join(RECEIVERS)}; got {receivers!r}")
    keys, des, rea = [], [], []
    for rec in intervals:
        E = np.asarray(rec.edges, dtype=np.int64).reshape(-1, 2)
        d = np.asarray(rec.desired, dtype=np.float64).reshape(-1)
        r = np.asarray(rec.realised, dtype=np.float64).reshape(-1)
        if E.shape[0] != d.size or d.size != r.size:
            raise InputError("every interval record needs one desired and one realised value per edge")
        if receivers == "uninformed" and E.shape[0]:
            keep = np.asarray(rec.uninformed_at_start, dtype=bool)[E[:, 0]]
            E, d, r = E[keep], d[keep], r[keep]
        keys.append(E)
        des.append(d)
        rea.append(r)
    if not keys:
        nan = float("nan")
        return RateRatio(nan, 0.0, 0.0, 0, nan, nan, nan, np.zeros((0, 2), dtype=np.int64), np.zeros(0))
    E = np.concatenate(keys)
    D = np.concatenate(des)
    Rz = np.concatenate(rea)
    total_d, total_r = float(D.sum()), float(Rz.sum())
    pooled = total_r / total_d if total_d > 0 else float("nan")
    if E.shape[0] == 0:
        nan = float("nan")
        return RateRatio(pooled, total_d, total_r, 0, nan, nan, nan, np.zeros((0, 2), dtype=np.int64), np.zeros(0))
    uniq, inv = np.unique(E, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    d_e = np.bincount(inv, weights=D, minlength=uniq.shape[0])
    r_e = np.bincount(inv, weights=Rz, minlength=uniq.shape[0])
    keep = d_e >= max(min_desired, 1e-300)
    ratios = r_e[keep] / d_e[keep]
    if ratios.size:
        p10, med, p90 = (float(v) for v in np.quantile(ratios, [0.1, 0.5, 0.9]))
    else:
        p10 = med = p90 = float("nan")
    return RateRatio(pooled=pooled, desired=total_d, realised=total_r, n_links=int(ratios.size), p10=p10,
                     median=med, p90=p90, edges=uniq[keep], ratios=ratios)


def wilson_interval(k, n, *, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval for ``k`` successes in ``n`` trials (vectorised; ``nan`` where ``n = 0``)."""
    k = np.asarray(k, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    if not (0 < confidence < 1):
        raise InputError(f"confidence must be in (0, 1); got {confidence!r}")
    z = float(norm.ppf(0.5 + confidence / 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / n
        den = 1.0 + z * z / n
        centre = (p + z * z / (2 * n)) / den
        half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = np.where(n > 0, np.clip(centre - half, 0.0, 1.0), np.nan)
    hi = np.where(n > 0, np.clip(centre + half, 0.0, 1.0), np.nan)
    return lo, hi


@dataclass(frozen=True)
class ReliabilityTable:
    """Binned predicted probability of staying uninformed against the observed frequency.

    One row per bin ``[edges[b], edges[b + 1])`` (the last bin includes 1).

    Attributes:
        edges: ``(B + 1,)`` bin edges on [0, 1].
        count: ``(B,)`` (interval, node) cases in the bin.
        predicted: ``(B,)`` mean predicted ``q`` in the bin (``nan`` if empty).
        observed: ``(B,)`` share of those cases still uninformed at the interval's end.
        lo, hi: ``(B,)`` Wilson interval of ``observed`` at ``confidence``.
        confidence: the interval's level.
    """

    edges: np.ndarray
    count: np.ndarray
    predicted: np.ndarray
    observed: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    confidence: float

    @property
    def total(self) -> int:
        """Number of cases."""
        return int(self.count.sum())

    def rows(self) -> list[dict]:
        """Non-empty bins as JSON-ready dicts."""
        out = []
        for b in np.flatnonzero(self.count > 0):
            out.append({"bin": [float(self.edges[b]), float(self.edges[b + 1])], "count": int(self.count[b]),
                        "predicted": float(self.predicted[b]), "observed": float(self.observed[b]),
                        "ci": [float(self.lo[b]), float(self.hi[b])]})
        return out


def reliability_table(q_pred, stayed, *, bins: int = 10, confidence: float = 0.95) -> ReliabilityTable:
    """Reliability table of predicted ``q`` against 0/1 outcomes.

    Args:
        q_pred: predicted probabilities of staying uninformed (finite values in [0, 1]).
        stayed: matching outcomes (True = still uninformed at the interval's end).
        bins: number of equal-width bins on [0, 1].
        confidence: level of the Wilson intervals.
    """
    q = np.asarray(q_pred, dtype=np.float64).reshape(-1)
    y = np.asarray(stayed, dtype=bool).reshape(-1)
    if q.size != y.size:
        raise InputError(f"q_pred and stayed must have the same length; got {q.size} and {y.size}")
    if not isinstance(bins, (int, np.integer)) or bins < 1:
        raise InputError(f"bins must be an integer >= 1; got {bins!r}")
    if q.size and (not np.all(np.isfinite(q)) or q.min() < 0 or q.max() > 1):
        raise InputError("q_pred must hold finite probabilities in [0, 1]")
    edges = np.linspace(0.0, 1.0, int(bins) + 1)
    b = np.clip(np.searchsorted(edges, q, side="right") - 1, 0, bins - 1)
    count = np.bincount(b, minlength=bins)
    k = np.bincount(b, weights=y.astype(np.float64), minlength=bins)
    s = np.bincount(b, weights=q, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        pred = np.where(count > 0, s / count, np.nan)
        obs = np.where(count > 0, k / count, np.nan)
    lo, hi = wilson_interval(k, count, confidence=confidence)
    return ReliabilityTable(edges=edges, count=count, predicted=pred, observed=obs, lo=lo, hi=hi,
                            confidence=float(confidence))


def reliability_from_intervals(intervals: Iterable, *, bins: int = 10, confidence: float = 0.95) -> ReliabilityTable:
    """:func:`reliability_table` over the nodes uninformed at the start of each interval.

    Intervals whose ``q_pred`` is ``nan`` (policies that predict nothing) are skipped.
    """
    qs, ys = [], []
    for rec in intervals:
        q = np.asarray(rec.q_pred, dtype=np.float64).reshape(-1)
        u0 = np.asarray(rec.uninformed_at_start, dtype=bool).reshape(-1)
        u1 = np.asarray(rec.uninformed_at_end, dtype=bool).reshape(-1)
        m = u0 & np.isfinite(q)
        qs.append(np.clip(q[m], 0.0, 1.0))
        ys.append(u1[m])
    if not qs:
        return reliability_table(np.zeros(0), np.zeros(0, dtype=bool), bins=bins, confidence=confidence)
    return reliability_table(np.concatenate(qs), np.concatenate(ys), bins=bins, confidence=confidence)

