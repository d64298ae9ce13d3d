"""Love–Weber grain stress (capabilities D7) against the continuum node law."""

import numpy as np
import jax
from scipy.integrate import quad

from granjax import dem
from granjax.dem import walls
from granjax.shape import disk, sphere

R = 0.01
K = 1e9


def test_disk_squeezed_between_plates_matches_continuum_stress():
    # Disk centre at R − δ above the floor, ceiling at 2(R − δ): each plate presses a
    # traction t(φ) = k (R cos φ − (R − δ)) over |φ| < θ0 of the rim (arc length R dφ),
    # applied at the midpoint of the penetration, arm_y = −R cos φ + pen / 2. Both plates
    # give the same product, so σ_yy = 2 ∫ arm_y t R dφ / (π R²) and σ_xx = σ_xy = 0.
    delta = 0.01 * R
    th = np.arccos(1 - delta / R)
    pen = lambda f: R * np.cos(f) - (R - delta)
    integrand = lambda f: (-R * np.cos(f) + 0.5 * pen(f)) * K * pen(f) * R
    expect_yy = 2 * quad(integrand, -th, th, epsabs=0, epsrel=1e-12)[0] / (np.pi * R * R)
    tmpl = disk(R, n_nodes=1600)
    plates = walls.plane([0, 0], [0, 1]) + walls.plane([0, 2 * (R - delta)], [0, -1])
    p = dem.make_params(2, dt=1e-7, k_n=K, gravity=[0, 0], walls=plates)
    s = dem.init_state([[0.0, R - delta]], tmpl, orientation=[0.3183 * 2 * np.pi / 1600])
    c = dem.BroadPhase(tmpl, skin=R, verbose=False).build(s, p)
    cf = jax.jit(dem.contact_forces)(s, c, tmpl, p)
    sig = np.asarray(dem.grain_stress(s, cf, tmpl))[0]
    # The node sum is a composite quadrature of a traction with a kink at the arc's edge
    # (error O(h²), ~1e-4 at 1600 nodes in tests/dem/test_contact.py): 1e-3 relative.
    assert sig[1, 1] < 0  # compression is negative (tension-positive convention)
    np.testing.assert_allclose(sig[1, 1], expect_yy, rtol=1e-3)
    # No tangential forces on frictionless-equivalent static plates: σ_xx, σ_xy vanish to
    # the node asymmetry (nodes are not mirror-symmetric about the vertical): 1e-3 |σ_yy|.
    assert abs(sig[0, 0]) < 1e-3 * abs(sig[1, 1])
    assert abs(sig[0, 1]) < 1e-3 * abs(sig[1, 1]) and abs(sig[1, 0]) < 1e-3 * abs(sig[1, 1])
    # Average over the one grain is its own stress; over the region 2× its area it halves.
    avg = np.asarray(dem.average_stress(s, cf, tmpl))
    np.testing.assert_allclose(avg, sig, rtol=1e-12, atol=1e-9 * abs(sig[1, 1]))
    half = np.asarray(dem.average_stress(s, cf, tmpl, volume=2 * float(tmpl.volume[0])))
    np.testing.assert_allclose(half, 0.5 * sig, rtol=1e-12, atol=1e-9 * abs(sig[1, 1]))


def test_sphere_pressed_by_six_plates_is_isotropic_and_balanced():
    # Six plates at distance R − δ from the centre: by the cube's symmetry the continuum
    # stress is −p I, with no antisymmetric part (plate forces are normal to the plates and
    # their resultants pass through the centre).
    delta = 0.01 * R
    tmpl = sphere(R, n_nodes=4002)
    lo, hi = np.full(3, -(R - delta)), np.full(3, R - delta)
    p = dem.make_params(3, dt=1e-7, k_n=K, gravity=[0, 0, 0], walls=walls.box(lo, hi))
    s = dem.init_state([[0.0, 0.0, 0.0]], tmpl)
    c = dem.BroadPhase(tmpl, skin=R, verbose=False).build(s, p)
    cf = jax.jit(dem.contact_forces)(s, c, tmpl, p)
    sig = np.asarray(dem.grain_stress(s, cf, tmpl))[0]
    diag = np.diag(sig)
    assert np.all(diag < 0)
    # Node sets on a sphere are not cube-symmetric; 4002 nodes resolve each wetted cap
    # (radius √(2Rδ) ≈ 0.14 R) with ~20 nodes, so the diagonal agrees to a few percent.
    np.testing.assert_allclose(diag, diag.mean(), rtol=0.05)
    off = sig - np.diag(diag)
    assert np.max(np.abs(off)) < 0.05 * abs(diag.mean())
    # The antisymmetric part is the moment of the plate forces about the centre / V: zero in
    # the continuum; here it comes from the same off-centre node caps as the off-diagonal
    # terms, so the same 5 % bound applies.
    assert np.max(np.abs(sig - sig.T)) < 0.05 * abs(diag.mean())


def test_two_grain_contact_stresses_are_consistent_with_the_contact_force():
    # Two disks overlapping along x, no walls: σ_i = (x_c − x_i) ⊗ f / A for each; the
    # sum of V_i σ_i equals the branch vector ⊗ force, (x_j − x_i) ⊗ f_on_j, exactly.
    tmpl = disk(R, n_nodes=400)
    p = dem.make_params(2, dt=1e-7, k_n=K, gravity=[0, 0])
    s = dem.init_state([[0.0, 0.0], [2 * R - 0.02 * R, 0.0]], tmpl)
    c = dem.BroadPhase(tmpl, skin=R, verbose=False).build(s, p)
    cf = jax.jit(dem.contact_forces)(s, c, tmpl, p)
    sig = np.asarray(dem.grain_stress(s, cf, tmpl))
    a = float(tmpl.volume[0])
    k = int(np.flatnonzero(np.asarray(cf.touching))[0])
    f_on_i = np.asarray(cf.force)[k]
    assert f_on_i[0] < 0  # repulsion pushes grain 0 towards −x
    branch = np.asarray(s.x)[1] - np.asarray(s.x)[0]
    total = a * (sig[0] + sig[1])
    # x_c cancels between the two grains: (x_c − x_0)⊗f + (x_c − x_1)⊗(−f) = (x_1 − x_0)⊗f.
    np.testing.assert_allclose(total, np.outer(branch, f_on_i), rtol=1e-10,
                               atol=1e-12 * np.abs(total).max())
    assert total[0, 0] < 0
