"""Level-set lookups/s: granjax's interpolation against tight compiled C loops (one core).

All evaluate the same bilinear Φ and ∇Φ of one 2D template grid at the same random
body-frame points (float32 and float64), in one command, timed in interleaved rounds:

* ``C AoS``: a plain ``-O3 -march=native`` loop (gcc, built here into a temp dir, called
  through ctypes), one thread, points and results interleaved ([N, 2] → [N, 3]); gcc
  leaves it scalar (its clamps are branches);
* ``C SoA``: the same lookups over separate coordinate and result arrays, clamps written
  as min/max and 1/h multiplied: gcc vectorises it (AVX2 gathers), the tightest loop of
  the two and the reference the ratios are taken against (the issue's "~6e8 lookups/s on
  one core" is of this kind);
* ``granjax packed``: `granjax.dem.lookup.phi_lookup_linear` as the narrow phase runs it
  per culled-in node with the linear interpolant: structure of arrays, one row of the
  `coefficient_table` per point where `use_coefficient_table` picks it, Φ and ∇Φ written
  to one [d + 1, N] buffer (`granjax.dem.narrow.narrow_phase`'s ``packed_lookup``); also
  without the table (2^d scalar corner gathers), and with Φ [N] and ∇Φ [N, 2] returned
  separately (XLA gives each output its own fusion);
* ``granjax vmap``: ``jax.vmap(lookup.phi_value_and_grad)`` jit-compiled (the per-point
  form, used with the smooth interpolant);
* ``granjax narrow phase`` (``--what narrow``): lookups per second inside a full node-law
  force evaluation (`narrow_phase` on a dense 2D lattice of 900 disks,
  `benchmarks.scenarios.dense_lattice`), i.e. with the culling, compaction, frame
  transforms and segment sums around each lookup.

Every granjax program is lowered and compiled first (compile time printed apart). The
default 2^17 points are the size of a narrow phase's node buffers (10^4–10^5 slots);
``--points`` sets the size. The C loops write into one preallocated buffer, each XLA call
into a fresh result array. XLA may use every core; the C loops are single-threaded, so for
the per-core ratio pin the command to one core. Each (what, dtype) runs in its own process.

    python -m benchmarks.bench_lookup [--points 131072]
    python -m benchmarks.bench_lookup --quick           # 2^14 points, 3 rounds
    taskset -c 0 python -m benchmarks.bench_lookup
"""

from __future__ import annotations

import argparse
import ctypes
import os
import shutil
import subprocess
import tempfile

import numpy as np

from benchmarks import common

C_SRC = r"""
#include <math.h>
#define DEF(T, NAME) \
void NAME(const T* phi, int nx, int ny, T ox, T oy, T h, const T* y, long n, T* out) { \
  for (long k = 0; k < n; ++k) { \
    T ux = (y[2*k] - ox) / h, uy = (y[2*k+1] - oy) / h; \
    T cx = ux < 0 ? 0 : (ux > nx - 1 ? nx - 1 : ux); \
    T cy = uy < 0 ? 0 : (uy > ny - 1 ? ny - 1 : uy); \
    int i = (int)cx; if (i > nx - 2) i = nx - 2; \
    int j = (int)cy; if (j > ny - 2) j = ny - 2; \
    T fx = cx - i, fy = cy - j; \
    const T* p = phi + (long)i * ny + j; \
    T p00 = p[0], p01 = p[1], p10 = p[ny], p11 = p[ny + 1]; \
    T a = p00 + fx * (p10 - p00), b = p01 + fx * (p11 - p01); \
    out[3*k] = a + fy * (b - a); \
    out[3*k+1] = ((1 - fy) * (p10 - p00) + fy * (p11 - p01)) / h; \
    out[3*k+2] = (b - a) / h; \
  } \
}
DEF(float, lookup_f32)
DEF(double, lookup_f64)

/* structure of arrays, branch-free clamps, 1/h multiplied: gcc -O3 vectorises this one */
#define SOA(T, NAME) \
void NAME(const T* restrict phi, int nx, int ny, T ox, T oy, T h, const T* restrict px, \
          const T* restrict py, long n, T* restrict o0, T* restrict o1, T* restrict o2) { \
  const T ih = (T)1 / h; \
  for (long k = 0; k < n; ++k) { \
    T ux = (px[k] - ox) * ih, uy = (py[k] - oy) * ih; \
    T cx = ux > 0 ? ux : 0; cx = cx < nx - 1 ? cx : nx - 1; \
    T cy = uy > 0 ? uy : 0; cy = cy < ny - 1 ? cy : ny - 1; \
    int i = (int)cx; i = i > nx - 2 ? nx - 2 : i; \
    int j = (int)cy; j = j > ny - 2 ? ny - 2 : j; \
    T fx = cx - i, fy = cy - j; \
    int b = i * ny + j; \
    T p00 = phi[b], p01 = phi[b + 1], p10 = phi[b + ny], p11 = phi[b + ny + 1]; \
    T a = p00 + fx * (p10 - p00), bb = p01 + fx * (p11 - p01); \
    o0[k] = a + fy * (bb - a); \
    o1[k] = ((1 - fy) * (p10 - p00) + fy * (p11 - p01)) * ih; \
    o2[k] = (bb - a) * ih; \
  } \
}
SOA(float, soa_f32)
SOA(double, soa_f64)
"""


