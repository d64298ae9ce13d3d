"""Template construction time (SPEC G1): from_outline, from_mesh, canonical shapes, images.

Template construction is host-side numpy (exact geometry, float64), so the "first call"
holds the one-off JAX start-up of `make_template` (first device transfer) and the first
call of each constructor; "median" is the median of ``--repeat`` further calls.

    python -m benchmarks.bench_templates [--repeat 5]
    python -m benchmarks.bench_templates --quick      # 1 repeat
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks import common


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="1 repeat")
    args = parser.parse_args()
    if args.quick:
        args.repeat = 1
    common.set_precision("float64")

    from granjax.shape import (ellipse, ellipse_outline, ellipsoid, from_labels, from_mesh,
                               from_outline, icosphere, rounded_box, three_disk_clump, to_image,
                               to_mesh, from_image)

    common.print_header("bench_templates", repeat=args.repeat)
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
        t, out = common.first_and_runs(fn, args.repeat)
        first, med = t.compile_s, t.median
        if hasattr(out, "phi"):
            info = f"grid {tuple(out.phi.shape[1:])}, {int(out.n_nodes()[0])} nodes"
        elif isinstance(out, tuple) and len(out) == 2:
            info = f"{len(out[1])} faces"
        elif hasattr(out, "templates"):
            info = f"grid {tuple(out.templates[0].phi.shape[1:])}"
        else:
            info = f"{np.shape(out)}"
        print(f"{name:58s} {first:15.3f} {med:11.3f}  {info}", flush=True)
        common.emit(dict(bench="bench_templates", case=name, info=info, **t.as_dict()))


if __name__ == "__main__":
    main()
