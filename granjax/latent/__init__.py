"""Learned shape space: a Flax NNX VAE of grain images with a PCA-rotated latent space (§5.1, SPEC V1–V5)."""

from granjax.latent.vae import (
    CPU_CONFIG,
    THESIS_CONFIG,
    VAE,
    VAEConfig,
    decode,
    decode_logits,
    encode,
    kl_divergence,
    loss_terms,
    reconstruction_nll,
    reparameterize,
    vae_loss,
)

__all__ = [
    "CPU_CONFIG", "THESIS_CONFIG", "VAE", "VAEConfig", "decode", "decode_logits", "encode",
    "kl_divergence", "loss_terms", "reconstruction_nll", "reparameterize", "vae_loss",
]
