"""Compile time of the programs one `dem.run` builds, per program and per run (seconds, CPU).

A run compiles, per set of buffer capacities, one program: the step chunk
(`granjax.dem.run.run_chunk`, a `lax.scan` of the step with the in-place list rebuild; the
forces before the first step, the rest check's unbalanced-force ratio and the buffer needs
come out of it too). Rows:

* ``chunk``: `run_chunk` lowered and compiled (``--chunk`` steps), trace + lower and XLA
  compile printed apart;
* ``contact_forces``: the public per-contact evaluation, for scale;
* ``run``: the first `dem.run` of 100 steps after `jax.clear_caches()` minus the second,
  identical one: everything a run pays before its first step (tracing, compiling, the
  eager host-side ops), as a user sees it.

Scenario (`benchmarks.scenarios.walled_pile`): a pile in a walled box (2D: 3 × 3 disks of
64 nodes; 3D: 2 × 2 × 2 spheres of 200 nodes), float64. Each program is compiled fresh
(`jax.clear_caches()` before each), so the numbers are XLA compile times, not cache hits.

    python -m benchmarks.bench_compile            # 2D and 3D, 2 repeats each
    python -m benchmarks.bench_compile --quick    # 2D, 1 repeat
    python -m benchmarks.bench_compile --dim 3 --repeat 3

Another source tree with this API: run the same command from that tree's root.
"""

from __future__ import annotations

import argparse
import time

from benchmarks import common


def compile_seconds(fn, *args, **static):
    """(lower_s, compile_s) of ``fn`` at ``args`` after `jax.clear_caches()`."""
    import jax

    jax.clear_caches()
    _, lower_s, compile_s = common.compile_jit(fn, *args, **static)
    return lower_s, compile_s


def run_seconds(dem, s, tmpl, p, chunk):
    """(first − second wall time of the same 100-step `dem.run`, None) after `jax.clear_caches()`."""
    import jax

    jax.clear_caches()
    kw = dict(n_steps=100, rest=None, chunk=chunk, verbose=False)
    t = []
    for _ in range(2):
        t0 = time.perf_counter()
        jax.block_until_ready(dem.run(s, tmpl, p, **kw)[0].x)
        t.append(time.perf_counter() - t0)
    return None, t[0] - t[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=500)
    ap.add_argument("--quick", action="store_true", help="2D only, one repeat")
    a = ap.parse_args()
    if a.quick:
        a.dim, a.repeat = [2], 1
    common.set_precision("float64")
    from granjax import dem
    from granjax.dem.run import run_chunk
    from benchmarks.scenarios import walled_pile

    common.print_header("bench_compile", chunk=a.chunk, repeat=a.repeat)
    for dim in a.dim:
        s, tmpl, p, bp, c = walled_pile(dim)
        progs = {
            "chunk": lambda: compile_seconds(run_chunk, s, c, tmpl, p, a.chunk,
                                             bp.device_carry(), n=a.chunk),
            "contact_forces": lambda: compile_seconds(dem.contact_forces, s, c, tmpl, p),
            "run": lambda: run_seconds(dem, s, tmpl, p, a.chunk),
        }
        for name, f in progs.items():
            samples = [f() for _ in range(a.repeat)]
            comp = [v for _, v in samples]
            low = [v for v, _ in samples if v is not None]
            lower = f", trace+lower min {min(low):.2f} s" if low else ""
            print(f"dim={dim} {name:15s} {min(comp):6.2f} s (min of {a.repeat}: "
                  + ", ".join(f"{v:.2f}" for v in comp) + f"){lower}", flush=True)
            common.emit(dict(bench="bench_compile", dim=dim, program=name, compile_s=comp,
                             lower_s=low or None, compile_min_s=min(comp)))


if __name__ == "__main__":
    main()
