"""Pluviation (§5.2, capabilities P1) and the packing job: gas state, resume, run folder."""

import json

import numpy as np
import pytest

import granjax.shape as gs
from granjax.packing import Pluviation, gas_state, pluviate
from granjax.packing.pluviation import PluviationCheckpoint


def _templates():
    return gs.stack([gs.disk(0.8, n_nodes=32), gs.ellipse(1.0, 0.6, n_nodes=32)])


def test_gas_state_is_a_non_overlapping_grid_with_bounded_speeds():
    tpl = _templates()
    setup = Pluviation(box_height=None, box_width=30.0, per_row=5, spacing=3.0)
    x, ori, v, template, box = gas_state(tpl, [7, 8], setup, seed=3)
    assert x.shape == (15, 2)
    # Exactly the requested number of grains per shape.
    assert np.bincount(template).tolist() == [7, 8]
    # Grid pitch = spacing > 2 × largest bounding radius, so no two grains overlap.
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.eye(15) * 1e9
    assert d.min() == pytest.approx(3.0)
    assert 2 * float(np.max(tpl.radius)) < d.min()
    # Speeds uniform in [-20, 20] m/s in a random direction (Table 5.1 default speed).
    assert np.all(np.linalg.norm(v, axis=1) <= 20.0 + 1e-12)
    # The grid is centred in the box and inside it.
    assert np.all(x > box[0]) and np.all(x < box[1])
    assert x[:, 0].mean() == pytest.approx(15.0)
    # Same seed, same gas state; another seed, another one.
    x2, ori2, v2, t2, _ = gas_state(tpl, [7, 8], setup, seed=3)
    np.testing.assert_array_equal(v, v2)
    np.testing.assert_array_equal(t2, template)
    _, _, v3, _, _ = gas_state(tpl, [7, 8], setup, seed=4)
    assert not np.allclose(v, v3)


def test_bad_setups_are_clear_errors():
    tpl = _templates()
    with pytest.raises(ValueError, match="box_width"):
        Pluviation(per_row=20, spacing=6.0, box_width=108.0)
    with pytest.raises(ValueError, match="spacing"):
        gas_state(tpl, [2, 2], Pluviation(spacing=1.5, per_row=4, box_width=10.0), seed=0)
    with pytest.raises(ValueError, match="box_height"):
        gas_state(tpl, [30, 30], Pluviation(box_height=10.0, per_row=5, spacing=3.0, box_width=20.0),
                  seed=0)
    with pytest.raises(ValueError, match="counts"):
        gas_state(tpl, [3], Pluviation(), seed=0)


@pytest.fixture(scope="module")
def resumable():
    """The packing job's config of a small two-shape pluviation, its templates and setup, an
    uninterrupted 900-step run and its checkpoints, and the checkpoints of a run stopped at
    600 steps. The resume tests below share them (and so the compiled programs of these
    shapes)."""
    from granjax.jobs import packing as J

    cfg = J.PackingConfig(
        shapes=(J.PackingShape("disk", {"radius": 0.8, "n_nodes": 32}, 6),
                J.PackingShape("ellipse", {"a": 1.0, "b": 0.6, "n_nodes": 32}, 6)),
        setup=Pluviation(box_height=None, box_width=16.0, per_row=5, spacing=3.0, speed=5.0,
                         max_steps=900, checkpoint_every=300, chunk=100, k_n=1e8))
    tpl = J.build_templates(cfg)
    setup = J.setup_for(cfg, tpl.dim)
    full_saved: list[PluviationCheckpoint] = []
    full = pluviate(tpl, [6, 6], seed=1, setup=setup, on_checkpoint=full_saved.append)
    saved: list[PluviationCheckpoint] = []
    partial = Pluviation(**{**setup.__dict__, "max_steps": 600})
    pluviate(tpl, [6, 6], seed=1, setup=partial, on_checkpoint=saved.append)
    return cfg, tpl, setup, (full, full_saved), saved


def _assert_same_state(a, b):
    """Bit-identical grains (positions, orientations, velocities, spins, forces, time) and
    tangential springs of two states / contact lists."""
    for f in ("x", "orientation", "v", "w", "force", "torque", "time"):
        np.testing.assert_array_equal(np.asarray(getattr(a[0], f)), np.asarray(getattr(b[0], f)),
                                      err_msg=f)
    for f in ("pairs", "ft", "wall_ft"):
        np.testing.assert_array_equal(np.asarray(getattr(a[1], f)), np.asarray(getattr(b[1], f)),
                                      err_msg=f)


