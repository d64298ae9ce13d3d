"""Differentiability (capabilities D10): jax.grad of an end-of-run quantity vs central differences."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from granjax import dem
from granjax.shape import disk

R = 0.01
N_STEPS = 150


@pytest.fixture(scope="module", params=["node", "master_slave"])
def setup(request):
    # Two disks in a glancing, frictional, damped collision, smooth interpolation and
    # softplus contact activation (ε = 1e-4 R), float64; they touch (overlap ≈ 0.01 R)
    # from the start and stay in contact during the run. The node law (the default) and
    # YADE's one-sided point rule (k_n in N/m: 1e9 N/m³ × a node's 1.3e-3 m of boundary
    # ≈ 1e6 N/m), whose deepest node, normal (∇Φ of the slave at its node) and
    # force all carry the gradient.
    law = request.param
    tmpl = disk(R, n_nodes=48, spacing=R / 8)
    s = dem.init_state([[0, 0], [1.95 * R, 0.4 * R]], tmpl, v=[[0.5, 0], [-0.5, 0]],
                       w=[3.0, 0.0])
    p = dem.make_params(2, dt=1e-6, k_n=1e9 if law == "node" else 1e6, mu=0.3, e_n=0.6,
                        e_t=0.6, gravity=[0, 0], smooth=True, smooth_eps=1e-4 * R, law=law)
    bp = dem.BroadPhase(tmpl, skin=R, capacities=dem.Capacities(nodes=200), verbose=False)
    c = bp.build(s, p)

    def quantity(phi, k_n, x0):
        t = tmpl.replace(phi=phi)
        pp = p.replace(k_n=k_n)
        st = dem.refresh_forces(s.replace(x=x0), c, t, pp)
        st, cc = jax.lax.fori_loop(0, N_STEPS, lambda _, sc: dem.step(*sc, t, pp), (st, c))
        # A smooth scalar of the end state: momentum-weighted velocity mix and a spin.
        return st.v[0, 0] + 0.3 * st.v[0, 1] - 0.2 * st.v[1, 1] + 1e-3 * st.w[0]

    f = jax.jit(quantity)
    g = jax.jit(jax.grad(quantity, argnums=(0, 1, 2)))
    args = (tmpl.phi, p.k_n, s.x)
    return f, g, args


def _central(f, args, which, direction, h):
    plus = list(args)
    minus = list(args)
    plus[which] = args[which] + h * direction
    minus[which] = args[which] - h * direction
    return (float(f(*plus)) - float(f(*minus))) / (2 * h)


def test_gradients_match_central_differences(setup, rng):
    f, g, args = setup
    grads = g(*args)
    assert abs(float(f(*args)) - 0.0) > 0  # a non-trivial end state
    # (level-set values, stiffness, initial positions); random unit directions for the
    # arrays. Steps: h·|direction| ≈ 1e-7 R of Φ / 1e-6 relative k_n / 1e-7 R of x,
    # where central differences have O(h²) truncation ≪ their 1e-9 round-off.
    dphi = rng.normal(size=args[0].shape)
    dphi /= np.linalg.norm(dphi)
    dx = rng.normal(size=args[2].shape)
    dx /= np.linalg.norm(dx)
    cases = [(0, jnp.asarray(dphi), 1e-7 * R), (1, jnp.asarray(1.0), 1e-6 * float(args[1])),
             (2, jnp.asarray(dx), 1e-7 * R)]
    for which, direction, h in cases:
        ad = float(jnp.vdot(grads[which], direction))
        fd = _central(f, args, which, direction, h)
        assert ad != 0.0 and fd != 0.0
        # float64: agreement to 1e-5 relative (FD round-off ≈ 1e-16/1e-9 ≈ 1e-7, plus the
        # O(h²) term).
        assert abs(ad - fd) <= 1e-5 * abs(fd) + 1e-12, (which, ad, fd)
    # Separated grains (no contact anywhere): gradients must be finite, not NaN
    # (double-where square roots where the contact switches off).
    apart = (args[0], args[1], args[2].at[1, 0].add(0.5 * R))
    for gr in g(*apart):
        assert bool(jnp.all(jnp.isfinite(gr)))
