"""Timing of the packing measures at thesis scale (host code: numpy / scipy Qhull).

Table 5.1 sizes: 900 grains (R, C, A runs) and 1800 grains (VAE runs), ~100
surface nodes per grain; and a 3D box of spheres for the central sub-volume φ.
There is no JIT here, so "compile" is the first call (imports, Qhull warm-up)
and "run" the median of the following calls.

    python benchmarks/bench_measure.py
"""

import platform
import time

import numpy as np
from scipy.spatial import cKDTree

from granjax.packing import coordination_number, packing_fraction, rve, rve_study


def jittered_hex(n_grains, n_nodes, rng, r=1.0):
    cols = 15 if n_grains == 900 else 30
    rows = n_grains // cols
    c = np.array([[2.02 * r * i + r * (j % 2), 1.75 * r * j] for j in range(rows) for i in range(cols)])
    c += rng.uniform(-0.05, 0.05, c.shape)
    t = 2 * np.pi * np.arange(n_nodes) / n_nodes
    ell = np.stack([1.0 * np.cos(t), 0.8 * np.sin(t)], 1)
    ang = rng.uniform(0, np.pi, len(c))
    rot = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1), np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    nodes = np.einsum("nij,mj->nmi", rot, ell) + c[:, None]
    return c, nodes, np.full(len(c), np.pi * 0.8)


def timed(fn, repeat=3):
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return out, first, float(np.median(runs))


def main():
    rng = np.random.default_rng(0)
    print(f"device: host CPU ({platform.processor() or platform.machine()}), numpy {np.__version__}")
    for n_grains in (900, 1800):
        c, nodes, areas = jittered_hex(n_grains, 100, rng)
        sel = rve(c, diameter=50.0 if n_grains == 1800 else 20.0)
        res, first, run = timed(lambda: packing_fraction(nodes, None, areas, sel, centroids=c))
        print(f"packing_fraction 2D  N={n_grains:5d} x 100 nodes: first call {first:.3f} s, run {run:.3f} s "
              f"(phi={res.phi:.4f}, counted {res.n_counted}, excluded {res.n_excluded})")
        pairs = np.array(sorted(cKDTree(c).query_pairs(2.2)))
        z, first, run = timed(lambda: coordination_number(pairs, len(c), sel))
        print(f"coordination_number  N={n_grains:5d}, K={len(pairs)}: first {first * 1e3:.2f} ms, run {run * 1e3:.2f} ms")
        st, first, run = timed(lambda: rve_study(c, pairs))
        print(f"rve_study            N={n_grains:5d}, {len(st.diameters)} diameters: first {first * 1e3:.1f} ms, "
              f"run {run * 1e3:.1f} ms")
    # 3D: 10x10x10 spheres with 200 nodes each, central sub-volume
    k, m = 10, 200
    c = np.array([[2.05 * i, 2.05 * j, 2.05 * l] for i in range(k) for j in range(k) for l in range(k)], float)
    g = rng.normal(size=(m, 3))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    nodes = c[:, None] + g[None]
    sel = rve(c, diameter=8.0)
    res, first, run = timed(lambda: packing_fraction(nodes, None, np.full(len(c), 4 / 3 * np.pi), sel,
                                                     centroids=c), repeat=1)
    print(f"packing_fraction 3D  N={len(c)} x {m} nodes, {sel.sum()} in the sub-volume: first {first:.2f} s, "
          f"run {run:.2f} s (phi={res.phi:.4f})")


if __name__ == "__main__":
    main()
