"""Training, evaluation and orbax checkpoints of the grain VAE (§5.1, eq 5.5; capabilities V1, V5, X3).

Training is Adam (optax) on the batch-mean loss of eq 5.5; one epoch is one
jitted `lax.scan` over its batches with the whole image set on the device.
Everything random is derived from the seed: the batch order of epoch e from
(seed, e), the reparameterisation noise of global step s from
``fold_in(key(seed), s)``. So training E epochs in one go or in pieces with
a checkpoint in between (`train(..., checkpoint_dir=...)` resumes from the
latest checkpoint) gives the same parameters.

Checkpoint layout (orbax `CheckpointManager`, one folder per epoch)::

    <dir>/<epoch>/state/   params, optimiser state, epoch, step (StandardSave)
    <dir>/<epoch>/meta/    JSON: VAE config, training config, loss history, granjax version
    <dir>/<epoch>/pca/     latent PCA (mean, components, scale) when saved with one

`save` / `restore` are the same format for a model outside training.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from granjax.io.config import check_fields, param
from granjax.latent.vae import VAE, VAEConfig, kl_divergence, loss_terms, reconstruction_nll

__all__ = ["Checkpoint", "EvalResult", "TrainConfig", "TrainResult", "epoch_permutation", "evaluate",
           "grain_errors", "iou", "make_epoch_fn", "make_optimizer", "restore", "save", "train"]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (the thesis does not give them; these are ordinary VAE choices).

    The ``optim:`` section of the VAE jobs (whose top-level ``seed`` is this seed).
    """

    epochs: int = param(20, ge=0, help="epochs in all (a resumed run counts the epochs already done)")
    batch_size: int = param(64, ge=1, help="images per Adam step")
    learning_rate: float = param(1e-3, gt=0, help="Adam step size")
    beta: float = param(1.0, ge=0, help="weight of the KL term (1 = eq 5.5)")
    seed: int = param(0, ge=0, help="batch order and reparameterisation noise")
    clip_norm: float = param(0.0, ge=0, help="global gradient-norm clip (0 = off)")

    def __post_init__(self):
        check_fields(self)


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Adam with the configured step size (and gradient clipping if ``clip_norm`` > 0)."""
    adam = optax.adam(config.learning_rate)
    return optax.chain(optax.clip_by_global_norm(config.clip_norm), adam) if config.clip_norm > 0 else adam


# --------------------------------------------------------------------------- checkpoints


class Checkpoint(NamedTuple):
    """A restored checkpoint."""

    model: VAE
    opt_state: Any
    """optax state (None if the checkpoint has none)."""
    epoch: int
    step: int
    vae_config: VAEConfig
    train_config: TrainConfig | None
    pca: dict | None
    """{'mean' [d], 'components' [d, d], 'scale' [d]} numpy arrays, or None."""
    history: list


def _manager(directory, *, max_to_keep: int | None = None, read_only: bool = False):
    import orbax.checkpoint as ocp

    # Not orbax's read_only mode (it logs a warning per call); restoring never writes.
    opts = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=not read_only,
                                        enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(directory).absolute(), options=opts,
                                 item_names=("state", "meta", "pca"))


def save(directory, model: VAE, *, epoch: int = 0, step: int = 0, opt_state=None,
         train_config: TrainConfig | None = None, pca: dict | None = None, history=(),
         max_to_keep: int | None = None) -> Path:
    """Save model parameters, optimiser state, configs, history and latent PCA under ``directory/<epoch>``.

    Overwrites an existing checkpoint of the same epoch. Returns the folder.
    """
    import orbax.checkpoint as ocp
    import granjax

    if epoch < 0:
        raise ValueError(f"epoch must be >= 0, got {epoch}")
    params = nnx.state(model, nnx.Param)
    state = {"params": params, "epoch": np.asarray(epoch, np.int64), "step": np.asarray(step, np.int64)}
    if opt_state is not None:
        state["opt_state"] = opt_state
    meta = {"vae_config": dataclasses.asdict(model.config),
            "train_config": None if train_config is None else dataclasses.asdict(train_config),
            "history": [dict(h) for h in history], "has_opt_state": opt_state is not None,
            "has_pca": pca is not None, "granjax": granjax.__version__}
    items = {"state": ocp.args.StandardSave(state), "meta": ocp.args.JsonSave(_jsonable(meta))}
    if pca is not None:
        items["pca"] = ocp.args.StandardSave({k: np.asarray(pca[k]) for k in ("mean", "components", "scale")})
    mgr = _manager(directory, max_to_keep=max_to_keep)
    if epoch in mgr.all_steps():
        mgr.delete(epoch)
    mgr.save(epoch, args=ocp.args.Composite(**items), force=True)
    mgr.wait_until_finished()
    mgr.close()
    return Path(directory) / str(epoch)


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def latest_epoch(directory) -> int | None:
    """The newest checkpointed epoch in ``directory`` (None if none)."""
    if not Path(directory).is_dir():
        return None
    mgr = _manager(directory, read_only=True)
    e = mgr.latest_step()
    mgr.close()
    return e


def restore(directory, *, epoch: int | None = None) -> Checkpoint:
    """Restore a checkpoint written by `save` / `train` (latest epoch unless ``epoch``).

    The model is rebuilt from the stored VAE config, the optimiser state's
    structure from the stored training config; arrays are restored exactly.
    Raises FileNotFoundError if there is no checkpoint.
    """
    import orbax.checkpoint as ocp

    mgr = _manager(directory, read_only=True)
    try:
        epoch = mgr.latest_step() if epoch is None else int(epoch)
        if epoch is None or epoch not in mgr.all_steps():
            raise FileNotFoundError(f"no checkpoint{'' if epoch is None else f' for epoch {epoch}'} in {directory}")
        meta = mgr.restore(epoch, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        cfg = VAEConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["vae_config"].items()})
        tcfg = None if meta["train_config"] is None else TrainConfig(**meta["train_config"])
        abstract = nnx.eval_shape(lambda: VAE(cfg, rngs=nnx.Rngs(0)))
        graphdef, abs_params = nnx.split(abstract, nnx.Param)
        target = {"params": abs_params, "epoch": np.asarray(0, np.int64), "step": np.asarray(0, np.int64)}
        if meta["has_opt_state"]:
            if tcfg is None:
                raise ValueError(f"{directory}: checkpoint has an optimiser state but no training config")
            target["opt_state"] = jax.eval_shape(make_optimizer(tcfg).init, abs_params)
        items = {"state": ocp.args.StandardRestore(target)}
        if meta["has_pca"]:
            items["pca"] = ocp.args.StandardRestore()
        out = mgr.restore(epoch, args=ocp.args.Composite(**items))
    finally:
        mgr.close()
    state = out["state"]
    model = nnx.merge(graphdef, state["params"])
    pca = None if not meta["has_pca"] else {k: np.asarray(v) for k, v in out["pca"].items()}
    return Checkpoint(model=model, opt_state=state.get("opt_state"), epoch=int(state["epoch"]),
                      step=int(state["step"]), vae_config=cfg, train_config=tcfg, pca=pca,
                      history=list(meta["history"]))


# --------------------------------------------------------------------------- training


class TrainResult(NamedTuple):
    model: VAE
    opt_state: Any
    history: list
    """one dict per epoch: epoch, loss, reconstruction, kl (train means), seconds, and eval terms if given."""
    timing: dict
    """compile_s (first epoch's compile), run_s (all epochs excluding compile), images_per_s."""


def make_epoch_fn(graphdef, tx, beta: float):
    """The jitted epoch ``(params, opt_state, images, perm, step0, base_key) -> (params, opt_state, mean terms)``.

    One `lax.scan` over the batches ``perm`` [n_batches, batch_size] (`epoch_permutation`)
    of Adam steps ``tx`` on eq 5.5 with KL weight ``beta``; global step s draws its
    reparameterisation noise from ``fold_in(base_key, s)``.
    """
    def epoch(params, opt_state, images, perm, step0, base_key):
        def one(carry, idx):
            p, o, s = carry

            def loss_fn(q):
                terms = loss_terms(nnx.merge(graphdef, q), images[idx], key=jax.random.fold_in(base_key, s),
                                   beta=beta)
                return terms["loss"], terms

            (_, terms), g = jax.value_and_grad(loss_fn, has_aux=True)(p)
            updates, o = tx.update(g, o, p)
            return (optax.apply_updates(p, updates), o, s + 1), terms

        (params, opt_state, _), terms = jax.lax.scan(one, (params, opt_state, step0), perm)
        return params, opt_state, jax.tree.map(jnp.mean, terms)

    return jax.jit(epoch)


def epoch_permutation(n: int, batch_size: int, seed: int, epoch: int) -> np.ndarray:
    """Batch order of an epoch: [n // batch_size, batch_size] image indices, a function of (seed, epoch)."""
    nb = n // batch_size
    if nb == 0:
        raise ValueError(f"batch_size {batch_size} is larger than the training set ({n} images)")
    rng = np.random.default_rng([seed, epoch])
    return rng.permutation(n)[:nb * batch_size].reshape(nb, batch_size).astype(np.int32)


def train(model: VAE, images, *, config: TrainConfig = TrainConfig(), eval_images=None,
          checkpoint_dir=None, checkpoint_every: int = 1, max_to_keep: int | None = 3,
          pca_fn: Callable[[VAE], dict] | None = None,
          progress: Callable[[int, int, str], None] | None = None) -> TrainResult:
    """Train ``model`` on images [N, 64, 64] with Adam on eq 5.5; resumes from ``checkpoint_dir`` if it holds one.

    Args:
      model: the VAE (its parameters are the starting point unless a checkpoint is resumed).
      images: training images, float in [0, 1] (capabilities G5).
      config: `TrainConfig` (epochs is the total, counting resumed epochs).
      eval_images: held-out images; their mean loss terms (z = μ + σε with a
        fixed key) and IoU are added to the history each epoch.
      checkpoint_dir: save every ``checkpoint_every`` epochs and at the end
        (model + optimiser state + configs + history); if it already holds
        checkpoints, training continues from the latest.
      pca_fn: ``pca_fn(model) -> {'mean','components','scale'}`` stored with the final checkpoint.
    Returns a `TrainResult` (the model is updated in place as well).
    """
    images = jnp.asarray(images, dtype=jnp.float32)
    if images.ndim != 3 or images.shape[1:] != (64, 64):
        raise ValueError(f"images must be [N, 64, 64], got shape {images.shape}")
    if checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be >= 1, got {checkpoint_every}")
    tx = make_optimizer(config)
    graphdef, params = nnx.split(model, nnx.Param)
    opt_state = tx.init(params)
    start, step, history = 0, 0, []
    if checkpoint_dir is not None and latest_epoch(checkpoint_dir) is not None:
        ck = restore(checkpoint_dir)
        if ck.vae_config != model.config:
            raise ValueError(f"{checkpoint_dir}: checkpoint VAE config {ck.vae_config} differs from the model's "
                             f"{model.config}")
        if ck.train_config is not None and dataclasses.replace(ck.train_config, epochs=config.epochs) != config:
            raise ValueError(f"{checkpoint_dir}: checkpoint training config {ck.train_config} differs from "
                             f"{config} (other than epochs); use a new checkpoint folder")
        params = nnx.state(ck.model, nnx.Param)
        opt_state = ck.opt_state if ck.opt_state is not None else opt_state
        start, step, history = ck.epoch, ck.step, list(ck.history)
    epoch_fn = make_epoch_fn(graphdef, tx, config.beta)
    base_key = jax.random.key(config.seed)
    n = images.shape[0]
    compile_s, run_s, n_img = 0.0, 0.0, 0
    for e in range(start, config.epochs):
        perm = jnp.asarray(epoch_permutation(n, config.batch_size, config.seed, e))
        t0 = time.perf_counter()
        if e == start:
            lowered = epoch_fn.lower(params, opt_state, images, perm, jnp.int32(step), base_key)
            compiled = lowered.compile()
            compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
        params, opt_state, terms = compiled(params, opt_state, images, perm, jnp.int32(step), base_key)
        terms = {k: float(v) for k, v in terms.items()}
        dt = time.perf_counter() - t0
        run_s += dt
        n_img += perm.size
        step += int(perm.shape[0])
        rec = {"epoch": e + 1, **terms, "seconds": dt}
        if eval_images is not None:
            ev = evaluate(nnx.merge(graphdef, params), eval_images, key=jax.random.key(config.seed + 1))
            rec.update(eval_loss=ev.loss, eval_reconstruction=ev.reconstruction, eval_kl=ev.kl,
                       eval_iou=float(np.mean(ev.iou)))
        history.append(rec)
        if progress is not None:
            progress(e + 1, config.epochs, f"loss {terms['loss']:.1f}")
        last = e + 1 == config.epochs
        if checkpoint_dir is not None and ((e + 1) % checkpoint_every == 0 or last):
            m = nnx.merge(graphdef, params)
            save(checkpoint_dir, m, epoch=e + 1, step=step, opt_state=opt_state, train_config=config,
                 pca=pca_fn(m) if (last and pca_fn is not None) else None, history=history,
                 max_to_keep=max_to_keep)
    nnx.update(model, params)
    timing = {"compile_s": compile_s, "run_s": run_s, "images_per_s": n_img / run_s if run_s > 0 else float("nan")}
    return TrainResult(model=model, opt_state=opt_state, history=history, timing=timing)


# --------------------------------------------------------------------------- evaluation


def iou(a, b, *, threshold: float = 0.5) -> np.ndarray:
    """Intersection over union of the grains (pixels > threshold) of two image stacks [B, H, W] → [B]."""
    a = np.asarray(a) > threshold
    b = np.asarray(b) > threshold
    inter = np.sum(a & b, axis=(-2, -1))
    union = np.sum(a | b, axis=(-2, -1))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)


