"""Side-by-side benchmark: YADE 2023.02a LS-DEM against granjax on the same settle-box scenario.

The scenario, YADE's script and its exported states are in ../shared/peers/yade (README §3:
N grains, 402 nodes each, h = R/10, box, dt = 3e-5 s, KN = 1e5 N/m, μ = 0.5, Cundall 0.3).
Both codes run the *same workload*: the same grains (YADE's exported level-set grid and
surface nodes, mass, inertia), the same box, the same time step, starting from the same
exported rest state (dense phase) or the same lattice (settling). granjax runs two contact
models: ``point`` (deepest node, linear spring k_n = KN, the YADE-like law, but granjax
checks nodes of both grains) and ``node`` (traction × node area, k_n mapped so that one
node carries KN; `yade_scenario.node_law_kn`). They are different models from YADE's
master–slave contact (peer README §7), so φ and Z are compared within seed scatter only.
``--settle-law master_slave`` runs granjax with YADE's own one-sided rule (the smaller
grain's nodes, here the lower id's, in the other's level set, its own normal:
`granjax.dem.laws`), like for like.

What is printed, per case: time per step (wall; granjax's dense cases: the median of
``--repeat`` runs of the same steps from the same state, 3 by default), CPU time per step
(all threads), steps/s, grain-steps/s, the ratio granjax/YADE, granjax's compile time
separately (the first chunk's time beyond the steady rate, plus the setup's first call
beyond its second), pairs visited and contacts, node evaluations per second, and
(settling) steps to rest, φ and Z.

    python -m benchmarks.bench_yade --quick      # spheres N = 50, 250 steps, 3 granjax variants
    python -m benchmarks.bench_yade              # N = 50, 100, 200 dense + N = 100 settling
    python -m benchmarks.bench_yade --skip-yade --quick --cases point:float32   # granjax only
    python -m benchmarks.bench_yade --n 50 100 200 400 --cases point:float32 point:float64 \
        node:float32 node:float64 --settle sphere ellipsoid     # everything (long)

Default granjax variants (`--cases`): point law float32 at every N, point float64 and node
float32 at N = 100 (each variant costs one compile per shape and N, the dominant cost).

The peer folder is `benchmarks.yade_scenario.PEER` (``$GRANJAX_YADE_PEER``). YADE runs as
``yade -jT -n -x settle_box.py`` on a copy of the peer script in .cache/yade_peer
(git-ignored; the peer folder is read-only). granjax runs in one subprocess per dtype
(float32 / float64 cannot be mixed in one JAX process), using every core XLA's CPU thread
pool sees. Results are printed as ``RESULT_JSON`` lines and appended as JSON lines, with the
machine report, to runs/bench_yade/results.jsonl (``--out``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time

from benchmarks import common
from benchmarks import yade_scenario as ys
from benchmarks.yade_scenario import CHUNK, PEER, ROOT, state_file

CACHE = os.path.join(ROOT, ".cache", "yade_peer")
RUNS = os.path.join(ROOT, "runs", "bench_yade")
DEFAULT_CASES = ["point:float32", "point:float64:100", "node:float32:100"]
QUICK_CASES = ["point:float32", "point:float64", "node:float32"]

# Wrapper around the peer script: adds the process CPU time of the timed O.run() calls.
_WRAPPER = r'''
import os, time, json
_CPU = [0.0]
_src = open("settle_box.py").read()
_old = "\tt = time.perf_counter()\n\tO.run(nsteps, True)\n"
_new = "\tt = time.perf_counter()\n\t_c = time.process_time()\n\tO.run(nsteps, True)\n\t_CPU[0] += time.process_time() - _c\n"
_patched = _old in _src
exec(_src.replace(_old, _new) if _patched else _src)
print("CPU_JSON " + json.dumps({"timed_cpu_s": _CPU[0] if _patched else None}))
'''


# ============================================================================ YADE side
def run_yade(shape: str, n: int, *, mode: str, steps: int, threads: int, init: str | None,
             timeout: float, extra_env: dict | None = None) -> dict:
    """One settle_box.py run; returns its RESULT_JSON dict plus timed_cpu_s (or an error dict)."""
    os.makedirs(CACHE, exist_ok=True)
    shutil.copy(os.path.join(PEER, "settle_box.py"), os.path.join(CACHE, "settle_box.py"))
    with open(os.path.join(CACHE, "run_timed.py"), "w") as fh:
        fh.write(_WRAPPER)
    env = dict(os.environ, N=str(n), SHAPE=shape, MODE=mode, S=str(steps),
               INIT=init or "", EXPORT="", OUT="", IPYTHONDIR=os.path.join(CACHE, "ipython"))
    env.update(extra_env or {})
    t0 = time.perf_counter()
    try:
        out = subprocess.run(["yade", f"-j{threads}", "-n", "-x", "run_timed.py"], cwd=CACHE,
                             env=env, capture_output=True, text=True, timeout=timeout)
    except FileNotFoundError:
        return dict(error="yade not found on PATH")
    except subprocess.TimeoutExpired:
        return dict(error=f"YADE timed out after {timeout:.0f} s")
    res = {}
    for line in out.stdout.splitlines():
        if line.startswith("RESULT_JSON "):
            res.update(json.loads(line.split(" ", 1)[1]))
        elif line.startswith("CPU_JSON "):
            res.update(json.loads(line.split(" ", 1)[1]))
    if "time_per_step_s" not in res:
        return dict(error="YADE produced no RESULT_JSON", stderr=out.stderr[-2000:],
                    stdout=out.stdout[-2000:])
    res["process_wall_s"] = time.perf_counter() - t0
    return res


# ============================================================================ granjax side
def _gj_case(case: dict) -> dict:
    """One granjax case (runs inside the worker process, dtype already set)."""
    import numpy as np
    import jax

    from granjax import dem

    sc = ys.load(case["file"])
    if case.get("seed") is not None:  # the lattice of settle_box.py's SEED (README §3.5)
        sc.params["SEED"] = int(case["seed"])
    n = sc.n_grains
    law = case["law"]
    tm = ys.template(sc)
    pr = ys.params(sc, law)
    m_nodes = int(tm.max_nodes)
    cf_jit = jax.jit(dem.contact_forces)
    out = dict(code="granjax", law=law, dtype=case["dtype"], shape=sc.shape["kind"], N=n,
               mode=case["mode"], seed=case.get("seed"), nodes_per_grain=m_nodes, file=os.path.basename(case["file"]),
               k_n=float(pr.k_n), node_weight_sum=float(np.asarray(tm.node_weight).sum()),
               analytic_area=ys.analytic_area(sc))
    run_kw = dict(rest=None, chunk=CHUNK, verbose=True)
    checks = dem.Checks(dt=False)

    def start_state(which):
        if which == "lattice":
            x, q, v = ys.lattice(sc)
            return dem.init_state(x, tm, orientation=q, v=v)
        x, q, v, w = ys.exported_state(sc, "rest")
        return dem.init_state(x, tm, orientation=q, v=v, w=w)

    def measure(st, c):
        cf = cf_jit(st, c, tm, pr)
        z = ys.coordination(cf, n)
        z["ke_ratio"] = ys.ke_ratio(sc, np.asarray(st.v), np.asarray(st.w))
        return z

    st0 = start_state("lattice" if case["mode"] == "settle" else "rest")
    # Setup: broad phase (jax-md), buffer sizing and the initial force evaluation, a dt = 0
    # step of the chunk program: the chunk compiles here. Its compile time is this call's
    # time minus that of the same call again (warm: nothing compiles).
    t0 = time.perf_counter()
    c0_state, c0, info0 = dem.run(st0, tm, pr, n_steps=0, checks=checks, **run_kw)
    jax.block_until_ready(c0_state.force)
    first_setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(dem.run(st0, tm, pr, n_steps=0, checks=checks, **run_kw)[0].force)
    out["setup_s"] = time.perf_counter() - t0
    out["setup_compile_s"] = max(first_setup - out["setup_s"], 0.0)
    bp = info0.broad_phase
    out["initial"] = measure(c0_state, c0)
    # Warm-up: one chunk (compiles it), from the start state.
    t0, c_0 = time.perf_counter(), time.process_time()
    st_w, c_w, info_w = dem.run(st0, tm, pr, broad_phase=bp, n_steps=CHUNK, checks=checks,
                                **run_kw)
    jax.block_until_ready(st_w.x)
    out["first_chunk_s"] = time.perf_counter() - t0
    if case["mode"] == "dense":
        # Timed: S steps from the same exported rest state, buffers already sized, repeated
        # R times (the same work each time); the median run is reported (the lower middle
        # one for an even R), all are kept.
        s = case["steps"]
        samples = []
        for _ in range(case.get("repeat", 1)):
            t0, c_0 = time.perf_counter(), time.process_time()
            st1, c1, info1 = dem.run(st0, tm, pr, broad_phase=bp, n_steps=s, checks=checks,
                                     **run_kw)
            jax.block_until_ready(st1.x)
            samples.append((time.perf_counter() - t0, time.process_time() - c_0))
        wall, cpu = sorted(samples)[(len(samples) - 1) // 2]
        out.update(steps=info1.steps, wall_s=wall, cpu_s=cpu, rebuilds=info1.rebuilds,
                   redone_chunks=info1.redone_chunks, wall_samples=[w for w, _ in samples])
        final_state, final_c = st1, c1
    else:
        # Settling from the lattice: KE ratio < 1e-4 at 3 consecutive checks every 250 steps
        # (YADE's criterion, README §3.11), capped in steps and wall time.
        st, c = st0, None
        streak, steps, rebuilds, hist = 0, 0, 0, []
        t0, c_0 = time.perf_counter(), time.process_time()
        reached = False
        while steps < case["max_steps"]:
            st, c, info = dem.run(st, tm, pr, contacts=c, broad_phase=bp, n_steps=CHUNK,
                                  checks=dem.Checks(dt=False, overlap=False), **run_kw)
            steps += info.steps
            rebuilds += info.rebuilds
            ke = ys.ke_ratio(sc, np.asarray(st.v), np.asarray(st.w))
            hist.append((steps, ke))
            streak = streak + 1 if ke < 1e-4 else 0  # KE/(N m g R_EQ), README §3.11
            if streak >= 3:
                reached = True
                break
            if time.perf_counter() - t0 > case["max_wall"]:
                break
        wall, cpu = time.perf_counter() - t0, time.process_time() - c_0
        out.update(steps=steps, wall_s=wall, cpu_s=cpu, rebuilds=rebuilds, rest_reached=reached,
                   rest_steps=steps, ke_history=hist[::max(1, len(hist) // 40)])
        final_state, final_c = st, c
    tps = out["wall_s"] / max(out["steps"], 1)
    out["time_per_step_s"] = tps
    out["cpu_per_step_s"] = out["cpu_s"] / max(out["steps"], 1)
    out["steps_per_s"] = 1.0 / tps
    out["grain_steps_per_s"] = n / tps
    # the first timed chunk's excess over the steady rate + the setup's
    out["compile_s"] = max(out["first_chunk_s"] - CHUNK * tps, 0.0) + out["setup_compile_s"]
    out["final"] = measure(final_state, final_c)
    pf = ys.packing_fraction(sc, np.asarray(final_state.x), np.asarray(final_state.orientation))
    out["final"]["phi"] = pf["phi"]
    # Work per step: every pair slot tests the M nodes of both grains against the partner's
    # bounding sphere and box (padded rows included); the compacted node buffer (capacity
    # ``nodes``) is interpolated (trilinear value + gradient), of which ``needs.nodes`` are
    # real; the ``walls`` (grain, wall, node block) triples within reach map their nodes.
    caps = final_c.capacities
    needs = final_c.needs.to_host()
    cap = int(final_c.capacity)
    wcap = int(caps.walls)
    out.update(pair_capacity=cap, pairs_in_list=needs["pairs"], node_capacity=int(caps.nodes),
               nodes_in_contact_range=needs["nodes"], wall_capacity=wcap,
               wall_pairs_in_reach=needs["walls"], capacities=caps.as_dict(), needs=needs)
    out["node_transforms_per_step"] = 2 * m_nodes * cap + wcap * m_nodes
    out["node_transforms_per_s"] = out["node_transforms_per_step"] / tps
    out["node_lookups_per_s"] = (out["node_capacity"] + wcap * m_nodes) / tps
    out["reallocations"] = [list(r) for r in bp.reallocations]
    out["cpu_over_wall"] = out["cpu_s"] / max(out["wall_s"], 1e-12)
    out["device"] = str(jax.devices()[0])
    out["bench"] = "bench_yade"
    return out


def worker(spec: str) -> None:
    """Run granjax cases in this process (``--worker`` JSON: dtype and the list of cases)."""
    cfg = json.loads(spec)
    common.set_precision(cfg["dtype"])
    for case in cfg["cases"]:
        case["dtype"] = cfg["dtype"]
        try:
            res = _gj_case(case)
        except Exception as exc:  # reported in the table, the other cases still run
            res = dict(code="granjax", error=f"{type(exc).__name__}: {exc}", **case)
        print("GJ_JSON " + json.dumps(res), flush=True)


def _samples(r: dict) -> str:
    """' (median of a, b, c)' ms/step for a case timed more than once, else ''."""
    w = r.get("wall_samples", ())
    if len(w) < 2:
        return ""
    return " (median of " + ", ".join(f"{1e3 * x / r['steps']:.3g}" for x in w) + ")"


def run_granjax(dtype: str, cases: list, timeout: float) -> list:
    """Spawn one worker for ``dtype`` over ``cases``; returns their result dicts."""
    spec = json.dumps(dict(dtype=dtype, cases=cases))
    lines = []
    proc = subprocess.Popen([sys.executable, "-m", "benchmarks.bench_yade", "--worker", spec],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    timer = threading.Timer(timeout, proc.kill)  # a hung worker is killed, its cases reported
    timer.start()
    for line in proc.stdout:  # stream: one line per finished case
        lines.append(line)
        if line.startswith("GJ_JSON "):
            r = json.loads(line.split(" ", 1)[1])
            print(f"# granjax {dtype} {r.get('shape', '?')} N={r.get('N', '?')} {r.get('law')} "
                  f"{r.get('mode')}: " + (r["error"][:200] if "error" in r else
                  f"{1e3 * r['time_per_step_s']:.3g} ms/step"
                  + _samples(r)
                  + f", compile {r['compile_s']:.1f} s + setup {r['setup_s']:.1f} s"), flush=True)
    proc.wait()
    killed = not timer.is_alive()
    timer.cancel()
    text = "".join(lines)
    err = f"granjax worker ({dtype}) killed after {timeout:.0f} s" if killed else text[-2000:]
    res = [json.loads(line.split(" ", 1)[1]) for line in text.splitlines()
           if line.startswith("GJ_JSON ")]
    done = {(os.path.basename(r.get("file", "")), r.get("law"), r.get("mode"), r.get("seed"))
            for r in res}
    for case in cases:
        key = (os.path.basename(case["file"]), case["law"], case["mode"], case.get("seed"))
        if key not in done:
            res.append(dict(code="granjax", dtype=dtype, error="not run: " + err[-800:], **case))
    return res


# ============================================================================ report
def _fmt(v, spec=".3g"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return format(v, spec)


def print_tables(dense: list, settle: list) -> None:
    """Markdown tables of the dense and settling results."""
    print("\n### Dense phase, from YADE's exported R1 rest states (402 nodes, h = R/10)\n")
    print("| shape | N | code | law | dtype | ms/step | CPU ms/step | steps/s | grain-steps/s | "
          "granjax/YADE time | compile s | pairs visited | contacts (gg+gw, end) | "
          "node transforms/s | node lookups/s | KE ratio end |")
    print("|" + "---|" * 16)
    yade = {(r["shape"], r["N"]): r for r in dense if r.get("code") == "yade" and "error" not in r}
    for r in dense:
        if "error" in r:
            print(f"| {r.get('shape', r.get('SHAPE', '?'))} | {r.get('N', '?')} | {r['code']} | "
                  f"{r.get('law', '')} | {r.get('dtype', '')} | error: {r['error'][:120]} |")
            continue
        if r["code"] == "yade":
            print(f"| {r['shape']} | {r['N']} | YADE -j{r['omp_threads']} | master–slave point "
                  f"| float64 | {_fmt(1e3 * r['time_per_step_s'])} | "
                  f"{_fmt(1e3 * r['timed_cpu_s'] / r['steps']) if r.get('timed_cpu_s') else '–'} | "
                  f"{_fmt(r['steps_per_s'], '.1f')} | {_fmt(r['grain_steps_per_s'], '.0f')} | 1 | – | "
                  f"{_fmt(r['mean_potential_pairs'], '.0f')} (AABB) | "
                  f"{r['final_contacts_gg']}+{r['final_contacts_gw']} | "
                  f"{_fmt(r['node_transforms_per_s'], '.2e')} | – | {_fmt(r['ke_ratio'], '.2g')} |")
        else:
            y = yade.get((r["shape"], r["N"]))
            ratio = r["time_per_step_s"] / y["time_per_step_s"] if y else None
            f = r["final"]
            print(f"| {r['shape']} | {r['N']} | granjax | {r['law']} | {r['dtype']} | "
                  f"{_fmt(1e3 * r['time_per_step_s'])} | {_fmt(1e3 * r['cpu_per_step_s'])} | "
                  f"{_fmt(r['steps_per_s'], '.1f')} | {_fmt(r['grain_steps_per_s'], '.0f')} | "
                  f"{_fmt(ratio, '.2f')} | {_fmt(r['compile_s'], '.1f')} (+{_fmt(r['setup_s'], '.1f')} setup) | "
                  f"{r['pairs_in_list']} of {r['pair_capacity']} slots (spheres+skin) | "
                  f"{f['contacts_gg']}+{f['contacts_gw']} | {_fmt(r['node_transforms_per_s'], '.2e')} | "
                  f"{_fmt(r['node_lookups_per_s'], '.2e')} | {_fmt(f['ke_ratio'], '.2g')} |")
    if not settle:
        return
    print("\n### Settling from the lattice (KE ratio < 1e-4 at 3 checks, every 250 steps)\n")
    print("| shape | N | seed | code | law | dtype | reached rest | steps | wall s | ms/step | "
          "φ (sub-box) | Z_gg | Z_all | KE ratio end |")
    print("|" + "---|" * 14)
    for r in settle:
        if "error" in r:
            print(f"| {r.get('shape', '?')} | {r.get('N', '?')} | {r.get('seed', '')} | {r['code']} | "
                  f"{r.get('law', '')} | "
                  f"{r.get('dtype', '')} | error: {r['error'][:120]} |")
            continue
        if r["code"] == "yade":
            print(f"| {r['shape']} | {r['N']} | {r.get('seed', '')} | YADE -j{r['omp_threads']} | "
                  f"master–slave point | "
                  f"float64 | {r['rest_reached']} | {r['rest_steps']} | {_fmt(r['rest_wall_s'], '.1f')} | "
                  f"{_fmt(1e3 * r['rest_time_per_step_s'])} | {_fmt(r['rest_packing_fraction'])} | "
                  f"{_fmt(r['rest_coordination_gg'])} | {_fmt(r['rest_coordination_all'])} | "
                  f"{_fmt(r['rest_ke_ratio'], '.2g')} |")
        else:
            f = r["final"]
            print(f"| {r['shape']} | {r['N']} | {r.get('seed', '')} | granjax | {r['law']} | "
                  f"{r['dtype']} | {r['rest_reached']} | {r['rest_steps']} | {_fmt(r['wall_s'], '.1f')} | "
                  f"{_fmt(1e3 * r['time_per_step_s'])} | {_fmt(f['phi'])} | {_fmt(f['Z_gg'])} | "
                  f"{_fmt(f['Z_all'])} | {_fmt(f['ke_ratio'], '.2g')} |")
    _settle_summary(settle)


def _settle_values(r):
    """(reached rest, φ, Z_gg, Z_all, steps) of one settling result, either code."""
    if r["code"] == "yade":
        return (r["rest_reached"], r["rest_packing_fraction"], r["rest_coordination_gg"],
                r["rest_coordination_all"], r["rest_steps"])
    f = r["final"]
    return r["rest_reached"], f["phi"], f["Z_gg"], f["Z_all"], r["rest_steps"]


def _settle_summary(settle: list) -> None:
    """Mean ± sample std over seeds of φ, Z and steps to rest, per (shape, code)."""
    import numpy as np

    groups = {}
    for r in settle:
        if "error" not in r:
            groups.setdefault((r["shape"], r["N"], r["code"]), []).append(_settle_values(r))
    if not groups:
        return
    print("\nOver seeds (runs that reached rest only; mean ± sample std):\n")
    print("| shape | N | code | runs at rest | φ | Z_gg | Z_all | steps to rest |")
    print("|" + "---|" * 8)
    for (shape, n, code), vals in sorted(groups.items()):
        ok = np.asarray([v[1:] for v in vals if v[0]], dtype=float)
        cells = []
        for k in range(4):
            if len(ok) == 0:
                cells.append("–")
            else:
                sd = f" ± {ok[:, k].std(ddof=1):.3g}" if len(ok) > 1 else ""
                cells.append(f"{ok[:, k].mean():.4g}{sd}")
        print(f"| {shape} | {n} | {code} | {len(ok)} of {len(vals)} | " + " | ".join(cells) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true",
                    help="spheres N = 50 only, 250 timed steps, no settling (cases: float32 "
                         "point+node and float64 point, unless --cases is given)")
    ap.add_argument("--n", type=int, nargs="+", default=[50, 100, 200], help="grain counts (dense)")
    ap.add_argument("--shapes", nargs="+", default=["sphere", "ellipsoid"])
    ap.add_argument("--steps", type=int, default=500, help="timed dense steps per case")
    ap.add_argument("--repeat", type=int, default=3,
                    help="granjax dense runs per case, from the same state; the median is "
                         "reported (YADE runs once: its process start and setup dominate)")
    ap.add_argument("--cases", nargs="+", default=None,
                    help="granjax variants LAW:DTYPE[:N,N,...] (no N list: every --n); each "
                         "costs one compile (~30-60 s on 2 cores) per shape and N; default "
                         + " ".join(DEFAULT_CASES) + ", --quick: " + " ".join(QUICK_CASES))
    ap.add_argument("--yade-threads", type=int, default=2)
    ap.add_argument("--settle", nargs="*", default=["sphere"],
                    help="shapes of the N = 100 settling run from the lattice (none: skip)")
    ap.add_argument("--settle-n", type=int, default=100)
    ap.add_argument("--settle-seeds", type=int, nargs="+", default=[1],
                    help="lattice seeds (settle_box.py SEED) of the settling runs, same in both codes")
    ap.add_argument("--settle-law", default="point", choices=("point", "master_slave", "node"),
                    help="granjax's contact law in the settling runs")
    ap.add_argument("--settle-dtype", default="float32")
    ap.add_argument("--settle-max-wall", type=float, default=240.0,
                    help="wall-clock cap of each settling run, s (YADE: MAX_WALL)")
    ap.add_argument("--no-dense", action="store_true", help="settling runs only")
    ap.add_argument("--skip-yade", action="store_true")
    ap.add_argument("--skip-granjax", action="store_true")
    ap.add_argument("--out", default=os.path.join(RUNS, "results.jsonl"))
    args = ap.parse_args()
    if args.worker:
        worker(args.worker)
        return
    if args.quick:
        args.n, args.steps, args.settle, args.shapes = [50], 250, [], ["sphere"]
        args.cases = args.cases or QUICK_CASES
    args.cases = args.cases or DEFAULT_CASES
    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    if args.repeat < 1:
        raise ValueError(f"--repeat must be >= 1, got {args.repeat}")
    variants = []
    for spec in args.cases:
        parts = spec.split(":")
        if len(parts) not in (2, 3) or parts[0] not in ("point", "master_slave", "node") or \
                parts[1] not in ("float32", "float64"):
            raise ValueError(f"--cases entry {spec!r}: expected LAW:DTYPE[:N,...] with LAW in "
                             "(point, master_slave, node) and DTYPE in (float32, float64)")
        ns = [int(v) for v in parts[2].split(",")] if len(parts) == 3 else list(args.n)
        variants.append((parts[0], parts[1], ns))
    if args.settle_dtype not in ("float32", "float64"):
        raise ValueError(f"--settle-dtype must be float32 or float64, got {args.settle_dtype!r}")

    machine = common.print_header("bench_yade", peer=PEER, dense_steps=args.steps, n=args.n,
                                  shapes=args.shapes)
    load = machine["load_average"]
    t_all = time.perf_counter()
    dense, settle = [], []
    cases = {dt: [] for dt in ("float32", "float64")}
    all_n = sorted(set(args.n) | {n for _, _, ns in variants for n in ns})
    for shape in ([] if args.no_dense else args.shapes):
        for n in all_n:
            f = state_file(shape, n)
            if not args.skip_yade:
                r = run_yade(shape, n, mode="steps", steps=args.steps, threads=args.yade_threads,
                             init=f, timeout=600)
                r.setdefault("shape", shape)
                r.setdefault("N", n)
                r["code"] = "yade"
                dense.append(r)
                print(f"# YADE {shape} N={n}: "
                      f"{_fmt(1e3 * r['time_per_step_s']) if 'error' not in r else r['error']} ms/step",
                      flush=True)
            for law, dt, ns in variants:
                if n in ns:
                    cases[dt].append(dict(file=f, law=law, mode="dense", steps=args.steps,
                                          repeat=args.repeat))
    if args.settle and args.settle != ["none"]:
        for shape in args.settle:
            f = state_file(shape, args.settle_n)
            for seed in args.settle_seeds:
                if not args.skip_yade:
                    r = run_yade(shape, args.settle_n, mode="rest", steps=0,
                                 threads=args.yade_threads, init=None,
                                 timeout=args.settle_max_wall + 120,
                                 extra_env=dict(MAX_WALL=str(args.settle_max_wall),
                                                MAX_TOTAL=str(args.settle_max_wall + 60),
                                                SEED=str(seed)))
                    r.setdefault("shape", shape)
                    r.setdefault("N", args.settle_n)
                    r["code"], r["seed"] = "yade", seed
                    settle.append(r)
                    print(f"# YADE settle {shape} seed {seed}: "
                          f"{r.get('rest_steps', r.get('error'))} steps", flush=True)
                cases[args.settle_dtype].append(dict(file=f, law=args.settle_law, mode="settle",
                                                     seed=seed, max_steps=400000,
                                                     max_wall=args.settle_max_wall))
    if not args.skip_granjax:
        for dt, cs in cases.items():
            # Dense cases share one worker; each settling run gets its own: a long run
            # recompiles its chunk as buffers grow, and after ~30 compiles one process
            # hit "LLVM compilation error: Cannot allocate memory" (the process's
            # memory-map limit, vm.max_map_count = 65530 here).
            groups = [[c for c in cs if c["mode"] != "settle"]] + [
                [c] for c in cs if c["mode"] == "settle"]
            for r in (r for g in groups if g for r in run_granjax(dt, g, timeout=3600)):
                (settle if r.get("mode") == "settle" else dense).append(r)
                if "error" in r:
                    print(f"# granjax {dt} {os.path.basename(r.get('file', '?'))} {r.get('law')}: "
                          f"{r['error'][:300]}", flush=True)
    dense.sort(key=lambda r: (r.get("shape", ""), r.get("N", 0), r["code"] != "yade",
                              r.get("law", ""), r.get("dtype", "")))
    print_tables(dense, settle)
    for r in dense + settle:
        common.emit({k: v for k, v in r.items() if k not in ("rest_history", "params")})
    load2 = list(os.getloadavg())
    print(f"\n# total {time.perf_counter() - t_all:.0f} s; load average at the end "
          f"{load2[0]:.2f} {load2[1]:.2f} {load2[2]:.2f}")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "a") as fh:
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
        for r in dense + settle:
            r = {k: v for k, v in r.items() if k not in ("rest_history", "params")}
            fh.write(json.dumps(dict(r, stamp=stamp, loadavg=[load, load2], machine=machine),
                                default=str) + "\n")
    print(f"# results appended to {args.out}")


if __name__ == "__main__":
    main()
