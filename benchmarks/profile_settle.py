"""Where a settling run's wall time goes: compiles for buffer growth against stepping.

Settles YADE's 2:1 ellipsoids (or spheres) from the lattice of one seed for a fixed number of
steps (../shared/peers/yade, as `bench_yade.py --settle`), point law, float32, two ways:

* ``calls``: `bench_yade`'s loop, one `dem.run` of 250 steps at a time (YADE's rest-check
  interval) with the contacts and broad phase carried over; every call slower than
  ``--slow`` seconds (a compile: the first chunk or a buffer growth) is printed;
* ``one``: a single `dem.run` over all the steps.

granjax prints each reallocation. The sum of the slow calls, less their ~250 steps each, is
the compile time; the rest is stepping (and, in ``calls``, the host work at each call).

    python benchmarks/profile_settle.py [--shape ellipsoid] [--seed 2] [--steps 10000]
"""
import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import bench_yade  # noqa: E402
import yade_scenario as ys  # noqa: E402
from granjax import dem  # noqa: E402

CHUNK = bench_yade.CHUNK


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shape", default="ellipsoid", choices=("sphere", "ellipsoid"))
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--mode", nargs="+", default=["calls", "one"], choices=("calls", "one"))
    ap.add_argument("--slow", type=float, default=3.0,
                    help="a call longer than this (s) is counted as one that compiled")
    a = ap.parse_args()
    if a.steps < CHUNK:
        raise SystemExit(f"--steps must be at least {CHUNK}, got {a.steps}")
    sc = ys.load(bench_yade.state_file(a.shape, 100))
    sc.params["SEED"] = a.seed
    tm = ys.template(sc)
    pr = ys.params(sc, "point")
    x, q, v = ys.lattice(sc)
    kw = dict(until_rest=False, chunk=CHUNK, check_dt=False, verbose=False, check_overlap=False)
    for mode in a.mode:
        st = dem.init_state(x, tm, orientation=q, v=v)
        t0 = time.perf_counter()
        slow, steps = [], 0
        if mode == "calls":
            c, bp = None, None
            while steps < a.steps:
                t = time.perf_counter()
                st, c, info = dem.run(st, tm, pr, contacts=c, broad_phase=bp, n_steps=CHUNK, **kw)
                bp = info.broad_phase
                ys.ke_ratio(sc, np.asarray(st.v), np.asarray(st.w))  # the benchmark's check
                steps += info.steps
                dt = time.perf_counter() - t
                if dt > a.slow:
                    slow.append((steps, dt))
                    print(f"  call ending at step {steps}: {dt:.1f} s", flush=True)
        else:
            st, c, info = dem.run(st, tm, pr, n_steps=a.steps, **kw)
            jax.block_until_ready(st.x)
            steps = info.steps
        wall = time.perf_counter() - t0
        extra = (f"; {len(slow)} slow calls, {sum(d for _, d in slow):.1f} s"
                 if mode == "calls" else "")
        print(f"{mode}: {steps} steps in {wall:.1f} s ({1e3 * wall / steps:.2f} ms/step){extra}",
              flush=True)


if __name__ == "__main__":
    main()
