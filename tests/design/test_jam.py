"""Jammed packings in a periodic cell under pressure (`granjax.design.jam`) and their shape
gradients by implicit differentiation (`granjax.design.implicit`), against the jamming
literature and finite differences."""

import importlib

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from granjax import design
from granjax.design import shapes
from granjax.shape import disk, stack

J = importlib.import_module("granjax.design.jam")
I = importlib.import_module("granjax.design.implicit")

P = 1e-4  # pressure in units of k_n × r̄ (node law, k_n = 1): overlaps ~0.2 % of a radius


@pytest.fixture(scope="module")
def bidisperse():
    """Three 64-disk packings, 50:50 of diameters 1 and 1.4 (O'Hern et al. 2003's mixture)."""
    tm = stack([disk(0.5, n_nodes=48), disk(0.7, n_nodes=64)])
    setup = design.JamSetup(pressure=P, rotations=False, force_tol=1e-5, pressure_tol=1e-5,
                            max_steps=100_000)
    return [design.jam(tm, [32, 32], setup=setup, key=jax.random.PRNGKey(s)) for s in range(3)]


def test_bidisperse_disks_jam_at_the_literature_packing_fraction(bidisperse):
    ms = [design.measures(j) for j in bidisperse]
    for j, m in zip(bidisperse, ms):
        assert j.converged and m["converged"]
        # the virial pressure is the prescribed one: force balance of the cell degree of
        # freedom (tolerance: pressure_tol 1e-5 plus round-off)
        assert m["pressure"] == pytest.approx(P, rel=2e-5)
        # near isostatic: Z → 2d = 4 as p → 0, Z − 4 ∝ (φ − φ_J)^½ small at this pressure
        assert 4.0 <= m["Z"] < 4.4
        assert m["n_rattlers"] <= 0.1 * j.n_grains  # a few % rattlers in 2D bidisperse packings
    phi = np.array([m["phi"] for m in ms])
    # O'Hern et al. (PRE 68, 011306, 2003): φ_J = 0.842 for N → ∞; at N = 64 the distribution
    # of φ_J over starts has a width of ~0.01 and a mean a few thousandths lower; the finite
    # pressure adds ~+0.003 (overlaps ~0.2 % of the radius over ~4 contacts)
    assert np.all((phi > 0.81) & (phi < 0.87)), phi
    assert 0.825 < phi.mean() < 0.855, phi


def test_stress_is_isotropic_and_equals_the_enthalpy_pressure(bidisperse):
    m = design.measures(bidisperse[0])
    s = np.asarray(m["stress"])
    # a jammed disordered packing's stress is isotropic to O(N^-½) fluctuations (64 grains)
    assert np.trace(s) / 2 == pytest.approx(P, rel=2e-5)
    assert abs(s[0, 1]) < 0.15 * P and abs(s[0, 0] - s[1, 1]) < 0.3 * P


@pytest.fixture(scope="module")
def ellipses():
    fam = shapes.ellipse(area=np.pi * 0.25, n_nodes=64, min_aspect=0.4)
    setup = design.JamSetup(pressure=P, force_tol=1e-10, pressure_tol=1e-10, max_steps=400_000,
                            chunk=10_000)
    a0 = 0.7
    jammed = design.jam(fam(jnp.asarray(a0)), [32], setup=setup, key=jax.random.PRNGKey(1))
    return fam, setup, a0, jammed


def _fd(fam, setup, jammed, theta, eps):
    """Central difference of φ, each side re-equilibrated from the same jammed state."""
    out = []
    for s in (+1, -1):
        jj = design.jam(fam(jnp.asarray(theta + s * eps)), list(jammed.counts), setup=setup,
                        init=jammed)
        assert jj.converged
        out.append(design.measures(jj)["phi"])
    return (out[0] - out[1]) / (2 * eps)


def test_implicit_gradient_of_phi_wrt_ellipse_aspect_ratio_matches_finite_differences(ellipses):
    fam, setup, a0, jammed = ellipses
    assert jammed.converged
    g = float(I.implicit_vjp(jammed, fam, jnp.asarray(a0), {"phi": 1.0}))
    # ε = 1e-5: the response is nonlinear beyond ~1e-4 (soft modes of a hypostatic ellipse
    # packing; a contact opens at 1e-3), and the equilibria are converged to 1e-10 of the
    # force scale, so the difference's round-off is ~1e-5 / 1e-5 relative
    fd = _fd(fam, setup, jammed, a0, 1e-5)
    assert g < 0  # φ still rises as the ellipses elongate from A = 0.7 (Donev et al. 2007)
    assert g == pytest.approx(fd, rel=0.05)


def test_differentiable_jam_works_under_jax_grad(ellipses):
    fam, setup, a0, jammed = ellipses
    dj = I.DifferentiableJam(fam, [32], setup=setup, init=jammed)
    val, g = jax.value_and_grad(lambda a: dj(a)["phi"])(jnp.asarray(a0))
    # the same packing (started from itself: no FIRE step is needed) and the same gradient
    assert float(val) == pytest.approx(design.measures(jammed)["phi"], rel=1e-12)
    ref = float(I.implicit_vjp(jammed, fam, jnp.asarray(a0), {"phi": 1.0}))
    assert float(g) == pytest.approx(ref, rel=1e-9)
    assert dj.last.steps == 0


