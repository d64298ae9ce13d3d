"""Timing of the packing measures at thesis scale (host code: numpy / scipy Qhull).

Table 5.1 sizes: 900 grains (R, C, A runs) and 1800 grains (VAE runs), ~100 surface nodes
per grain (a jittered hexagonal packing of ellipses); and a 3D box of spheres (10³, 200
nodes each) for the central sub-volume φ. There is no JIT here, so "first call" is the
first call (imports, Qhull warm-up) and "run" the median of the following ``--repeat``
calls.

    python -m benchmarks.bench_measure
    python -m benchmarks.bench_measure --quick      # 900 grains, a 5³ box, 1 repeat
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks import common


def jittered_hex(n_grains, n_nodes, rng, r=1.0):
    cols = 15 if n_grains == 900 else 30
    rows = n_grains // cols
    c = np.array([[2.02 * r * i + r * (j % 2), 1.75 * r * j] for j in range(rows) for i in range(cols)])
    c += rng.uniform(-0.05, 0.05, c.shape)
    t = 2 * np.pi * np.arange(n_nodes) / n_nodes
    ell = np.stack([1.0 * np.cos(t), 0.8 * np.sin(t)], 1)
    ang = rng.uniform(0, np.pi, len(c))
    rot = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1),
                    np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    nodes = np.einsum("nij,mj->nmi", rot, ell) + c[:, None]
    return c, nodes, np.full(len(c), np.pi * 0.8)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="900 grains, a 5³ box, 1 repeat")
    a = ap.parse_args()
    from scipy.spatial import cKDTree

    from granjax.packing import coordination_number, packing_fraction, rve, rve_study

    sizes, k = ((900,), 5) if a.quick else ((900, 1800), 10)
    repeat = 1 if a.quick else a.repeat
    common.print_header("bench_measure", numpy=np.__version__)
    rng = np.random.default_rng(0)

    def row(name, t, scale=1.0, unit="s", **extra):
        print(f"{name}: first call {t.compile_s * scale:.3f} {unit}, run {t.median * scale:.3f} "
              f"{unit}" + "".join(f", {k} {v}" for k, v in extra.items()), flush=True)
        common.emit(dict(bench="bench_measure", case=name, **extra, **t.as_dict()))

    for n_grains in sizes:
        c, nodes, areas = jittered_hex(n_grains, 100, rng)
        sel = rve(c, diameter=50.0 if n_grains == 1800 else 20.0)
        t, res = common.first_and_runs(
            lambda: packing_fraction(nodes, None, areas, sel, centroids=c), repeat)
        row(f"packing_fraction 2D N={n_grains} x 100 nodes", t, phi=round(res.phi, 4),
            counted=res.n_counted, excluded=res.n_excluded)
        pairs = np.array(sorted(cKDTree(c).query_pairs(2.2)))
        t, _ = common.first_and_runs(lambda: coordination_number(pairs, len(c), sel), repeat)
        row(f"coordination_number N={n_grains} K={len(pairs)}", t, 1e3, "ms")
        t, st = common.first_and_runs(lambda: rve_study(c, pairs), repeat)
        row(f"rve_study N={n_grains}", t, 1e3, "ms", diameters=len(st.diameters))
    # 3D: k × k × k spheres with 200 nodes each, central sub-volume
    m = 200
    c = np.array([[2.05 * i, 2.05 * j, 2.05 * l] for i in range(k) for j in range(k)
                  for l in range(k)], float)
    g = rng.normal(size=(m, 3))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    nodes = c[:, None] + g[None]
    sel = rve(c, diameter=0.8 * k)
    t, res = common.first_and_runs(
        lambda: packing_fraction(nodes, None, np.full(len(c), 4 / 3 * np.pi), sel, centroids=c), 1)
    row(f"packing_fraction 3D N={len(c)} x {m} nodes", t, in_sub_volume=int(sel.sum()),
        phi=round(res.phi, 4))


if __name__ == "__main__":
    main()
