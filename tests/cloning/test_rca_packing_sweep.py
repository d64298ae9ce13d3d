"""The (R, C, A) packing sweep job (granjax.jobs.rca_packing_sweep, §5.3 / fig 5.5) on a tiny library."""

import json

import numpy as np
import pytest
import yaml

from granjax.cloning import ShapeLibrary
from granjax.io.config import ConfigError
from granjax.jobs import run_config

from granjax.jobs.rca_packing_sweep import point_templates


def assert_png(path):
    """``path`` is a PNG picture that decodes, and something is drawn on it (not a blank canvas)."""
    from matplotlib.image import imread

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    img = imread(path)
    assert img.ndim == 3 and min(img.shape[:2]) >= 100, f"{path}: {img.shape}"
    assert (img[..., :3] < 0.9).any(-1).mean() > 0.005, f"{path} is blank"


def _ellipse(a, b, n=500):
    t = 2 * np.pi * np.arange(n) / n
    return np.stack([a * np.cos(t), b * np.sin(t)], -1)


def _library(path):
    # Two grid points: (1.0, 1.0, 0.8) with two successful "clones" (ellipses
    # of aspect 0.8 in GA units), (1.0, 1.0, 0.5) whose only clone failed.
    outlines = np.stack([_ellipse(11.0, 8.8), _ellipse(10.5, 8.4), _ellipse(14.0, 7.0)])
    k = len(outlines)
    lib = ShapeLibrary(outlines=outlines, control_points=outlines[:, ::62], target=np.array(
        [[1.0, 1.0, 0.8], [1.0, 1.0, 0.8], [1.0, 1.0, 0.5]]), achieved=np.array(
        [[1.0, 1.0, 0.8], [1.0, 1.0, 0.8], [1.0, 1.0, 0.5]]), cost=np.zeros(k),
        generations=np.ones(k, int), success=np.array([True, True, False]), seed=np.arange(k),
        wall_time_s=np.zeros(k), provenance={})
    return lib.save(path)


def test_point_templates_have_the_thesis_area():
    tpl = point_templates(np.stack([_ellipse(11.0, 8.8), _ellipse(20.0, 4.0)]), area=6.0, n_nodes=48,
                          density=2650.0)
    # from_outline integrates the scaled polygon exactly; the 500-gon's area is
    # the target to rounding, so the template area is 6 m² to ~1e-12.
    np.testing.assert_allclose(np.asarray(tpl.volume), 6.0, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(tpl.mass), 6.0 * 2650.0, rtol=1e-9)


def test_packing_sweep_job_packs_reached_points_and_skips_others(tmp_path):
    lib_path = _library(tmp_path / "lib.npz")
    cfg = {"job": "rca_packing_sweep", "library": str(lib_path),
           "shapes_per_packing": 2, "min_shapes": 1, "grains_per_shape": 3, "seeds": [0],
           "n_nodes": 32, "rve_diameter": 6.0,
           "setup": {"per_row": 4, "spacing": 3.5, "box_width": 16.0, "box_height": None, "speed": 5.0,
                     "k_n": 1.0e8, "max_steps": 200, "checkpoint_every": 200, "chunk": 100}}
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(cfg))
    run = run_config(path, out=tmp_path / "runs", name="tiny", progress=False)
    res = json.loads((run.path / "results.json").read_text())
    assert res["n_points_packed"] == 1 and res["n_points_skipped"] == 1
    (row,) = res["rows"]
    assert row["point"] == [1.0, 1.0, 0.8] and row["n_shapes"] == 2 and row["steps"] == 200
    # 200 steps do not settle the grains: the RVE may be empty (φ recorded as
    # null); the job's bookkeeping, not the physics, is tested here (the
    # packing job's own tests cover settled packings).
    phi_row = np.nan if row["phi"] is None else row["phi"]
    with np.load(run.path / "maps.npz") as z:
        phi = z["phi"]
        assert phi.shape == (1, 1, 2)
        # A = 0.5 (index 0) had no successful clone: blank (NaN) cell of fig 5.5.
        assert np.isnan(phi[0, 0, 0])
        np.testing.assert_equal(phi[0, 0, 1], phi_row)
    assert_png(run.path / "plots" / "phi_Z_maps.png")


def test_packing_sweep_needs_a_library(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump({"job": "rca_packing_sweep",
                                    "library": str(tmp_path / "missing.npz")}))
    with pytest.raises(ConfigError, match="library"):
        run_config(path, out=tmp_path / "runs", progress=False)


def test_batched_sweep_killed_after_a_batch_resumes_to_the_uninterrupted_result(tmp_path):
    """4 packings (2 points x 2 seeds) in batches of 2; a `granjax run` process SIGKILLed right
    after its first batch's results are written, then resumed, equals the uninterrupted run
    (every number but timings)."""
    import os
    import subprocess
    import sys

    from granjax.jobs.runner import FAULT_ENV, reset_faults

    outlines = np.stack([_ellipse(11.0, 8.8), _ellipse(10.5, 8.4), _ellipse(14.0, 7.0),
                         _ellipse(13.0, 7.5)])
    target = np.array([[1.0, 1.0, 0.8]] * 2 + [[1.0, 1.0, 0.5]] * 2)
    lib = ShapeLibrary(outlines=outlines, control_points=outlines[:, ::62], target=target,
                       achieved=target, cost=np.zeros(4), generations=np.ones(4, int),
                       success=np.ones(4, bool), seed=np.arange(4), wall_time_s=np.zeros(4),
                       provenance={})
    lib_path = lib.save(tmp_path / "lib.npz")
    cfg = {"job": "rca_packing_sweep", "library": str(lib_path), "shapes_per_packing": 2,
           "min_shapes": 2, "grains_per_shape": 6, "seeds": [0, 1], "n_nodes": 32,
           "rve_diameter": 8.0, "batch_size": 2,
           "setup": {"per_row": 3, "spacing": 4.5, "box_width": 14.0, "box_height": None,
                     "speed": 1.0, "k_n": 1.0e8, "max_steps": 1500, "checkpoint_every": 1500,
                     "chunk": 100}}
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(cfg))
    reset_faults()
    ref = run_config(path, out=tmp_path / "runs", name="ref", progress=False)
    # the killed run: a child process in float64 like this session, killed by SIGKILL at the
    # fault point right after the first batch's results.json is written
    env = {**os.environ, "JAX_ENABLE_X64": "1", FAULT_ENV: "batch_done@1:sigkill"}
    child = subprocess.run([sys.executable, "-m", "granjax.cli", "run", str(path), "--out",
                            str(tmp_path / "runs"), "--name", "cut", "--quiet"], env=env,
                           capture_output=True, text=True, timeout=900)
    assert child.returncode == -9, child.stderr[-2000:]
    folder = tmp_path / "runs" / "cut"
    partial = json.loads((folder / "results.json").read_text())
    assert len(partial["rows"]) == 2 and partial["batch_size"] == 2  # the first batch, kept
    reset_faults()
    run_config(resume=folder, out=tmp_path / "runs", progress=False)
    a = json.loads((ref.path / "results.json").read_text())
    b = json.loads((folder / "results.json").read_text())
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]
    assert len(a["rows"]) == 4 and all(r["batch"] == 2 for r in a["rows"])
    # the same batches ran (the recorded batch size), so the same numbers, bit for bit
    assert strip(b["rows"]) == strip(a["rows"])
    assert a["points"] == b["points"]
    # the packings are real: 12 grains fallen for 1,500 steps touch (finite Z in the RVE)
    assert all(r["steps"] <= 1500 and r["Z"] is not None and r["Z"] > 0 for r in a["rows"])
