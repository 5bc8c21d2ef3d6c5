"""PNG of a co-simulation run: the forest, every robot's trajectory, the links and who informed whom."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from rhcast import records as rec

__all__ = ["plot_run"]


def plot_run(records: Sequence[rec.Record], path: str | Path, *, title: str = "") -> Path:
    """Draw one run from its records and write a PNG.

    Trees are grey discs; each robot's trajectory is a thin line coloured by the time it
    was informed (grey if never), its last position a dot; the links up at the end are
    thin blue lines, and every transmission that informed a robot is an arrow from the
    sender's to the receiver's position at that moment.

    Args:
        records: the run's records (a :class:`rhcast.sim.cosim.Recorder` keeping at least
            ``Forest``, ``Poses``, ``Links`` and ``Transmission``).
        path: output ``.png`` (parent folders are created).
        title: figure title.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.patches import Circle

    forest = next((r for r in records if isinstance(r, rec.Forest)), None)
    poses = [r for r in records if isinstance(r, rec.Poses)]
    links = [r for r in records if isinstance(r, rec.Links)]
    txs = [r for r in records if isinstance(r, rec.Transmission)]
    if forest is None or not poses:
        raise ValueError("plot_run needs the run's Forest and Poses records")
    t = np.array([p.t for p in poses])
    X = np.stack([p.positions for p in poses])  # (T, n, 2)
    n = X.shape[1]
    informed_at = np.full(n, np.inf)
    run = next((r for r in records if isinstance(r, rec.RunInfo)), None)
    src = int(run.config.get("source", 0)) if run is not None else 0
    informed_at[src] = 0.0
    for tx in txs:
        informed_at[tx.receiver] = min(informed_at[tx.receiver], tx.t)

    fig, ax = plt.subplots(figsize=(8, 8 * forest.height / max(forest.width, 1e-9)), dpi=110)
    if len(forest.radii):
        ax.add_collection(PatchCollection([Circle(c, r) for c, r in zip(forest.centers, forest.radii)],
                                          facecolor="0.55", edgecolor="none", alpha=0.8))
    cmap = plt.get_cmap("viridis")
    t_max = max(float(t[-1]), 1e-9)
    for i in range(n):
        col = cmap(informed_at[i] / t_max) if np.isfinite(informed_at[i]) else (0.5, 0.5, 0.5, 1.0)
        ax.plot(X[:, i, 0], X[:, i, 1], lw=0.8, color=col, alpha=0.9)
        ax.plot(X[-1, i, 0], X[-1, i, 1], "o", ms=5, color=col, mec="k", mew=0.5)
    ax.plot(X[0, src, 0], X[0, src, 1], "*", ms=14, color="tab:red", mec="k", label="source")
    if links:
        last = links[-1]
        up = last.in_range & last.los
        seg = np.stack([X[-1, last.pairs[up, 0]], X[-1, last.pairs[up, 1]]], axis=1)
        ax.add_collection(LineCollection(seg, colors="tab:blue", linewidths=0.7, alpha=0.6, label="links up (end)"))
    for tx in txs:
        k = min(int(np.searchsorted(t, tx.t, side="right")) - 1, len(t) - 1)
        a, b = X[max(k, 0), tx.sender], X[max(k, 0), tx.receiver]
        ax.annotate("", xy=b, xytext=a, arrowprops=dict(arrowstyle="->", color="tab:red", lw=1.0))
    ax.set_xlim(0, forest.width)
    ax.set_ylim(0, forest.height)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "co-simulation")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, t_max))
    fig.colorbar(sm, ax=ax, fraction=0.04, label="informed at (s)")
    ax.legend(loc="upper right", fontsize=8)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out
