"""Shared test helpers."""

from __future__ import annotations

import numpy as np
import pytest


def random_pattern(rng: np.random.Generator, n: int, p: float) -> np.ndarray:
    """Directed random link pattern: each off-diagonal entry with probability ``p``."""
    A = rng.random((n, n)) < p
    np.fill_diagonal(A, False)
    return A


def random_rates(rng: np.random.Generator, n: int, p: float, scale: float = 2.0) -> np.ndarray:
    """Directed random graph with edge probability ``p`` and uniform(0, scale] rates."""
    return random_pattern(rng, n, p) * rng.uniform(1e-3, scale, size=(n, n))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def kernels_on():
    """The compiled kernels on for the test (also when ``RHCAST_NO_JIT=1`` started the session
    with them off), and the switch put back as it was afterwards (tests flip it to compare the
    kernels with the numpy path)."""
    from rhcast.comms import _jit

    before = _jit._STATE["enabled"]
    _jit.use_jit(True)
    yield
    _jit.use_jit(before)


def on_numpy_path(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` on the numpy path (kernels off), the kernels back on afterwards."""
    from rhcast.comms import _jit

    _jit.use_jit(False)
    try:
        return fn(*args, **kwargs)
    finally:
        _jit.use_jit(True)


def float_bits(a) -> np.ndarray:
    """The float64 bit patterns of ``a`` (compares NaNs and signed zeros exactly)."""
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


def assert_same_bits(a, b) -> None:
    """``a`` and ``b`` have the same shape and the same float64 bits (NaNs, signed zeros)."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    np.testing.assert_array_equal(float_bits(a), float_bits(b))


def run_in_fresh_process(code: str, *, no_jit: str = "") -> list[str]:
    """The words ``code`` prints, run by a new Python process with this process's import path
    (so that it imports the same rhcast) and ``RHCAST_NO_JIT=no_jit``: for state that is per
    process (the kernel loader, numba's cache)."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path), RHCAST_NO_JIT=no_jit)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return out.stdout.split()
