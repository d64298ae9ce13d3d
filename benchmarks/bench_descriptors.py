"""Benchmark: batched 2D descriptors (R, C, A) of GA-sized populations.

Prints the device, the compile time (first call, including tracing) and the
steady-state run time of `granjax.shape.descriptors.descriptors_2d` for
batches of B outlines with n points, in float32 (the product default) —
outlines per second. Run: ``python benchmarks/bench_descriptors.py``.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from granjax.shape.descriptors import descriptors_2d


def population(rng, batch: int, n: int) -> np.ndarray:
    """GA-like outlines: points on an ellipse (area 300) with radial noise (§5.1)."""
    a = np.sqrt(300 / np.pi / 0.6)
    t = 2 * np.pi * np.arange(n) / n + rng.normal(0, 0.05, (batch, n))
    r = 1 + rng.normal(0, 0.05, (batch, n))
    return np.stack([a * r * np.cos(t), 0.6 * a * r * np.sin(t)], -1).astype(np.float32)


def bench(batch: int, n: int, repeats: int) -> tuple[float, float]:
    x = jnp.asarray(population(np.random.default_rng(0), batch, n))
    t0 = time.perf_counter()
    jax.block_until_ready(descriptors_2d(x))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(descriptors_2d(x))
        times.append(time.perf_counter() - t0)
    return compile_s, float(np.median(times))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--batches", type=int, nargs="+", default=[50, 1000])
    parser.add_argument("--points", type=int, nargs="+", default=[8, 16, 32, 64])
    args = parser.parse_args()
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), "
          f"{len(jax.devices())} device(s), float32, 500 samples per outline")
    print(f"{'B':>6} {'n':>4} {'compile s':>10} {'run ms':>9} {'outlines/s':>11}")
    for batch in args.batches:
        for n in args.points:
            compile_s, run_s = bench(batch, n, args.repeats if batch <= 100 else 5)
            print(f"{batch:>6} {n:>4} {compile_s:>10.2f} {run_s * 1e3:>9.2f} "
                  f"{batch / run_s:>11.0f}")


if __name__ == "__main__":
    main()
