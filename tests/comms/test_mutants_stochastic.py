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
