"""Shared test fixtures.

float64 is switched on for the whole test session: accuracy tests compare with
closed forms at tolerances far below float32's 1e-7 relative resolution. Tests
of the float32 default build their arrays with an explicit dtype.
"""

import gc
import os

import jax
import numpy as np
import pytest

import granjax  # noqa: F401  (XLA's CPU defaults: set before any backend starts, granjax.xla_defaults)

jax.config.update("jax_enable_x64", True)

# A compilation cache on disk, shared by the xdist workers: a program that the other worker
# (or this one, before `jax.clear_caches` below) already compiled is loaded instead of
# compiled again. The key is the program, its compile options and the JAX version, so
# results do not depend on the cache. Programs that compile in under 0.1 s are left out
# (the disk round trip is not worth it); most of the suite's programs are small ones that
# take 0.1–0.7 s each on a 2-core CPU, and with 0.1 instead of 1 s the suite ran in 789
# instead of 885 s (session 19, same code, one run each, cold cache, 1,134 entries, 48 MB).
# A maximum size makes JAX take a file lock (the `filelock` package) around every read and
# write, so a worker never reads an entry the other is still writing.
# GRANJAX_TEST_JAX_CACHE="" switches it off; another path moves it. (Session 10's cache
# segfaulted in a write: that was before the memory-map bound below, probably the same
# limit, and without the lock.)
_CACHE = os.environ.get("GRANJAX_TEST_JAX_CACHE",
                        os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                     ".pytest_cache", "jax"))
# `granjax run` in a child process (tests of the command line, notebooks) uses the same
# folder, or none: never the user's own ~/.cache/granjax (granjax.compile_cache)
os.environ["GRANJAX_COMPILE_CACHE"] = _CACHE or "0"
if _CACHE:
    jax.config.update("jax_compilation_cache_dir", _CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    jax.config.update("jax_compilation_cache_max_size", 4 * 2**30)  # bytes; enables the lock


@pytest.fixture
def key():
    """A reproducible PRNG key (fixed seed, so failures replay exactly)."""
    return jax.random.key(20261214)


@pytest.fixture
def rng():
    """A reproducible numpy generator for host-side random test data."""
    return np.random.default_rng(20261214)


@pytest.fixture(autouse=True)
def _private_job_registry(monkeypatch):
    """Jobs a test registers (toy plug-ins) go into a copy of the registry and leave with the test,
    so that tests listing exactly the built-in jobs see no others."""
    from granjax.jobs import registry

    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))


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


#: Memory maps past which a finished test file's compiled programs are dropped: the largest
#: file (tests/dem/test_periodic.py) adds ~26,000 maps on its own, so a worker stays below
#: 20,000 + 26,000 ≈ 46,000, well under vm.max_map_count (65,530 by default).
MAPS_BEFORE_CLEARING = 20_000


def _memory_maps() -> int | None:
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux: no count, clear after every file
        return None


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs_when_maps_run_high():
    """Drop every compiled program after a test file once the process holds many maps.

    A compiled CPU program holds memory mappings (~20 for a small function, ~1,000 for an
    engine chunk; see `granjax.dem.run.MAX_CACHED_PROGRAMS`), and a pytest worker runs many
    files in one process with the engine's own eviction switched off (above). Kept for the
    whole session, a worker's programs would reach ~88,000 maps (measured, CI's order of
    files) and the worker died mid-test at the kernel's vm.max_map_count (CI, stop 16:
    test_pluviation's checkpoint test). Below the threshold the programs are kept, so files
    still share the small ones (primitives run op by op compile once per shape).
    """
    yield
    maps = _memory_maps()
    if maps is None or maps > MAPS_BEFORE_CLEARING:
        jax.clear_caches()
        gc.collect()
