"""`pluviate_batch`: B pluviations in one batched run give the packings of B `pluviate` calls."""

import numpy as np
import pytest

import granjax.shape as gs
from granjax.packing import Pluviation, gas_state, pluviate, pluviate_batch

# one skin for both (pluviate's default depends on the member's own radii, the batch's on
# all members'); every other setting is pluviate's
SETUP = Pluviation(box_height=None, box_width=12.0, per_row=4, spacing=2.5, speed=1.0,
                   skin=0.3, max_steps=40000, checkpoint_every=40000, chunk=500)


def test_batch_packings_equal_separate_pluviations():
    shapes = [gs.disk(0.8, n_nodes=32), gs.ellipse(1.0, 0.6, n_nodes=32),
              gs.ellipse(1.0, 0.6, n_nodes=32)]
    counts = [[16], [14], [14]]
    seeds = [0, 1, 2]
    pks = pluviate_batch(shapes, counts, seeds, setup=SETUP)
    assert [p.n_grains for p in pks] == [16, 14, 14]
    for b, pk in enumerate(pks):
        assert pk.reached_rest
        # the member's gas state is pluviate's for its seed (same shapes, counts, setup)
        x0, *_ = gas_state(shapes[b], counts[b], SETUP, seed=seeds[b])
        assert pk.state.x.shape == x0.shape
        ref = pluviate(shapes[b], counts[b], seed=seeds[b], setup=SETUP)
        assert ref.reached_rest
        # The same physics to round-off: buffer sizes differ, and a deposit amplifies
        # round-off by contact events (measured 2e-6 m at most over 2,000-3,000 steps); the
        # packings agree far within a grain's size and have the same contacts.
        dx = np.abs(np.asarray(pk.state.x) - np.asarray(ref.state.x)).max()
        assert dx < 1e-3 * float(np.min(shapes[b].radius))
        # rest is detected at the same chunk end (both check every 500 steps)
        assert pk.steps == ref.steps
        np.testing.assert_array_equal(pk.touching_pairs(), ref.touching_pairs())
        # the walls carry the weight: rest's unbalanced ratio < 0.01 bounds the residual
        weight = float(np.asarray(shapes[b].mass)[0]) * sum(counts[b]) * SETUP.gravity
        up = np.asarray(pk.forces.wall_force)[..., 1].sum()
        assert abs(up - weight) < 0.02 * weight


def test_batch_inputs_are_checked_per_member():
    with pytest.raises(ValueError, match="member 1"):
        pluviate_batch([gs.disk(0.8, n_nodes=32), gs.disk(2.0, n_nodes=32)], [4], [0, 1],
                       setup=SETUP)  # member 1's grains are wider than the gas spacing
    with pytest.raises(ValueError, match="2 shapes for 3 members"):
        pluviate_batch([gs.disk(0.8, n_nodes=32)] * 2, [4], [0, 1, 2], setup=SETUP)


def test_automatic_batch_size_is_bounded_by_memory_and_platform(monkeypatch):
    from granjax.packing import sweep

    tpl = gs.disk(0.8, n_nodes=32)
    small = sweep.member_bytes(tpl, 100, 2)
    assert sweep.member_bytes(tpl, 1000, 2) > 5 * small  # grows with the grain count
    members = [sweep.SweepMember(key=k, templates=tpl, counts=[100], seed=k) for k in range(20)]
    # a CPU with plenty of memory: capped at MAX_AUTO_BATCH["cpu"]
    monkeypatch.setattr(sweep, "device_memory_bytes", lambda: ("cpu", 64 * 2**30))
    assert sweep.batch_size_for(members, 2) == sweep.MAX_AUTO_BATCH["cpu"]
    # a GPU: as many as a quarter of its memory holds, at most the members there are
    monkeypatch.setattr(sweep, "device_memory_bytes", lambda: ("gpu", 80 * 2**30))
    assert sweep.batch_size_for(members, 2) == 20
    fit = int(sweep.MEMORY_SHARE * 2**30 // small)
    monkeypatch.setattr(sweep, "device_memory_bytes", lambda: ("gpu", 2**30))
    assert sweep.batch_size_for(members, 2) == max(1, min(fit, 20))
    # too little memory for even one: still 1 (the run itself then says what does not fit)
    monkeypatch.setattr(sweep, "device_memory_bytes", lambda: ("gpu", 1))
    assert sweep.batch_size_for(members, 2) == 1
