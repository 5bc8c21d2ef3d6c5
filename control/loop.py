"""Closed-loop network runs: a policy driving the exact piecewise-constant-rate simulator."""

from __future__ import annotations

import numpy as np

from rhcast.comms.stochastic import SampledRun, simulate_sampled
from rhcast.errors import InputError

__all__ = ["run_network", "share_optimal"]


def run_network(policy, x0, *, rng, t_max: float, dt: float | None = None) -> SampledRun:
    """Run ``policy`` in closed loop on the exact SI simulator.

    Args:
        policy: a controller (:class:`~rhcast.control.RecedingHorizonController`,
            :class:`~rhcast.control.OpenLoop`) or any callable ``(t, x) -> Decision | W``.
        x0: 0/1 initial informed state.
        rng: numpy Generator or int seed (keyword-only).
        t_max: stop time (the run also stops once everyone is informed).
        dt: sample period; defaults to ``policy.dt``.

    Returns:
        The :class:`~rhcast.comms.stochastic.SampledRun`: informed times, every decision, counters.
    """
    step = dt if dt is not None else getattr(policy, "dt", None)
    if step is None:
        raise InputError("dt is required when the policy has no dt attribute")
    if hasattr(policy, "reset"):
        policy.reset()
    return simulate_sampled(policy, x0, dt=float(step), t_max=t_max, rng=rng)


def share_optimal(run: SampledRun) -> bool:
    """True when every decision of the run had status ``optimal`` (so the bound applies)."""
    return all(getattr(d, "status", "optimal") == "optimal" for d in run.decisions)
