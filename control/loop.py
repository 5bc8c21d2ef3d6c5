"""Closed-loop network runs: a policy driving the exact piecewise-constant-rate simulator."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from rhcast.comms.stochastic import SampledRun, simulate_sampled
from rhcast.control._validate import unreachable as _unreachable
from rhcast.control.policy import Policy
from rhcast.errors import InputError
from rhcast.records import DecisionRecord, Informed, Record, Transmission

__all__ = ["run_network", "share_optimal", "NetworkRun"]

Observer = Callable[[Record], None]


@dataclass(frozen=True)
class NetworkRun(SampledRun):
    """A :class:`~rhcast.comms.stochastic.SampledRun` of :func:`run_network`, plus what the
    policy reported about reachability."""

    @property
    def unreachable(self) -> tuple[int, ...]:
        """Nodes still uninformed at the end that the policy's links could not reach.

        Taken from the last decision (``Decision.unreachable``; for a policy that returns
        bare rate matrices, from the pattern of the last ``W``). Empty when every node was
        informed or could still be. Non-empty means the graph breaks the paper's
        Assumption 1: those nodes are never informed, whatever the rates.
        """
        if not self.decisions:
            return ()
        last = self.decisions[-1]
        nodes = getattr(last, "unreachable", None)
        if nodes is None:
            W = np.asarray(getattr(last, "W", last))
            rows, cols = np.nonzero(W)
            nodes = _unreachable(rows, cols, self.states[-1])
        return tuple(int(i) for i in nodes)


def _as_callable(policy) -> Callable[[float, np.ndarray], object]:
    if isinstance(policy, Policy):
        return lambda t, x: policy.decide(t, x)
    if callable(policy):
        return policy
    raise InputError(f"policy must have decide(t, x) (see rhcast.control.Policy) or be a callable (t, x) -> W; "
                     f"got {type(policy).__name__}")


def _record_of(decision) -> DecisionRecord | None:
    to_record = getattr(decision, "to_record", None)
    return to_record() if callable(to_record) else None


def run_network(policy, x0, *, rng, t_max: float, dt: float | None = None,
                observers: Iterable[Observer] = ()) -> NetworkRun:
    """Run ``policy`` in closed loop on the exact SI simulator (fixed graph, ``topology=None``).

    At every sample time ``t_k = k dt`` the policy sees the informed state and returns the
    rates held on ``[t_k, t_k + dt)``; informed times inside the interval are exact.

    Args:
        policy: any :class:`~rhcast.control.Policy` (its ``decide(t, x)`` is called, and
            ``reset()`` before the run), e.g. :class:`~rhcast.control.RecedingHorizonController`
            or :class:`~rhcast.control.OpenLoop`; or a plain callable ``(t, x) -> W`` (or
            ``-> Decision``).
        x0: 0/1 initial informed state.
        rng: numpy Generator or int seed (keyword-only).
        t_max: stop time (the run also stops once everyone is informed).
        dt: sample period; defaults to ``policy.dt``.
        observers: callables that receive, at every sample, an
            :class:`~rhcast.records.Informed` record (the state the policy sees) and then,
            when the policy returns a :class:`~rhcast.control.Decision`, its
            :class:`~rhcast.records.DecisionRecord`, then a
            :class:`~rhcast.records.Transmission` for every node informed in the interval
            (exact time, sender); after the last sample, one more ``Informed`` with the
            state at the stop time. Records arrive in time order.

    Returns:
        The :class:`NetworkRun`: informed times, every decision, counters, and
        :attr:`NetworkRun.unreachable`.

    Raises:
        InputError: ``dt`` missing for a policy without one, or a ``policy`` that is
            neither a policy nor callable (and the simulator's own input errors).
    """
    step = dt if dt is not None else getattr(policy, "dt", None)
    if step is None:
        raise InputError("dt is required when the policy has no dt attribute")
    decide = _as_callable(policy)
    if hasattr(policy, "reset"):
        policy.reset()
    observers = tuple(observers)
    for obs in observers:
        if not callable(obs):
            raise InputError(f"observers must be callables taking a record; got {type(obs).__name__}")
    if observers:
        inner = decide

        def decide(t, x):
            informed = Informed(t=float(t), informed=np.asarray(x, dtype=bool).copy())
            for obs in observers:
                obs(informed)
            decision = inner(t, x)
            record = _record_of(decision)
            if record is not None:
                for obs in observers:
                    obs(record)
            return decision

    on_events = None
    if observers:
        def on_events(times, receivers, senders):
            for t, i, j in zip(times.tolist(), receivers.tolist(), senders.tolist()):
                tx = Transmission(t=t, receiver=i, sender=j)
                for obs in observers:
                    obs(tx)

    run = simulate_sampled(decide, x0, dt=float(step), t_max=t_max, rng=rng, on_events=on_events)
    result = NetworkRun(**{f.name: getattr(run, f.name) for f in dataclasses.fields(run)})
    if observers:
        t_end = min(float(step) * run.n_decisions, float(t_max))
        final = Informed(t=t_end, informed=np.asarray(run.informed_times <= t_end))
        for obs in observers:
            obs(final)
    return result


def share_optimal(run: SampledRun) -> bool:
    """True when every decision of the run had status ``optimal`` (so the bound applies)."""
    return all(getattr(d, "status", "optimal") == "optimal" for d in run.decisions)
