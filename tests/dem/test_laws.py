"""Contact-law building blocks: impact ODE, restitution table, level-set lookup."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from scipy.special import beta as beta_fn

from granjax.dem import laws
from granjax.dem.contact import phi_value, phi_value_and_grad
from granjax.shape import disk, sphere, stack, value, value_and_grad
from granjax.shape.library import ellipse, ellipsoid


@pytest.mark.parametrize("p", [1.0, 1.5, 2.0])
def test_undamped_impact_duration_closed_form(p):
    # s'' = −s^p: s_max = ((p+1)/2)^{1/(p+1)}, t_c = 2 s_max B(1/(p+1), 1/2)/(p+1).
    e, t_c = laws.impact_restitution(0.0, p, return_duration=True)
    q = p + 1
    exact = 2 * (q / 2) ** (1 / q) * beta_fn(1 / q, 0.5) / q
    # ODE solved at rtol 1e-11; the event is located to ~1e-9 in scaled time.
    assert abs(e - 1) < 1e-8
    assert abs(t_c - exact) / exact < 1e-6


def test_linear_dashpot_without_clipping_limit():
    # For small β the force never goes tensile before separation ends being relevant only at
    # the very end; e → exp(−πζ/√(1−ζ²)) with ζ = β/2 as β → 0 (first order agreement).
    b = 1e-3
    e = laws.impact_restitution(b, 1.0)
    zeta = b / 2
    classical = np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2))
    # Clipping changes e at O(β²); at β = 1e-3 that is ~1e-6.
    assert abs(e - classical) < 5e-6


@pytest.mark.parametrize("e,p", [(0.37, 1.7), (0.83, 2.3), (0.12, 1.0)])
def test_damping_table_interpolation(e, p):
    b = float(laws.damping_beta(e, p))
    e_back = laws.impact_restitution(b, p)
    # Bilinear interpolation on a 0.01 (e) × 0.125 (p) grid of a smooth β(e, p):
    # the restitution it reproduces is within 0.3% (well inside the 1% requirement).
    assert abs(e_back - e) / e < 3e-3


def test_phi_lookup_matches_levelset_value(rng):
    # The engine's block lookup must equal granjax.shape.levelset.value exactly
    # (same interpolant), inside, near the border and outside the grid, linear and C¹.
    for tmpl, d in ((stack([disk(1.0), ellipse(1.5, 0.7)]), 2),
                    (stack([sphere(1.0), ellipsoid(1.4, 1.0, 0.6)]), 3)):
        pts = rng.uniform(-2.2, 2.2, size=(40, d))
        for t in range(2):
            ph = tmpl.phi[t][tuple(slice(0, int(k)) for k in np.asarray(tmpl.grid_shape[t]))]
            for smooth in (False, True):
                mine = jax.vmap(lambda y: phi_value_and_grad(tmpl, t, y, smooth))(jnp.asarray(pts))
                ref = jax.vmap(lambda y: value_and_grad(ph, tmpl.origin[t], tmpl.spacing[t], y,
                                                        smooth=smooth))(jnp.asarray(pts))
                # Same arithmetic up to summation order: float64 round-off.
                np.testing.assert_allclose(mine[0], ref[0], atol=1e-12)
                np.testing.assert_allclose(mine[1], ref[1], atol=1e-10)


def test_traction_hertz_and_linear():
    pen = jnp.array([0.0, 0.5, 2.0])
    t, dt, e = laws.traction(pen, 3.0, 1.5)
    np.testing.assert_allclose(t, 3.0 * pen**1.5)
    np.testing.assert_allclose(dt, [0.0, 4.5 * 0.5**0.5, 4.5 * 2**0.5])
    np.testing.assert_allclose(e, 3.0 * pen**2.5 / 2.5)
