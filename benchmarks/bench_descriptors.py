"""Batched 2D descriptors (R, C, A) of GA-sized populations: compile time and outlines/s.

`granjax.shape.descriptors.descriptors_2d` on batches of B outlines of n points (points on
an ellipse of area 300 with radial noise, as a GA population), float32 (the product
default), 500 samples per outline. The first call (tracing and compiling inside
`descriptors_2d`) is printed apart from the steady state: the median of ``--repeats``
calls (5 for batches above 100).

    python -m benchmarks.bench_descriptors
    python -m benchmarks.bench_descriptors --quick      # B = 50, n = 8 16, 3 repeats
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks import common


def population(rng, batch: int, n: int) -> np.ndarray:
    """GA-like outlines: points on an ellipse (area 300) with radial noise (§5.1)."""
    a = np.sqrt(300 / np.pi / 0.6)
    t = 2 * np.pi * np.arange(n) / n + rng.normal(0, 0.05, (batch, n))
    r = 1 + rng.normal(0, 0.05, (batch, n))
    return np.stack([a * r * np.cos(t), 0.6 * a * r * np.sin(t)], -1).astype(np.float32)


def bench(batch: int, n: int, repeats: int) -> common.Timing:
    import jax.numpy as jnp
    from granjax.shape.descriptors import descriptors_2d

    x = jnp.asarray(population(np.random.default_rng(0), batch, n))
    return common.first_and_runs(lambda: descriptors_2d(x), repeats=repeats)[0]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--batches", type=int, nargs="+", default=[50, 1000])
    parser.add_argument("--points", type=int, nargs="+", default=[8, 16, 32, 64])
    parser.add_argument("--quick", action="store_true", help="B = 50, n = 8 16, 3 repeats")
    args = parser.parse_args()
    if args.quick:
        args.batches, args.points, args.repeats = [50], [8, 16], 3
    common.set_precision("float32")
    common.print_header("bench_descriptors", samples_per_outline=500)
    print(f"{'B':>6} {'n':>4} {'first call s':>12} {'run ms':>9} {'outlines/s':>11}")
    for batch in args.batches:
        for n in args.points:
            t = bench(batch, n, args.repeats if batch <= 100 else min(args.repeats, 5))
            print(f"{batch:>6} {n:>4} {t.compile_s:>12.2f} {t.median * 1e3:>9.2f} "
                  f"{batch / t.median:>11.0f}", flush=True)
            common.emit(dict(bench="bench_descriptors", batch=batch, points=n,
                             outlines_per_s=batch / t.median, **t.as_dict()))


if __name__ == "__main__":
    main()
