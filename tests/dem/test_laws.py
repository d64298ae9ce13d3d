"""Contact-law building blocks: impact ODE, restitution table, level-set lookup."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from scipy.special import beta as beta_fn

from granjax.dem import laws
from granjax.dem.lookup import phi_value, phi_value_and_grad
from granjax.shape import disk, ellipse, ellipsoid, sphere, stack, value, value_and_grad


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


def test_shear_spring_twists_about_the_normal_by_the_mean_spin(rng):
    # 3D: the stored spring ft ⊥ n turns about n by θ = ½ dt n·(ω_a + ω_b) before the
    # increment (YADE's ScGeom twist), an exact rotation: with v_rel = 0 the new spring is
    # R_n(θ) ft, its length kept, to float64 round-off (1e-15 of |ft|); spin components
    # normal to n do not twist it. Without ``increment`` (a refresh of a given state) and
    # in 2D (ω normal to the plane) there is no twist.
    law = dict(k_ratio=0.5, mu=0.5, e_n=1.0, e_t=1.0, dt=1e-4)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    ft = np.cross(n, rng.normal(size=3))  # ⊥ n
    ft *= 0.1 / np.linalg.norm(ft)  # |ft| = 0.1 N ≪ μ |F_n| = 5 N: no slip
    spin = 700.0
    w_sum = spin * n + np.cross(n, rng.normal(size=3)) * 50.0  # + a part ⊥ n
    args = (jnp.asarray(10.0 * n), 1e4, 1e-3, jnp.zeros(3), 1.0, jnp.asarray(ft))
    _, new, _, _ = laws.pair_law(*args, jnp.asarray(w_sum), **law)
    th = 0.5 * law["dt"] * spin
    want = np.cos(th) * ft + np.sin(th) * np.cross(n, ft)
    np.testing.assert_allclose(np.asarray(new), want, rtol=0, atol=1e-15)
    assert abs(np.linalg.norm(np.asarray(new)) - 0.1) < 1e-15
    _, same, _, _ = laws.pair_law(*args, jnp.asarray(w_sum), increment=False, **law)
    np.testing.assert_allclose(np.asarray(same), ft, rtol=0, atol=1e-15)
    _, none, _, _ = laws.pair_law(*args, None, **law)
    np.testing.assert_allclose(np.asarray(none), ft, rtol=0, atol=1e-15)
    a2 = (jnp.asarray([10.0, 0.0]), 1e4, 1e-3, jnp.zeros(2), 1.0, jnp.asarray([0.0, 0.1]))
    _, f2, _, _ = laws.pair_law(*a2, jnp.asarray(spin), **law)
    np.testing.assert_allclose(np.asarray(f2), [0.0, 0.1], rtol=0, atol=1e-15)
