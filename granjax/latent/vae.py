"""The convolutional VAE of grain images (Tables 5.2 / 5.3, eq 5.5; capabilities V1).

Architecture (thesis sizes; ``widths`` and ``latent_dim`` are configurable so a
CPU-sized model exists beside the thesis-sized one):

Encoder (Table 5.2), input [64, 64, 1]::

    conv k4 s2 p2, ReLU  →  widths[0] × 33 × 33     (64)
    conv k4 s2 p2, ReLU  →  widths[1] × 17 × 17     (128)
    conv k4 s2 p2, ReLU  →  widths[2] ×  9 ×  9     (256)
    conv k4 s2 p2, ReLU  →  widths[3] ×  5 ×  5     (512)
    conv k4 s2 p2, ReLU  →  widths[4] ×  3 ×  3     (1024)
    global average pool  →  widths[4]
    linear (no activation) → hidden                 (2048)
    linear → μ [d], linear → log σ² [d]              (d = 20)

Decoder (Table 5.3), input z [d]::

    linear (no activation) → widths[4], reshaped to 1 × 1
    transposed conv k3 s2, ReLU → widths[3] ×  3 ×  3   (512)
    transposed conv k3 s2, ReLU → widths[2] ×  7 ×  7   (256)
    transposed conv k3 s2, ReLU → widths[1] × 15 × 15   (128)
    transposed conv k3 s2, ReLU → widths[0] × 31 × 31   (64)
    transposed conv k4 s2, sigmoid → 1 × 64 × 64

Readings (the tables are silent or ambiguous): the second encoder head is the
log-variance log σ² (the parameterisation of the code the thesis cites, Rath
2021), not σ itself; the transposed convolutions use no padding (``VALID``),
which is what reproduces the table's output sizes 3, 7, 15, 31, 64; the
decoder returns logits and `decode` applies the sigmoid, so the Bernoulli
log-likelihood of eq 5.5 is computed stably from logits.

Arrays are NHWC: images [B, 64, 64] (grain white = 1 on black = 0, capabilities G5),
the channel axis is added inside.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from granjax.io.config import check_fields, param

__all__ = ["VAE", "VAEConfig", "CPU_CONFIG", "THESIS_CONFIG", "abstract_vae", "count_params", "decode",
           "decode_logits", "encode", "layer_shapes",
           "kl_divergence", "loss_terms", "reconstruction_nll", "reparameterize", "vae_loss"]

IMAGE_SIZE = 64


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """Sizes of the VAE (Tables 5.2 / 5.3); the ``model:`` section of the VAE jobs."""

    widths: tuple[int, ...] = param((64, 128, 256, 512, 1024), ge=1,
                                    help="channels of the 5 encoder convolutions; the decoder mirrors widths[3::-1]")
    hidden: int = param(2048, ge=1, help="width of the encoder's linear layer after the pool")
    latent_dim: int = param(20, ge=1, help="d, the latent size")

    def __post_init__(self):
        if len(self.widths) != 5 or not all(int(w) == w for w in self.widths):
            raise ValueError(f"VAEConfig.widths must be 5 positive integers (Table 5.2), got {self.widths}")
        for name in ("hidden", "latent_dim"):
            if int(getattr(self, name)) != getattr(self, name):
                raise ValueError(f"VAEConfig.{name} must be an integer, got {getattr(self, name)!r}")
        check_fields(self)
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))


THESIS_CONFIG = VAEConfig()
"""Tables 5.2 / 5.3 exactly: widths 64…1024, hidden 2048, d = 20 (GPU-sized)."""
CPU_CONFIG = VAEConfig(widths=(8, 16, 32, 64, 128), hidden=256, latent_dim=20)
"""Same layers with widths ÷ 8 (about 1/64 of the thesis model's multiply-adds and weights)."""


_LECUN_NORMAL = nnx.initializers.lecun_normal()


def conv_kernel_init(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
    """Flax's default kernel initializer (LeCun normal: truncated normal, variance 1 / fan-in)
    for a convolution kernel [*window, in, out], drawn as the [prod(window)·in, out] matrix
    and reshaped: the same fan-in, the same random bits in the same row-major order, hence
    the same values (tested). XLA's CPU compiler takes seconds for JAX's threefry random bits
    over a 4-D shape and a fraction of that over a 2-D one, which keeps building the VAE's
    initial parameters to a few seconds of compiles (benchmarks/bench_vae.py)."""
    shape = tuple(int(v) for v in shape)
    return _LECUN_NORMAL(key, (int(np.prod(shape[:-1])), shape[-1]), dtype).reshape(shape)


class Encoder(nnx.Module):
    """Image [B, 64, 64] → (μ [B, d], log σ² [B, d]) (Table 5.2)."""

    def __init__(self, config: VAEConfig, *, rngs: nnx.Rngs):
        chans = (1,) + config.widths
        self.convs = nnx.List([
            nnx.Conv(cin, cout, kernel_size=(4, 4), strides=(2, 2), padding=((2, 2), (2, 2)),
                      kernel_init=conv_kernel_init, rngs=rngs)
            for cin, cout in zip(chans[:-1], chans[1:])])
        self.hidden = nnx.Linear(config.widths[-1], config.hidden, rngs=rngs)
        self.mu = nnx.Linear(config.hidden, config.latent_dim, rngs=rngs)
        self.log_var = nnx.Linear(config.hidden, config.latent_dim, rngs=rngs)

    def features(self, images: jax.Array) -> list[jax.Array]:
        """Activations after each convolution (for shape checks)."""
        x = images[..., None]
        out = []
        for conv in self.convs:
            x = jax.nn.relu(conv(x))
            out.append(x)
        return out

    def __call__(self, images: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = self.features(images)[-1]
        h = self.hidden(jnp.mean(x, axis=(-3, -2)))
        return self.mu(h), self.log_var(h)


class Decoder(nnx.Module):
    """z [B, d] → logits [B, 64, 64] (Table 5.3; `decode` applies the sigmoid)."""

    def __init__(self, config: VAEConfig, *, rngs: nnx.Rngs):
        w = config.widths
        self.linear = nnx.Linear(config.latent_dim, w[-1], rngs=rngs)
        chans = (w[4], w[3], w[2], w[1], w[0])
        self.deconvs = nnx.List([
            nnx.ConvTranspose(cin, cout, kernel_size=(3, 3), strides=(2, 2), padding="VALID",
                              kernel_init=conv_kernel_init, rngs=rngs)
            for cin, cout in zip(chans[:-1], chans[1:])])
        self.out = nnx.ConvTranspose(w[0], 1, kernel_size=(4, 4), strides=(2, 2), padding="VALID",
                                     kernel_init=conv_kernel_init, rngs=rngs)

    def features(self, z: jax.Array) -> list[jax.Array]:
        """Activations after each transposed convolution, the last being the logits [B, 64, 64, 1]."""
        x = self.linear(z)[..., None, None, :]
        out = []
        for deconv in self.deconvs:
            x = jax.nn.relu(deconv(x))
            out.append(x)
        out.append(self.out(x))
        return out

    def __call__(self, z: jax.Array) -> jax.Array:
        return self.features(z)[-1][..., 0]


class VAE(nnx.Module):
    """Convolutional VAE of 64×64 grain images (§5.1, Tables 5.2 / 5.3, Fig 5.4).

    ``VAE(config, rngs=nnx.Rngs(seed))``; ``model(images, key=key)`` →
    (logits [B, 64, 64], μ [B, d], log σ² [B, d]) with z = μ + σ ⊙ ε drawn
    with ``key`` (the reparameterisation of §5.1).
    """

    def __init__(self, config: VAEConfig = CPU_CONFIG, *, rngs: nnx.Rngs):
        self.config = config
        self.encoder = Encoder(config, rngs=rngs)
        self.decoder = Decoder(config, rngs=rngs)

    def __call__(self, images: jax.Array, *, key: jax.Array):
        mu, log_var = self.encoder(images)
        z = reparameterize(mu, log_var, key=key)
        return self.decoder(z), mu, log_var


def _check_images(images) -> jax.Array:
    images = jnp.asarray(images)
    if images.ndim == 2:
        images = images[None]
    if images.ndim != 3 or images.shape[1:] != (IMAGE_SIZE, IMAGE_SIZE):
        raise ValueError(f"images must be [B, {IMAGE_SIZE}, {IMAGE_SIZE}] (or one [64, 64] image), "
                         f"got shape {images.shape}")
    return images


def encode(model: VAE, images) -> tuple[jax.Array, jax.Array]:
    """Encoder means and log-variances of images: [B, 64, 64] → (μ [B, d], log σ² [B, d]) (Table 5.2)."""
    return model.encoder(_check_images(images))


def decode_logits(model: VAE, z) -> jax.Array:
    """Decoder logits of latent vectors z [B, d] (or [d]) → [B, 64, 64] (or [64, 64]) (Table 5.3)."""
    z = jnp.asarray(z)
    if z.shape[-1] != model.config.latent_dim or z.ndim not in (1, 2):
        raise ValueError(f"z must be [d] or [B, d] with d = {model.config.latent_dim}, got shape {z.shape}")
    out = model.decoder(z[None] if z.ndim == 1 else z)
    return out[0] if z.ndim == 1 else out


def decode(model: VAE, z) -> jax.Array:
    """Decoded images (pixel probabilities in (0, 1)) of z [B, d] or [d] (Table 5.3, sigmoid output)."""
    return jax.nn.sigmoid(decode_logits(model, z))


def reparameterize(mu, log_var, *, key) -> jax.Array:
    """z = μ + σ ⊙ ε, ε ~ N(0, I), σ = exp(½ log σ²) (§5.1); differentiable in μ and log σ²."""
    eps = jax.random.normal(key, jnp.shape(mu), dtype=jnp.result_type(mu))
    return mu + jnp.exp(0.5 * log_var) * eps


def reconstruction_nll(logits, images) -> jax.Array:
    """−log p(x | z) of a Bernoulli decoder per image: Σ_pixels BCE(sigmoid(logits), x) → [B] (eq 5.5, term 1).

    Grey (antialiased) targets x ∈ [0, 1] are allowed; the value is then the
    cross-entropy, minimal (not zero) at sigmoid(logits) = x.
    """
    per_pixel = jnp.logaddexp(0.0, logits) - images * logits  # = −x log p − (1−x) log(1−p)
    return jnp.sum(per_pixel, axis=(-2, -1))


def kl_divergence(mu, log_var) -> jax.Array:
    """KL(N(μ, σ²) ‖ N(0, I)) = −½ Σ (1 + log σ² − μ² − σ²) per sample → [B] (eq 5.5, term 2)."""
    return -0.5 * jnp.sum(1.0 + log_var - mu**2 - jnp.exp(log_var), axis=-1)


def loss_terms(model: VAE, images, *, key, beta: float = 1.0) -> dict[str, jax.Array]:
    """Batch-mean loss of eq 5.5 with its two terms: {'loss', 'reconstruction', 'kl'} (scalars).

    loss = mean_i [−log p(x_i | z_i) + β KL(q(z | x_i) ‖ N(0, I))], one
    reparameterised sample z_i per image (β = 1 is eq 5.5).
    """
    images = _check_images(images)
    logits, mu, log_var = model(images, key=key)
    rec = jnp.mean(reconstruction_nll(logits, images))
    kl = jnp.mean(kl_divergence(mu, log_var))
    return {"loss": rec + beta * kl, "reconstruction": rec, "kl": kl}


def vae_loss(model: VAE, images, *, key, beta: float = 1.0) -> jax.Array:
    """Scalar batch-mean loss of eq 5.5 (see `loss_terms`)."""
    return loss_terms(model, images, key=key, beta=beta)["loss"]


def abstract_vae(config: VAEConfig = CPU_CONFIG) -> VAE:
    """The `VAE` with shape-only parameters (`nnx.eval_shape`): for shapes and counts without computing."""
    return nnx.eval_shape(lambda: VAE(config, rngs=nnx.Rngs(0)))


def count_params(model: VAE) -> int:
    """Number of trainable parameters (works on an `abstract_vae`)."""
    return int(sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param))))


def layer_shapes(model: VAE, batch: int = 1) -> dict[str, list[tuple[int, ...]]]:
    """Per-layer output shapes [B, H, W, C] / [B, d], by `jax.eval_shape` (works on an `abstract_vae`)."""
    graphdef, state = nnx.split(model)
    x = jax.ShapeDtypeStruct((batch, IMAGE_SIZE, IMAGE_SIZE), jnp.float32)
    z = jax.ShapeDtypeStruct((batch, model.config.latent_dim), jnp.float32)
    enc = jax.eval_shape(lambda st, a: nnx.merge(graphdef, st).encoder.features(a), state, x)
    mu = jax.eval_shape(lambda st, a: nnx.merge(graphdef, st).encoder(a), state, x)
    dec = jax.eval_shape(lambda st, a: nnx.merge(graphdef, st).decoder.features(a), state, z)
    return {"encoder": [tuple(s.shape) for s in enc] + [tuple(m.shape) for m in mu],
            "decoder": [tuple(s.shape) for s in dec]}
