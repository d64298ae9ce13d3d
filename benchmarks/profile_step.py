"""Where one LS-DEM step spends its time: per-fusion CPU time from a `jax.profiler` trace.

Traces ``--calls`` calls of the jit-compiled `granjax.dem.step` on one of YADE's exported
rest states (`benchmarks.yade_scenario.state_file`, as `bench_yade`), reads the trace back
with `jax.profiler.ProfileData` and prints the events (XLA fusions, scatters, thunks) with
the largest total duration per call. Each XLA worker thread has its own line, so a fusion
split over several cores is listed once per thread. The output is a guide to where the time
goes. It is not a benchmark: tracing adds overhead, and the step times are `bench_yade`'s.

    python -m benchmarks.profile_step --shape ellipsoid --law point
    python -m benchmarks.profile_step --quick           # spheres N = 50, 5 calls
    python -m benchmarks.profile_step --shape sphere --law node --top 40 --hlo step.hlo
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import re
import tempfile

from benchmarks import common


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shape", default="ellipsoid", choices=("sphere", "ellipsoid"))
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--law", default="point", choices=("point", "node"))
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--hlo", help="also write the compiled HLO text here (fusion bodies)")
    ap.add_argument("--by-rows", action="store_true",
                    help="also total the XLA events by the leading dimension of their output "
                         "(node buffer, wall candidates, pairs, grains)")
    ap.add_argument("--quick", action="store_true", help="spheres N = 50, 5 calls")
    a = ap.parse_args()
    if a.quick:
        a.shape, a.n, a.calls = "sphere", 50, 5
    common.set_precision("float32")
    import jax
    from jax.profiler import ProfileData

    from benchmarks import yade_scenario as ys
    from granjax import dem

    common.print_header("profile_step", shape=a.shape, n=a.n, law=a.law, calls=a.calls)
    sc = ys.load(ys.state_file(a.shape, a.n))
    tm, pr = ys.template(sc), ys.params(sc, a.law)
    x, q, v, w = ys.exported_state(sc, "rest")
    st = dem.init_state(x, tm, orientation=q, v=v, w=w)
    st, contacts, _ = dem.run(st, tm, pr, n_steps=0, rest=None, checks=dem.Checks(dt=False),
                              verbose=False)
    fn, lower_s, compile_s = common.compile_jit(jax.jit(lambda s, c: dem.step(s, c, tm, pr)),
                                                st, contacts)
    jax.block_until_ready(fn(st, contacts))
    print(f"step: trace+lower {lower_s:.2f} s, compile {compile_s:.2f} s")
    hlo = fn.as_text()
    if a.hlo:
        with open(a.hlo, "w") as f:
            f.write(hlo)
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d)
        for _ in range(a.calls):
            jax.block_until_ready(fn(st, contacts))
        jax.profiler.stop_trace()
        trace = glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True)[0]
        data = ProfileData.from_file(trace)
    total, count = collections.Counter(), collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            for ev in line.events:
                total[(line.name, ev.name)] += ev.duration_ns
                count[(line.name, ev.name)] += 1
    print(f"{a.shape} N={a.n} {a.law} law: per call, largest events first "
          f"(node buffer {contacts.capacities.nodes}, nodes listed {int(contacts.nodes.count)})")
    for (line, name), ns in total.most_common(a.top):
        print(f"{ns / a.calls / 1e3:9.1f} us  x{count[(line, name)] / a.calls:<5.1f} "
              f"{line[:24]:24s} {name[:90]}")
    if a.by_rows:
        # output shape of every named instruction: "%name = f32[35113,3]{1,0} fusion(..."
        rows = {m.group(1): m.group(2).split(",")[0] or "scalar"
                for m in re.finditer(r"%([\w.-]+) = \(?[a-z]+\d*\[([\d,]*)\]", hlo)}
        by = collections.Counter()
        for (line, name), ns in total.items():
            if line.startswith("tf_XLAEigen") and name in rows:
                by[rows[name]] += ns
        print("XLA events by leading output dimension (all worker threads, per call):")
        for r, ns in by.most_common(12):
            print(f"{ns / a.calls / 1e3:9.1f} us  rows {r}")


if __name__ == "__main__":
    main()
