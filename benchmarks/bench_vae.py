"""Training throughput of the grain VAE: CPU-sized vs thesis-sized model (Tables 5.2 / 5.3).

One jitted training epoch (a `lax.scan` over batches, `granjax.latent.train`) is lowered and
compiled (compile time apart), then run ``--repeats`` times (median and best): images/s and
the time per epoch of the thesis's 10,000-image set. Random 64 × 64 images: the cost does
not depend on the pixel values. float32.

    python -m benchmarks.bench_vae [--images 256] [--batch 64] [--repeats 2] [--only cpu|thesis]
    python -m benchmarks.bench_vae --quick      # CPU model, 64 images, batch 32, 1 repeat
"""

import argparse

import jax
import numpy as np
from flax import nnx

from benchmarks import common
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
    key = jax.random.key(0)
    compiled, lower_s, compile_s = common.compile_jit(fn, params, opt_state, images, perm,
                                                      jax.numpy.int32(0), key)
    state = [params, opt_state, 0]

    def epoch():  # the trained parameters carry over, as in training
        p, o, r = state
        p, o, terms = compiled(p, o, images, perm, jax.numpy.int32(r), key)
        state[:] = [p, o, r + 1]
        return terms

    t = common.time_calls(epoch, repeats=repeats)
    t.lower_s, t.compile_s = lower_s, compile_s
    ips = perm.size / t.median
    return {"params": count_params(model), "images_per_s": ips, "epoch_10k_s": 10000 / ips,
            "images_per_epoch": int(perm.size), **t.as_dict()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=256)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--only", choices=("cpu", "thesis"))
    ap.add_argument("--quick", action="store_true", help="CPU model, 64 images, batch 32, 1 repeat")
    a = ap.parse_args()
    if a.quick:
        a.images, a.batch, a.repeats, a.only = 64, 32, 1, "cpu"
    common.set_precision("float32")
    common.print_header("bench_vae", images=a.images, batch=a.batch, repeats=a.repeats)
    for name, cfg in (("cpu", CPU_CONFIG), ("thesis", THESIS_CONFIG)):
        if a.only and a.only != name:
            continue
        r = bench(cfg, a.images, a.batch, a.repeats)
        print(f"{name:7s} widths={cfg.widths} d={cfg.latent_dim} params={r['params']:,}  "
              f"compile {r['compile_s']:.1f} s  epoch of {r['images_per_epoch']} images "
              f"{r['median']:.2f} s (median of {len(r['samples'])})  -> "
              f"{r['images_per_s']:.1f} images/s, {r['epoch_10k_s']:.0f} s per 10,000-image epoch",
              flush=True)
        common.emit(dict(bench="bench_vae", model=name, widths=list(cfg.widths),
                         latent_dim=cfg.latent_dim, **r))


if __name__ == "__main__":
    main()