def build_c(tmp):
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise SystemExit("bench_lookup needs a C compiler (gcc or cc) for the reference loop")
    src = os.path.join(tmp, "lookup.c")
    lib = os.path.join(tmp, "lookup.so")
    with open(src, "w") as f:
        f.write(C_SRC)
    subprocess.run([cc, "-O3", "-march=native", "-shared", "-fPIC", src, "-o", lib, "-lm"],
                   check=True)
    return ctypes.CDLL(lib)


def best_of(fns, repeat=15):
    """Best wall time of each of ``fns``, timed in interleaved rounds (a change in the
    shared host's load then hits every candidate alike, not only the one timed then)."""
    t = common.interleaved(dict(enumerate(fns)), repeat)
    return [t[i].best for i in range(len(fns))]


def run(dtype: str, n_points: int, lib, repeat: int = 15) -> dict:
    common.set_precision(dtype)
    import jax
    import jax.numpy as jnp
    from granjax.dem import lookup
    from granjax.shape import disk

    r = 1.0
    tmpl = disk(r, n_nodes=100)
    phi = np.ascontiguousarray(np.asarray(tmpl.phi[0]), dtype=dtype)
    nx, ny = (int(v) for v in np.asarray(tmpl.grid_shape[0]))
    ox, oy = (float(v) for v in np.asarray(tmpl.origin[0]))
    h = float(tmpl.spacing[0])
    rng = np.random.default_rng(0)
    # points spread over the band a partner's culled-in nodes occupy (|y| ≲ r + skin)
    y = rng.uniform(-1.1 * r, 1.1 * r, size=(n_points, 2)).astype(dtype)
    px, py = np.ascontiguousarray(y[:, 0]), np.ascontiguousarray(y[:, 1])
    out = np.empty((n_points, 3), dtype)
    soa = np.empty((3, n_points), dtype)
    ct = ctypes.c_float if dtype == "float32" else ctypes.c_double
    sfx = "f32" if dtype == "float32" else "f64"
    fn, fs = getattr(lib, "lookup_" + sfx), getattr(lib, "soa_" + sfx)
    ptr = lambda a: a.ctypes.data_as(ctypes.POINTER(ct))
    call_c = lambda: fn(ptr(phi), nx, ny, ct(ox), ct(oy), ct(h), ptr(y), ctypes.c_long(n_points),
                        ptr(out))
    call_soa = lambda: fs(ptr(phi), nx, ny, ct(ox), ct(oy), ct(h), ptr(px), ptr(py),
                          ctypes.c_long(n_points), ptr(soa[0]), ptr(soa[1]), ptr(soa[2]))
    call_c()
    call_soa()
    # same numbers (the interpolant is the same): a check that every loop does the same work
    # (1/h multiplied instead of divided: an ulp of the gradient, 1e3 × the value's tolerance)
    tol = 1e-4 if dtype == "float32" else 1e-10

    def agree(name, val, grad):
        err = float(np.max(np.abs(np.asarray(val) - out[:, 0])))
        gerr = float(np.max(np.abs(np.asarray(grad) - out[:, 1:])))
        if err > tol or gerr > 1e3 * tol:
            raise SystemExit(f"C and {name} lookups disagree: |ΔΦ| {err:.3g}, |Δ∇Φ| {gerr:.3g}")
        return err

    agree("C SoA", soa[0], soa[1:].T)
    yj = jnp.asarray(y)
    f, _, t_compile = common.compile_jit(
        jax.jit(jax.vmap(lambda p: lookup.phi_value_and_grad(tmpl, 0, p))), yj)
    val, grad = jax.block_until_ready(f(yj))
    err = agree("vmap", val, grad)
    # the structure-of-arrays lookup the narrow phase runs (lookup.phi_lookup_linear), as
    # there: the coefficient table where `use_coefficient_table` picks it, Φ and ∇Φ packed
    # into one [d + 1, N] buffer; without the table; and as Φ [N], ∇Φ [N, 2] returned
    # separately (each output is its own fusion)
    table = (lookup.coefficient_table(tmpl) if lookup.use_coefficient_table(tmpl, n_points)
             else None)

    def packed(pts, tab):
        v, g = lookup.phi_lookup_linear(tmpl, None, pts, tab, columns=True)
        return jnp.stack((v,) + g)

    fp, _, t_compile_packed = common.compile_jit(jax.jit(lambda pts: packed(pts, table)), yj)
    fnt = common.compile_jit(jax.jit(lambda pts: packed(pts, None)), yj)[0]
    fb = common.compile_jit(jax.jit(lambda pts: lookup.phi_lookup_linear(tmpl, None, pts)),
                            yj)[0]
    for name, fun in (("packed", fp), ("packed, no table", fnt)):
        v = np.asarray(jax.block_until_ready(fun(yj)))
        agree(name, v[0], v[1:].T)
    agree("separate", *jax.block_until_ready(fb(yj)))
    t_c, t_s, t_j, t_p, t_n, t_b = best_of([
        call_c, call_soa, lambda: f(yj), lambda: fp(yj), lambda: fnt(yj), lambda: fb(yj)],
        repeat)
    ref = min(t_c, t_s)  # the tighter C loop
    return {"dtype": dtype, "points": n_points, "c_per_s": n_points / t_c,
            "soa_per_s": n_points / t_s, "ref": "C SoA" if t_s <= t_c else "C AoS",
            "jax_per_s": n_points / t_j, "jax_compile_s": t_compile,
            "packed_compile_s": t_compile_packed, "ratio": ref / t_j,
            "max_dphi": err, "packed_per_s": n_points / t_p, "packed_ratio": ref / t_p,
            "packed_aos_ratio": t_c / t_p, "table": table is not None,
            "notable_per_s": n_points / t_n, "notable_ratio": ref / t_n,
            "batched_per_s": n_points / t_b, "batched_ratio": ref / t_b}


