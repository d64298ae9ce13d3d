"""Timing, machine report and result lines shared by the benchmark scripts.

Timing. `compile_jit` lowers and compiles a `jax.jit` function
(``fn.lower(...).compile()``), so compile time is measured apart from run time;
`time_calls` times calls with `jax.block_until_ready` (warm-up calls not counted) and
returns a `Timing` (samples, median, best); `timed_jit` does both; `first_and_runs` times
code that cannot be lowered (host code, or a function that jits inside): its first call
stands for the compile; `interleaved` times several candidates in alternating rounds, so a
change in a shared host's load hits all of them alike.

Machine. `machine_report` (CPU model, cores, load average, Python, jax / jaxlib, backend and
devices, ``XLA_FLAGS``, float precision, which granjax was imported and its commit);
`print_header` prints it as ``#`` lines and one ``MACHINE_JSON`` line.

Results. `emit` prints one ``RESULT_JSON {...}`` line per measurement (what
``benchmarks/compare_trees.py`` parses); `run_module` runs ``python -m benchmarks.X`` in a
sub-process (float32 and float64 cannot share a JAX process: ``jax_enable_x64`` is
process-wide).

granjax is imported first: its import sets XLA's CPU flags, which must happen before JAX
starts a backend (`granjax.xla_defaults`).
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import granjax  # noqa: F401  (before any JAX backend starts: granjax.xla_defaults)
import jax


# ------------------------------------------------------------------ precision
def set_precision(dtype: str) -> str:
    """Turn 64-bit types on for ``"float64"``, off for ``"float32"`` (before any array is made)."""
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    jax.config.update("jax_enable_x64", dtype == "float64")
    return dtype


# ------------------------------------------------------------------ timing
@dataclass
class Timing:
    """Wall-clock samples of repeated calls, s; ``compile_s`` (and ``lower_s``) apart."""

    samples: list = field(default_factory=list)
    compile_s: float | None = None
    """XLA compile (``Lowered.compile``), or the first call where nothing could be lowered."""
    lower_s: float | None = None
    """trace and lower (``jit(...).lower``)."""

    @property
    def median(self) -> float:
        return float(statistics.median(self.samples)) if self.samples else float("nan")

    @property
    def best(self) -> float:
        return float(min(self.samples)) if self.samples else float("nan")

    @property
    def repeats(self) -> int:
        return len(self.samples)

    def as_dict(self) -> dict:
        return dict(asdict(self), median=self.median, best=self.best)

    def __str__(self) -> str:
        parts = []
        if self.lower_s is not None:
            parts.append(f"lower {self.lower_s:.2f} s")
        if self.compile_s is not None:
            parts.append(f"compile {self.compile_s:.2f} s")
        parts.append(f"run median {fmt_seconds(self.median)} (best {fmt_seconds(self.best)}, "
                     f"{self.repeats} calls)")
        return ", ".join(parts)


def fmt_seconds(s: float) -> str:
    """``1.23 s``, ``12.3 ms`` or ``123 us``."""
    if s != s:  # nan
        return "nan"
    if s >= 1:
        return f"{s:.2f} s"
    if s >= 1e-3:
        return f"{1e3 * s:.3g} ms"
    return f"{1e6 * s:.3g} us"


def compile_jit(fn, *args, **static):
    """(compiled, lower_s, compile_s) of the `jax.jit` function ``fn`` at ``args`` (static
    arguments by keyword). Call the result without the static arguments."""
    t0 = time.perf_counter()
    lowered = fn.lower(*args, **static)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    return compiled, t1 - t0, t2 - t1


def time_calls(call: Callable[[], object], repeats: int = 3, warmup: int = 0) -> Timing:
    """Wall time of ``repeats`` calls of ``call()`` (each waited for with
    `jax.block_until_ready`) after ``warmup`` uncounted ones."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    for _ in range(warmup):
        jax.block_until_ready(call())
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(call())
        samples.append(time.perf_counter() - t0)
    return Timing(samples=samples)


def timed_jit(fn, args: tuple, static: dict | None = None, repeats: int = 3,
              warmup: int = 1):
    """(Timing, compiled): ``fn`` lowered and compiled at ``args`` (compile time apart), then
    ``repeats`` timed calls after ``warmup`` uncounted ones."""
    compiled, lower_s, compile_s = compile_jit(fn, *args, **(static or {}))
    t = time_calls(lambda: compiled(*args), repeats=repeats, warmup=warmup)
    t.lower_s, t.compile_s = lower_s, compile_s
    return t, compiled


