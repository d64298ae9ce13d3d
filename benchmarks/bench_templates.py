"""Template construction time (SPEC G1): from_outline, from_mesh, canonical shapes, images.

Template construction is host-side numpy (exact geometry, float64), so "compile"
here is the one-off JAX start-up of `make_template` (first device transfer) and
the first call of each constructor; "run" is the median of repeated calls.

    python benchmarks/bench_templates.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np


def _timed(fn, repeat):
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
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    jax.config.update("jax_enable_x64", True)  # benchmark script, not library code

    from granjax.shape import (ellipse, ellipse_outline, ellipsoid, from_labels, from_mesh,
                               from_outline, icosphere, rounded_box, three_disk_clump, to_image,
                               to_mesh, from_image)

    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), "
          f"jax {jax.__version__}, float64 on")
    V, F = icosphere(3)
    ax = np.array([2.0, 1.5, 1.0])
    r_eq = float(np.prod(ax) ** (1 / 3))
    r_eq2 = float(np.sqrt(2.0))
    outline = ellipse_outline(2.0, 1.0, 100)
    t_img = ellipse(2.0, 1.0)
    img, px = to_image(t_img, return_pixel_size=True)
    I, J, K = np.mgrid[:40, :40, :40]
    lab3 = ((I - 20) ** 2 + (J - 20) ** 2 + (K - 20) ** 2 < 10**2).astype(np.int32)
    cases = [
        ("from_outline: 100-point ellipse, h = r_eq/10, 100 nodes",
         lambda: from_outline(outline, spacing=r_eq2 / 10, n_nodes=100)),
        ("ellipse(2, 1): exact Eberly SDF, default h", lambda: ellipse(2.0, 1.0)),
        ("three_disk_clump(1): arc SDF, default h", lambda: three_disk_clump(1.0)),
        (f"from_mesh: ellipsoid mesh {len(F)} faces, h = R/10",
         lambda: from_mesh(V * ax, F, spacing=r_eq / 10)),
        ("ellipsoid(2, 1.5, 1): exact Eberly SDF, h = R/10", lambda: ellipsoid(*ax)),
        ("rounded_box: closed-form SDF, default h", lambda: rounded_box([1.0, 0.8, 0.6], 0.2)),
        ("to_image 64×64 (antialiased) of ellipse template", lambda: to_image(t_img)),
        ("from_image 64×64 → template", lambda: from_image(img, pixel_size=px)),
        ("from_labels: one 3D ball, r = 10 voxels", lambda: from_labels(lab3)),
        ("to_mesh: ellipsoid template → ~150 faces", None),
    ]
    t_ell = ellipsoid(*ax)
    cases[-1] = (cases[-1][0], lambda: to_mesh(t_ell, 150))
    print(f"{'case':58s} {'first call (s)':>15s} {'median (s)':>11s}  grid / size")
    for name, fn in cases:
        out, first, med = _timed(fn, args.repeat)
        if hasattr(out, "phi"):
            info = f"grid {tuple(out.phi.shape[1:])}, {int(out.n_nodes()[0])} nodes"
        elif isinstance(out, tuple) and len(out) == 2:
            info = f"{len(out[1])} faces"
        elif hasattr(out, "templates"):
            info = f"grid {tuple(out.templates[0].phi.shape[1:])}"
        else:
            info = f"{np.shape(out)}"
        print(f"{name:58s} {first:15.3f} {med:11.3f}  {info}")


if __name__ == "__main__":
    main()
