"""Throughput of batched packings (`dem.run_batch`) against the same members run one after
another (`dem.run`), in one process: grain-steps per second, compile and run time apart.

Members: B gases of ``--n`` grains (2D: disks of radius 0.8 m and 1 × 0.6 m ellipses, 32
nodes; 3D: spheres of radius 1 m and 1.1 × 0.8 × 0.7 m ellipsoids, 60 nodes), each its own
seed (`packing.gas_state` of a Table 5.1 pluviation box), falling under gravity for
``--steps`` steps (no rest detection, chunk 200). For each B of ``--batches``:

* separate: every member through `dem.run`, one after another — a cold pass (it compiles
  the programs its buffer sizes need);
* batched: `run_batch` of the B members, a cold pass;
* then ``--repeat`` warm passes of each, alternated; the minimum of each is kept.

compile ≈ cold − warm; the ratio batched / separate is of the warm minima (same process,
same members). ``bytes_per_member``: `BatchInfo.bytes_per_member`. ``--node-skin``: the
batch's node-list margin (the separate runs keep their default).

    python -m benchmarks.bench_batch                       # 2D, B = 1 4 16, N = 200
    python -m benchmarks.bench_batch --dim 3 --batches 1 4
    python -m benchmarks.bench_batch --quick               # a check that it runs
"""

from __future__ import annotations

import argparse
import time

from benchmarks import common


def members(dim: int, n: int, count: int):
    import numpy as np
    import granjax.shape as gs
    from granjax import dem
    from granjax.packing import Pluviation, gas_state
    from granjax.packing.pluviation import make_params

    if dim == 2:
        per = int(np.ceil(np.sqrt(n)))
        setup = Pluviation(box_height=None, box_width=2.5 * per + 2, per_row=per, spacing=2.5)
        tpl = gs.stack([gs.disk(0.8, n_nodes=32), gs.ellipse(1.0, 0.6, n_nodes=32)])
    else:
        per = int(np.ceil(n ** (1 / 3)))
        setup = Pluviation(dim=3, per_row=per, spacing=2.6, box_width=2.6 * per + 2,
                           box_height=None, k_n=1e8, local_damping=0.3)
        tpl = gs.stack([gs.sphere(1.0, n_nodes=60), gs.ellipsoid(1.1, 0.8, 0.7, n_nodes=60)])
    out = []
    for k in range(count):
        counts = [n // 2, n - n // 2]
        x, ori, v, tem, box = gas_state(tpl, counts, setup, seed=k)
        out.append((dem.init_state(x, tpl, orientation=ori, v=v, template=tem), tpl,
                    make_params(tpl, setup, box)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, default=2, choices=(2, 3))
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    ap.add_argument("--repeat", type=int, default=3, help="warm passes of each, alternated")
    ap.add_argument("--node-skin", type=float, default=None,
                    help="run_batch's node_skin, m (default: each member's BroadPhase rule)")
    ap.add_argument("--quick", action="store_true", help="N = 30, B = 1 2, 100 steps, 1 repeat")
    args = ap.parse_args(argv)
    if args.quick:
        args.n, args.batches, args.steps, args.repeat = 30, [1, 2], 100, 1
    common.set_precision(args.dtype)
    common.print_header("bench_batch", dim=args.dim, n=args.n, steps=args.steps,
                        dtype=args.dtype)
    from granjax import dem
    from granjax.dem.batch import run_batch

    skin = 0.2
    for B in args.batches:
        ms = members(args.dim, args.n, B)
        kw = dict(n_steps=args.steps, rest=None, chunk=200, skin=skin)

        def separate():
            for s, t, p in ms:
                dem.run(s, t, p, verbose=False, **kw)

        def batched():
            return run_batch([m[0] for m in ms], [m[1] for m in ms], [m[2] for m in ms],
                             node_skin=args.node_skin, **kw)

        t0 = time.perf_counter(); separate(); sep_cold = time.perf_counter() - t0
        t0 = time.perf_counter(); batched(); bat_cold = time.perf_counter() - t0
        sep_runs, bat_runs = [], []
        for _ in range(args.repeat):  # alternated, the minimum of each kept (a loaded host)
            t0 = time.perf_counter(); separate(); sep_runs.append(time.perf_counter() - t0)
            t0 = time.perf_counter(); _, info = batched(); bat_runs.append(time.perf_counter() - t0)
        sep_warm, bat_warm = min(sep_runs), min(bat_runs)
        work = B * args.n * args.steps
        rec = dict(dim=args.dim, n=args.n, batch=B, steps=args.steps, dtype=args.dtype,
                   node_skin=args.node_skin,
                   separate_cold_s=sep_cold, separate_warm_s=sep_warm,
                   separate_warm_runs_s=sep_runs, batched_warm_runs_s=bat_runs,
                   separate_compile_s=max(sep_cold - sep_warm, 0.0),
                   batched_cold_s=bat_cold, batched_warm_s=bat_warm,
                   batched_compile_s=max(bat_cold - bat_warm, 0.0),
                   separate_grain_steps_per_s=work / sep_warm,
                   batched_grain_steps_per_s=work / bat_warm,
                   batched_over_separate_time=bat_warm / sep_warm,
                   bytes_per_member=info.bytes_per_member, devices=info.devices,
                   capacities=info.capacities.as_dict())
        print(f"B={B:3d}: separate {sep_warm:7.2f} s warm ({sep_cold:7.2f} cold), batched "
              f"{bat_warm:7.2f} s warm ({bat_cold:7.2f} cold); batched/separate "
              f"{bat_warm / sep_warm:.2f}; {work / bat_warm:.3g} grain-steps/s batched, "
              f"{info.bytes_per_member / 2**20:.2f} MiB per member", flush=True)
        common.emit(rec)


if __name__ == "__main__":
    main()
