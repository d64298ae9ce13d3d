"""The (R, C, A) sweep job (granjax.jobs.rca_sweep, §5.1 / fig 5.3) on a tiny config."""

import json

import numpy as np
import pytest
import yaml

from granjax.cloning import ShapeLibrary
from granjax.io.config import ConfigError
from granjax.jobs import run_config
from granjax.shape import descriptors2d as d2

from granjax.jobs.rca_sweep import RCASweepConfig, distances, grid_axis, sweep_targets


def assert_png(path):
    """``path`` is a PNG picture that decodes, and something is drawn on it (not a blank canvas)."""
    from matplotlib.image import imread

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    img = imread(path)
    assert img.ndim == 3 and min(img.shape[:2]) >= 100, f"{path}: {img.shape}"
    assert (img[..., :3] < 0.9).any(-1).mean() > 0.005, f"{path} is blank"

TINY = {"job": "rca_sweep", "R": [0.6, 0.6, 0.1], "C": [0.95, 1.0, 0.05], "A": [0.6, 0.6, 0.1],
        "realisations": 1, "seed": 3, "ga": {"max_generations": 4, "population": 8}, "batch_size": 1}


def _write(tmp_path, **over):
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump({**TINY, **over}))
    return path


def test_grid_axis_and_target_order():
    np.testing.assert_allclose(grid_axis((0.2, 1.0, 0.1)), np.arange(2, 11) / 10, atol=1e-12)
    cfg = RCASweepConfig()
    axes, targets, idx = sweep_targets(cfg)
    # Thesis sweep: 9 R × 4 C × 9 A points × 10 realisations = 3,240 clones (§5.1).
    assert [len(a) for a in axes] == [9, 4, 9] and len(targets) == 3240
    np.testing.assert_allclose(targets, np.stack([axes[d][idx[:, d]] for d in range(3)], 1))
    # Realisation-major: every block of 324 clones visits each grid point once,
    # so a sweep stopped early (time budget) covers the grid evenly.
    for r in range(10):
        block = {tuple(v) for v in idx[r * 324:(r + 1) * 324].tolist()}
        assert len(block) == 324
    with pytest.raises(ValueError, match="R"):
        grid_axis((0.2, 1.2, 0.1), "R")
    with pytest.raises(ValueError, match="step"):
        grid_axis((0.2, 1.0, 0.0), "C")


def test_distances_are_zero_for_identical_samples_and_shift_by_offset(rng):
    t = rng.uniform(0.2, 1.0, (50, 3))
    d0 = distances(t, t)
    assert all(d0[n]["wasserstein"] == 0 and d0[n]["ks"] == 0 for n in "RCA")
    # A constant shift δ moves the whole distribution: W1 = δ exactly.
    d1 = distances(t, t + 0.01)
    assert d1["C"]["wasserstein"] == pytest.approx(0.01, rel=1e-9)


def test_sweep_job_writes_library_rates_figure_and_resumes(tmp_path):
    run = run_config(_write(tmp_path), out=tmp_path / "runs", name="tiny", progress=False)
    lib = ShapeLibrary.load(run.path / "library.npz")
    assert len(lib) == 2
    np.testing.assert_allclose(lib.target, [[0.6, 0.95, 0.6], [0.6, 1.0, 0.6]])
    np.testing.assert_array_equal(lib.seed, [3, 4])
    with np.load(run.path / "sweep.npz") as z:
        rate, example = z["success_rate"], z["example"]
        assert rate.shape == (1, 2, 1)
        # One realisation per point: the rate is that clone's success flag.
        np.testing.assert_array_equal(rate[0, :, 0], lib.success.astype(float))
        np.testing.assert_array_equal(example[0, :, 0] >= 0, lib.success)
    assert_png(run.path / "plots" / "rca_grid.png")
    assert_png(run.path / "plots" / "success_rate.png")
    res = json.loads((run.path / "results.json").read_text())
    assert res["n_clones"] == 2 and res["n_success"] == int(lib.success.sum())
    # The recorded achieved values are those of the outlines (re-measured
    # independently: R on a spline through the 500 samples, C on all samples;
    # see tests/cloning/test_ga2d.py for the 1e-2 / 1e-3 bounds).
    R, C, A = (np.asarray(v) for v in d2.descriptors_2d(lib.outlines))
    np.testing.assert_allclose(R, lib.achieved[:, 0], atol=1e-2)
    np.testing.assert_allclose(C, lib.achieved[:, 1], atol=1e-2)
    np.testing.assert_allclose(A, lib.achieved[:, 2], atol=1e-3)
    w = res["distances_all"]["A"]["wasserstein"]
    assert w == pytest.approx(np.mean(np.abs(np.sort(lib.target[:, 2]) - np.sort(lib.achieved[:, 2]))))
    # Resume of a finished run clones nothing new and keeps the library.
    again = run_config(resume=run.path, progress=False)
    np.testing.assert_array_equal(ShapeLibrary.load(again.path / "library.npz").control_points,
                                  lib.control_points)


def test_bad_sweep_config_is_rejected_before_running(tmp_path):
    with pytest.raises(ConfigError, match="R"):
        run_config(_write(tmp_path, R=[0.2, 1.5, 0.1]), out=tmp_path / "runs", progress=False)
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())
