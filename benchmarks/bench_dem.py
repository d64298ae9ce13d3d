"""LS-DEM engine throughput: steps/s, grain·steps/s, node lookups/s, with compile time apart.

Scenario (`benchmarks.scenarios.dense_lattice`): a dense lattice (2D hexagonal disks of 100
nodes, 3D cubic spheres of 402) with every neighbouring pair overlapping by 0.2 % of the
diameter, so every step does contact work; node law, no walls, no gravity, a fixed contact
list (no rebuild inside the timed chunk). The program timed is the run driver's compiled
chunk (`granjax.dem.run.run_chunk`, ``--steps`` scanned steps), lowered and compiled first
(compile time), then called ``--repeat`` times (median and best). "Lookups" are the nodes
that survive the culling and are interpolated in a partner's level set
(``Contacts.needs.nodes``); "node transforms" the 2 × pair slots × nodes per grain that
are tested against a partner's bounds.

Each case runs in its own process (``jax_enable_x64`` is process-wide).

    python -m benchmarks.bench_dem                      # the default set (docs/benchmarks.md)
    python -m benchmarks.bench_dem --quick              # 2D N = 100, 3D N = 27, 20 steps
    python -m benchmarks.bench_dem --dim 2 --n 900 --dtype float64 --steps 200
    python -m benchmarks.bench_dem --scaling            # 2D N = 1e2 … 1e4
"""

from __future__ import annotations

import argparse

from benchmarks import common

DEFAULT_CASES = [(2, 900, "float32"), (2, 900, "float64"), (3, 50, "float32"),
                 (3, 200, "float32"), (3, 400, "float32"), (3, 200, "float64")]
QUICK_CASES = [(2, 100, "float32"), (3, 27, "float32")]


def bench(dim: int, n: int, dtype: str, steps: int, nodes: int | None = None,
          repeat: int = 3) -> dict:
    common.set_precision(dtype)
    import jax
    from granjax import dem
    from granjax.dem.run import run_chunk
    from benchmarks.scenarios import dense_lattice

    s, tmpl, p = dense_lattice(dim, n, nodes)
    r = float(tmpl.radius[0])
    bp = dem.BroadPhase(tmpl, skin=0.2 * r, verbose=False)
    build = common.first_and_runs(lambda: bp.build(s, p), repeats=1)[0]
    c = bp.build(s, p)
    s = jax.jit(dem.refresh_forces)(s, c, tmpl, p)
    compiled, lower_s, compile_s = common.compile_jit(run_chunk, s, c, tmpl, p, steps, n=steps)
    out = jax.block_until_ready(compiled(s, c, tmpl, p, steps))  # the warm-up call, checked
    if int(out.done) != steps or bool(out.contacts.overflow):
        raise RuntimeError(f"the chunk ran {int(out.done)} of {steps} steps "
                           f"(overflow {bool(out.contacts.overflow)}): not a fixed-list run")
    t = common.time_calls(lambda: compiled(s, c, tmpl, p, steps), repeats=repeat)
    t.lower_s, t.compile_s = lower_s, compile_s
    lookups = int(out.contacts.needs.nodes)
    transforms = 2 * c.capacity * tmpl.max_nodes
    sps = steps / t.median
    return {
        "bench": "bench_dem", "device": str(jax.devices()[0]), "dim": dim, "N": n,
        "dtype": dtype, "steps": steps, "nodes_per_grain": int(tmpl.max_nodes),
        "pairs": int(c.needs.pairs), "capacity": c.capacity,
        "capacities": c.capacities.as_dict(), "build_first_s": build.compile_s,
        "build_s": build.median, "lower_s": t.lower_s, "compile_s": t.compile_s,
        "run_s": t.median, "run_best_s": t.best, "run_samples": t.samples,
        "steps_per_s": sps, "steps_per_s_best": steps / t.best, "grain_steps_per_s": sps * n,
        "lookups_per_step": lookups, "lookups_per_s": lookups * sps,
        "node_transforms_per_s": transforms * sps,
    }


def report(r: dict) -> None:
    print(f"{r['dim']}D N={r['N']:5d} {r['dtype']} nodes={r['nodes_per_grain']} pairs={r['pairs']}: "
          f"compile {r['compile_s']:.1f} s, {r['steps_per_s']:.1f} steps/s "
          f"(median of {len(r['run_samples'])}; best {r['steps_per_s_best']:.1f}), "
          f"{r['grain_steps_per_s']:.3g} grain·steps/s, {r['lookups_per_s']:.3g} lookups/s, "
          f"{r['node_transforms_per_s']:.3g} node transforms/s [{r['device']}]", flush=True)
    common.emit(r)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, choices=(2, 3))
    ap.add_argument("--n", type=int)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--steps", type=int, default=100, help="scanned steps per timed call")
    ap.add_argument("--repeat", type=int, default=3, help="timed calls (median reported)")
    ap.add_argument("--nodes", type=int, help="nodes per grain (default 100 in 2D, 402 in 3D)")
    ap.add_argument("--scaling", action="store_true", help="2D N = 100 … 10000")
    ap.add_argument("--quick", action="store_true", help="2D N = 100 and 3D N = 27, 20 steps")
    ap.add_argument("--no-header", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.dim and a.n:  # one case in this process
        r = bench(a.dim, a.n, a.dtype, a.steps, a.nodes, a.repeat)
        if not a.no_header:
            common.print_header("bench_dem")
        report(r)
        return
    if a.quick:
        cases, a.steps, a.repeat = QUICK_CASES, 20, 2
    elif a.scaling:
        cases = [(2, n, a.dtype) for n in (100, 300, 1000, 3000, 10000)]
    else:
        cases = DEFAULT_CASES
    common.print_header("bench_dem", steps=a.steps, repeat=a.repeat)
    for dim, n, dt in cases:
        args = ["--dim", dim, "--n", n, "--dtype", dt, "--steps", a.steps, "--repeat", a.repeat,
                "--no-header"]
        if a.nodes:
            args += ["--nodes", a.nodes]
        common.run_module(__spec__.name, args)


if __name__ == "__main__":
    main()
