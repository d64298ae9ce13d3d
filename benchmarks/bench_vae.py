"""Training throughput of the grain VAE: CPU-sized vs thesis-sized model (Tables 5.2 / 5.3).

Prints the device, the compile time of one jitted training epoch (a `lax.scan`
over batches) and the run time of the compiled epoch, as images/s and the
time per epoch of the thesis's 10,000-image set. Random images: the cost
does not depend on the pixel values.

    python benchmarks/bench_vae.py [--images 256] [--batch 64] [--repeats 2] [--only cpu|thesis]
"""

import argparse
import time

import jax
import numpy as np
from flax import nnx

from granjax.latent import CPU_CONFIG, THESIS_CONFIG, VAE
from granjax.latent.train import TrainConfig, epoch_permutation as _perm, make_epoch_fn as _epoch_fn, make_optimizer
from granjax.latent.vae import count_params


def bench(config, n_images, batch, repeats):
    model = VAE(config, rngs=nnx.Rngs(0))
    tc = TrainConfig(batch_size=batch)
    tx = make_optimizer(tc)
    graphdef, params = nnx.split(model, nnx.Param)
    opt_state = tx.init(params)
    images = jax.numpy.asarray(np.random.default_rng(0).random((n_images, 64, 64), dtype=np.float32))
    perm = jax.numpy.asarray(_perm(n_images, batch, 0, 0))
    fn = _epoch_fn(graphdef, tx, 1.0)
    t0 = time.perf_counter()
    compiled = fn.lower(params, opt_state, images, perm, jax.numpy.int32(0), jax.random.key(0)).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        params, opt_state, terms = compiled(params, opt_state, images, perm, jax.numpy.int32(r), jax.random.key(0))
        jax.block_until_ready(terms)
        times.append(time.perf_counter() - t0)
    best = min(times)
    ips = perm.size / best
    return {"params": count_params(model), "compile_s": compile_s, "epoch_s": best, "images_per_s": ips,
            "epoch_10k_s": 10000 / ips}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=256)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--only", choices=("cpu", "thesis"))
    a = ap.parse_args()
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), {len(jax.devices())} device(s)")
    for name, cfg in (("cpu", CPU_CONFIG), ("thesis", THESIS_CONFIG)):
        if a.only and a.only != name:
            continue
        r = bench(cfg, a.images, a.batch, a.repeats)
        print(f"{name:7s} widths={cfg.widths} d={cfg.latent_dim} params={r['params']:,}  compile {r['compile_s']:.1f} s  "
              f"epoch of {a.images // a.batch * a.batch} images {r['epoch_s']:.2f} s  -> {r['images_per_s']:.1f} images/s, "
              f"{r['epoch_10k_s']:.0f} s per 10,000-image epoch", flush=True)


if __name__ == "__main__":
    main()
