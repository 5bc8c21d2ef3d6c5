"""The expected broadcast-time bound (:func:`rhcast.control.expected_broadcast_time_bound`).

Prompted by mutation testing (docs/testing.md): the tests had only used ``dt = 1``. Checked
here against the published values of docs/controller.md and against the bound summed
directly from its definition, for periods other than 1.
"""

from __future__ import annotations

import math

import pytest

from rhcast.control import expected_broadcast_time_bound
from rhcast.errors import InputError


def _bound_by_summing(N0: int, r: float, dt: float) -> float:
    """``tau_1 + sum_{k >= k_1} dt N0 e^{-r k dt}``, ``k_1`` the first grid index with
    ``N0 e^{-r k dt} <= 1``, the series summed term by term."""
    k1 = 0
    while N0 * math.exp(-r * k1 * dt) > 1.0 + 1e-12:
        k1 += 1
    total, k = 0.0, k1
    while True:
        term = dt * N0 * math.exp(-r * k * dt)
        total += term
        if term < 1e-16:
            break
        k += 1
    return k1 * dt + total


@pytest.mark.parametrize(("N0", "r", "dt", "published"), [(14, 0.22, 1.0, 17.06), (99, 2.8, 0.1, 2.05)])
def test_the_published_bounds(N0, r, dt, published):
    assert expected_broadcast_time_bound(N0, r, dt) == pytest.approx(published, abs=0.005)


@pytest.mark.parametrize(("N0", "r", "dt"), [(14, 0.22, 0.5), (5, 1.3, 0.25), (40, 0.05, 3.0), (1, 0.7, 0.2)])
def test_the_bound_is_its_series_summed(N0, r, dt):
    assert expected_broadcast_time_bound(N0, r, dt) == pytest.approx(_bound_by_summing(N0, r, dt), rel=1e-9)


def test_nobody_to_inform_takes_no_time_and_bad_input_is_named():
    assert expected_broadcast_time_bound(0, 0.5, 1.0) == 0.0
    for n in (-1, 2.5):
        with pytest.raises(InputError, match=rf"^n_uninformed must be a non-negative integer; got {n!r}$"):
            expected_broadcast_time_bound(n, 0.5, 1.0)
    for r, dt in ((0.0, 1.0), (0.5, 0.0), (-1.0, 1.0), (0.5, -2.0)):
        with pytest.raises(InputError, match=rf"^r and dt must be > 0; got r = {r!r}, dt = {dt!r}$"):
            expected_broadcast_time_bound(3, r, dt)
