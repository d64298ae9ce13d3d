"""Benchmark: the 2D GA cloner of §5.1 (granjax.cloning) at thesis settings.

Prints the device, then

1. the population cost (eq. 5.4: 8 control points → 500 spline samples →
   R, C, A, sharp-corner / self-intersection / bottleneck penalties) for the
   two call sizes the GA uses (64 and 128 individuals): compile time (first
   call) and steady-state run time, as population evaluations per second;
2. single clones (`clone_2d`) of targets spread over the sweep grid:
   median and 90th-percentile wall time per clone, generations used;
3. a stream of lockstep GAs (`clone_stream`, at most ``--pool`` at a time,
   refilled as GAs finish — what `clone_library` and the sweep use) over
   targets spread over the grid: wall time per clone, evaluations per second;
4. ``--library N``: the library builder (`clone_library`) on N targets of
   the sweep grid (one of every ``324 // N``-th point, the sweep's order),
   first in one process, then with ``--workers`` spawned processes, in the
   same command: wall time each (worker start-up and compile included),
   clones per hour and the speed-up; the two libraries must be equal.

Compile time is excluded from 2 and 3 (the cost function is compiled for
both call sizes first). float32, as in production (no x64).

    python -m benchmarks.bench_cloning [--single 4] [--batch 32] [--max-generations 500]
    python -m benchmarks.bench_cloning --quick      # 1 single clone, 4 streamed, 30 generations
    python -m benchmarks.bench_cloning --library 32 --workers 2
"""

from __future__ import annotations

import argparse
import time

import jax.numpy as jnp
import numpy as np

from benchmarks import common
from granjax.cloning import GAParams, clone_2d, clone_library, clone_stream
from granjax.cloning.cost import population_cost_fn
from granjax.cloning.ga2d import CALL_SIZES, initial_control_points, polar_to_xy


def grid_targets(n: int, seed: int = 0) -> list[tuple[float, float, float]]:
    """n targets drawn from the sweep grid of §5.1 (R 0.2–1, C 0.7–1, A 0.2–1, step 0.1)."""
    rng = np.random.default_rng(seed)
    R = rng.integers(2, 11, n) / 10
    C = rng.integers(7, 11, n) / 10
    A = rng.integers(2, 11, n) / 10
    return [(float(r), float(c), float(a)) for r, c, a in zip(R, C, A)]


