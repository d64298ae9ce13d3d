"""A batch of independent simulations in one program (`dem.run_batch`, SPEC X6): batched runs
equal separate `run` calls, padding changes no number, per-member rest and errors, and the
batch axis sharded over 4 forced host devices equals the unsharded batch."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import granjax.shape as gs
from granjax import dem
from granjax.dem import batching
from granjax.dem.batch import run_batch
from granjax.packing import Pluviation, gas_state
from granjax.packing.pluviation import make_params

SKIN = 0.15  # one skin for batch and separate runs (the list's rebuild times depend on it)


def _members(dim: int, n_members: int):
    """Members of different shapes, template counts and grain counts, each a small gas of
    grains falling into its own box (walls at different heights)."""
    if dim == 2:
        setup = Pluviation(box_height=None, box_width=12.0, per_row=4, spacing=2.5, speed=1.0)
        shapes = [(gs.disk(0.8, n_nodes=32), [12]),
                  (gs.ellipse(1.0, 0.6, n_nodes=32), [9]),
                  (gs.stack([gs.disk(0.7, n_nodes=24), gs.ellipse(1.0, 0.5, n_nodes=40)]), [5, 6]),
                  (gs.rounded_polygon(4, 0.9, 0.25, n_nodes=36), [8])]
    else:
        setup = Pluviation(dim=3, spacing=2.6, per_row=3, box_width=8.0, box_height=None,
                           speed=1.0, k_n=1e8, local_damping=0.3)
        shapes = [(gs.sphere(1.0, n_nodes=60), [9]),
                  (gs.ellipsoid(1.1, 0.8, 0.7, n_nodes=60), [7]),
                  (gs.stack([gs.sphere(0.8, n_nodes=50), gs.ellipsoid(1.0, 0.8, 0.8, n_nodes=60)]),
                   [4, 4])]
    states, tpls, prms = [], [], []
    for k in range(n_members):
        t, counts = shapes[k % len(shapes)]
        counts = [c - (k // len(shapes)) for c in counts]  # later copies: fewer grains
        x, ori, v, tem, box = gas_state(t, counts, setup, seed=k)
        states.append(dem.init_state(x, t, orientation=ori, v=v, template=tem))
        tpls.append(t)
        prms.append(make_params(t, setup, box))
    return states, tpls, prms


def _padded(states, tpls, prms):
    """The members padded as the batch pads them (templates, grains), for separate runs that
    compile one program for all."""
    tp = batching.pad_templates(tpls)
    n = max(s.n_grains for s in states)
    lo = np.min([np.asarray(p.walls.point).min(0) for p in prms], 0)
    hi = np.max([np.asarray(p.walls.point).max(0) for p in prms], 0)
    return [batching.pad_state(s, n, lo, hi) for s in states], tp


@pytest.mark.parametrize("dim,n_members,steps", [(2, 8, 600), (3, 8, 300)])
def test_batch_equals_separate_runs(dim, n_members, steps):
    states, tpls, prms = _members(dim, n_members)
    out, info = run_batch(states, tpls, prms, n_steps=steps, rest=None, chunk=150, skin=SKIN)
    assert info.n_grains == [s.n_grains for s in states]
    assert len({s.n_grains for s in states}) > 1  # the batch does pad grains
    # Separate runs of the same members, padded as the batch pads them, with the batch's
    # final buffer sizes: one compiled program, the same arithmetic per member.
    padded, tp = _padded(states, tpls, prms)
    caps = info.capacities
    for b in range(n_members):
        s, _, ri = dem.run(padded[b], tp[b], prms[b], n_steps=steps, rest=None, chunk=150,
                           skin=SKIN, capacities=caps, verbose=False)
        n = states[b].n_grains
        assert out[b].x.shape == states[b].x.shape
        assert info.members[b].steps == ri.steps == steps
        # float64 on the CPU: the batched program's per-member arithmetic is the separate
        # program's; measured bit-equal (0.0) here. 1e-12 m leaves room for XLA ordering a
        # fused sum otherwise on another CPU.
        np.testing.assert_allclose(np.asarray(out[b].x), np.asarray(s.x)[:n], rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(out[b].v), np.asarray(s.v)[:n], rtol=0, atol=1e-10)
        # the grains moved (a batch that took no step would pass the comparison above)
        assert np.abs(np.asarray(out[b].x) - np.asarray(states[b].x)).max() > 0.05


def test_padding_changes_no_number():
    """A run padded with inactive grains (and templates padded to a larger grid and node
    count) gives the unpadded run's trajectory: padding grains touch nothing."""
    states, tpls, prms = _members(2, 3)
    padded, tp = _padded(states, tpls, prms)
    assert padded[1].n_grains > states[1].n_grains
    assert tp[1].max_nodes > tpls[1].max_nodes
    a, _, _ = dem.run(states[1], tpls[1], prms[1], n_steps=400, rest=None, chunk=200,
                      skin=SKIN, verbose=False)
    b, _, _ = dem.run(padded[1], tp[1], prms[1], n_steps=400, rest=None, chunk=200,
                      skin=SKIN, verbose=False)
    n = states[1].n_grains
    # different buffer sizes and padded arrays: the same sums up to round-off of the order
    # of 1e-16 relative per step, grown by the contacts' dynamics over 400 steps
    np.testing.assert_allclose(np.asarray(b.x)[:n], np.asarray(a.x), rtol=0, atol=1e-9)
    # the padding grains never moved
    np.testing.assert_array_equal(np.asarray(b.x)[n:], np.asarray(padded[1].x)[n:])


