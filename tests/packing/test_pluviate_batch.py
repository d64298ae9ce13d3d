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