def test_resume_from_checkpoint_equals_uninterrupted_run(resumable):
    _, tpl, setup, (full, full_saved), saved = resumable
    # the job's shapes are the library's (the job adds nothing to the templates)
    np.testing.assert_array_equal(np.asarray(tpl.phi), np.asarray(_templates().phi))
    assert [int(c.steps) for c in saved] == [300, 600]
    assert [int(c.steps) for c in full_saved] == [300, 600, 900]
    # A lower step limit does not change the trajectory up to it: the stopped run's
    # checkpoints are the uninterrupted run's, bit for bit.
    for a, b in zip(saved, full_saved):
        _assert_same_state((a.state, a.contacts), (b.state, b.contacts))
    resumed = pluviate(tpl, [6, 6], seed=1, setup=setup, resume=saved[-1])
    assert resumed.steps == full.steps == 900
    # The last segment did something (every grain moved; the run is not at rest yet), so
    # the equality below is not that of an unchanged state.
    assert not full.reached_rest
    moved = np.linalg.norm(np.asarray(full.state.x) - np.asarray(saved[-1].state.x), axis=1)
    assert moved.min() > 0 and moved.max() > 0.1
    # Same segments, same contact-list rebuilds, same capacities: bit-identical.
    _assert_same_state((resumed.state, resumed.contacts), (full.state, full.contacts))


