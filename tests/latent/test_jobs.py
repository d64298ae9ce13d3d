"""The vae_train and vae_latent_dim jobs end to end on tiny configs (data → train → checkpoints →
evaluation → S grid, reconstructions, quality against d) and their pictures."""

import json

import numpy as np
import pytest

from granjax.jobs import run_config
from granjax.latent import restore


def assert_png(path):
    """``path`` is a PNG picture that decodes, and something is drawn on it (not a blank canvas)."""
    from matplotlib.image import imread

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    img = imread(path)
    assert img.ndim == 3 and min(img.shape[:2]) >= 100, f"{path}: {img.shape}"
    assert (img[..., :3] < 0.9).any(-1).mean() > 0.005, f"{path} is blank"


@pytest.mark.slow
def test_vae_train_job_writes_a_resumable_run(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(f"""
job: vae_train
seed: 0
data: {{n_fourier: 40, n_ga: 0, holdout: 0.2, cache_dir: "{tmp_path / 'cache'}"}}
model: {{widths: [2, 4, 4, 8, 8], hidden: 8, latent_dim: 4}}
optim: {{epochs: 2, batch_size: 16, learning_rate: 0.01}}
checkpoint_every: 1
n_rca: 4
physicality_directions: 2
physicality_radii: [0.0, 8.0]
""")
    run = run_config(cfg, out=tmp_path / "runs", progress=False)
    res = json.loads((run.path / "results.json").read_text())
    assert res["n_train"] == 32 and res["n_held_out"] == 8  # 20 % of 40 held out
    assert [h["epoch"] for h in res["history"]] == [1, 2]
    assert 0 <= res["held_out"]["iou_mean"] <= 1
    assert sorted(p.name for p in (run.path / "plots").glob("*.png")) == [
        "latent_grid_S.png", "latent_grid_S_wide.png", "reconstructions.png"]
    for p in (run.path / "plots").glob("*.png"):
        assert_png(p)
    ck = restore(run.path / "vae_checkpoints")
    assert ck.epoch == 2 and ck.pca["components"].shape == (4, 4)
    # the stored PCA whitens the training latents: its scales are the stds reported
    np.testing.assert_allclose(ck.pca["scale"], res["pca_scale"], rtol=1e-12)
    # resuming a finished run trains no more epochs and reproduces the same history
    again = run_config(None, resume=run.path, progress=False)
    res2 = json.loads((again.path / "results.json").read_text())
    assert [h["loss"] for h in res2["history"]] == [h["loss"] for h in res["history"]]


@pytest.mark.slow
def test_vae_latent_dim_job_tabulates_and_pictures_quality_against_d(tmp_path):
    cfg = tmp_path / "dims.yaml"
    cfg.write_text(f"""
job: vae_latent_dim
seed: 0
data: {{n_fourier: 40, n_ga: 0, holdout: 0.2, cache_dir: "{tmp_path / 'cache'}"}}
model: {{widths: [2, 4, 4, 8, 8], hidden: 8}}
optim: {{epochs: 1, batch_size: 16, learning_rate: 0.01}}
checkpoint_every: 1
latent_dims: [2, 4]
n_rca: 2
""")
    run = run_config(cfg, out=tmp_path / "runs", progress=False)
    res = json.loads((run.path / "results.json").read_text())
    assert [r["d"] for r in res["rows"]] == [2, 4] and res["n_held_out"] == 8
    assert all(0 <= r["iou_mean"] <= 1 and r["rca_n"] == 2 for r in res["rows"])
    assert [p.name for p in (run.path / "plots").glob("*.png")] == ["quality_vs_d.png"]
    assert_png(run.path / "plots" / "quality_vs_d.png")
