"""Scenarios shared by the benchmark scripts (the YADE peer scenario is `benchmarks.yade_scenario`).

* `lattice` / `dense_lattice`: a dense lattice (2D hexagonal disks, 3D cubic spheres) with
  every neighbouring pair overlapping by 0.2 % of the diameter, no walls, no gravity: every
  step does contact work (`bench_dem`, `bench_lookup`).
* `walled_pile`: a few grains stacked in a walled box, float64 (`bench_compile`,
  `profile_compile`): a small program to compile, with walls.

Each returns what the scripts need to build a contact list; the precision is the caller's
(`benchmarks.common.set_precision` before calling).
"""

from __future__ import annotations

import numpy as np


def lattice(dim: int, n: int, radius: float, overlap: float = 0.002) -> np.ndarray:
    """[n, dim] centres of a hexagonal (2D) or cubic (3D) lattice of pitch 2 r (1 − overlap)."""
    pitch = 2 * radius * (1 - overlap)
    if dim == 2:
        side = int(np.ceil(np.sqrt(n)))
        ij = np.array([(i, j) for j in range(side) for i in range(side)][:n], dtype=float)
        return np.stack([(ij[:, 0] + 0.5 * (ij[:, 1] % 2)) * pitch,
                         ij[:, 1] * pitch * np.sqrt(3) / 2], 1)
    side = int(np.ceil(n ** (1 / 3)))
    ijk = np.array([(i, j, k) for k in range(side) for j in range(side) for i in range(side)][:n],
                   dtype=float)
    return ijk * pitch


def dense_lattice(dim: int, n: int, nodes: int | None = None, law: str = "node",
                  radius: float = 0.01):
    """(state, templates, params) of `lattice`: disks of 100 nodes (2D) or spheres of 402
    (3D), random 2D orientations, dt = 1e-7 s, k_n = 1e9, no gravity, no walls."""
    from granjax import dem
    from granjax.shape import disk, sphere

    tmpl = (disk(radius, n_nodes=nodes or 100) if dim == 2
            else sphere(radius, n_nodes=nodes or 402))
    x = lattice(dim, n, radius)
    ori = np.random.default_rng(1).uniform(0, 2 * np.pi, n) if dim == 2 else None
    s = dem.init_state(x, tmpl, orientation=ori)
    p = dem.make_params(dim, dt=1e-7, k_n=1e9, mu=0.5, e_n=0.5, e_t=0.5,
                        gravity=np.zeros(dim), law=law)
    return s, tmpl, p


def walled_pile(dim: int):
    """(state, templates, params, broad phase, contacts) of a pile in a walled box: 2D 3 × 3
    disks of 64 nodes, 3D 2 × 2 × 2 spheres of 200 nodes, local damping 0.3."""
    from granjax import dem
    from granjax.dem import walls
    from granjax.shape import disk, sphere

    r = 0.01
    if dim == 2:
        tmpl = disk(r, n_nodes=64)
        x = [[(i - 1) * 2.3 * r, 1.1 * r + j * 2.3 * r] for j in range(3) for i in range(3)]
        box = walls.box([-3.6 * r, 0.0], [3.6 * r, 20 * r])
    else:
        tmpl = sphere(r, n_nodes=200)
        x = [[(i - 0.5) * 2.3 * r, (j - 0.5) * 2.3 * r, 1.1 * r + k * 2.3 * r]
             for k in range(2) for j in range(2) for i in range(2)]
        box = walls.box([-3.6 * r] * 2 + [0.0], [3.6 * r] * 2 + [20 * r])
    s = dem.init_state(np.array(x), tmpl)
    p = dem.make_params(dim, dt=5e-5 if dim == 2 else 2e-5, k_n=1e8, mu=0.5, e_n=0.4, e_t=0.5,
                        local_damping=0.3, walls=box)
    bp = dem.BroadPhase(tmpl, skin=0.2 * r, verbose=False)
    return s, tmpl, p, bp, bp.build(s, p)
