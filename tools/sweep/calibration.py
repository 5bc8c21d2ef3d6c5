"""The ``calibration`` trial kind: a known random number, optionally after some busy work.

Trial ``k`` returns ``value = mean + sd * Z`` with ``Z`` the first standard normal of
``default_rng(SeedSequence(k))``: the outcome's distribution is known exactly, which makes
this kind the check of a sweep set-up (every seed once, the same table on every backend, the
confidence bands of ``rhcast sweep plot`` covering ``mean``) and the measure of the cost of
the machinery itself (``work = 0``: the scheduler overhead per trial).
"""

from __future__ import annotations

import os
import time
from typing import Any, Mapping, Sequence

import numpy as np

from rhcast.tools.sweep.kinds import Column, Param, TrialKind

__all__ = ["KIND", "run_trial"]


def run_trial(params: Mapping[str, Any], seed: int, *, observers: Sequence[Any] = ()) -> dict[str, Any]:
    """``value = mean + sd * Z``, ``Z`` the first normal of ``default_rng(SeedSequence(seed))``,
    after ``work`` seconds of busy CPU work (observers are not used)."""
    z = float(np.random.default_rng(np.random.SeedSequence(seed)).standard_normal())
    end = time.perf_counter() + params["work"]
    spins = 0
    while time.perf_counter() < end:  # busy, not sleeping: occupies a core as a real trial does
        spins += 1
    return {"value": params["mean"] + params["sd"] * z, "z": z, "wall_pid": os.getpid()}


KIND = TrialKind(
    name="calibration", version=1,
    params=(
        Param("mean", "float", 0.0, "mean of the value"),
        Param("sd", "float", 1.0, "standard deviation of the value", ge=0),
        Param("work", "float", 0.0, "seconds of busy CPU work per trial", ge=0),
        Param("label", "str", "", "free label (a hue for plots)"),
    ),
    outcomes=(
        Column("value", "float", "mean + sd * z"),
        Column("z", "float", "the trial's standard normal draw"),
        Column("wall_pid", "int", "process id of the worker that ran the trial"),
    ),
    run=run_trial, libraries=("numpy",), logs=lambda: "calibration trials have nothing to log",
    help="A normal random number of known mean and spread per trial, after optional busy work: "
         "checks a sweep set-up and measures the machinery's overhead per trial.",
    seed_help="the normal draw",
    summary=("value",),
)
