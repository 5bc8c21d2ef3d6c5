"""Closed-loop runs: ``share_optimal`` and the last ``Informed`` record of ``run_network``.

Prompted by mutation testing (docs/testing.md, "Mutation testing"): the statuses that
``share_optimal`` counts (docs/controller.md: the bound applies only to runs in which every
step was ``optimal``), and the record at the stop time that observers get last (its time is
the end of the last sampled interval or ``t_max``, whichever comes first; its state is the
set informed by then), computed here from the run's own informed times.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rhcast.control import Decision, run_network, share_optimal
from rhcast.records import Informed

# a path 0 - 1 - 2, rates 1 both ways
W_PATH = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 0.0]])


def _decision(t: float, status: str) -> Decision:
    rows, cols = np.nonzero(W_PATH)
    return Decision(t=float(t), W=W_PATH.copy(), omega=W_PATH[rows, cols], edges=np.column_stack([rows, cols]),
                    status=status, slack=0.0, q=np.zeros(3), target=np.zeros(3), cost=0.0, iterations=1,
                    solve_time=0.0)


def _run(statuses):
    """A closed-loop run on the path whose k-th decision has status ``statuses[k]`` (the last repeats)."""
    def policy(t, x):
        k = int(round(t))
        return _decision(t, statuses[min(k, len(statuses) - 1)])

    return run_network(policy, [1, 0, 0], rng=11, t_max=200.0, dt=1.0)


def test_share_optimal_is_true_only_when_every_decision_is_optimal():
    run = _run(["optimal"])
    assert run.n_decisions >= 2  # the property is about several steps
    assert share_optimal(run) is True
    for bad in ("relaxed", "fallback"):
        mixed = _run(["optimal", bad])
        assert mixed.n_decisions >= 2
        assert share_optimal(mixed) is False
        assert share_optimal(_run([bad])) is False


def test_share_optimal_counts_bare_rate_matrices_as_optimal():
    # a policy returning rate matrices reports no status: nothing voids the bound
    run = run_network(lambda t, x: W_PATH, [1, 0, 0], rng=3, t_max=200.0, dt=1.0)
    assert run.n_decisions >= 2
    assert share_optimal(run) is True
    # one decision object among bare matrices decides the answer
    one = dataclasses.replace(run, decisions=list(run.decisions) + [_decision(0.0, "relaxed")])
    assert share_optimal(one) is False


@pytest.mark.parametrize("t_max", [200.0, 2.5, 0.5])
def test_the_last_record_is_the_state_at_the_stop_time(t_max):
    seen = []
    run = run_network(lambda t, x: W_PATH, [1, 0, 0], rng=5, t_max=t_max, dt=1.0, observers=[seen.append])
    last = seen[-1]
    assert isinstance(last, Informed)
    # the stop time: the end of the last sampled interval, cut at t_max
    t_end = min(1.0 * run.n_decisions, t_max)
    assert last.t == pytest.approx(t_end, rel=0, abs=1e-12)
    assert last.t >= max(r.t for r in seen[:-1])
    np.testing.assert_array_equal(last.informed, run.informed_times <= t_end)
    if t_max == 200.0:
        assert run.status == "complete" and last.informed.all()
        assert run.n_decisions >= 2  # the stop time is a multiple of dt, not dt itself
        assert last.t == float(np.ceil(run.broadcast_time))


def test_bad_run_network_arguments_name_what_is_missing():
    from rhcast.errors import InputError

    with pytest.raises(InputError, match=r"^dt is required when the policy has no dt attribute$"):
        run_network(lambda t, x: W_PATH, [1, 0, 0], rng=0, t_max=1.0)
    with pytest.raises(InputError, match=r"or be a callable \(t, x\) -> W; got int$"):
        run_network(42, [1, 0, 0], rng=0, t_max=1.0, dt=1.0)
    with pytest.raises(InputError, match=r"^observers must be callables taking a record; got str$"):
        run_network(lambda t, x: W_PATH, [1, 0, 0], rng=0, t_max=1.0, dt=1.0, observers=["log"])