def bench_cost(repeats: int):
    fn = population_cost_fn(GAParams())
    rng = np.random.default_rng(1)
    base = initial_control_points(0.6, 8, 300.0)
    rows = []
    for size in CALL_SIZES:
        pol = base[None] + np.stack([rng.normal(0, 1, (size, 8)), rng.normal(0, 0.05, (size, 8))], -1)
        xy = jnp.asarray(polar_to_xy(pol), jnp.float32)
        tgt = jnp.asarray(np.tile([0.5, 0.9, 0.6], (size, 1)), jnp.float32)
        t = common.first_and_runs(lambda: fn(xy, tgt), repeats=repeats)[0]
        rows.append((size, t))
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--single", type=int, default=4, help="single clones to time")
    parser.add_argument("--batch", type=int, default=32, help="targets of the lockstep stream (0: skip)")
    parser.add_argument("--pool", type=int, default=64, help="GAs in lockstep at a time")
    parser.add_argument("--max-generations", type=int, default=500)
    parser.add_argument("--library", type=int, default=0,
                        help="targets for the one-process vs multi-process library builder (0: skip)")
    parser.add_argument("--workers", type=int, default=2, help="processes of the library builder")
    parser.add_argument("--quick", action="store_true",
                        help="3 repeats, 1 single clone, 4 streamed targets, 30 generations")
    args = parser.parse_args()
    if args.quick:  # the options left at their defaults
        for k, v in dict(repeats=3, single=1, batch=4, max_generations=30).items():
            if getattr(args, k) == parser.get_default(k):
                setattr(args, k, v)
    common.set_precision("float32")
    common.print_header("bench_cloning", max_generations=args.max_generations, pool=args.pool)
    print("\n1. population cost (eq 5.4), one jitted call")
    print(f"{'P':>5} {'first call s':>12} {'median ms':>10} {'min ms':>8} {'evals/s':>9}")
    for size, t in bench_cost(args.repeats):
        print(f"{size:>5} {t.compile_s:>12.2f} {t.median * 1e3:>10.1f} {t.best * 1e3:>8.1f} "
              f"{size / t.median:>9.0f}", flush=True)
        common.emit(dict(bench="bench_cloning", part="cost", population=size,
                         evals_per_s=size / t.median, **t.as_dict()))

    kw = dict(max_generations=args.max_generations)
    if args.single:
        print(f"\n2. single clones (clone_2d, population 50, <= {args.max_generations} generations)")
        walls, gens, ok = [], [], []
        for k, tgt in enumerate(grid_targets(args.single, seed=2)):
            t0 = time.perf_counter()
            res = clone_2d(tgt, key=k, **kw)
            walls.append(time.perf_counter() - t0)
            gens.append(res.generations)
            ok.append(res.success)
            print(f"   target {tgt}: {walls[-1]:7.2f} s, {res.generations:3d} generations, "
                  f"success {res.success}, {res.evaluations / walls[-1]:6.0f} evals/s "
                  f"({res.evaluations} individuals evaluated)")
        w = np.asarray(walls)
        print(f"   per clone: median {np.median(w):.2f} s, p90 {np.percentile(w, 90):.2f} s; "
              f"per generation: {1e3 * w.sum() / (np.sum(gens) + len(gens)):.1f} ms; "
              f"{sum(ok)}/{len(ok)} succeeded")
        common.emit(dict(bench="bench_cloning", part="single", samples=walls,
                         generations=[int(g) for g in gens], succeeded=int(sum(ok))))
    if args.batch:
        targets = grid_targets(args.batch, seed=3)
        print(f"\n3. lockstep stream (clone_stream, {args.batch} targets over the grid, "
              f"pool {args.pool})")
        out = {}
        t0 = time.perf_counter()
        clone_stream(targets, seeds=list(range(args.batch)), pool=args.pool,
                     on_result=lambda k, r: out.__setitem__(k, r), **kw)
        wall = time.perf_counter() - t0
        res = [out[k] for k in range(args.batch)]
        g = np.asarray([r.generations for r in res])
        evals = sum(r.evaluations for r in res)
        print(f"   wall {wall:.1f} s = {wall / args.batch:.2f} s per clone; generations: median "
              f"{np.median(g):.0f}, max {g.max()}; {sum(r.success for r in res)}/{args.batch} succeeded; "
              f"{evals / wall:.0f} evals/s")
        print(f"   3,240 clones (the thesis sweep) at this rate: ~{3240 * wall / args.batch / 3600:.1f} h "
              "(depends on the share of unreachable targets, which run all generations)")
        common.emit(dict(bench="bench_cloning", part="stream", targets=args.batch, wall_s=wall,
                         evals_per_s=evals / wall, succeeded=int(sum(r.success for r in res))))
    if args.library:
        bench_library(args.library, args.workers, args.pool, kw)


def bench_library(n: int, workers: int, pool: int, kw: dict):
    from granjax.jobs.rca_sweep import RCASweepConfig, sweep_targets

    _, grid, _ = sweep_targets(RCASweepConfig(realisations=1))
    step = max(1, len(grid) // n)
    targets = [tuple(map(float, t)) for t in grid[::step][:n]]
    print(f"\n4. library builder (clone_library, {len(targets)} sweep targets, every {step}th "
          f"point, pool {pool} per process)")
    libs, walls = [], []
    for w in (1, workers):
        t0 = time.perf_counter()
        libs.append(clone_library(targets, key=0, ga_params=kw, batch_size=pool, workers=w))
        walls.append(time.perf_counter() - t0)
        lib = libs[-1]
        print(f"   workers {w}: wall {walls[-1]:.1f} s = {walls[-1] / len(targets):.2f} s per clone, "
              f"{3600 * len(targets) / walls[-1]:.0f} clones/h; {int(lib.success.sum())}/{len(lib)} "
              f"succeeded; 3,240 clones at this rate ~{3240 * walls[-1] / len(targets) / 3600:.2f} h")
    same = all(np.array_equal(libs[0].control_points, lb.control_points) for lb in libs[1:])
    print(f"   speed-up with {workers} workers: {walls[0] / walls[1]:.2f}x; libraries equal: {same}")
    common.emit(dict(bench="bench_cloning", part="library", targets=len(targets),
                     workers=[1, workers], wall_s=walls, equal=bool(same)))


if __name__ == "__main__":
    main()