class EvalResult(NamedTuple):
    loss: float
    """mean eq-5.5 loss with one sample per image (fixed key)."""
    reconstruction: float
    kl: float
    iou: np.ndarray
    """[B] IoU of input vs decode(μ), both thresholded at ½."""
    reconstructions: np.ndarray
    """[B, 64, 64] decode(μ)."""
    mu: np.ndarray
    """[B, d] encoder means."""


@nnx.jit
def _eval_batch_terms(model, images, key):
    mu, log_var = model.encoder(images)
    z = mu + jnp.exp(0.5 * log_var) * jax.random.normal(key, mu.shape, mu.dtype)
    rec = reconstruction_nll(model.decoder(z), images)
    return rec, kl_divergence(mu, log_var), jax.nn.sigmoid(model.decoder(mu)), mu


def evaluate(model: VAE, images, *, key=None, batch_size: int = 256) -> EvalResult:
    """Held-out loss terms of eq 5.5, IoU of the mean reconstructions, reconstructions and μ."""
    images = np.asarray(images, dtype=np.float32)
    if images.ndim != 3 or images.shape[1:] != (64, 64) or len(images) == 0:
        raise ValueError(f"images must be a non-empty [B, 64, 64] stack, got shape {images.shape}")
    key = jax.random.key(0) if key is None else key
    rec, kl, recon, mu = [], [], [], []
    for s in range(0, len(images), batch_size):
        r, k, x, m = _eval_batch_terms(model, jnp.asarray(images[s:s + batch_size]), jax.random.fold_in(key, s))
        rec.append(np.asarray(r)); kl.append(np.asarray(k)); recon.append(np.asarray(x)); mu.append(np.asarray(m))
    rec, kl, recon, mu = (np.concatenate(v) for v in (rec, kl, recon, mu))
    return EvalResult(loss=float(np.mean(rec + kl)), reconstruction=float(np.mean(rec)), kl=float(np.mean(kl)),
                      iou=iou(images, recon), reconstructions=recon, mu=mu)