@pytest.mark.slow
def test_small_packing_settles_and_measures(tmp_path):
    from granjax.io import load_run
    from granjax.jobs import run_config

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(
        "job: packing\nseeds: [0, 1]\n"
        "shapes:\n"
        "  - {kind: disk, params: {radius: 0.8, n_nodes: 32}, count: 20}\n"
        "  - {kind: ellipse, params: {a: 1.0, b: 0.6, n_nodes: 32}, count: 20}\n"
        "setup: {per_row: 4, spacing: 3.0, box_width: 12.0, box_height: null, speed: 2.0,\n"
        "        k_n: 1.0e8, max_steps: 20000, checkpoint_every: 2000, chunk: 250}\n"
        "measure: {rve_diameter: 7.0}\n")
    run = run_config(cfg, out=tmp_path / "runs", progress=False)
    res = load_run(run.path)
    assert res.record["status"] == "complete"
    tpl = np.load(run.path / "templates.npz")
    phis, zs = [], []
    for seed in ("0", "1"):
        row = res.results["per_seed"][seed]
        assert row["reached_rest"] and row["steps"] < 20000  # at rest before the step limit
        assert row["n_grains"] == 40
        assert row["n_phi"] >= 3 and row["n_phi"] + row["n_phi_excluded"] == row["n_rve"]
        # φ of a random jammed packing in 2D: frictional disks jam down to ≈ 0.77 (μ → ∞),
        # frictionless bidisperse disks at ≈ 0.84, and ellipses of this aspect ratio
        # (b/a = 0.6) up to ≈ 0.88; a crystal would be 0.907. With μ = 0.5 and half of
        # them ellipses, 0.76 < φ < 0.89 (measured 0.834 / 0.827 for seeds 0 / 1).
        assert 0.76 < row["phi"] < 0.89, row["phi"]
        arrays = np.load(run.path / f"packing_seed{seed}.npz")
        # Z recomputed from the saved contacts: the distinct grain partners of each RVE
        # grain (no RVE grain touches a wall, `measure.rve`), averaged.
        pairs = np.unique(np.sort(arrays["pairs"], axis=1), axis=0)
        deg = np.bincount(pairs.ravel(), minlength=40)
        sel = arrays["rve"]
        assert row["Z"] == pytest.approx(deg[sel].mean(), rel=1e-12)
        # Under gravity every RVE grain rests on other grains: one contact cannot carry its
        # weight and balance its torque (only at an unstable balance), so ≥ 2 (measured
        # minimum 2 / 3). On average, a stable frictional packing needs Z ≥ d + 1 = 3
        # (isostatic as μ → ∞), a frictionless one has Z = 2 × degrees of freedom (4 for
        # disks, ≤ 6 for ellipses, hypostatic); frictional ones lie in between: 3 ≤ Z < 5
        # for this mix (measured 3.64 / 3.80).
        assert deg[sel].min() >= 2
        assert 3.0 <= row["Z"] < 5.0, row["Z"]
        # At rest by the pluviation's criterion, KE < 1e-4 Σm g R̄ (R̄ the mean bounding
        # radius): the saved kinetic energy history ends below it, and the translational
        # energy of the saved velocities is part of that last value.
        m = tpl["mass"][arrays["template"]]
        threshold = 1e-4 * m.sum() * 9.81 * tpl["radius"][arrays["template"]].mean()
        ke_trans = 0.5 * float(np.sum(m[:, None] * arrays["v"] ** 2))
        assert arrays["ke_history"][-1] < threshold
        assert ke_trans <= arrays["ke_history"][-1] * (1 + 1e-9)
        # Every grain's boundary inside the box (walls x = 0 and 12, floor y = 0), up to the
        # overlap of the soft contacts: k_n = 1e8 is 10× softer than the default (whose
        # overlaps stay below ~1 % of a radius), and the deepest node is 0.026 into the
        # floor under the weight of the column (measured); bound 0.06, a tenth of the
        # smallest half-extent (0.6), where a grain through a wall is a grain size out.
        x, t, ori = arrays["x"], arrays["template"], arrays["orientation"]
        c, sn = np.cos(ori)[:, None], np.sin(ori)[:, None]
        nodes, mask = tpl["nodes"][t], tpl["node_mask"][t].astype(bool)
        wx = x[:, None, 0] + c * nodes[..., 0] - sn * nodes[..., 1]
        wy = x[:, None, 1] + sn * nodes[..., 0] + c * nodes[..., 1]
        assert wx[mask].min() > -0.06 and wx[mask].max() < 12.0 + 0.06 and wy[mask].min() > -0.06
        assert x.shape == (40, 2) and np.all(arrays["normal_force"] > 0)
        phis.append(row["phi"])
        zs.append(row["Z"])
    # The job's summary: mean and sample standard deviation (ddof = 1) of the per-seed
    # values, recomputed here; two seeds, two different packings, so a spread > 0.
    out = res.results
    assert out["n_seeds"] == 2 and out["all_at_rest"]
    assert out["phi_mean"] == pytest.approx(np.mean(phis), rel=1e-12)
    assert out["phi_std"] == pytest.approx(np.std(phis, ddof=1), rel=1e-12)
    assert out["Z_mean"] == pytest.approx(np.mean(zs), rel=1e-12)
    assert out["Z_std"] == pytest.approx(np.std(zs, ddof=1), rel=1e-12)
    assert out["phi_std"] > 0
    # the grain areas the job reports (and φ divides by) are the shapes' exact ones
    areas = {s["name"]: s["area"] for s in out["shapes"]}
    assert areas["disk"] == pytest.approx(np.pi * 0.8**2, rel=1e-9)
    assert areas["ellipse"] == pytest.approx(np.pi * 1.0 * 0.6, rel=1e-9)
    for f in ("packing_seed0.npz", "templates.npz", "plots/packing_seed0.png",
              "plots/force_chains_seed1.png", "vtk/grains_seed0.vtp", "checkpoints/seed1.npz"):
        assert (run.path / f).exists(), f
    assert (run.path / "plots/rve_study.png").exists()


