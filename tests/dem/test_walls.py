"""Analytic walls: signed distances and normals of planes, cylinders and the §4.1 frustum."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from granjax import dem
from granjax.dem import walls
from granjax.shape import sphere

_sd = jax.jit(jax.vmap(walls.signed_distance, in_axes=(None, 0)))


def _one(w, k):
    return jax.tree_util.tree_map(lambda a: a[k], w)


def test_plane_and_box(rng):
    b = walls.box([0, 0, 0], [1, 2, 3], open_top=True)
    assert b.n_walls == 5
    pts = rng.uniform([0, 0, 0], [1, 2, 3], size=(50, 3))
    s = np.stack([np.asarray(_sd(_one(b, k), jnp.asarray(pts))[0]) for k in range(5)], 1)
    ref = np.stack([pts[:, 0], 1 - pts[:, 0], pts[:, 1], 2 - pts[:, 1], pts[:, 2]], 1)
    np.testing.assert_allclose(s, ref, atol=1e-14)


def test_cylinder_distance_and_normal(rng):
    c = walls.cylinder([1.0, 2.0, 0.0], [0, 0, 1], 0.5)
    pts = np.column_stack([rng.uniform(0.6, 1.4, 40), rng.uniform(1.6, 2.4, 40), rng.normal(size=40)])
    s, n = _sd(_one(c, 0), jnp.asarray(pts))
    rho = np.hypot(pts[:, 0] - 1, pts[:, 1] - 2)
    np.testing.assert_allclose(s, 0.5 - rho, atol=1e-14)
    radial = np.column_stack([pts[:, 0] - 1, pts[:, 1] - 2, 0 * rho]) / rho[:, None]
    np.testing.assert_allclose(n, -radial, atol=1e-12)  # pushes grains back towards the axis


def test_frustum_distance_is_euclidean_near_the_wall(rng):
    # §4.1 container: 11.4 cm high, 7 → 9.8 cm diameters. For points near the cone the
    # analytic s must equal the true Euclidean distance to the cone surface
    # (brute force over a fine sampling of the surface).
    f = walls.frustum()
    assert f.n_walls == 2  # cone + floor
    cone = _one(f, 0)
    r_of = lambda z: 0.035 + (0.049 - 0.035) * z / 0.114
    for _ in range(10):
        z = rng.uniform(0.01, 0.1)
        rho = r_of(z) - rng.uniform(0.0005, 0.005)
        a = rng.uniform(0, 2 * np.pi)
        pt = np.array([rho * np.cos(a), rho * np.sin(a), z])
        s, n = _sd(cone, jnp.asarray(pt[None]))
        zs = np.linspace(z - 0.01, z + 0.01, 20001)  # step 1e-6 m around the foot point
        brute = np.min(np.hypot(r_of(zs) - rho, zs - z))
        # Sampling error ≤ step²/(8·dist) ≈ 1e-10 m.
        assert abs(float(s[0]) - brute) < 1e-9
        # normal: unit, pointing inward and slightly up (the wall leans outward)
        nn = np.asarray(n[0])
        assert abs(np.linalg.norm(nn) - 1) < 1e-12 and nn[2] > 0
        assert nn[:2] @ pt[:2] < 0


def test_sphere_force_against_cylinder_matches_plane_limit():
    # A sphere pressed δ into a cylinder wall of radius ≫ R feels ≈ the plane force
    # π k R δ² (curvature correction O(R/R_cyl) = 1%).
    r, k, delta, big = 0.01, 1e9, 3e-4, 1.0
    tmpl = sphere(r, n_nodes=4000)
    p = dem.make_params(3, dt=1e-7, k_n=k, gravity=[0, 0, 0],
                        walls=walls.cylinder([0, 0, 0], [0, 0, 1], big))
    s = dem.init_state([[big - r + delta, 0, 0]], tmpl)
    bp = dem.BroadPhase(tmpl, skin=r, verbose=False)
    c = bp.build(s, p)
    cf = jax.jit(dem.contact_forces)(s, c, tmpl, p)
    exact = np.pi * k * r * delta**2
    # 2% node quadrature (4000 Fibonacci nodes, test_contact) + 1% curvature.
    assert abs(float(cf.wall_normal[0, 0]) - exact) / exact < 0.03
    assert float(cf.wall_force[0, 0, 0]) < 0  # pushed back inside


def test_wall_constructors_reject_bad_input():
    with pytest.raises(ValueError, match="cylinder radius"):
        walls.cylinder([0, 0, 0], [0, 0, 1], -1.0)
    with pytest.raises(ValueError, match="lo < hi"):
        walls.box([0, 0], [0, 1])
    with pytest.raises(ValueError, match="non-zero"):
        walls.plane([0, 0], [0, 0])
