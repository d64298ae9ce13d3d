"""The narrow phase alone, contact law against contact law, in one process.

On YADE's exported dense rest states (../shared/peers/yade/states, ``_R1``; N = 400:
``_R1_cont``), float32, one jitted `contact.narrow_phase` per law, timed two ways:

* ``culled``: the node list is culled at every call (``contacts.nodes`` None), as in a
  step where the list is stale (a settling run culls every few steps);
* ``listed``: the list built by `BroadPhase.build` is reused, as in a step at rest.

The laws' samples are interleaved (law A, law B, law A, ...), ``REPEAT`` rounds, and the
best of each is printed with its ratio to the first law, so the host's drift during the
command cancels from the ratios. Compile time is printed separately.

    python benchmarks/bench_narrow.py                          # ellipsoid + sphere, N = 100 400
    NS=400 SHAPES=ellipsoid LAWS="point master_slave node" python benchmarks/bench_narrow.py
"""
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402

import bench_yade  # noqa: E402
import yade_scenario as ys  # noqa: E402
from granjax import dem  # noqa: E402
from granjax.dem import contact  # noqa: E402


def main():
    repeat = int(os.environ.get("REPEAT", "15"))
    laws = os.environ.get("LAWS", "point master_slave").split()
    for n_grains in (int(v) for v in os.environ.get("NS", "100 400").split()):
        for shape in os.environ.get("SHAPES", "ellipsoid sphere").split():
            sc = ys.load(bench_yade.state_file(shape, n_grains))
            tm = ys.template(sc)
            x, q, v, w = ys.exported_state(sc, "rest")
            st = dem.init_state(x, tm, orientation=q, v=v, w=w)
            fns, info = {}, {}
            for law in laws:
                pr = ys.params(sc, law)
                c = dem.BroadPhase(tm, skin=0.2 * sc.r_eq, verbose=False).build(st, pr)
                nphase = jax.jit(lambda s, cc, pr=pr: contact.narrow_phase(s, cc, tm, pr).f_el)
                for how, cc in (("culled", c.replace(nodes=None)), ("listed", c)):
                    t = time.perf_counter()
                    jax.block_until_ready(nphase(st, cc))
                    info[law, how] = (time.perf_counter() - t, int(c.nodes.count),
                                      int(c.node_capacity))
                    fns[law, how] = (nphase, cc)
            best = {k: float("inf") for k in fns}
            for _ in range(repeat):
                for k, (fn, cc) in fns.items():
                    t = time.perf_counter()
                    jax.block_until_ready(fn(st, cc))
                    best[k] = min(best[k], time.perf_counter() - t)
            for how in ("culled", "listed"):
                base = best[laws[0], how]
                for law in laws:
                    comp, count, cap = info[law, how]
                    print(f"{shape} N={n_grains} {how} {law}: {best[law, how] * 1e3:.3f} ms "
                          f"(x{best[law, how] / base:.2f} of {laws[0]}; compile+first "
                          f"{comp:.1f} s; {count} nodes listed, buffer {cap}; best of "
                          f"{repeat})", flush=True)


if __name__ == "__main__":
    main()
