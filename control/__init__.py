"""Receding-horizon control of broadcast rates (docs/controller.md).

Public API:

- :class:`RecedingHorizonController` and its :class:`Decision`
- :class:`OpenLoop`: the even-split baseline
- :func:`run_network`: closed loop on the exact simulator, its :class:`NetworkRun`
- :class:`Policy` (the protocol every policy satisfies) and :class:`Topology`
- :func:`expected_broadcast_time_bound`: the paper's Section 3.2 bound
- :class:`Budget`: the budget models (receiver, sender, link)
"""

from rhcast.control.bound import expected_broadcast_time_bound
from rhcast.control.budget import BUDGETS, Budget
from rhcast.control.decision import STATUSES, Decision
from rhcast.control.loop import NetworkRun, run_network, share_optimal
from rhcast.control.open_loop import OpenLoop
from rhcast.control.policy import Policy, Topology
from rhcast.control.predictors import PREDICTORS
from rhcast.control.receding_horizon import CONSTRAINTS, RecedingHorizonController

__all__ = [
    "RecedingHorizonController", "Decision", "OpenLoop", "run_network", "share_optimal", "NetworkRun",
    "Policy", "Topology",
    "expected_broadcast_time_bound", "Budget", "BUDGETS", "STATUSES", "PREDICTORS", "CONSTRAINTS",
]
