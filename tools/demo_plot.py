"""Figure of the demo: ``E[S(t)]`` (exact, RMC band, Monte Carlo) and the broadcast CDF.

Draws on a bare :class:`matplotlib.figure.Figure` with the Agg canvas, never pyplot, so it
runs headless and leaves no global figure state behind.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rhcast.tools.demo import Z95, DemoResult

__all__ = ["plot_demo"]


def plot_demo(result: DemoResult, path: Path, *, dpi: int = 120) -> Path:
    """Draw the two-panel demo figure and save it as PNG.

    Left: exact ``E[S(t)]`` (line), RMC bounds (shaded), Monte Carlo mean with its 95 % band.
    Right: exact ``Pr(t_b <= t)`` against the empirical CDF of the sampled broadcast times.

    Args:
        result: output of :func:`rhcast.tools.demo.run_demo`.
        path: PNG file to write (parent folders are created).
        dpi: resolution.

    Returns:
        ``path``.
    """
    cfg = result.config
    t = result.t
    fig = Figure(figsize=(10.0, 4.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax_s, ax_c = fig.subplots(1, 2)

    ax_s.fill_between(t, result.rmc_lower, result.rmc_upper, color="tab:orange", alpha=0.25,
                      linewidth=0, label="RMC bounds")
    half = Z95 * result.mc_se
    ax_s.fill_between(t, result.mc_mean - half, result.mc_mean + half, color="tab:blue", alpha=0.35,
                      linewidth=0, label="MC 95% band")
    ax_s.plot(t, result.mc_mean, "o", ms=2.5, color="tab:blue", label=f"MC mean ({cfg.samples} runs)")
    ax_s.plot(t, result.exact_mean, "-", color="black", lw=1.2, label="exact")
    ax_s.set(xlabel="t", ylabel=r"$E[S(t)]$", ylim=(0, cfg.n + 0.5), xlim=(t[0], t[-1]),
             title=f"Informed nodes, n = {cfg.n}, p = {cfg.p:g}")
    ax_s.legend(loc="lower right", fontsize="small")

    tb = np.sort(result.broadcast_samples)
    ecdf = np.arange(1, tb.size + 1) / tb.size
    ax_c.step(np.concatenate([[0.0], tb]), np.concatenate([[0.0], ecdf]), where="post",
              color="tab:blue", lw=1.0, label="empirical")
    ax_c.plot(t, result.cdf_exact, "-", color="black", lw=1.2, label="exact")
    ax_c.axvline(result.expected_tb_exact, color="gray", ls="--", lw=0.8,
                 label=rf"exact $E[t_b]$ = {result.expected_tb_exact:.3f}")
    ax_c.set(xlabel="t", ylabel=r"$\Pr(t_b \leq t)$", ylim=(0, 1.02), xlim=(t[0], t[-1]),
             title="Broadcast-time CDF")
    ax_c.legend(loc="lower right", fontsize="small")

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
