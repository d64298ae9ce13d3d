"""Compile time of the programs one `dem.run` builds, per program and per run (seconds, CPU).

A run compiles, per set of buffer capacities, one program: the step chunk (`lax.scan` of
`step` with the in-place list rebuild; the forces before the first step, the rest check's
unbalanced-force ratio and the buffer needs come out of it too). Before session 12 it also
compiled the evaluation `_evaluate`; that row is printed when the imported granjax has it
(an A/B against an older tree: ``PYTHONPATH`` does not override an editable install, so
pass ``--tree DIR`` to import granjax from DIR). ``contact_forces`` is the public
per-contact evaluation, for scale. "run" is the first `dem.run` of 100 steps in a fresh
process state minus the second, identical one: everything a run pays before its first step
(tracing, compiling, the eager host-side ops), as a user sees it.
Scenario: a settled-looking pile in a walled box (2D: 3 × 3 disks of 64 nodes; 3D: 2 × 2 × 2
spheres of 200 nodes), float64. Each program is lowered and compiled fresh in this process
(`jax.clear_caches()` before each), so the numbers are XLA compile times, not cache hits.

    python benchmarks/bench_compile.py            # 2D and 3D, 2 repeats each
    python benchmarks/bench_compile.py --dim 3 --repeat 3
"""

from __future__ import annotations

import argparse
import importlib
import time

import numpy as np


def scenario(dim: int):
    from granjax import dem
    from granjax.dem import walls
    from granjax.shape import disk, sphere

    r = 0.01
    if dim == 2:
        tmpl = disk(r, n_nodes=64)
        x = [[(i - 1) * 2.3 * r, 1.1 * r + j * 2.3 * r] for j in range(3) for i in range(3)]
        box = walls.box([-3.6 * r, 0.0], [3.6 * r, 20 * r])
    else:
        tmpl = sphere(r, n_nodes=200)
        x = [[(i - 0.5) * 2.3 * r, (j - 0.5) * 2.3 * r, 1.1 * r + k * 2.3 * r]
             for k in range(2) for j in range(2) for i in range(2)]
        box = walls.box([-3.6 * r] * 2 + [0.0], [3.6 * r] * 2 + [20 * r])
    s = dem.init_state(np.array(x), tmpl)
    p = dem.make_params(dim, dt=5e-5 if dim == 2 else 2e-5, k_n=1e8, mu=0.5, e_n=0.4, e_t=0.5,
                        local_damping=0.3, walls=box)
    bp = dem.BroadPhase(tmpl, skin=0.2 * r, verbose=False)
    return s, tmpl, p, bp, bp.build(s, p)


def compile_seconds(fn, *args, **static):
    import jax

    jax.clear_caches()
    t0 = time.perf_counter()
    fn.lower(*args, **static).compile()
    return time.perf_counter() - t0


def run_seconds(dem, s, tmpl, p, chunk):
    """First minus second wall time of the same 100-step `dem.run` after `jax.clear_caches()`."""
    import jax

    jax.clear_caches()
    kw = dict(n_steps=100, until_rest=False, chunk=chunk, verbose=False)
    t = []
    for _ in range(2):
        t0 = time.perf_counter()
        jax.block_until_ready(dem.run(s, tmpl, p, **kw)[0].x)
        t.append(time.perf_counter() - t0)
    return t[0] - t[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=500)
    ap.add_argument("--tree", default=None, help="import granjax from this source tree")
    a = ap.parse_args()
    if a.tree:
        import sys

        sys.path.insert(0, a.tree)
    import jax

    jax.config.update("jax_enable_x64", True)
    from granjax import dem

    run_mod = importlib.import_module("granjax.dem.run")
    for dim in a.dim:
        s, tmpl, p, bp, c = scenario(dim)
        progs = {
            "chunk": lambda: compile_seconds(run_mod._chunk_jit, s, c, tmpl, p, a.chunk,
                                             bp.device_carry(), n=a.chunk),
            "contact_forces": lambda: compile_seconds(dem.contact_forces, s, c, tmpl, p),
            "run": lambda: run_seconds(dem, s, tmpl, p, a.chunk),
        }
        if hasattr(run_mod, "_evaluate_jit"):
            progs["evaluate"] = lambda: compile_seconds(run_mod._evaluate_jit, s, c, tmpl, p)
        for name, f in progs.items():
            t = [f() for _ in range(a.repeat)]
            print(f"dim={dim} {name:15s} {min(t):6.2f} s (min of {a.repeat}: "
                  + ", ".join(f"{v:.2f}" for v in t) + ")", flush=True)


if __name__ == "__main__":
    main()
