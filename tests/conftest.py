"""Shared test fixtures.

float64 is switched on for the whole test session: accuracy tests compare with
closed forms at tolerances far below float32's 1e-7 relative resolution. Tests
of the float32 default build their arrays with an explicit dtype.
"""

import gc

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

# No persistent compilation cache: JAX 0.10's CPU executable serialisation segfaulted in a
# cache write (tests/packing, a 3D pluviation chunk) when the workers shared one (session 10).


@pytest.fixture
def key():
    """A reproducible PRNG key (fixed seed, so failures replay exactly)."""
    return jax.random.key(20261214)


@pytest.fixture
def rng():
    """A reproducible numpy generator for host-side random test data."""
    return np.random.default_rng(20261214)


@pytest.fixture(autouse=True)
def _keep_compiled_programs(monkeypatch):
    """No eviction of compiled engine programs inside tests.

    `granjax.dem.run` clears its compile caches past MAX_CACHED_PROGRAMS entries (a guard
    against the kernel's memory-map limit in long runs). A test worker process compiles many
    shapes across tests, so an eviction could hit any test that counts traces ("same shapes:
    nothing recompiled"). The guard itself is tested with an explicit bound in
    tests/dem/test_run.py.
    """
    import importlib

    run_mod = importlib.import_module("granjax.dem.run")  # granjax.dem.run is also a function
    monkeypatch.setattr(run_mod, "MAX_CACHED_PROGRAMS", 10**9)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs_after_each_file():
    """Drop every compiled program when a test file is done.

    A compiled CPU program holds memory mappings (~20 for a small function, ~1,000 for an
    engine chunk; see `granjax.dem.run.MAX_CACHED_PROGRAMS`), and a pytest worker runs many
    files in one process with the engine's own eviction switched off (above). Kept for the
    whole session, the mappings of a worker's few hundred programs reached the kernel's
    vm.max_map_count (65,530) and the worker died mid-test (CI, stop 16:
    test_pluviation's checkpoint test, late in its worker's run). With --dist loadfile a file
    never shares compiled programs with another file anyway.
    """
    yield
    jax.clear_caches()
    gc.collect()
