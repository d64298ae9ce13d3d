"""Training lowers the loss; orbax checkpoints restore bit-identically; resume continues the same optimisation."""

import jax
import numpy as np
import pytest
from flax import nnx

from granjax.latent import TrainConfig, VAE, decode, encode, evaluate, iou, restore, save, train
from granjax.latent.train import latest_epoch


def _params(model):
    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model, nnx.Param))]


def test_training_lowers_the_held_out_loss(tiny_images, tiny_trained, make_ellipses, tiny_config):
    held_out = make_ellipses(16, seed=7)
    fresh = VAE(tiny_config, rngs=nnx.Rngs(0))
    before = evaluate(fresh, held_out, key=jax.random.key(5))
    model, result = tiny_trained
    after = evaluate(model, held_out, key=jax.random.key(5))
    losses = [h["loss"] for h in result.history]
    # An untrained decoder outputs ≈ ½ everywhere: −log ½ × 4096 px ≈ 2839 nats per image. A VAE that
    # learned the ellipses must beat that by far; we ask for a 3× lower held-out loss (the tiny model
    # reaches ≈ 6× here) and a clearly better IoU than the untrained model.
    assert before.loss > 2000
    assert after.loss < before.loss / 3
    assert losses[-1] < losses[0] / 3
    assert np.mean(after.iou) > 0.9 > np.mean(before.iou)


def test_iou_of_hand_masks():
    a = np.zeros((1, 4, 4)); a[0, :2, :2] = 1  # 4 px
    b = np.zeros((1, 4, 4)); b[0, :2, 1:3] = 1  # 4 px, 2 shared
    np.testing.assert_allclose(iou(a, b), [2 / 6])
    np.testing.assert_allclose(iou(a, a), [1.0])


def test_checkpoint_restore_is_bit_identical(tmp_path, tiny_trained, tiny_images, tiny_config):
    model, result = tiny_trained
    pca = {"mean": np.arange(4.0), "components": np.eye(4)[::-1], "scale": np.array([3.0, 2.0, 1.0, 0.5])}
    cfg = TrainConfig(epochs=60, batch_size=16, learning_rate=1e-2, seed=0)
    save(tmp_path / "ck", model, epoch=60, step=240, opt_state=result.opt_state, train_config=cfg, pca=pca,
         history=result.history)
    ck = restore(tmp_path / "ck")
    assert (ck.epoch, ck.step, ck.vae_config, ck.train_config) == (60, 240, tiny_config, cfg)
    for a, b in zip(_params(model), _params(ck.model)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    for a, b in zip(jax.tree.leaves(result.opt_state), jax.tree.leaves(ck.opt_state)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    z = np.random.default_rng(0).standard_normal((5, 4)).astype(np.float32)
    assert np.array_equal(np.asarray(decode(model, z)), np.asarray(decode(ck.model, z)))
    assert np.array_equal(np.asarray(encode(model, tiny_images[:5])[0]), np.asarray(encode(ck.model, tiny_images[:5])[0]))
    for k in pca:
        assert np.array_equal(ck.pca[k], pca[k])
    assert [h["loss"] for h in ck.history] == [h["loss"] for h in result.history]


def test_restore_without_checkpoint_raises(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        restore(tmp_path / "nothing")


def test_resume_continues_the_same_optimisation(tmp_path, tiny_images, tiny_config):
    cfg = TrainConfig(epochs=4, batch_size=16, learning_rate=3e-3, seed=3)
    straight = VAE(tiny_config, rngs=nnx.Rngs(4))
    train(straight, tiny_images, config=cfg)
    first = VAE(tiny_config, rngs=nnx.Rngs(4))
    train(first, tiny_images, config=TrainConfig(epochs=2, batch_size=16, learning_rate=3e-3, seed=3),
          checkpoint_dir=tmp_path / "ck")
    assert latest_epoch(tmp_path / "ck") == 2
    # a new model with other weights: everything must come from the checkpoint
    resumed = VAE(tiny_config, rngs=nnx.Rngs(99))
    res = train(resumed, tiny_images, config=cfg, checkpoint_dir=tmp_path / "ck")
    assert [h["epoch"] for h in res.history] == [1, 2, 3, 4]
    assert latest_epoch(tmp_path / "ck") == 4
    # same batches, same noise keys, same Adam state: identical arithmetic on one CPU → bit-identical
    for a, b in zip(_params(straight), _params(resumed)):
        assert np.array_equal(a, b)


def test_resume_refuses_another_training_config(tmp_path, tiny_images, tiny_config):
    m = VAE(tiny_config, rngs=nnx.Rngs(0))
    train(m, tiny_images[:16], config=TrainConfig(epochs=1, batch_size=16), checkpoint_dir=tmp_path / "ck")
    with pytest.raises(ValueError, match="training config"):
        train(m, tiny_images[:16], config=TrainConfig(epochs=2, batch_size=16, learning_rate=0.1),
              checkpoint_dir=tmp_path / "ck")


@pytest.mark.parametrize("bad", [dict(batch_size=0), dict(learning_rate=0.0), dict(beta=-1.0)])
def test_train_config_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="TrainConfig"):
        TrainConfig(**bad)