def test_job_checkpoint_file_round_trip_resumes_exactly(tmp_path, resumable):
    # The packing job's on-disk checkpoint (npz of the pytree leaves, including the
    # empty bond slot and the static capacities) must resume bit-identically.
    from granjax.io.results import RunFolder
    from granjax.jobs import packing as J

    cfg, tpl, setup, (full, _), saved = resumable
    run = RunFolder(tmp_path)
    run.checkpoint_dir.mkdir(parents=True)
    J.save_seed_checkpoint(run, 1, saved[0], cfg)  # the one at 300 steps
    ck = J.load_seed_checkpoint(run, 1, tpl, cfg, setup)
    assert int(ck.steps) == 300 and ck.capacities == saved[0].capacities
    assert not bool(ck.reached_rest) and ck.forces is None
    # the kinetic energy of every step so far, and the simulation's wall time, travel with it
    np.testing.assert_array_equal(np.asarray(ck.ke_history), np.asarray(saved[0].ke_history))
    assert ck.ke_history.shape == (300,) and float(ck.wall_s) == float(saved[0].wall_s) > 0
    # the file holds the checkpoint exactly (no rounding, no dropped history)
    _assert_same_state((ck.state, ck.contacts), (saved[0].state, saved[0].contacts))
    resumed = pluviate(tpl, [6, 6], seed=1, setup=setup, resume=ck)
    assert resumed.steps == 900
    _assert_same_state((resumed.state, resumed.contacts), (full.state, full.contacts))
    # the resumed run's history is the whole run's, and its wall time includes the first part
    np.testing.assert_array_equal(resumed.ke_history, full.ke_history)
    assert resumed.wall_time_s > float(ck.wall_s)


@pytest.mark.slow
def test_3d_box_deposition_settles_on_the_floor_and_measures():
    # 3D counterpart of §5.2 (capabilities P1, "the same for 3D"): 48 spheres rain from a 4 × 4 × 3
    # gas grid into a box and settle; the floor then carries the weight, and φ of the
    # packing's central sub-volume is a set-Voronoi ratio below the densest sphere packing.
    from granjax.dem import walls as W

    r = 1.0
    tpl = gs.sphere(r, n_nodes=200)
    setup = Pluviation(dim=3, spacing=2.5, per_row=4, box_width=10.0, box_height=None,
                       speed=1.0, k_n=1e8, local_damping=0.3, max_steps=30000,
                       checkpoint_every=30000, chunk=500)
    pk = pluviate(tpl, [48], seed=2, setup=setup)
    assert pk.reached_rest
    weight = 48 * float(tpl.mass[0]) * 9.81
    wall_f = np.asarray(pk.forces.wall_force)  # [N, W, 3]
    floor = int(np.argmax(np.asarray(pk.params.walls.axis)[:, 2]))  # the wall with normal +z
    assert np.asarray(pk.params.walls.axis)[floor, 2] == 1.0
    assert int(np.asarray(pk.params.walls.kind)[floor]) == W.PLANE
    up = wall_f[..., 2].sum()
    # At rest the unbalanced-force ratio is < 0.01: the walls carry the weight to ~1 %
    # (3 % allowed for the residual net forces of 48 grains).
    assert abs(up - weight) < 0.03 * weight
    assert wall_f[:, floor, 2].sum() > 0.5 * weight  # most of it on the floor
    out = pk.measure(rve_diameter=6.0)
    # Only grains whose set-Voronoi cell is closed by neighbours count (the others reach a
    # wall or the open top): in this small box, the middle of the middle layer.
    assert out["n_phi"] >= 1 and out["n_phi"] + out["n_phi_excluded"] == out["n_rve"]
    # φ of that cell (or those): a random deposit of frictional spheres lies between random
    # loose (≈ 0.55) and random close packing (≈ 0.64), and one Voronoi cell's local φ
    # spreads by ≈ 0.03 about the mean: 0.50 < φ < 0.70 (measured 0.589, one cell).
    assert 0.50 < out["phi"] < 0.70, out["phi"]
    # Z recomputed from the engine's contacts: the distinct grain partners of each RVE
    # grain (none touches a wall), averaged. Under gravity each of them rests on ≥ 3
    # spheres (fewer cannot hold it but at an unstable balance; measured minimum 3), and
    # a frictional packing has Z below the frictionless isostatic 2d = 6 (measured 4.13).
    from granjax.packing import measure as M

    sel = M.rve(np.asarray(pk.state.x), np.asarray(pk.state.active), diameter=6.0, box=pk.box,
                radius=np.asarray(tpl.radius)[np.asarray(pk.state.template)],
                touching_wall=pk.touching_wall())
    assert sel.sum() == out["n_rve"]
    pairs = np.unique(np.sort(pk.touching_pairs(), axis=1), axis=0)
    deg = np.bincount(pairs.ravel(), minlength=48)
    assert out["Z"] == pytest.approx(deg[sel].mean(), rel=1e-12)
    assert deg[sel].min() >= 3
    assert 3.0 <= out["Z"] < 6.0, out["Z"]