def first_and_runs(call: Callable[[], object], repeats: int = 3):
    """(Timing, first result) for code that cannot be lowered: the first call (tracing,
    compiling, caches warming) is ``compile_s``, then ``repeats`` timed calls."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(call())
    first = time.perf_counter() - t0
    t = time_calls(call, repeats=repeats)
    t.compile_s = first
    return t, out


def interleaved(calls: dict, repeats: int = 15) -> dict:
    """{name: Timing} of the ``calls`` ({name: zero-argument callable}), timed in ``repeats``
    rounds of one call each, in order (the candidates see the same host load)."""
    samples = {k: [] for k in calls}
    for _ in range(repeats):
        for k, call in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(call())
            samples[k].append(time.perf_counter() - t0)
    return {k: Timing(samples=v) for k, v in samples.items()}


# ------------------------------------------------------------------ machine report
def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else `platform.processor`."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def git_commit(path: str) -> str | None:
    """Short commit of the git tree holding ``path`` (``+dirty`` with uncommitted changes)."""
    try:
        d = os.path.dirname(os.path.abspath(path))
        head = subprocess.run(["git", "-C", d, "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=10)
        if head.returncode:
            return None
        dirty = subprocess.run(["git", "-C", d, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def machine_report() -> dict:
    """What a measurement ran on: host, CPU, cores, load, versions, backend, devices,
    ``XLA_FLAGS``, precision, granjax's path and commit."""
    import jaxlib

    devices = jax.devices()
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        affinity = os.cpu_count()
    x64 = bool(jax.config.jax_enable_x64)
    return {
        "host": platform.node(),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": affinity,
        "load_average": [round(v, 2) for v in os.getloadavg()],
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "backend": jax.default_backend(),
        "devices": [f"{d.platform}:{d.device_kind}" for d in devices],
        "n_devices": len(devices),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "granjax_xla_cpu_defaults": getattr(granjax, "XLA_CPU_DEFAULTS", None),
        "x64": x64,
        "float": "float64" if x64 else "float32",
        "granjax": os.path.dirname(os.path.abspath(granjax.__file__)),
        "granjax_commit": git_commit(granjax.__file__),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


def print_header(title: str, **extra) -> dict:
    """Print the machine report (``#`` lines and one ``MACHINE_JSON`` line); returns it."""
    r = machine_report()
    r.update(extra)
    print(f"# {title}", flush=True)
    print(f"# {r['host']}: {r['cpu']}, {r['cores']} cores ({r['cores_usable']} usable), "
          f"load {' '.join(str(v) for v in r['load_average'])}", flush=True)
    print(f"# jax {r['jax']}, jaxlib {r['jaxlib']}, backend {r['backend']} "
          f"({', '.join(r['devices'])}), {r['float']}; XLA_FLAGS={r['xla_flags']!r}", flush=True)
    print(f"# granjax {r['granjax']} ({r['granjax_commit']})", flush=True)
    for k, v in extra.items():
        print(f"# {k}: {v}", flush=True)
    print("MACHINE_JSON " + json.dumps(r), flush=True)
    return r


# ------------------------------------------------------------------ results, sub-processes
def emit(record: dict, tag: str = "RESULT_JSON") -> None:
    """Print one ``TAG {json}`` line (values that JSON cannot hold become strings)."""
    print(f"{tag} " + json.dumps(record, default=str), flush=True)


def parse_lines(text: str, tag: str = "RESULT_JSON") -> list:
    """The records of the ``TAG {json}`` lines in ``text``."""
    out = []
    for line in text.splitlines():
        if line.startswith(tag + " "):
            out.append(json.loads(line.split(" ", 1)[1]))
    return out


def run_module(module: str, args, *, env: dict | None = None, cwd: str | None = None,
               check: bool = True) -> subprocess.CompletedProcess:
    """``python -m module args`` with this interpreter (output passed through)."""
    cmd = [sys.executable, "-m", module, *[str(a) for a in args]]
    return subprocess.run(cmd, env=None if env is None else {**os.environ, **env}, cwd=cwd,
                          check=check)
