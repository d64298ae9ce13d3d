"""GrainTemplates: stacking with padding, and the grid's own area/volume estimate."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax.shape import (disk, ellipse, ellipsoid, rounded_box, rounded_polygon, sphere, stack,
                           three_disk_clump, value)
from granjax.shape.outline import grid_axes


@partial(jax.jit, static_argnames="smooth")
def _eval_jit(phi, origin, h, x, grid_shape, smooth):
    return jax.vmap(lambda p: value(phi, origin, h, p, grid_shape, smooth=smooth))(x)


def _eval(phi, origin, h, x, grid_shape, smooth):
    """Φ at points x [N, d]; points padded to a multiple of 4096 so shapes (and compilations)
    repeat across templates."""
    n = len(x)
    xp = np.concatenate([x, np.zeros(((-n) % 4096, x.shape[1]))])
    return np.asarray(_eval_jit(phi, origin, h, jnp.asarray(xp), grid_shape, smooth))[:n]


def _check_stack(parts, smooth_modes, rng):
    batch = stack(parts)
    d = parts[0].dim
    assert batch.phi.shape[1:] == tuple(np.max([t.phi.shape[1:] for t in parts], axis=0))
    for k, t in enumerate(parts):
        own_shape = np.asarray(t.grid_shape[0])
        assert np.array_equal(np.asarray(batch.grid_shape[k]), own_shape)
        origin, h = np.asarray(t.origin[0]), float(t.spacing[0])
        pts = grid_axes(origin, h, own_shape).reshape(-1, d)
        far = origin + h * (own_shape - 1)
        # random points over a box reaching 4 cells past the valid grid (into the padding)
        extra = rng.uniform(origin - 4 * h, far + 4 * h, size=(400, d))
        for smooth in smooth_modes:
            at_nodes = _eval(batch.phi[k], batch.origin[k], batch.spacing[k], pts, batch.grid_shape[k], smooth)
            np.testing.assert_allclose(at_nodes, np.asarray(t.phi[0]).ravel(), atol=1e-13)
            got = _eval(batch.phi[k], batch.origin[k], batch.spacing[k], extra, batch.grid_shape[k], smooth)
            ref = _eval(t.phi[0], t.origin[0], t.spacing[0], extra, None, smooth)
            np.testing.assert_allclose(got, ref, atol=1e-13)  # the padding is never read
        if tuple(own_shape) != batch.phi.shape[1:]:
            # the points do reach the padding: ignoring grid_shape gives other values there
            blind = _eval(batch.phi[k], batch.origin[k], batch.spacing[k], extra, None, False)
            ref = _eval(t.phi[0], t.origin[0], t.spacing[0], extra, None, False)
            assert np.max(np.abs(blind - ref)) > 1e-3
        mask = np.asarray(batch.node_mask[k])
        assert mask.sum() == t.n_nodes()[0]
        np.testing.assert_array_equal(np.asarray(batch.nodes[k])[mask], np.asarray(t.nodes[0]))
        assert np.all(np.asarray(batch.node_weight[k])[~mask] == 0)
        assert float(batch.node_weight[k].sum()) == pytest.approx(float(t.node_weight.sum()), rel=1e-15)
        for f in ("volume", "mass", "inertia", "radius", "density", "spacing"):
            np.testing.assert_array_equal(np.asarray(getattr(batch, f)[k]), np.asarray(getattr(t, f)[0]))


def test_stack_2d_preserves_each_templates_phi(rng):
    parts = [disk(1.0, n_nodes=64), ellipse(2.0, 0.9), rounded_polygon(4, 1.0, 0.2, spacing=0.05),
             three_disk_clump(0.7)]
    _check_stack(parts, (False, True), rng)


def test_stack_3d_preserves_each_templates_phi(rng):
    # linear interpolant only: the smooth 3D kernel compiles for ~10 s per grid shape here
    parts = [sphere(1.0, n_nodes=100), ellipsoid(1.5, 1.0, 0.7), rounded_box([0.8, 0.6, 0.5], 0.1)]
    _check_stack(parts, (False,), rng)


def test_stack_rejects_mixed_or_empty():
    with pytest.raises(ValueError, match="mixed dimension"):
        stack([disk(1.0), sphere(1.0)])
    with pytest.raises(ValueError, match="at least one"):
        stack([])


def _smoothed_heaviside(x, eps):
    """H_ε(x): 0 below −ε, 1 above ε, (1 + x/ε + sin(πx/ε)/π)/2 between (C¹)."""
    inner = 0.5 * (1 + x / eps + np.sin(np.pi * x / eps) / np.pi)
    return np.where(x < -eps, 0.0, np.where(x > eps, 1.0, inner))


# final-level bounds: measured 3.7e-4 (ellipse), 2.6e-4 (clump), 4.5e-3 (ellipsoid), ×1.4
@pytest.mark.parametrize("make, spacings, d, bound", [
    (lambda h: ellipse(2.0, 1.0, spacing=h), (0.2, 0.1, 0.05), 2, 5e-4),
    (lambda h: three_disk_clump(1.0, spacing=h), (0.2, 0.1, 0.05), 2, 4e-4),
    (lambda h: ellipsoid(1.5, 1.0, 0.7, spacing=h), (0.14, 0.07), 3, 6.5e-3),
])
def test_grid_area_volume_estimate_converges_at_second_order(make, spacings, d, bound):
    """Σ H_ε(−Φ) h^d with ε = 1.5 h → exact area/volume, error O(h²)."""
    errs = []
    for h in spacings:
        t = make(h)
        est = np.sum(_smoothed_heaviside(-np.asarray(t.phi[0]), 1.5 * h)) * h**d
        errs.append(abs(est / float(t.volume[0]) - 1))
    order = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(order > 1.8)  # measured orders 1.97–2.14
    assert errs[-1] < bound
