"""levelset.value / value_and_grad on disk and sphere templates: accuracy, continuation, C¹."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from granjax.shape import disk, sphere, value, value_and_grad


@jax.jit
def _vg_linear(phi, origin, h, x):
    return jax.vmap(lambda p: value_and_grad(phi, origin, h, p))(x)


@jax.jit
def _vg_smooth(phi, origin, h, x):
    return jax.vmap(lambda p: value_and_grad(phi, origin, h, p, smooth=True))(x)


def _batched(t, smooth):
    """(Φ, ∇Φ) at points [N, d]; grid as argument and points padded to 2048: one compilation
    per grid shape (the smooth 3D kernel takes ~10 s to compile on these machines)."""
    f = _vg_smooth if smooth else _vg_linear

    def run(x):
        n = len(x)
        xp = np.concatenate([x, np.zeros(((-n) % 2048, x.shape[1]))])
        return tuple(np.asarray(a)[:n] for a in f(t.phi[0], t.origin[0], t.spacing[0], jnp.asarray(xp)))
    return run


def _shell_points(rng, d, n, r_lo, r_hi):
    u = rng.normal(size=(n, d))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * rng.uniform(r_lo, r_hi, (n, 1))


# The grids reach r + 3h. The smooth (4-point) stencil clamps at the grid edge, which costs
# accuracy within 2 cells of it (documented in levelset.py), so accuracy points stay below
# r + h; the outside continuation is tested separately.


@pytest.mark.parametrize("d", [2, 3])
def test_phi_and_normal_inside_the_grid(rng, d):
    r = 1.0
    t = disk(r) if d == 2 else sphere(r)
    h = float(t.spacing[0])
    x = _shell_points(rng, d, 2000, 0.5 * r, 1.1 * r)
    rad = np.linalg.norm(x, axis=1)
    phi, grad = _batched(t, smooth=False)(x)
    # multilinear interpolation of f = |x| − r: error ≤ (h²/8) Σ_k max |∂²f/∂x_k²| ≤ (h²/8) d / |x|
    # over the cell; cells here have |x| ≥ 0.5 r − h√d
    rmin = 0.5 * r - h * np.sqrt(d)
    assert np.max(np.abs(phi - (rad - r))) <= h * h / 8 * d / rmin
    # gradient of the multilinear interpolant: a divided difference, error ≤ h max|D²f| ≤ h/|x|
    assert np.max(np.linalg.norm(grad - x / rad[:, None], axis=1)) <= h / rmin
    phi_s, grad_s = _batched(t, smooth=True)(x)
    err_lin = np.max(np.abs(phi - (rad - r)))
    err_s = np.max(np.abs(phi_s - (rad - r)))
    # Catmull-Rom reproduces quadratics: O(h³) vs O(h²); measured 17–30× smaller at h = r/10
    assert err_s < err_lin / 8
    assert np.max(np.linalg.norm(grad_s - x / rad[:, None], axis=1)) < \
        np.max(np.linalg.norm(grad - x / rad[:, None], axis=1)) / 8


@pytest.mark.parametrize("d, modes", [(2, (False, True)), (3, (False,))])
def test_convergence_orders(rng, d, modes):
    """Value error O(h²) (linear) and O(h³) (smooth); gradient error O(h) and O(h²).

    3D runs the linear interpolant only: the smooth 3D kernel (64-point stencil)
    takes ~10 s to compile per grid shape on these machines; its accuracy in 3D is
    checked at h = r/10 above.
    """
    make = disk if d == 2 else sphere
    x = _shell_points(rng, d, 500, 0.6, 1.05)
    rad = np.linalg.norm(x, axis=1)
    errs = []
    for h in (0.1, 0.05):
        t = make(1.0, spacing=h)
        row = []
        for smooth in modes:
            phi, grad = _batched(t, smooth)(x)
            row += [np.max(np.abs(phi - rad + 1)), np.max(np.linalg.norm(grad - x / rad[:, None], axis=1))]
        errs.append(row)
    order = np.log2(np.array(errs[0]) / np.array(errs[1]))
    # measured: 2.0, 1.0 (linear), 3.0, 2.0 (smooth); allow 0.3 for the pre-asymptotic range
    np.testing.assert_array_less([1.7, 0.7, 2.7, 1.7][:len(order)], order)


@pytest.mark.parametrize("d", [2, 3])
def test_outside_the_grid_safe_positive_continuation(rng, d):
    t = disk(1.0) if d == 2 else sphere(1.0)
    h = float(t.spacing[0])
    edge = float(-t.origin[0][0])  # grid half-width: r + 3h
    x = _shell_points(rng, d, 500, 2 * edge, 5 * edge)
    phi, grad = _batched(t, smooth=False)(x)
    rad = np.linalg.norm(x, axis=1)
    # Φ(x_c) + |x − x_c| ≥ |x| − r (triangle inequality) up to the interpolation error at x_c
    assert np.all(phi > 0)
    assert np.all(phi >= rad - 1.0 - h * h)
    # ∇ = (x − x_c)/|x − x_c| plus Φ's tangential slope along the grid face: outward, |∇| ≥ 1
    assert np.all(np.einsum("ij,ij->i", grad, x) > 0)
    assert np.all(np.linalg.norm(grad, axis=1) >= 1 - 1e-12)
    # along a coordinate axis the continuation is exact: x_c lies on the ray
    axis = np.zeros((4, d))
    axis[:, 0] = [2 * edge, 3 * edge, -2.5 * edge, -4 * edge]
    phi_a, _ = _batched(t, smooth=False)(axis)
    np.testing.assert_allclose(phi_a, np.abs(axis[:, 0]) - 1.0, atol=1e-12)


@pytest.mark.parametrize("d", [2, 3])
def test_smooth_interpolant_exact_at_grid_points_and_c1_across_cell_faces(rng, d):
    t = disk(1.0) if d == 2 else sphere(1.0)
    phi, origin, h = t.phi[0], t.origin[0], float(t.spacing[0])
    idx = rng.integers(2, np.asarray(t.grid_shape[0]) - 2, size=(50, d))
    pts = np.asarray(origin) + h * idx
    for smooth in (False, True):
        got, _ = _batched(t, smooth)(pts)
        np.testing.assert_allclose(got, np.asarray(phi)[tuple(idx.T)], atol=1e-13)
    # a cell face x_0 = const: the gradient's jump there, smooth vs linear
    eps = 1e-7 * h
    base = pts + 0.37 * h  # generic point on a cell face (offset in all but axis 0)
    base[:, 0] = pts[:, 0]
    lo, hi = base.copy(), base.copy()
    lo[:, 0] -= eps
    hi[:, 0] += eps
    jumps = {}
    for smooth in (False, True):
        f = _batched(t, smooth)
        jumps[smooth] = np.max(np.linalg.norm(f(hi)[1] - f(lo)[1], axis=1))
    assert jumps[True] < 1e-6  # C¹: the jump vanishes with ε (here O(ε/h · h·κ) ≈ 1e-8)
    assert jumps[False] > 1e-3  # bilinear/trilinear: ∇ jumps by O(h κ) ≈ 1e-2 across faces


def test_smooth_gradient_matches_finite_differences():
    t = disk(1.0)
    phi, origin, h = t.phi[0], t.origin[0], t.spacing[0]
    f = jax.jit(lambda x: value(phi, origin, h, x, smooth=True))
    for x in ([0.33, -0.41], [0.91, 0.12], [-0.2, 0.7]):
        # first order only: Catmull-Rom is C¹ but f'' jumps at knots, so a central difference
        # of step ε straddling one errs by ≤ ε |[f'']| / 2 ~ 1e-6 · O(1)
        check_grads(f, (jnp.asarray(x),), order=1, modes=["rev", "fwd"], eps=1e-6,
                    atol=1e-6, rtol=1e-6)
