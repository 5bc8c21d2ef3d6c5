"""Monte Carlo sampler contracts (found by mutation testing, docs/testing.md).

A seed reproduces a sample exactly; ``size`` and the sampled simulator's ``dt`` and
``t_max`` accept exactly the documented ranges and name the argument otherwise.
"""

from __future__ import annotations

import numpy as np
import pytest

from rhcast.comms import stochastic
from rhcast.errors import InputError

W = np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 0.0], [0.0, 1.5, 0.0]])  # 0 -> 1 -> 2 -> 0
X0 = [1, 0, 0]


def test_a_seed_reproduces_broadcast_times_and_different_seeds_differ():
    a = stochastic.broadcast_times(W, X0, rng=12)
    np.testing.assert_array_equal(a, stochastic.broadcast_times(W, X0, rng=12))
    np.testing.assert_array_equal(a, stochastic.broadcast_times(W, X0, rng=np.random.default_rng(12)))
    assert not np.array_equal(a, stochastic.broadcast_times(W, X0, rng=13))
    assert a[0] == 0.0 and np.all(a[1:] > 0)


def test_sample_size_one_is_allowed_and_zero_is_not():
    one = stochastic.sample_broadcast_times(W, X0, 1, rng=0)
    assert one.shape == (1, 3)
    for bad in (0, -2, 2.0):
        with pytest.raises(InputError, match=f"size must be a positive integer; got {bad!r}"):
            stochastic.sample_broadcast_times(W, X0, bad, rng=0)


def _constant(t, x):
    return W


@pytest.mark.parametrize("dt", [0.0, -1.0, np.inf, np.nan])
def test_sampled_simulator_refuses_a_bad_dt(dt):
    with pytest.raises(InputError, match=r"dt must be a finite number > 0; got"):
        stochastic.simulate_sampled(_constant, X0, dt=dt, t_max=5.0, rng=0)


@pytest.mark.parametrize("t_max", [0.0, -1.0, np.inf, np.nan])
def test_sampled_simulator_refuses_a_bad_t_max(t_max):
    with pytest.raises(InputError, match=r"t_max must be a finite number > 0; got"):
        stochastic.simulate_sampled(_constant, X0, dt=0.5, t_max=t_max, rng=0)


def test_sampled_simulator_accepts_a_horizon_below_one():
    run = stochastic.simulate_sampled(_constant, X0, dt=0.1, t_max=0.5, rng=0)
    assert np.all(run.informed_times[np.isfinite(run.informed_times)] <= 0.5)


def test_sampled_informed_times_are_exponential_for_a_constant_two_node_policy():
    """0 -> 1 at rate a held over every period: T_1 ~ Exp(a), T_0 = 0 (mean within 4 SE)."""
    a, dt = 1.3, 0.4
    W2 = np.array([[0.0, 0.0], [a, 0.0]])
    gen = np.random.default_rng(2024)
    times = []
    for _ in range(400):
        run = stochastic.simulate_sampled(lambda t, x: W2, [1, 0], dt=dt, t_max=60.0, rng=gen)
        assert run.status == "complete" and run.informed_times[0] == 0.0
        assert run.n_events == 1 and run.n_decisions == run.sample_times.size
        # informed within the period that started at the last sample time
        assert run.sample_times[-1] <= run.informed_times[1] < run.sample_times[-1] + dt
        times.append(run.informed_times[1])
    times = np.array(times)
    se = times.std(ddof=1) / np.sqrt(times.size)
    assert abs(times.mean() - 1 / a) < 4 * se


def test_sampled_run_stops_at_a_t_max_between_sample_times():
    run = stochastic.simulate_sampled(lambda t, x: 50 * W, X0, dt=0.1, t_max=0.03, rng=5)
    informed = np.isfinite(run.informed_times)
    assert np.all(run.informed_times[informed] < 0.03)  # nothing after t_max, however fast
    assert run.status == ("complete" if informed.all() else "t_max")
    slow = stochastic.simulate_sampled(lambda t, x: 1e-9 * W, X0, dt=0.1, t_max=0.35, rng=5)
    assert slow.status == "t_max"
    np.testing.assert_allclose(slow.sample_times, [0.0, 0.1, 0.2, 0.3])


def test_sampled_run_times_its_policy_within_the_call():
    import time

    start = time.perf_counter()
    run = stochastic.simulate_sampled(_constant, X0, dt=0.5, t_max=50.0, rng=1)
    elapsed = time.perf_counter() - start
    assert 0.0 <= run.policy_seconds <= elapsed


def test_sampled_run_names_a_bad_state_and_a_bad_policy_result():
    with pytest.raises(InputError, match=r"x0 must be a 1-D 0/1 vector; got shape \(1, 3\)"):
        stochastic.simulate_sampled(_constant, [X0], dt=0.5, t_max=5.0, rng=0)
    with pytest.raises(InputError, match="W returned by policy must be 3 x 3; got 2 x 2"):
        stochastic.simulate_sampled(lambda t, x: np.zeros((2, 2)), X0, dt=0.5, t_max=5.0, rng=0)
    with pytest.raises(InputError, match="W returned by policy must hold non-negative rates"):
        stochastic.simulate_sampled(lambda t, x: -W, X0, dt=0.5, t_max=5.0, rng=0)


def test_sampled_run_never_informs_after_t_max_in_a_late_short_period():
    # t_max = 0.55 with dt = 0.5: the second period is 0.05 long and must not run for 0.5
    for seed in range(20):
        run = stochastic.simulate_sampled(lambda t, x: 3 * W, X0, dt=0.5, t_max=0.55, rng=seed)
        informed = np.isfinite(run.informed_times)
        assert np.all(run.informed_times[informed] < 0.55)


def test_sampled_run_adds_up_the_time_of_every_policy_call():
    import time

    inside = []

    def policy(t, x):
        t0 = time.perf_counter()
        np.linalg.svd(np.random.default_rng(0).random((60, 60)))  # some work inside the call
        inside.append(time.perf_counter() - t0)
        return 0.2 * W

    run = stochastic.simulate_sampled(policy, X0, dt=0.2, t_max=50.0, rng=3)
    assert run.n_decisions == len(inside) >= 3
    assert run.policy_seconds >= sum(inside)  # each call's interval contains the work inside it


def test_first_passage_reads_any_sparse_format_and_checks_its_input():
    import scipy.sparse as sp

    WT = sp.csr_matrix(W.T)
    a = stochastic.first_passage(WT, [0], rng=4)
    b = stochastic.first_passage(sp.csc_matrix(W.T), [0], rng=4)
    np.testing.assert_array_equal(a.times, b.times)
    np.testing.assert_array_equal(a.predecessors, b.predecessors)
    with pytest.raises(InputError, match=r"WT must be a square scipy.sparse matrix .*got csr_matrix of shape \(2, 3\)"):
        stochastic.first_passage(sp.csr_matrix(np.ones((2, 3))), [0], rng=0)
    with pytest.raises(InputError, match=r"got ndarray of shape \(3, 3\)"):
        stochastic.first_passage(W.T.copy(), [0], rng=0)
    with pytest.raises(InputError, match="got list of shape None"):
        stochastic.first_passage(W.T.tolist(), [0], rng=0)
    explicit_zero = sp.csr_matrix(W.T)
    explicit_zero.data[0] = 0.0
    with pytest.raises(InputError, match=r"WT must store only finite rates > 0 .*found values in \[0, "):
        stochastic.first_passage(explicit_zero, [0], rng=0)
    with pytest.raises(InputError, match="sources must hold node indices"):
        stochastic.first_passage(WT, [3], rng=0)
