"""Pluviation (§5.2, SPEC P1) and the packing job: gas state, resume, run folder."""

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
    uninterrupted 900-step run, and the checkpoints of a run stopped at 600 steps. The
    resume tests below share them (and so the compiled programs of these shapes)."""
    from granjax.packing import job as J

    cfg = J.PackingConfig(
        shapes=(J.PackingShape("disk", {"radius": 0.8, "n_nodes": 32}, 6),
                J.PackingShape("ellipse", {"a": 1.0, "b": 0.6, "n_nodes": 32}, 6)),
        setup=J.SetupConfig(box_height=None, box_width=16.0, per_row=5, spacing=3.0, speed=5.0,
                            max_steps=900, checkpoint_every=300, chunk=100, k_n=1e8))
    tpl = J._templates(cfg, "")
    setup = J._setup(cfg, tpl.dim)
    full = pluviate(tpl, [6, 6], seed=1, setup=setup)
    saved: list[PluviationCheckpoint] = []
    partial = Pluviation(**{**setup.__dict__, "max_steps": 600})
    pluviate(tpl, [6, 6], seed=1, setup=partial, on_checkpoint=saved.append)
    return cfg, tpl, setup, full, saved


def test_resume_from_checkpoint_equals_uninterrupted_run(resumable):
    _, tpl, setup, full, saved = resumable
    # the job's shapes are the library's (the job adds nothing to the templates)
    np.testing.assert_array_equal(np.asarray(tpl.phi), np.asarray(_templates().phi))
    assert [int(c.steps) for c in saved] == [300, 600]
    resumed = pluviate(tpl, [6, 6], seed=1, setup=setup, resume=saved[-1])
    assert resumed.steps == full.steps == 900
    # Same segments, same contact-list rebuilds, same capacities: bit-identical.
    np.testing.assert_array_equal(np.asarray(resumed.state.x), np.asarray(full.state.x))
    np.testing.assert_array_equal(np.asarray(resumed.state.v), np.asarray(full.state.v))
    np.testing.assert_array_equal(np.asarray(resumed.contacts.ft), np.asarray(full.contacts.ft))


@pytest.mark.slow
def test_small_packing_settles_and_measures(tmp_path):
    from granjax.io import load_run, run_config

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
    for seed in ("0", "1"):
        row = res.results["per_seed"][seed]
        assert row["reached_rest"]
        # A settled packing of convex grains: φ well above a gas and below the
        # hexagonal-disk maximum π/(2√3) ≈ 0.907; Z between 2 and 6.
        assert row["n_phi"] >= 3
        assert 0.6 < row["phi"] < 0.907
        assert 2.0 < row["Z"] < 6.0
    assert res.results["phi_std"] >= 0
    for f in ("packing_seed0.npz", "templates.npz", "plots/packing_seed0.png",
              "plots/force_chains_seed1.png", "vtk/grains_seed0.vtp", "checkpoints/seed1.npz"):
        assert (run.path / f).exists(), f
    arrays = np.load(run.path / "packing_seed0.npz")
    assert arrays["x"].shape == (40, 2) and np.all(arrays["normal_force"] > 0)
    assert (run.path / "plots/rve_study.png").exists()


def test_job_checkpoint_file_round_trip_resumes_exactly(tmp_path, resumable):
    # The packing job's on-disk checkpoint (npz of the pytree leaves, including the
    # empty bond slot and the static capacities) must resume bit-identically.
    from granjax.io.results import RunFolder
    from granjax.packing import job as J

    cfg, tpl, setup, full, saved = resumable
    run = RunFolder(tmp_path)
    run.checkpoint_dir.mkdir(parents=True)
    J._save_checkpoint(run, 0, saved[0])  # the one at 300 steps
    ck = J._load_checkpoint(run, 0, J._like(tpl, cfg, setup))
    assert int(ck.steps) == 300 and ck.capacity == saved[0].capacity
    assert (ck.node_capacity, ck.cover_capacity, ck.block_capacity, ck.wall_capacity) == (
        saved[0].node_capacity, saved[0].cover_capacity, saved[0].block_capacity,
        saved[0].wall_capacity)
    resumed = pluviate(tpl, [6, 6], seed=1, setup=setup, resume=ck)
    np.testing.assert_array_equal(np.asarray(resumed.state.x), np.asarray(full.state.x))
    np.testing.assert_array_equal(np.asarray(resumed.contacts.ft), np.asarray(full.contacts.ft))


@pytest.mark.slow
def test_3d_box_deposition_settles_on_the_floor_and_measures():
    # 3D counterpart of §5.2 (SPEC P1, "the same for 3D"): 48 spheres rain from a 4 × 4 × 3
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
    assert np.asarray(pk.params.walls.axis)[floor, 2] == 1.0 and W.PLANE == 0
    up = wall_f[..., 2].sum()
    # At rest the unbalanced-force ratio is < 0.01: the walls carry the weight to ~1 %
    # (3 % allowed for the residual net forces of 48 grains).
    assert abs(up - weight) < 0.03 * weight
    assert wall_f[:, floor, 2].sum() > 0.5 * weight  # most of it on the floor
    out = pk.measure(rve_diameter=6.0)
    # Only grains whose set-Voronoi cell is closed by neighbours count (the others reach a
    # wall or the open top): in this small box, the middle of the middle layer.
    assert out["n_phi"] >= 1 and out["n_phi"] + out["n_phi_excluded"] == out["n_rve"]
    # φ is a grain volume over its cell volume: in (0, π/(3√2)], the densest sphere packing.
    assert 0.0 < out["phi"] <= np.pi / (3 * np.sqrt(2)) + 1e-9
    # Settled spheres in a box touch several neighbours (mechanically stable: Z > 2).
    assert out["Z"] > 2.0
