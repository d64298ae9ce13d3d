"""Shared test fixtures.

float64 is switched on for the whole test session: accuracy tests compare with
closed forms at tolerances far below float32's 1e-7 relative resolution. Tests
of the float32 default build their arrays with an explicit dtype.
"""

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def key():
    """A reproducible PRNG key (fixed seed, so failures replay exactly)."""
    return jax.random.key(20261214)


@pytest.fixture
def rng():
    """A reproducible numpy generator for host-side random test data."""
    return np.random.default_rng(20261214)
