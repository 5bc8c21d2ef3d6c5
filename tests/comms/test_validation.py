"""Bad input raises a ValueError subclass that names the argument and what is allowed."""

from __future__ import annotations

import numpy as np
import pytest

from rhcast.comms import exact, moment_closure, stochastic
from rhcast.errors import ExactLimitError, InputError, RhcastError

GOOD = np.array([[0.0, 0.0], [1.0, 0.0]])

ENTRY_POINTS = [
    lambda W, x0: exact.marginals(W, x0, [1.0]),
    lambda W, x0: exact.broadcast_cdf(W, x0, [1.0]),
    lambda W, x0: exact.expected_broadcast_time(W, x0),
    lambda W, x0: moment_closure.bounds(W, x0, [1.0]),
    lambda W, x0: stochastic.broadcast_times(W, x0, rng=0),
]


@pytest.mark.parametrize("call", ENTRY_POINTS)
@pytest.mark.parametrize(
    "W, x0, match",
    [
        (np.zeros((2, 3)), [1, 0], "W must be a square"),
        (np.array([[0, -1.0], [1, 0]]), [1, 0], "non-negative"),
        (np.array([[0, np.nan], [1, 0]]), [1, 0], "finite"),
        (GOOD, [0, 0], "x0 must have at least one informed node"),
        (GOOD, [1, 0, 0], "x0 must be a 0/1 vector of length n = 2"),
        (GOOD, [1, 2], "x0 must hold only 0 and 1"),
    ],
)
def test_bad_input(call, W, x0, match):
    with pytest.raises(InputError, match=match) as info:
        call(W, x0)
    assert isinstance(info.value, ValueError) and isinstance(info.value, RhcastError)


def test_exact_limit_suggests_moment_closure():
    n = exact.EXACT_MAX_UNINFORMED + 2
    with pytest.raises(ExactLimitError, match="moment_closure.bounds"):
        exact.marginals(np.ones((n, n)), np.eye(n, dtype=int)[0], [1.0])


@pytest.mark.parametrize("t, match", [([1.0, 0.5], "non-decreasing"), ([-1.0], ">= 0"), ([[1.0]], "1-D"),
                                      ([np.inf], "finite")])
def test_bad_times(t, match):
    with pytest.raises(InputError, match=match):
        exact.marginals(GOOD, [1, 0], t)
    with pytest.raises(InputError, match=match):
        moment_closure.bounds(GOOD, [1, 0], t)


def test_bad_rng_and_sampled_arguments():
    with pytest.raises(InputError, match="rng must be"):
        stochastic.broadcast_times(GOOD, [1, 0], rng="seed")
    with pytest.raises(InputError, match="dt must be"):
        stochastic.simulate_sampled(lambda t, x: GOOD, [1, 0], dt=0.0, t_max=1.0, rng=0)
    with pytest.raises(InputError, match="t_max must be"):
        stochastic.simulate_sampled(lambda t, x: GOOD, [1, 0], dt=1.0, t_max=np.nan, rng=0)
    with pytest.raises(InputError, match="W returned by policy must be 2 x 2"):
        stochastic.simulate_sampled(lambda t, x: np.zeros((3, 3)), [1, 0], dt=1.0, t_max=2.0, rng=0)
