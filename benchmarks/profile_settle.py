"""Where a settling run's wall time goes: compiles for buffer growth against stepping.

Settles YADE's 2:1 ellipsoids (or spheres) from the lattice of one seed for a fixed number of
steps (the YADE peer's N = 100 scenario, as ``bench_yade --settle``), point law, float32,
two ways:

* ``calls``: `bench_yade`'s loop, one `dem.run` of 250 steps at a time (YADE's rest-check
  interval, `benchmarks.yade_scenario.CHUNK`) with the contacts and broad phase carried
  over; every call slower than ``--slow`` seconds (a compile: the first chunk or a buffer
  growth) is printed;
* ``one``: a single `dem.run` over all the steps.

granjax logs each reallocation (logger ``granjax.dem``). The sum of the slow calls, less
their ~250 steps each, is the compile time; the rest is stepping (and, in ``calls``, the
host work at each call).

    python -m benchmarks.profile_settle [--shape ellipsoid] [--seed 2] [--steps 10000]
    python -m benchmarks.profile_settle --quick      # spheres, 500 steps, calls only
"""
import argparse
import logging
import time

import numpy as np

from benchmarks import common
from benchmarks import yade_scenario as ys
from benchmarks.yade_scenario import CHUNK


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shape", default="ellipsoid", choices=("sphere", "ellipsoid"))
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--mode", nargs="+", default=["calls", "one"], choices=("calls", "one"))
    ap.add_argument("--slow", type=float, default=3.0,
                    help="a call longer than this (s) is counted as one that compiled")
    ap.add_argument("--quick", action="store_true", help="spheres, 500 steps, calls only")
    a = ap.parse_args()
    if a.quick:
        a.shape, a.steps, a.mode = "sphere", 2 * CHUNK, ["calls"]
    if a.steps < CHUNK:
        raise SystemExit(f"--steps must be at least {CHUNK}, got {a.steps}")
    common.set_precision("float32")
    import jax
    from granjax import dem

    logging.basicConfig(level=logging.WARNING, format="  %(name)s: %(message)s")
    common.print_header("profile_settle", shape=a.shape, seed=a.seed, steps=a.steps)
    sc = ys.load(ys.state_file(a.shape, 100))
    sc.params["SEED"] = a.seed
    tm = ys.template(sc)
    pr = ys.params(sc, "point")
    x, q, v = ys.lattice(sc)
    kw = dict(rest=None, chunk=CHUNK, checks=dem.Checks(dt=False, overlap=False), verbose=True)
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
        common.emit(dict(bench="profile_settle", mode=mode, shape=a.shape, seed=a.seed,
                         steps=steps, wall_s=wall, slow_calls=slow))


if __name__ == "__main__":
    main()
