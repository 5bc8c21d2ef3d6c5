"""Expected broadcast-time bound of the paper's Section 3.2 (docs/controller.md)."""

from __future__ import annotations

import math

from rhcast.errors import InputError

__all__ = ["expected_broadcast_time_bound"]


def expected_broadcast_time_bound(n_uninformed: int, r: float, dt: float) -> float:
    """Upper bound on ``E[t_b]`` when every controller step is feasible.

    With ``N0 = n - S(X(0))`` uninformed nodes at the start::

        tau_1 = dt * ceil( ln(N0) / (r dt) )
        E[t_b] <= tau_1 + N0 dt exp(-r tau_1) / (1 - exp(-r dt))

    (The paper's definition of tau_1 writes X(t) where X(0) is meant.) The bound holds only
    if every step met its constraint (status ``optimal``); report it beside measured means.

    Args:
        n_uninformed: ``N0`` (>= 0).
        r: decay rate (> 0).
        dt: sample period (> 0).
    """
    if n_uninformed < 0 or int(n_uninformed) != n_uninformed:
        raise InputError(f"n_uninformed must be a non-negative integer; got {n_uninformed!r}")
    if not (r > 0 and dt > 0):
        raise InputError(f"r and dt must be > 0; got r = {r!r}, dt = {dt!r}")
    if n_uninformed == 0:
        return 0.0
    tau1 = dt * math.ceil(math.log(n_uninformed) / (r * dt))
    return tau1 + n_uninformed * dt * math.exp(-r * tau1) / (1.0 - math.exp(-r * dt))
