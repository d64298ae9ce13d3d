"""The narrow phase alone, contact law against contact law, in one process.

On the YADE peer's exported dense rest states (`benchmarks.yade_scenario.state_file`,
``_R1``; N = 400: ``_R1_cont``), float32, one jitted `granjax.dem.narrow.narrow_phase`
per law, timed two ways:

* ``culled``: the node list is culled at every call (``contacts.nodes`` None), as in a
  step where the list is stale (a settling run culls every few steps);
* ``listed``: the list built by `BroadPhase.build` is reused, as in a step at rest.

Each program is lowered and compiled first (compile time printed apart). The laws' samples
are interleaved (law A, law B, law A, ...; `benchmarks.common.interleaved`), ``--repeat``
rounds, and the best of each is printed with its ratio to the first law, so the host's
drift during the command cancels from the ratios.

    python -m benchmarks.bench_narrow                   # ellipsoids + spheres, N = 100 400
    python -m benchmarks.bench_narrow --quick           # spheres N = 50, 3 rounds
    python -m benchmarks.bench_narrow --n 400 --shapes ellipsoid --laws point master_slave node
"""

from __future__ import annotations

import argparse

from benchmarks import common


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[100, 400])
    ap.add_argument("--shapes", nargs="+", default=["ellipsoid", "sphere"])
    ap.add_argument("--laws", nargs="+", default=["point", "master_slave"],
                    choices=("point", "master_slave", "node"))
    ap.add_argument("--repeat", type=int, default=15, help="interleaved rounds")
    ap.add_argument("--quick", action="store_true", help="spheres N = 50, 3 rounds")
    a = ap.parse_args()
    if a.quick:
        a.n, a.shapes, a.repeat = [50], ["sphere"], 3
    common.set_precision("float32")
    import jax
    from granjax import dem
    from granjax.dem.narrow import narrow_phase
    from benchmarks import yade_scenario as ys

    common.print_header("bench_narrow", peer=ys.PEER, repeat=a.repeat)
    jitted = jax.jit(lambda s, cc, tm, pr: narrow_phase(s, cc, tm, pr).f_el)
    for n_grains in a.n:
        for shape in a.shapes:
            sc = ys.load(ys.state_file(shape, n_grains))
            tm = ys.template(sc)
            x, q, v, w = ys.exported_state(sc, "rest")
            st = dem.init_state(x, tm, orientation=q, v=v, w=w)
            calls, info = {}, {}
            for law in a.laws:
                pr = ys.params(sc, law)
                c = dem.BroadPhase(tm, skin=0.2 * sc.r_eq, verbose=False).build(st, pr)
                for how, cc in (("culled", c.replace(nodes=None)), ("listed", c)):
                    compiled, lower_s, compile_s = common.compile_jit(jitted, st, cc, tm, pr)
                    jax.block_until_ready(compiled(st, cc, tm, pr))
                    info[law, how] = (lower_s + compile_s, int(c.nodes.count),
                                      int(c.capacities.nodes))
                    calls[law, how] = (lambda f=compiled, cc=cc, pr=pr: f(st, cc, tm, pr))
            t = common.interleaved(calls, a.repeat)
            for how in ("culled", "listed"):
                base = t[a.laws[0], how].best
                for law in a.laws:
                    comp, count, cap = info[law, how]
                    best = t[law, how].best
                    print(f"{shape} N={n_grains} {how} {law}: {best * 1e3:.3f} ms "
                          f"(x{best / base:.2f} of {a.laws[0]}; compile {comp:.1f} s; "
                          f"{count} nodes listed, buffer {cap}; best of {a.repeat})", flush=True)
                    common.emit(dict(t[law, how].as_dict(), bench="bench_narrow", shape=shape,
                                     N=n_grains, how=how, law=law, compile_s=comp,
                                     nodes_listed=count, node_capacity=cap, ratio=best / base))


if __name__ == "__main__":
    main()
