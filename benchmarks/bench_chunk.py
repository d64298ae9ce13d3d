"""Time per step of the run driver's compiled chunk on YADE's dense rest states.

The program `dem.run` compiles (`granjax.dem.run.run_chunk`: the scanned step with the
in-place list rebuild) is lowered and compiled for ``--steps`` steps (compile time apart),
then called ``--repeat`` times from the same state (median and best ms/step), for the R1
rest states exported by the YADE peer (`benchmarks.yade_scenario.PEER`), float32. The
buffers are those a ``dem.run(n_steps=0)`` sizes.

    python -m benchmarks.bench_chunk                      # spheres and ellipsoids, N = 100
    python -m benchmarks.bench_chunk --quick              # spheres N = 50, point law
    python -m benchmarks.bench_chunk --n 100 400 --laws point master_slave

To time another source tree with the same script (its API must be this one), run from that
tree's root, so that its granjax and benchmarks are the ones imported (the header names the
granjax it imported): ``cd /tmp/other && python -m benchmarks.bench_chunk``.
"""

from __future__ import annotations

import argparse

from benchmarks import common


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[100], help="grain counts (R1 states)")
    ap.add_argument("--shapes", nargs="+", default=["sphere", "ellipsoid"])
    ap.add_argument("--laws", nargs="+", default=["point", "node"],
                    choices=("point", "node", "master_slave"))
    ap.add_argument("--steps", type=int, default=100, help="scanned steps per call")
    ap.add_argument("--repeat", type=int, default=3, help="timed calls (median reported)")
    ap.add_argument("--quick", action="store_true", help="spheres N = 50, point law, 50 steps")
    a = ap.parse_args()
    if a.quick:
        a.n, a.shapes, a.laws, a.steps, a.repeat = [50], ["sphere"], ["point"], 50, 2
    common.set_precision("float32")
    import jax
    from granjax import dem
    from granjax.dem.run import run_chunk
    from benchmarks import yade_scenario as ys

    common.print_header("bench_chunk", peer=ys.PEER, steps=a.steps, repeat=a.repeat)
    for n_grains in a.n:
        for shape in a.shapes:
            sc = ys.load(ys.state_file(shape, n_grains))
            tm = ys.template(sc)
            x, q, v, w = ys.exported_state(sc, "rest")
            for law in a.laws:
                pr = ys.params(sc, law)
                st = dem.init_state(x, tm, orientation=q, v=v, w=w)
                # buffers sized, forces refreshed
                st, c, info = dem.run(st, tm, pr, n_steps=0, rest=None,
                                      checks=dem.Checks(dt=False), verbose=False, chunk=a.steps)
                bp = info.broad_phase
                carry = bp.device_carry()
                args = (st, c, tm, pr, a.steps, carry)
                jax.clear_caches()  # the compile below is fresh, not dem.run's program again
                t, _ = common.timed_jit(run_chunk, args, static=dict(n=a.steps), repeats=a.repeat)
                caps = bp.capacities
                print(f"{shape} N={n_grains} {law}: {1e3 * t.median / a.steps:.3f} ms/step "
                      f"(median of {t.repeats} × {a.steps} steps; best "
                      f"{1e3 * t.best / a.steps:.3f}); compile {t.compile_s:.1f} s; buffers: "
                      f"blocks {caps.blocks}, cover {caps.cover}, nodes {caps.nodes}", flush=True)
                common.emit(dict(bench="bench_chunk", shape=shape, N=n_grains, law=law,
                                 dtype="float32", steps=a.steps, ms_per_step=1e3 * t.median / a.steps,
                                 steps_per_s=a.steps / t.median, capacities=caps.as_dict(),
                                 device=str(jax.devices()[0]), **t.as_dict()))


if __name__ == "__main__":
    main()
