"""A persistent cache of compiled XLA programs, on disk, for granjax's command line.

On a CPU most of a short granjax run is compilation (a run chunk takes seconds to compile:
benchmarks/bench_compile.py), and a study of many runs with the same shapes (grain count,
templates, buffer sizes) compiles the same programs again in every process. JAX can keep
compiled programs on disk (its persistent compilation cache) and load them instead; the key
is the program, its compile options, the devices and the JAX/jaxlib versions, so what a run
computes does not depend on the cache.

``granjax run`` calls `enable_compile_cache` before anything compiles. The folder is
``$GRANJAX_COMPILE_CACHE`` if that is set (``0``, ``off``, ``false``, ``no`` or empty turn the
cache off), else ``$XDG_CACHE_HOME/granjax/jax`` (``~/.cache/granjax/jax``). Programs that
compile in under ``$GRANJAX_COMPILE_CACHE_MIN_S`` seconds (default 0.2) are not stored.
The folder is bounded (2 GiB; JAX drops the least recently used entries past it), and
bounding it also makes JAX lock the folder around each read and write, so runs in parallel
processes can share it. A cache folder already configured in this process (``jax.config``'s
``jax_compilation_cache_dir``, or ``JAX_COMPILATION_CACHE_DIR``) is left as it is.

Library and notebook users can call ``granjax.enable_compile_cache()`` themselves.
"""

from __future__ import annotations

import os
import warnings

ENV = "GRANJAX_COMPILE_CACHE"
MIN_ENV = "GRANJAX_COMPILE_CACHE_MIN_S"
MAX_BYTES = 2 * 2**30
DEFAULT_MIN_S = 0.2
_OFF = ("", "0", "off", "false", "no")


def default_path() -> str | None:
    """The cache folder `enable_compile_cache` uses by default, or None if turned off."""
    value = os.environ.get(ENV)
    if value is not None:
        value = value.strip()
        return None if value.lower() in _OFF else os.path.abspath(os.path.expanduser(value))
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "granjax", "jax")


def _min_compile_s() -> float:
    raw = os.environ.get(MIN_ENV)
    if raw is None or not raw.strip():
        return DEFAULT_MIN_S
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not value >= 0:
        raise ValueError(f"{MIN_ENV} must be a number of seconds >= 0, got {raw!r}")
    return value


def enable_compile_cache(path: str | os.PathLike | None = None) -> str | None:
    """Keep compiled programs in the folder ``path`` (default `default_path`) and load
    them from there in later processes. Returns the folder in use, or None when the cache
    is off or the folder cannot be created (a warning says why; the run goes on without).
    A folder already configured in this process wins and is returned unchanged."""
    import jax

    min_s = _min_compile_s()  # a malformed value is an error even where it goes unused
    current = jax.config.jax_compilation_cache_dir
    if current:
        return str(current)
    folder = default_path() if path is None else os.path.abspath(os.fspath(path))
    if folder is None:
        return None
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as err:
        warnings.warn(f"granjax: no compile cache (cannot create {folder}: {err}); "
                      f"set {ENV} to another folder or to 0", stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_s)
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return folder
