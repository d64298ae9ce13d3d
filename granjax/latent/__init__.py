"""Learned shape space: a Flax NNX VAE of grain images with a PCA-rotated latent space (§5.1, capabilities V1–V5).

Public API: `VAE` (Tables 5.2 / 5.3), `encode`, `decode`, the loss of eq 5.5
(`loss_terms`), `train` (optax, resumable), `evaluate`, `save` / `restore`
(orbax: model, optimiser state, configs, latent PCA), `LatentSpace`
(`fit_pca`, `to_latent`, `from_latent`, `subspace_grid`, `to_template`,
`smooth_template`), `check_physical`, `physicality_report`, and the
differentiable image → template path of `granjax.latent.contour`.
"""

from granjax.latent.contour import contour_points, contour_topology, polygon_properties, smooth_template
from granjax.latent.space import SUBSPACE_S, LatentSpace, Physicality, check_physical, physicality_report
from granjax.latent.train import (
    Checkpoint,
    EvalResult,
    TrainConfig,
    TrainResult,
    evaluate,
    grain_errors,
    iou,
    make_optimizer,
    restore,
    save,
    train,
)
from granjax.latent.vae import (
    CPU_CONFIG,
    THESIS_CONFIG,
    VAE,
    VAEConfig,
    abstract_vae,
    count_params,
    decode,
    decode_logits,
    encode,
    kl_divergence,
    layer_shapes,
    loss_terms,
    reconstruction_nll,
    reparameterize,
    vae_loss,
)

__all__ = [
    "CPU_CONFIG", "THESIS_CONFIG", "VAE", "VAEConfig", "abstract_vae", "count_params", "decode", "decode_logits",
    "encode", "layer_shapes",
    "kl_divergence", "loss_terms", "reconstruction_nll", "reparameterize", "vae_loss",
    "Checkpoint", "EvalResult", "TrainConfig", "TrainResult", "evaluate", "grain_errors", "iou",
    "make_optimizer", "restore", "save", "train",
    "SUBSPACE_S", "LatentSpace", "Physicality", "check_physical", "physicality_report",
    "contour_points", "contour_topology", "polygon_properties", "smooth_template",
]