def test_implicit_gradient_of_phi_wrt_corner_radius_matches_finite_differences():
    fam = shapes.rounded_polygon(4, size=0.5, n_nodes=64, n_arc=12)
    setup = design.JamSetup(pressure=P, force_tol=1e-10, pressure_tol=1e-10, max_steps=400_000,
                            chunk=10_000)
    rho = 0.25
    jammed = design.jam(fam(jnp.asarray(rho)), [24], setup=setup, key=jax.random.PRNGKey(2))
    assert jammed.converged
    g = float(I.implicit_vjp(jammed, fam, jnp.asarray(rho), {"phi": 1.0}))
    fd = _fd(fam, setup, jammed, rho, 1e-5)  # (ε: as for the ellipses)
    assert g == pytest.approx(fd, rel=0.05)


def test_gradient_step_moves_phi_as_the_slope_says(ellipses):
    fam, setup, a0, jammed = ellipses
    g = float(I.implicit_vjp(jammed, fam, jnp.asarray(a0), {"phi": 1.0}))
    step = 2e-5 * np.sign(g)  # an ascent step, small enough to stay on this branch
    phi0 = design.measures(jammed)["phi"]
    after = design.jam(fam(jnp.asarray(a0 + step)), [32], setup=setup, init=jammed)
    dphi = design.measures(after)["phi"] - phi0
    assert dphi > 0  # ascent
    assert dphi == pytest.approx(g * step, rel=0.1)  # first order (the FD test's accuracy)


def test_bad_inputs_are_clear_errors(ellipses):
    fam, setup, a0, jammed = ellipses
    with pytest.raises(ValueError, match="outside"):
        fam(jnp.asarray(0.2))  # below the family's grid
    with pytest.raises(ValueError, match="mu"):
        design.JamSetup(pressure=P, mu=0.3)
    with pytest.raises(ValueError, match="pressure"):
        design.JamSetup(pressure=0.0)
    short = design.JamSetup(pressure=P, max_steps=50, chunk=50)
    dj = I.DifferentiableJam(fam, [32], setup=short, key=jax.random.PRNGKey(5))
    with pytest.raises(I.NotJammedError, match="did not jam"):
        jax.grad(lambda a: dj(a)["phi"])(jnp.asarray(a0))
    # an adjoint solve that cannot reach its tolerance is an error, not a silent gradient
    with pytest.raises(I.SingularHessianError, match="did not converge"):
        I.implicit_vjp(jammed, fam, jnp.asarray(a0), {"phi": 1.0}, maxiter=2)
    with pytest.raises(TypeError, match="concrete"):
        jax.jit(lambda a: I.DifferentiableJam(fam, [32], setup=setup, init=jammed)(a)["phi"])(
            jnp.asarray(a0))


def test_implicit_gradient_wrt_a_latent_coordinate_matches_finite_differences():
    """θ = the first PCA latent coordinate of a tiny VAE trained on ellipse images: decode →
    contour (topology of z0) → template → jammed packing."""
    from flax import nnx

    from granjax.latent import LatentSpace, TrainConfig, VAE, VAEConfig, train

    rng = np.random.default_rng(1)
    sub = (np.arange(64 * 4) + 0.5) / 4 - 32.0
    xg, yg = np.meshgrid(sub, -sub)
    imgs = np.stack([((xg / 31.0) ** 2 + (yg / rng.uniform(14.0, 28.0)) ** 2 < 1.0)
                     .reshape(64, 4, 64, 4).mean(axis=(1, 3)) for _ in range(64)]).astype(np.float32)
    model = VAE(VAEConfig(widths=(4, 8, 8, 16, 16), hidden=32, latent_dim=4), rngs=nnx.Rngs(0))
    train(model, imgs, config=TrainConfig(epochs=60, batch_size=16, learning_rate=1e-2, seed=0))
    # float64 weights: the finite difference below needs φ to ~1e-10
    nnx.update(model, jax.tree.map(lambda a: a.astype(jnp.float64), nnx.state(model)))
    space = LatentSpace.fit_pca(model, imgs)
    z0 = jnp.zeros(4)
    fam = shapes.latent(space, z0, pixel_size=1 / 31, n_nodes=64, grid_size=80)
    setup = design.JamSetup(pressure=P, force_tol=1e-10, pressure_tol=1e-10, max_steps=400_000,
                            chunk=10_000)
    jammed = design.jam(fam(z0), [16], setup=setup, key=jax.random.PRNGKey(3))
    assert jammed.converged
    g = np.asarray(I.implicit_vjp(jammed, fam, z0, {"phi": 1.0}))
    assert g.shape == (4,) and np.all(np.isfinite(g))
    e0 = jnp.zeros(4).at[0].set(1.0)
    out = []
    for s in (+1, -1):
        jj = design.jam(fam(z0 + s * 1e-5 * e0), [16], setup=setup, init=jammed)
        out.append(design.measures(jj)["phi"])
    fd = (out[0] - out[1]) / 2e-5  # (ε: as for the ellipses)
    assert g[0] == pytest.approx(fd, rel=0.05)
    two = np.zeros((64, 64))
    two[10:20, 10:20] = two[40:50, 40:50] = 1.0  # two separate grains in one image
    with pytest.raises(ValueError, match="non-physical"):
        fam._check(two, z0)