def image_outline(image, *, n_points: int = 256) -> np.ndarray | None:
    """The grain outline [n_points, 2] of an image (largest component, holes filled; pixel units), or None."""
    from granjax.shape import from_image
    from granjax.shape.outline import outline_of, resample_closed

    try:
        t = from_image(image, pixel_size=1.0, keep_largest=True, n_nodes=n_points)
    except ValueError:
        return None
    return resample_closed(outline_of(t), n_points)[0]


def grain_errors(originals, reconstructions, *, n_points: int = 256) -> dict[str, np.ndarray]:
    """(R, C, A) of the grains of two image stacks, both measured through the same image → contour path.

    Returns {'rca_original' [B, 3], 'rca_reconstructed' [B, 3], 'abs_error' [B, 3]};
    rows where a reconstruction has no grain are NaN.
    """
    from granjax.shape.descriptors2d import descriptors_2d

    outs = []
    for stack in (originals, reconstructions):
        outl = [image_outline(im, n_points=n_points) for im in np.asarray(stack)]
        ok = np.array([o is not None for o in outl])
        rca = np.full((len(outl), 3), np.nan)
        if ok.any():
            R, C, A = descriptors_2d(np.stack([o for o in outl if o is not None]))
            rca[ok] = np.stack([np.asarray(R), np.asarray(C), np.asarray(A)], axis=1)
        outs.append(rca)
    return {"rca_original": outs[0], "rca_reconstructed": outs[1], "abs_error": np.abs(outs[1] - outs[0])}