def narrow(dtype: str, repeat: int = 15, n: int = 900) -> dict:
    """Culled-in lookups per second inside full force evaluations (2D lattice of n disks)."""
    common.set_precision(dtype)
    import jax
    from granjax import dem
    from granjax.dem.narrow import narrow_phase
    from benchmarks.scenarios import dense_lattice

    s, tmpl, p = dense_lattice(2, n)
    c = dem.BroadPhase(tmpl, skin=0.2 * float(tmpl.radius[0]), verbose=False).build(s, p)
    f, _, t_compile = common.compile_jit(jax.jit(narrow_phase), s, c, tmpl, p)
    g = jax.block_until_ready(f(s, c, tmpl, p))
    t, = best_of([lambda: f(s, c, tmpl, p)], repeat)
    used = int(g.nodes.count)
    cap = int(c.capacities.nodes)
    return {"dtype": dtype, "N": n, "lookups_used": used, "buffer": cap, "compile_s": t_compile,
            "used_per_s": used / t, "buffer_per_s": cap / t, "ms": 1e3 * t}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1 << 17)
    ap.add_argument("--dtype", choices=("float32", "float64"))
    ap.add_argument("--what", choices=("lookup", "narrow"))
    ap.add_argument("--repeat", type=int, default=15, help="interleaved rounds (best reported)")
    ap.add_argument("--quick", action="store_true",
                    help="2^14 points, a 2D lattice of 100 disks, 3 rounds")
    a = ap.parse_args()
    if a.quick:
        a.points, a.repeat = 1 << 14, 3
    if a.dtype and a.what:  # one configuration in this process (x64 is a process-wide switch)
        if a.what == "lookup":
            with tempfile.TemporaryDirectory() as tmp:
                r = run(a.dtype, a.points, build_c(tmp), a.repeat)
            print(f"lookup {r['dtype']}, {r['points']} points: C AoS {r['c_per_s']:.3g}/s, "
                  f"C SoA {r['soa_per_s']:.3g}/s (1 thread; ratios against {r['ref']}); "
                  f"granjax packed (the narrow phase's form"
                  f"{', coefficient table' if r['table'] else ''}) {r['packed_per_s']:.3g}/s "
                  f"= {r['packed_ratio']:.2f} (C AoS: {r['packed_aos_ratio']:.2f}); "
                  f"packed, no table {r['notable_per_s']:.3g}/s = {r['notable_ratio']:.2f}; "
                  f"separate outputs {r['batched_per_s']:.3g}/s = {r['batched_ratio']:.2f}; "
                  f"vmap {r['jax_per_s']:.3g}/s = {r['ratio']:.2f} (compile "
                  f"{r['jax_compile_s']:.2f} s; packed {r['packed_compile_s']:.2f} s)  "
                  f"[max |ΔΦ| {r['max_dphi']:.2g}]", flush=True)
        else:
            r = narrow(a.dtype, a.repeat, n=100 if a.quick else 900)
            print(f"narrow phase {r['dtype']} N={r['N']}: {r['ms']:.2f} ms per evaluation "
                  f"(best of {a.repeat}; compile {r['compile_s']:.2f} s), {r['lookups_used']} "
                  f"culled-in lookups ({r['used_per_s']:.3g}/s), buffer {r['buffer']} "
                  f"({r['buffer_per_s']:.3g} slots/s)", flush=True)
        common.emit(dict(bench="bench_lookup", what=a.what, **r))
        return
    common.print_header("bench_lookup", points=a.points, repeat=a.repeat)
    for what in ([a.what] if a.what else ["lookup", "narrow"]):
        for dt in ([a.dtype] if a.dtype else ["float32", "float64"]):
            args = ["--dtype", dt, "--what", what, "--points", a.points, "--repeat", a.repeat]
            common.run_module(__spec__.name, args + (["--quick"] if a.quick else []))


if __name__ == "__main__":
    main()
