"""Batched jams (`granjax.design.jam_batch`): a generation of shapes jammed as one vmapped
minimisation gives each shape's own `jam`."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from granjax import design
from granjax.design import shapes
from granjax.design.jam_batch import jam_batch


def test_jam_batch_equals_separate_jams():
    fam = shapes.ellipse(area=np.pi * 0.25, n_nodes=32, min_aspect=0.4)
    setup = design.JamSetup(pressure=1e-4, force_tol=1e-8, pressure_tol=1e-8,
                            max_steps=200_000, chunk=5_000)
    aspects = [0.6, 0.8, 1.0]
    key = jax.random.PRNGKey(0)
    batch = jam_batch([fam(jnp.asarray(a)) for a in aspects], [16], setup=setup, key=key)
    for a, jb in zip(aspects, batch):
        js = design.jam(fam(jnp.asarray(a)), [16], setup=setup, key=key)
        assert jb.converged and js.converged
        assert jb.residual["force"] < 1e-8 and jb.residual["pressure"] < 1e-8
        # the same random start and minimiser: the same jammed state, to the tolerance's
        # reach (measured |Δφ| ≤ 1e-11, positions 1e-9; a member that restarted after the
        # batch's buffers grew takes other steps to the same minimum)
        phi_b, phi_s = float(design.measures(jb)["phi"]), float(design.measures(js)["phi"])
        assert phi_b == pytest.approx(phi_s, abs=1e-8)
        np.testing.assert_allclose(np.asarray(jb.state.x), np.asarray(js.state.x), atol=1e-6)
    # different shapes jam differently: the batch kept its members apart
    phis = [float(design.measures(j)["phi"]) for j in batch]
    assert len({round(p, 4) for p in phis}) == 3


def test_jam_batch_checks_its_members():
    fam = shapes.ellipse(area=np.pi * 0.25, n_nodes=32, min_aspect=0.4)
    other = shapes.ellipse(area=np.pi * 0.25, n_nodes=48, min_aspect=0.4)
    setup = design.JamSetup(pressure=1e-4, max_steps=100, chunk=100)
    with pytest.raises(ValueError, match="equal array shapes"):
        jam_batch([fam(jnp.asarray(0.7)), other(jnp.asarray(0.7))], [16], setup=setup,
                  key=jax.random.PRNGKey(0))
