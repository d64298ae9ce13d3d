"""The ``vae_train`` and ``vae_latent_dim`` jobs of `granjax run` (capabilities V1–V5, X1–X3).

``vae_train``: build (or load from cache) the image set, split off held-out
grains, train the VAE with orbax checkpoints in the run folder (``granjax run
--resume RUN`` continues), evaluate held-out reconstruction (loss terms of eq
5.5, IoU, (R, C, A) error of the reconstructed grains), fit the latent PCA,
picture the decoded grid over S of eq 5.6 (fig 5.1c) and report where in z_L
decodes stop being physical.

``vae_latent_dim``: the same training for several latent sizes d and the
held-out reconstruction quality vs d (§5.1: "d = 20 is the lowest value of d
necessary for successful reconstruction").
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from granjax.io.config import param
from granjax.jobs.registry import JobSpec
from granjax.latent.train import TrainConfig
from granjax.latent.vae import CPU_CONFIG, VAEConfig

__all__ = ["DataConfig", "VAE_LATENT_DIM_JOB", "VAE_TRAIN_JOB", "VaeLatentDimConfig", "VaeTrainConfig",
           "vae_latent_dim_job", "vae_train_job"]


@dataclass(frozen=True)
class DataConfig:
    """The grain image set (`granjax.latent.data.build_dataset`)."""

    n_fourier: int = param(600, ge=0, help="random smooth star-shaped outlines")
    n_ga: int = param(0, ge=0, help="GA clone targets uniform over (R, C, A) (only successful clones are kept)")
    ga_max_generations: int = param(80, ge=1, help="GA generation limit (thesis: 500)")
    library: str = param("", help="a saved shape library (.npz, e.g. an rca_sweep run's library.npz) "
                                  "whose successful clones join the data set")
    max_library: int = param(0, ge=0, help="use at most this many of the library's successful clones (0: all)")
    holdout: float = param(0.1, gt=0, lt=1, help="held-out fraction")
    cache_dir: str = param("runs/.cache/latent", help="where generated image sets are cached")


@dataclass(frozen=True)
class VaeTrainConfig:
    """Config of the ``vae_train`` job."""

    seed: int = param(0, ge=0, help="seed of the data set, the split, the initial weights and training")
    data: DataConfig = param(default_factory=DataConfig)
    model: VAEConfig = param(default_factory=lambda: CPU_CONFIG,
                             help="granjax.latent.VAEConfig (default: CPU_CONFIG, the thesis widths ÷ 8)")
    optim: TrainConfig = param(default_factory=TrainConfig, exclude=("seed",),
                               help="granjax.latent.TrainConfig (its seed: the top-level seed)")
    checkpoint_every: int = param(5, ge=1, help="epochs between checkpoints")
    pixel_size: float = param(0.045, gt=0, unit="m", help="pixel edge length of decoded grains (thesis 0.045)")
    n_rca: int = param(64, ge=0, help="held-out grains whose (R, C, A) error is measured")
    physicality_directions: int = param(32, ge=1, help="random z_L directions for the physicality report")
    physicality_radii: tuple[float, ...] = param((0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0), ge=0,
                                                 help="max-norm radii |z_L|∞ probed")


@dataclass(frozen=True)
class VaeLatentDimConfig:
    """Config of the ``vae_latent_dim`` job."""

    seed: int = param(0, ge=0, help="seed of the data set, the split, the initial weights and training")
    data: DataConfig = param(default_factory=DataConfig)
    model: VAEConfig = param(default_factory=lambda: CPU_CONFIG,
                             help="granjax.latent.VAEConfig (latent_dim: each of latent_dims in turn)")
    optim: TrainConfig = param(default_factory=TrainConfig, exclude=("seed",),
                               help="granjax.latent.TrainConfig (its seed: the top-level seed)")
    checkpoint_every: int = param(5, ge=1, help="epochs between checkpoints")
    latent_dims: tuple[int, ...] = param((2, 4, 8, 20), ge=1, help="d values to train")
    n_rca: int = param(48, ge=0)


def _dataset(cfg, progress):
    from granjax.latent.data import build_dataset, split

    ds = build_dataset(n_fourier=cfg.data.n_fourier, n_ga=cfg.data.n_ga, seed=cfg.seed,
                       cache_dir=cfg.data.cache_dir, ga_params={"max_generations": cfg.data.ga_max_generations},
                       library=cfg.data.library, max_library=cfg.data.max_library,
                       progress=progress)
    train_idx, test_idx = split(len(ds), cfg.data.holdout, seed=cfg.seed)
    return ds, train_idx, test_idx


def _fit(cfg, vcfg: VAEConfig, images, held_out, ckpt_dir, progress):
    from flax import nnx

    from granjax.latent import VAE, LatentSpace, train

    tcfg = dataclasses.replace(cfg.optim, seed=cfg.seed)
    model = VAE(vcfg, rngs=nnx.Rngs(cfg.seed))
    res = train(model, images, config=tcfg, eval_images=held_out[:256], checkpoint_dir=ckpt_dir,
                checkpoint_every=cfg.checkpoint_every,
                pca_fn=lambda m: LatentSpace.fit_pca(m, images).pca(), progress=progress)
    return model, res, tcfg


def _quality(model, held_out, n_rca):
    from granjax.latent import evaluate, grain_errors

    ev = evaluate(model, held_out)
    out = {"loss": ev.loss, "reconstruction": ev.reconstruction, "kl": ev.kl,
           "iou_mean": float(np.mean(ev.iou)), "iou_median": float(np.median(ev.iou)),
           "iou_p10": float(np.percentile(ev.iou, 10)), "n_held_out": int(len(held_out))}
    if n_rca:
        k = min(n_rca, len(held_out))
        ge = grain_errors(held_out[:k], ev.reconstructions[:k])
        err = ge["abs_error"]
        ok = ~np.isnan(err[:, 0])
        out.update({f"rca_abs_error_{n}": float(np.mean(err[ok, i])) if ok.any() else None
                    for i, n in enumerate("RCA")})
        out["rca_n"] = int(k)
        out["rca_failed"] = int(np.isnan(err[:, 0]).sum())
    return ev, out


def vae_train_job(cfg: VaeTrainConfig, run, progress) -> dict[str, Any]:
    """Train the grain VAE, evaluate it on held-out grains, map the latent space S."""
    from granjax.io.results import device_info
    from granjax.latent import LatentSpace, physicality_report, restore
    from granjax.viz import plot_latent_grid, plot_reconstructions

    t0 = time.perf_counter()
    ds, tr, te = _dataset(cfg, progress)
    run.add_timing("data_s", time.perf_counter() - t0)
    images, held_out = ds.images[tr], ds.images[te]
    model, res, _ = _fit(cfg, cfg.model, images, held_out, run.path / "vae_checkpoints", progress)
    run.add_timing("train_compile_s", res.timing["compile_s"])
    run.add_timing("train_run_s", res.timing["run_s"])
    ck = restore(run.path / "vae_checkpoints")
    space = LatentSpace.from_pca(model, ck.pca)
    ev, quality = _quality(model, held_out, cfg.n_rca)
    # S of eq 5.6 needs d >= 4; smaller latent spaces show the plane of their first two axes
    axes, fixed = ((2, 3), None) if space.dim >= 4 else ((0, 1), {})
    grid, values = space.subspace_grid(axes, fixed=fixed)
    decoded = np.asarray(space.decode(grid))
    where = "S (eq 5.6)" if space.dim >= 4 else "the plane of the first two PCA axes (S needs d ≥ 4)"
    run.plots_dir.mkdir(parents=True, exist_ok=True)
    plot_latent_grid(run.plots_dir / "latent_grid_S.png", decoded, values, axes=axes,
                     title=f"decoded grains over {where}, latent size d = {space.dim}")
    wide, wvalues = space.subspace_grid(axes, fixed=fixed, lo=-8.0, hi=8.0, spacing=1.6)
    plot_latent_grid(run.plots_dir / "latent_grid_S_wide.png", np.asarray(space.decode(wide)), wvalues, axes=axes,
                     title=f"decoded grains over {where} out to ±8, latent size d = {space.dim}")
    from granjax.latent import check_physical

    phys_grid = np.array([[check_physical(im).physical for im in row] for row in decoded])
    report = physicality_report(space, radii=cfg.physicality_radii, n_directions=cfg.physicality_directions,
                                seed=cfg.seed)
    k = min(8, len(held_out))
    run.save_arrays("vae_eval", held_out=held_out[:k], reconstructions=ev.reconstructions[:k],
                    iou=ev.iou, grid=grid, grid_images=decoded, mu_train_pca_scale=space.scale)
    plot_reconstructions(run.plots_dir / "reconstructions.png", held_out[:k], ev.reconstructions[:k],
                         iou=np.asarray(ev.iou)[:k])
    return {"n_images": len(ds), "sources": {s: int((ds.source == s).sum()) for s in np.unique(ds.source)},
            "n_train": int(len(tr)), "n_held_out": int(len(te)), "model": dataclasses.asdict(cfg.model),
            "history": res.history, "timing": res.timing, "held_out": quality,
            "S_grid_physical_fraction": float(phys_grid.mean()), "physicality": report,
            "pca_scale": space.scale.tolist(), "device": device_info().get("device_kind")}


def vae_latent_dim_job(cfg: VaeLatentDimConfig, run, progress) -> dict[str, Any]:
    """Held-out reconstruction quality (IoU, (R, C, A) error) vs latent size d."""
    from granjax.viz import plot_quality_vs_d

    ds, tr, te = _dataset(cfg, progress)
    images, held_out = ds.images[tr], ds.images[te]
    rows = []
    for d in cfg.latent_dims:
        mc = dataclasses.replace(cfg.model, latent_dim=int(d))
        progress.stage(f"d = {d}")
        model, res, _ = _fit(cfg, mc, images, held_out, run.path / f"vae_d{d}", progress)
        _, q = _quality(model, held_out, cfg.n_rca)
        rows.append({"d": int(d), **q, "train_loss": res.history[-1]["loss"], "train_run_s": res.timing["run_s"],
                     "images_per_s": res.timing["images_per_s"]})
        run.write_results({"rows": rows})
    run.plots_dir.mkdir(parents=True, exist_ok=True)
    plot_quality_vs_d(run.plots_dir / "quality_vs_d.png", rows)
    return {"rows": rows, "n_train": int(len(tr)), "n_held_out": int(len(te))}


VAE_TRAIN_JOB = JobSpec(name="vae_train", func=vae_train_job, schema=VaeTrainConfig)
"""The ``vae_train`` job (its description: `granjax.jobs.registry.BUILTIN_JOBS`)."""
VAE_LATENT_DIM_JOB = JobSpec(name="vae_latent_dim", func=vae_latent_dim_job, schema=VaeLatentDimConfig)
"""The ``vae_latent_dim`` job (its description: `granjax.jobs.registry.BUILTIN_JOBS`)."""
