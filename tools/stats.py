"""Statistics shared by sweeps, ``rhcast paper`` and ``rhcast compare``: means with t-based
confidence intervals, paired t intervals and paired-bootstrap intervals.

Everything here is a plain function of arrays: no I/O, no run records, no global random state
(the bootstrap takes a keyword-only ``rng``). Confidence levels are rounded to 12 decimals
before the quantiles are taken, so ``confidence=0.95`` uses exactly the quantiles 0.975 and
0.025 (``(1 + 0.95) / 2`` and ``(1 - 0.95) / 2`` are not exactly those numbers in floating
point).

- :func:`mean_ci`: sample mean and the half-width ``t_{(1+c)/2, n-1} s / sqrt(n)`` of the
  t-based interval (the Student interval of a mean; exact for normal samples, asymptotically
  right for any finite-variance sample).
- :func:`paired_t`: the same interval for the mean of paired differences ``a - b``.
- :func:`paired_bootstrap`: percentile interval of a statistic of two paired samples,
  resampling the pairs (whole trials) with replacement; :func:`relative_gain` is the
  statistic of the paper's headline numbers, ``(mean a - mean b) / mean b``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import stats as _scipy_stats

from rhcast.comms._validate import as_rng
from rhcast.errors import InputError

__all__ = ["MeanCI", "PairedStat", "BootstrapCI", "t_quantile", "mean_ci", "paired_t", "relative_gain",
           "paired_bootstrap"]

#: Default resamples of :func:`paired_bootstrap`.
RESAMPLES = 4000


def _level(confidence: float) -> float:
    if not (isinstance(confidence, (int, float)) and 0 < confidence < 1):
        raise InputError(f"confidence must be a number in (0, 1); got {confidence!r}")
    return float(confidence)


def _upper(confidence: float) -> float:
    """``(1 + c) / 2`` rounded to 12 decimals (0.95 -> exactly 0.975)."""
    return round((1.0 + _level(confidence)) / 2.0, 12)


def _sample(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise InputError(f"{name} must be a 1-D sample; got shape {a.shape}")
    return a


@dataclass(frozen=True)
class MeanCI:
    """A sample mean with its t-based confidence interval.

    Attributes:
        mean: sample mean (``nan`` for an empty sample).
        half_width: ``t_{(1+c)/2, n-1} s / sqrt(n)``; ``nan`` with fewer than two values or a
            non-finite value (no interval can be given).
        n: sample size.
        confidence: the level ``c``.
    """

    mean: float
    half_width: float
    n: int
    confidence: float = 0.95

    @property
    def lo(self) -> float:
        """Lower end ``mean - half_width``."""
        return self.mean - self.half_width

    @property
    def hi(self) -> float:
        """Upper end ``mean + half_width``."""
        return self.mean + self.half_width

    def __iter__(self):
        """``mean, half_width = mean_ci(x)``."""
        return iter((self.mean, self.half_width))


@dataclass(frozen=True)
class PairedStat:
    """Mean of paired differences ``a - b`` with a t confidence interval.

    Attributes:
        mean_a, mean_b: the two sample means.
        diff: mean of ``a - b``.
        half_width: half-width of the interval of ``diff`` (``nan`` with fewer than 2 pairs).
        n: pairs.
        confidence: the level.
    """

    mean_a: float
    mean_b: float
    diff: float
    half_width: float
    n: int
    confidence: float = 0.95

    @property
    def lo(self) -> float:
        """Lower end of the interval of ``diff``."""
        return self.diff - self.half_width

    @property
    def hi(self) -> float:
        """Upper end of the interval of ``diff``."""
        return self.diff + self.half_width


@dataclass(frozen=True)
class BootstrapCI:
    """A statistic of the observed pairs with its percentile bootstrap interval.

    Attributes:
        value: the statistic of the observed sample.
        lo, hi: the ``(1 - c) / 2`` and ``(1 + c) / 2`` quantiles over resamples (``nan`` with
            fewer than 2 pairs or a non-finite value).
        resamples: bootstrap resamples drawn.
        confidence: the level.
    """

    value: float
    lo: float
    hi: float
    resamples: int
    confidence: float = 0.95


def t_quantile(confidence: float, n: int) -> float:
    """The two-sided Student quantile ``t_{(1+c)/2, n-1}`` of a mean of ``n`` values (``n >= 2``)."""
    if not isinstance(n, (int, np.integer)) or n < 2:
        raise InputError(f"n must be an integer >= 2; got {n!r}")
    return float(_scipy_stats.t.ppf(_upper(confidence), n - 1))


def mean_ci(x, *, confidence: float = 0.95) -> MeanCI:
    """Sample mean and the half-width of its t-based confidence interval.

    Args:
        x: 1-D sample.
        confidence: level in (0, 1).

    Returns:
        :class:`MeanCI`; unpacks as ``mean, half_width``.

    Raises:
        InputError: ``x`` is not 1-D, or ``confidence`` is not in (0, 1).
    """
    a = _sample(x, "x")
    c = _level(confidence)
    if a.size == 0:
        return MeanCI(math.nan, math.nan, 0, c)
    m = float(a.mean())
    if a.size < 2 or not np.all(np.isfinite(a)):
        return MeanCI(m, math.nan, int(a.size), c)
    half = float(_scipy_stats.t.ppf(_upper(c), a.size - 1) * a.std(ddof=1) / math.sqrt(a.size))
    return MeanCI(m, half, int(a.size), c)


def paired_t(a, b, *, confidence: float = 0.95) -> PairedStat:
    """Paired-difference t interval: ``mean(a - b) +- t_{(1+c)/2, n-1} sd(a - b) / sqrt(n)``.

    Args:
        a, b: paired samples of the same length (pair ``k`` shares trial ``k``'s randomness).
        confidence: level in (0, 1).

    Raises:
        InputError: shapes differ or are not 1-D.
    """
    x, y = _sample(a, "a"), _sample(b, "b")
    if x.shape != y.shape:
        raise InputError(f"a and b must have the same length; got {x.size} and {y.size}")
    c = _level(confidence)
    if x.size == 0:
        nan = math.nan
        return PairedStat(nan, nan, nan, nan, 0, c)
    d = mean_ci(x - y, confidence=c)
    return PairedStat(float(x.mean()), float(y.mean()), d.mean, d.half_width, d.n, c)


def relative_gain(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(mean a - mean b) / mean b`` along the last axis (the paper's ``(open - ctrl) / ctrl``)."""
    ma, mb = np.mean(a, axis=-1), np.mean(b, axis=-1)
    return (ma - mb) / mb


def paired_bootstrap(a, b, statistic: Callable[[np.ndarray, np.ndarray], np.ndarray] = relative_gain, *,
                     rng, resamples: int = RESAMPLES, confidence: float = 0.95) -> BootstrapCI:
    """Percentile bootstrap interval of ``statistic(a, b)``, resampling the pairs ``(a_k, b_k)``.

    One resample draws ``n`` pair indices with replacement (an ``(resamples, n)`` integer draw
    from ``rng``) and evaluates ``statistic`` on the resampled rows, so the dependence between
    ``a_k`` and ``b_k`` (same graph, same random numbers) is kept.

    Args:
        a, b: paired 1-D samples of the same length.
        statistic: vectorised over rows: ``(R, n), (R, n) -> (R,)`` (and ``(n,), (n,) -> ()``
            for the observed value); default :func:`relative_gain`.
        rng: Generator, int seed or SeedSequence (keyword-only).
        resamples: bootstrap resamples (>= 1).
        confidence: level in (0, 1).

    Returns:
        :class:`BootstrapCI`; ``lo``/``hi`` are ``nan`` with fewer than 2 pairs or a non-finite value.

    Raises:
        InputError: shapes differ, ``resamples < 1`` or ``confidence`` not in (0, 1).
    """
    x, y = _sample(a, "a"), _sample(b, "b")
    if x.shape != y.shape:
        raise InputError(f"a and b must have the same length; got {x.size} and {y.size}")
    if not isinstance(resamples, (int, np.integer)) or resamples < 1:
        raise InputError(f"resamples must be an integer >= 1; got {resamples!r}")
    c = _level(confidence)
    gen = as_rng(rng)
    value = float(statistic(x, y)) if x.size else math.nan
    if x.size < 2 or not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        return BootstrapCI(value, math.nan, math.nan, 0, c)
    idx = gen.integers(0, x.size, size=(int(resamples), x.size))
    boot = statistic(x[idx], y[idx])
    lo = float(np.quantile(boot, round((1.0 - c) / 2.0, 12)))
    hi = float(np.quantile(boot, _upper(c)))
    return BootstrapCI(value, lo, hi, int(resamples), c)
