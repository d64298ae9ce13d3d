"""granjax's one default for XLA's CPU compiler: the classic fusion emitters.

XLA's CPU backend emits each fusion through its MLIR "fusion emitters" by default. For
granjax's programs the classic (elemental IR) emitters compile the run chunk in about 0.7×
the time, and the compiled steps run as fast (benchmarks/bench_compile.py,
benchmarks/bench_chunk.py; docs/benchmarks.md). Compile time is most of what a short run, a
test or a notebook cell pays on a CPU, so `import granjax` adds
``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS`` when all of these hold:

* ``GRANJAX_XLA_CPU_DEFAULTS`` is not ``0`` / ``false`` / ``no`` / ``off`` (the opt-out);
* ``XLA_FLAGS`` does not already name ``xla_cpu_use_fusion_emitters`` (the user's choice
  wins);
* the installed jaxlib knows the flag (its libraries hold the flag's name): XLA aborts the
  process on an unknown flag, so a jaxlib that dropped it must not be given it;
* JAX has not started a backend yet (XLA reads ``XLA_FLAGS`` once, when the first backend
  starts; later the variable would only reach subprocesses, so it is left alone).

The flag only changes how the CPU backend generates code; GPU and TPU programs are not
affected, and results are the same up to floating-point rounding (fused expressions may be
evaluated in a different order). `XLA_CPU_DEFAULTS` says what the import did.
"""

from __future__ import annotations

import glob
import importlib.util
import mmap
import os
import sys

FLAG = "--xla_cpu_use_fusion_emitters=false"
OPT_OUT = "GRANJAX_XLA_CPU_DEFAULTS"

#: What `apply_cpu_defaults` did at import: "set", or why not.
XLA_CPU_DEFAULTS = "not applied"


def _jaxlib_knows(name: bytes) -> bool:
    """Whether one of the installed jaxlib's shared libraries holds ``name`` (an XLA flag is
    registered under its name, so a jaxlib without the string does not know the flag).
    Scans the files without importing jaxlib (cheap next to any compile)."""
    spec = importlib.util.find_spec("jaxlib")
    if spec is None or spec.origin is None:
        return False
    root = os.path.dirname(spec.origin)
    for path in sorted(glob.glob(os.path.join(root, "**", "*.so"), recursive=True)):
        try:
            with open(path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as m:
                if m.find(name) >= 0:
                    return True
        except (OSError, ValueError):  # empty or unreadable file
            continue
    return False


def _backend_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - a JAX without the module: assume started
        return True
    return bool(getattr(xla_bridge, "_backends", {1: None}))


def apply_cpu_defaults(environ=None) -> str:
    """Add `FLAG` to ``XLA_FLAGS`` in ``environ`` (default ``os.environ``) under the
    conditions of the module docstring; returns "set" or the reason it was not."""
    env = os.environ if environ is None else environ
    if env.get(OPT_OUT, "").strip().lower() in ("0", "false", "no", "off"):
        return f"off ({OPT_OUT}={env[OPT_OUT]})"
    flags = env.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return "left to XLA_FLAGS (it names xla_cpu_use_fusion_emitters)"
    if _backend_started():
        return "not set: a JAX backend had already started"
    # NUL-delimited: the flag's C string literal, not a longer name that contains it
    if not _jaxlib_knows(b"\0" + FLAG[2:].split("=")[0].encode() + b"\0"):
        return "not set: the installed jaxlib does not know the flag"
    env["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return "set"