def test_members_rest_on_their_own_and_errors_name_the_member():
    states, tpls, prms = _members(2, 2)
    rest = dem.Rest(unbalanced_threshold=0.05)
    out, info = run_batch(states, tpls, prms, max_steps=20000, rest=rest, chunk=500, skin=SKIN)
    for b in range(2):
        m = info.members[b]
        assert m.status is dem.RunStatus.AT_REST
        # at rest: kinetic energy below the default threshold (1e-4 Σm |g| R̄) at the end
        t = tpls[b]
        mass = np.asarray(t.mass)[np.asarray(states[b].template)]
        r = np.asarray(t.radius)[np.asarray(states[b].template)].mean()
        assert m.ke_history[-1] < 1e-4 * mass.sum() * 9.81 * r
        assert m.unbalanced_history[-1] < 0.05
        # the walls carry the weight (the unbalanced ratio < 0.05 bounds the residual)
        up = np.asarray(m.forces.wall_force)[..., 1].sum()
        assert abs(up - mass.sum() * 9.81) < 0.05 * mass.sum() * 9.81
    # the two members need different step counts: each stopped at its own rest
    assert info.members[0].steps != info.members[1].steps
    # when the first came to rest the batch was cut to the other (compact); kept in the batch,
    # masked, to the end, the numbers agree to round-off: XLA compiles a batch of 1 and of 2
    # differently (measured 1.8e-15 m; 1e-12 m allowed), and the rest comes at the same step
    assert info.compactions == [1]
    kept, info2 = run_batch(states, tpls, prms, max_steps=20000, rest=rest, chunk=500,
                            skin=SKIN, compact=False)
    assert info2.compactions == []
    for b in range(2):
        assert info2.members[b].steps == info.members[b].steps
        np.testing.assert_allclose(np.asarray(kept[b].x), np.asarray(out[b].x), rtol=0,
                                   atol=1e-12)
    # an initial overlap in member 1 is reported for member 1
    bad = states[1].replace(x=states[1].x.at[1].set(states[1].x[0]))
    with pytest.raises(ValueError, match="batch member 1"):
        run_batch([states[0], bad], tpls, prms, n_steps=10, rest=None)
    nan = states[1].replace(v=states[1].v.at[2, 0].set(np.nan))
    with pytest.raises(ValueError, match="batch member 1: .*grain 2"):
        run_batch([states[0], nan], tpls, prms, n_steps=10, rest=None)
    # a runaway inside the run (grain 3 of member 1 shot at 1e4 m/s: it would cross its own
    # radius in a step, beyond Checks.max_move) is reported for that member and grain
    fast = states[1].replace(v=states[1].v.at[3].set(np.array([0.0, -1e4])))
    with pytest.raises(dem.RunawayError, match="batch member 1: runaway in step 1: grain 3"):
        run_batch([states[0], fast], tpls, prms, n_steps=10, rest=None, skin=SKIN)
    with pytest.raises(ValueError, match="static options differ"):
        run_batch(states, tpls, [prms[0], prms[1].replace(law="point")], n_steps=10)


SHARD_SCRIPT = textwrap.dedent("""
    import os, sys
    import numpy as np, jax
    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[1])))
    from test_batch import _members, SKIN
    from granjax.dem.batch import run_batch
    assert len(jax.local_devices()) == 4, jax.local_devices()
    states, tpls, prms = _members(2, 6)
    one, i1 = run_batch(states, tpls, prms, n_steps=300, rest=None, chunk=150, skin=SKIN,
                        devices=jax.local_devices()[:1])
    four, i4 = run_batch(states, tpls, prms, n_steps=300, rest=None, chunk=150, skin=SKIN)
    assert i1.devices == 1 and i4.devices == 4
    err = max(float(np.abs(np.asarray(a.x) - np.asarray(b.x)).max()) for a, b in zip(one, four))
    moved = min(float(np.abs(np.asarray(a.x) - np.asarray(s.x)).max()) for a, s in zip(one, states))
    print("ERR", err, "MOVED", moved)
""")


def test_sharded_over_four_host_devices_equals_one_device(tmp_path):
    script = tmp_path / "shard.py"
    script.write_text(SHARD_SCRIPT)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, str(script), __file__], env=env, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("ERR")][-1].split()
    err, moved = float(line[1]), float(line[3])
    # 6 members over 4 devices (padded to 8 with copies that never step): the same program
    # per member; 1e-12 m (float64) is the bound for sharded vs unsharded
    assert err <= 1e-12
    assert moved > 0.05
