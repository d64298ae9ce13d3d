"""LS-DEM engine throughput: steps/s, grain·steps/s, node lookups/s (compile time apart).

Scenario: a dense lattice (2D hexagonal disks, 3D cubic spheres) with every
neighbour pair overlapping by 0.2 % of the diameter, so every step does real
contact work; no walls, no gravity, fixed contact list (no rebuild inside the
timed chunk). "Lookups" = nodes that survive the culling and are interpolated
in a partner's level set (``Contacts.n_nodes_needed``).

    python benchmarks/bench_dem.py                      # default set
    python benchmarks/bench_dem.py --dim 2 --n 900 --dtype float64 --steps 200
    python benchmarks/bench_dem.py --scaling            # 2D N = 1e2 … 1e4
"""

from __future__ import annotations

import argparse
import importlib
import time

import numpy as np


def lattice(dim: int, n: int, radius: float, overlap: float = 0.002):
    pitch = 2 * radius * (1 - overlap)
    if dim == 2:
        side = int(np.ceil(np.sqrt(n)))
        ij = np.array([(i, j) for j in range(side) for i in range(side)][:n], dtype=float)
        x = np.stack([(ij[:, 0] + 0.5 * (ij[:, 1] % 2)) * pitch, ij[:, 1] * pitch * np.sqrt(3) / 2], 1)
    else:
        side = int(np.ceil(n ** (1 / 3)))
        ijk = np.array([(i, j, k) for k in range(side) for j in range(side) for i in range(side)][:n],
                       dtype=float)
        x = ijk * pitch
    return x


def bench(dim: int, n: int, dtype: str, steps: int, nodes: int | None = None, repeat: int = 2):
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    import jax.numpy as jnp
    from granjax import dem
    from granjax.shape import disk, sphere

    run_mod = importlib.import_module("granjax.dem.run")
    r = 0.01
    tmpl = disk(r, n_nodes=nodes or 100) if dim == 2 else sphere(r, n_nodes=nodes or 402)
    x = lattice(dim, n, r)
    rng = np.random.default_rng(1)
    ori = rng.uniform(0, 2 * np.pi, n) if dim == 2 else None
    s = dem.init_state(x, tmpl, orientation=ori)
    p = dem.make_params(dim, dt=1e-7, k_n=1e9, mu=0.5, e_n=0.5, e_t=0.5, gravity=np.zeros(dim))
    bp = dem.BroadPhase(tmpl, skin=0.2 * r, verbose=False)
    t0 = time.perf_counter()
    c = bp.build(s, p)
    t_build = time.perf_counter() - t0
    s = jax.jit(dem.refresh_forces)(s, c, tmpl, p)
    f = run_mod._chunk_jit
    t0 = time.perf_counter()
    compiled = f.lower(s, c, tmpl, p, steps, n=steps).compile()
    t_compile = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = compiled(s, c, tmpl, p, steps)
        jax.block_until_ready(out)
        best = min(best, time.perf_counter() - t0)
    s1, c1, done, *_ = out
    assert int(done) == steps and not bool(c1.overflow)
    lookups = int(c1.n_nodes_needed)
    transforms = 2 * c.capacity * tmpl.max_nodes
    sps = steps / best
    return {
        "device": str(jax.devices()[0]), "dim": dim, "N": n, "dtype": dtype,
        "nodes_per_grain": tmpl.max_nodes, "pairs": int(c.n_pairs_needed), "capacity": c.capacity,
        "build_s": t_build, "compile_s": t_compile, "run_s": best, "steps_per_s": sps,
        "grain_steps_per_s": sps * n, "lookups_per_step": lookups,
        "lookups_per_s": lookups * sps, "node_transforms_per_s": transforms * sps,
    }


def _print(r):
    print(f"{r['dim']}D N={r['N']:5d} {r['dtype']} nodes={r['nodes_per_grain']} pairs={r['pairs']}: "
          f"compile {r['compile_s']:.1f} s, {r['steps_per_s']:.1f} steps/s, "
          f"{r['grain_steps_per_s']:.3g} grain·steps/s, {r['lookups_per_s']:.3g} lookups/s, "
          f"{r['node_transforms_per_s']:.3g} node transforms/s [{r['device']}]", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, choices=(2, 3))
    ap.add_argument("--n", type=int)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--scaling", action="store_true", help="2D N = 100 … 10000")
    a = ap.parse_args()
    if a.dim and a.n:
        _print(bench(a.dim, a.n, a.dtype, a.steps))
        return
    import subprocess
    import sys

    # Each configuration in its own process: x64 is a process-wide switch.
    if a.scaling:
        cases = [(2, n, a.dtype) for n in (100, 300, 1000, 3000, 10000)]
    else:
        cases = [(2, 900, "float32"), (2, 900, "float64"), (3, 50, "float32"),
                 (3, 200, "float32"), (3, 400, "float32"), (3, 200, "float64")]
    for dim, n, dt in cases:
        subprocess.run([sys.executable, __file__, "--dim", str(dim), "--n", str(n), "--dtype", dt,
                        "--steps", str(a.steps)], check=True)


if __name__ == "__main__":
    main()
