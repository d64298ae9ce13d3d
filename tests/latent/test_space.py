"""Latent space: PCA, subspace grids, physicality, decode → grain → image, and d(grain property)/dz."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax.latent import (LatentSpace, check_physical, contour_points, contour_topology, polygon_properties,
                            smooth_template)
from granjax.shape import from_image, to_image, value


def _disk(shape, centre, radius):
    i, j = np.mgrid[:shape[0], :shape[1]]
    return ((i - centre[0]) ** 2 + (j - centre[1]) ** 2 <= radius**2).astype(np.float32)


@pytest.fixture(scope="module")
def space(tiny_trained, tiny_images):
    model, _ = tiny_trained
    return LatentSpace.fit_pca(model, tiny_images)


def test_pca_whitens_the_training_latents(rng, tiny_trained):
    model, _ = tiny_trained
    mu = rng.standard_normal((500, 4)) @ np.array([[3, 0, 0, 0], [1, 1, 0, 0], [0, 0, 0.2, 0], [0, 0, 0.5, 2.0]]) + 7
    s = LatentSpace.fit_pca_to(model, mu)
    zl = s.to_latent(mu)
    # exact algebra on the sample it was fitted to: mean 0 and identity covariance to float64 rounding
    np.testing.assert_allclose(zl.mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(np.cov(zl, rowvar=False), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(s.from_latent(zl), mu, atol=1e-12)
    assert np.all(np.diff(s.scale) <= 0)  # axis 0 has the largest variance (z_L,1)


def test_subspace_grid_is_s_of_eq_5_6(space):
    grid, values = space.subspace_grid()
    # thesis grid: spacing 0.8 on [−4, 4] → 11 values, z_L2 = −4, z_L3 and z_L4 free, others 0
    np.testing.assert_allclose(values, np.linspace(-4, 4, 11), atol=1e-12)
    assert grid.shape == (11, 11, 4)
    np.testing.assert_array_equal(grid[..., 0], 0.0)
    np.testing.assert_array_equal(grid[..., 1], -4.0)
    np.testing.assert_allclose(grid[3, 7, 2:], [values[3], values[7]])
    with pytest.raises(ValueError, match="axes"):
        space.subspace_grid(axes=(2, 9))


def test_physicality_flags_two_blobs_holes_and_necks():
    two = np.maximum(_disk((64, 64), (32, 16), 10), _disk((64, 64), (32, 48), 10))
    p = check_physical(two)
    assert not p.physical and p.n_components == 2
    ring = _disk((64, 64), (32, 32), 20) - _disk((64, 64), (32, 32), 8)
    p = check_physical(ring)
    assert not p.physical and p.n_components == 1 and p.n_holes == 1
    dumbbell = np.maximum(two, np.zeros_like(two))
    dumbbell[31:33, 16:48] = 1.0  # a 2-pixel neck between the blobs
    p = check_physical(dumbbell)
    assert not p.physical and p.n_components == 1 and p.n_holes == 0 and p.bottleneck
    # a thin but neck-free grain (1:5 ellipse, 12 px wide) and a disk are physical
    i, j = np.mgrid[:64, :64]
    thin = (((j - 31.5) / 31) ** 2 + ((i - 31.5) / 6.2) ** 2 <= 1).astype(float)
    assert check_physical(thin).physical and check_physical(_disk((64, 64), (32, 32), 25)).physical


def test_decode_grain_image_round_trip(space):
    z_l = np.zeros(4)
    img = np.asarray(space.decode(z_l), dtype=np.float64)
    px = 0.045
    template, phys = space.to_template(z_l, pixel_size=px)
    assert phys.physical
    t2, centre, angle = from_image(img, pixel_size=px, return_pose=True)
    back = to_image(template, pixel_size=px)
    # the re-rendered grain has the template's area: to_image's coverage is exact, but it renders the
    # template's node polygon, a chordal resampling of the contour (relative area deficit of order
    # (node spacing × curvature)² / 12, a few 1e-4 here), so 2e-3
    np.testing.assert_allclose(back.sum() * px**2, float(template.volume[0]), rtol=2e-3)
    # and the decoded grain's: Σ over the ½-thresholded pixels is the area to within half the
    # perimeter's pixels (a pixel cut by the boundary counts 0 or 1 instead of its fraction)
    perimeter_px = float(np.asarray(template.node_weight).sum()) / px
    assert abs((img > 0.5).sum() - back.sum()) < 0.5 * perimeter_px
    # same shape: the re-rendered grain sits at the template's body frame, shifted from the decoded
    # grain by its pose; boundary pixels that flip are at most perimeter × (shift + ½) of the area
    shift_px = float(np.linalg.norm(centre)) / px + 32 * abs(float(angle))
    union_bound = perimeter_px * (shift_px + 0.5) / (img > 0.5).sum()
    inter = np.sum((img > 0.5) & (back > 0.5)) / np.sum((img > 0.5) | (back > 0.5))
    assert 1 - inter <= union_bound and inter > 0.8


def test_contour_path_matches_from_image(space, make_ellipses):
    img = np.asarray(space.decode(np.zeros(4)), dtype=np.float64)
    topo = contour_topology(img)
    poly = np.asarray(contour_points(jnp.asarray(img), topo, pixel_size=0.045))
    ref = from_image(img, pixel_size=0.045)
    # same marching-squares polygon → same area (float64 rounding)
    np.testing.assert_allclose(float(polygon_properties(jnp.asarray(poly))["area"]), float(ref.volume[0]),
                               rtol=1e-9)
    t = smooth_template(jnp.asarray(img), pixel_size=0.045, n_nodes=96)
    np.testing.assert_allclose(float(t.volume[0]), float(ref.volume[0]), rtol=1e-9)
    np.testing.assert_allclose(float(t.inertia[0]), float(ref.inertia[0]), rtol=1e-6)
    # Φ vanishes on the nodes. For any grain, within the proven bound of the culling radius
    # below: Φ is 1-Lipschitz, so its interpolant at a node (Φ = 0) is within h √2 / 2.
    h = 0.045
    phi_at_nodes = lambda t: jax.vmap(lambda x: value(t.phi[0], t.origin[0], t.spacing[0], x))(
        t.nodes[0])
    assert float(jnp.max(jnp.abs(phi_at_nodes(t)))) <= h * np.sqrt(2) / 2
    # For a smooth grain, far closer: bilinear interpolation of a distance function errs by
    # ≤ (h²/8)·|∇²Φ| ≈ (h²/8)·κ near the boundary, 0.007 h at this ellipse's sharpest point
    # (κ = a / b² = 0.054 / px); the marching-squares polygon's kinks (one vertex per pixel)
    # add more: measured 0.022–0.030 h on ellipses with b = 10–24 px. The decoded grain depends on the tiny VAE's training,
    # which differs between CPUs (one gave 0.065 h), so this check uses a fixed ellipse
    # (a = 31 px, b = 24 px: 0.023 h measured); 0.05 h leaves a ×2 margin.
    smooth = smooth_template(jnp.asarray(make_ellipses(1, seed=0, b=24.0)[0], jnp.float64),
                             pixel_size=h, n_nodes=96)
    assert float(jnp.max(jnp.abs(phi_at_nodes(smooth)))) < 0.05 * h
    # The traceable culling radius (farthest vertex + h √2 / 2) bounds the interpolated solid:
    # at least the host-side branch-and-bound bound (`solid_extent`, itself an upper bound
    # with slack 0.01 h) minus that slack (a theorem: both bound the same solid). The second
    # check is not a theorem: it holds while the interpolated solid reaches the farthest
    # vertex to within the slack, as it does for this rounded grain. Bilinear interpolation
    # can cut a sharp vertex off (a 40 × 24 px ellipse: solid to 0.9033, vertex 0.9070), and
    # then the margin exceeds h √2 / 2 by that cut.
    from granjax.shape.templates import solid_extent

    h = 0.045
    tight = solid_extent(np.asarray(t.phi[0]), np.asarray(t.origin[0]), h)
    reach = float(t.culling_radius[0])
    assert reach >= tight - 0.0101 * h and reach >= float(t.radius[0])
    assert reach - tight <= np.sqrt(2) / 2 * h + 0.0101 * h


def test_grain_area_and_inertia_gradients_match_finite_differences(space):
    z0 = jnp.array([0.3, -0.2, 0.1, 0.4])
    topo = contour_topology(np.asarray(space.decode(z0), dtype=np.float64))

    def props(z):
        t = smooth_template(space.decode(z), pixel_size=0.045, n_nodes=64, topology=topo)
        return jnp.stack([t.volume[0], t.inertia[0] / 2650.0])

    jac = jax.jacobian(props)(z0.astype(jnp.float64))
    h = 1e-4
    for k in range(4):
        e = jnp.zeros(4).at[k].set(h)
        for zz in (z0 + e, z0 - e):  # the finite-difference points keep the contour topology
            t = contour_topology(np.asarray(space.decode(zz), dtype=np.float64))
            assert np.array_equal(t.a, topo.a) and np.array_equal(t.b, topo.b)
        fd = (props(z0 + e) - props(z0 - e)) / (2 * h)
        # central differences in float64: truncation O(h²) ≈ 1e-8 relative, rounding ≈ 1e-16 / h;
        # the decoder runs in float64 here, so 1e-5 relative (plus a floor) is generous
        np.testing.assert_allclose(jac[:, k], fd, rtol=1e-5, atol=1e-9 * float(jnp.abs(jac).max()))
    assert float(jnp.abs(jac).max()) > 0


@pytest.mark.slow
def test_a_decoded_grain_packs_in_the_engine(space):
    # V4: a latent vector decodes to a template that the engine packs. 16
    # copies of the decoded grain (z_L = 0, an ellipse-like grain ~2.8 m long
    # at the thesis's 0.045 m pixels) rain into a 15 m box and come to rest.
    from granjax.packing import Pluviation, pluviate

    template, phys = space.to_template(np.zeros(4), pixel_size=0.045, n_nodes=48)
    assert phys.physical
    r = float(template.radius[0])
    setup = Pluviation(spacing=2.2 * r, per_row=4, box_width=10 * r, box_height=None, speed=2.0,
                       k_n=1e8, max_steps=30000, chunk=250, checkpoint_every=30000)
    pk = pluviate(template, [16], seed=0, setup=setup)
    assert pk.reached_rest
    # At rest every grain is inside the box and the walls carry the weight:
    # the vertical wall force equals the total weight within the rest
    # criterion's unbalanced-force ratio (< 0.01, capabilities D6) plus the
    # remaining kinetic energy's share (KE < 1e-4 N m̄ g R̄): 2 % allowed.
    x = np.asarray(pk.state.x)
    assert np.all((x > pk.box[0]) & (x < pk.box[1]))
    weight = float(np.sum(np.asarray(template.mass)[np.asarray(pk.state.template)])) * 9.81
    wall_fy = float(np.sum(np.asarray(pk.forces.wall_force)[..., 1]))
    assert wall_fy == pytest.approx(weight, rel=0.02)
    # A pile of 16 convex grains: contacts between grains exist (Z > 1.5 over
    # all grains: each rests on at least one grain or the floor and most on two).
    pairs = pk.touching_pairs()
    assert 2 * len(pairs) / 16 > 1.5
