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


# ------------------------------------------------------------------------------ one number check

from rhcast.comms._validate import check_positive, check_real, unique_times  # noqa: E402
from rhcast.errors import ConfigError  # noqa: E402


@pytest.mark.parametrize("value", [2, 2.5, np.float32(2.5), np.int64(3), np.array(4.0)])
def test_check_positive_accepts_real_scalars(value):
    assert check_positive(value, "rate") == float(value)


@pytest.mark.parametrize(
    "value, kw, message",
    [
        (0.0, {}, r"rate must be a finite number > 0; got 0\.0"),
        (-1, {"allow_zero": True}, r"rate must be a finite number >= 0; got -1"),
        (float("nan"), {}, r"rate must be a finite number > 0; got nan"),
        (float("inf"), {}, r"rate must be a finite number > 0; got inf"),
        ("1", {}, r"rate must be a finite number > 0; got '1' \(a str\)"),
        (True, {}, r"rate must be a finite number > 0; got True \(a bool\)"),
        (None, {}, r"rate must be a finite number > 0; got None \(a NoneType\)"),
        (np.array([1.0]), {}, r"rate must be a finite number > 0; got array\(\[1\.\]\) \(a ndarray\)"),
    ],
)
def test_check_positive_names_the_argument_and_reports_the_value(value, kw, message):
    with pytest.raises(InputError, match=message):
        check_positive(value, "rate", **kw)


def test_check_positive_error_class_and_infinity():
    with pytest.raises(ConfigError, match="dt must be a finite number > 0; got -2"):
        check_positive(-2, "dt", error=ConfigError)
    assert check_positive(float("inf"), "t_max", finite=False) == float("inf")
    with pytest.raises(InputError, match="t_max must be a number > 0; got nan"):
        check_positive(float("nan"), "t_max", finite=False)


def test_check_real_ranges():
    assert check_real(0.5, "p", low=0, high=1, low_open=True, high_open=True) == 0.5
    assert check_real(1.0, "p", low=0, high=1) == 1.0
    with pytest.raises(InputError, match=r"p must be a finite number in \(0, 1\); got 1\.0"):
        check_real(1.0, "p", low=0, high=1, low_open=True, high_open=True)
    with pytest.raises(InputError, match=r"k must be a finite number <= 3; got 4"):
        check_real(4, "k", high=3)


def test_unique_times_scatter_back():
    t = np.array([0.0, 0.0, 0.5, 1.0, 1.0, 1.0])
    u, inv = unique_times(t)
    np.testing.assert_array_equal(u, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(u[inv], t)
