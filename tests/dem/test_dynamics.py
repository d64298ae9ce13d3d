"""Dynamics: collisions conserve momentum, energy drift ∝ dt², torque-free rigid body,
friction on an incline, rolling without slip."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from scipy.integrate import solve_ivp

from granjax import dem
from granjax.dem import walls
from granjax.dem.integrate import rotation_matrix
from granjax.shape import disk, ellipse, ellipsoid, make_template, rounded_polygon, sphere, stack

from .helpers import simulate

R = 0.01


def _momenta(traj, tmpl, tidx, d):
    m = np.asarray(tmpl.mass)[tidx]
    inertia = np.asarray(tmpl.inertia)[tidx]
    p = (m[None, :, None] * traj["v"]).sum(1)
    x = traj["x"]
    if d == 2:
        orb = (x[..., 0] * traj["v"][..., 1] - x[..., 1] * traj["v"][..., 0]) * m
        return p, (orb + inertia * traj["w"]).sum(1)
    rots = jax.vmap(jax.vmap(rotation_matrix))(jnp.asarray(traj["orientation"]))
    spin = np.einsum("tnab,tnb->tna", np.asarray(rots), inertia[None] * traj["w"])
    return p, (np.cross(x, m[None, :, None] * traj["v"]) + spin).sum(1)


@pytest.mark.parametrize("d,glancing", [(2, False), (2, True), (3, True)])
def test_collision_conserves_momentum(d, glancing):
    # Friction, damping and non-round shapes on: linear and angular momentum of the pair
    # must still be conserved to round-off (exact action–reaction, torques about each
    # centroid with the same contact point).
    if d == 2:
        tmpl = stack([disk(R, n_nodes=200), ellipse(1.5 * R, 0.7 * R, n_nodes=200)])
        ori = [0.3, 0.0]  # long axis of the ellipse along the line of approach
    else:
        tmpl = stack([sphere(R, n_nodes=600), ellipsoid(1.4 * R, R, 0.7 * R, n_nodes=600)])
        ori = [[1, 0, 0, 0], [1, 0, 0, 0]]
    b = 0.6 * R if glancing else 0.0
    x = np.zeros((2, d))
    x[1, 0] = 2.6 * R  # bounding radii sum to 2.5 R: no initial overlap
    x[1, 1] = b
    v = np.zeros((2, d))
    v[0, 0] = 2.0
    v[1, 0] = -2.0
    w = np.array([20.0, -5.0]) if d == 2 else np.array([[0, 0, 20.0], [5.0, 0, 0]])
    s = dem.init_state(x, tmpl, orientation=ori, template=[0, 1], v=v, w=w)
    p = dem.make_params(d, dt=2e-7, k_n=2e10, mu=0.4, e_n=0.5, e_t=0.5, gravity=np.zeros(d))
    s, _, traj = simulate(s, tmpl, p, 8000, every=40, skin=1.5 * R)
    mom, ang = _momenta(traj, tmpl, np.array([0, 1]), d)
    m = np.asarray(tmpl.mass)
    p_scale = m.sum() * 2.0
    assert np.abs(traj["force"]).max() > 0  # the grains did collide
    assert not np.allclose(traj["v"][-1], v)  # and changed their velocities
    # Round-off: ~1e-16 per step × 8000 steps of forces ≫ momentum → a few 1e-13.
    assert np.abs(mom - mom[0]).max() < 1e-12 * p_scale
    assert np.abs(ang - ang[0]).max() < 1e-12 * p_scale * R * 10


@jax.jit
def _max_energy_error(s, c, tmpl, p, n_steps):
    """max_t |E(t) − E(0)| over n_steps (traced: one compile for every dt).

    Iteration 0 runs with dt = 0: nothing moves and the steps evaluate the forces at the
    initial state, which the first half kick of iteration 1 uses (as `dem.run` does), so
    the test compiles one program instead of two (`refresh_forces` compiles as slowly as a
    step)."""
    e0 = sum(dem.energy(s, c, tmpl, p))

    def body(i, carry):
        s, c, err = carry
        pi = p.replace(dt=jnp.where(i == 0, jnp.zeros_like(p.dt), p.dt))
        s, c = jax.lax.fori_loop(0, 10, lambda _, sc: dem.step(*sc, tmpl, pi), (s, c))
        return s, c, jnp.maximum(err, jnp.abs(sum(dem.energy(s, c, tmpl, p)) - e0))

    # Energy sampled every 10 steps.
    s, c, err = jax.lax.fori_loop(0, n_steps // 10 + 1, body, (s, c, jnp.zeros(())))
    return s, c, err / e0


def _box_energy(dt, n_steps):
    tmpl = disk(R, n_nodes=120, spacing=R / 10)
    x = np.array([[0.0, 1.05 * R], [2.1 * R, 1.5 * R], [1.0 * R, 3.3 * R], [3.3 * R, 3.4 * R]])
    v = np.array([[3.0, -1.0], [-2.0, 0.0], [0.0, -3.0], [-1.0, -2.0]])
    s = dem.init_state(x, tmpl, v=v)
    p = dem.make_params(2, dt=dt, k_n=1e9, mu=0.0, e_n=1.0, e_t=1.0, smooth=True,
                        walls=walls.box([-1.5 * R, 0.0], [5 * R, 10 * R]))
    bp = dem.BroadPhase(tmpl, skin=4 * R, capacities=dem.Capacities(nodes=600),
                        verbose=False)
    c = bp.build(s, p)
    s1, c1, err = _max_energy_error(s, c, tmpl, p, n_steps)
    assert not bool(c1.stale) and not bool(c1.overflow)
    # The disks must have collided with each other and the walls for the test to mean much.
    assert float(jnp.abs(s1.v - s.v).max()) > 1.0
    return float(err)


@pytest.mark.slow
def test_energy_drift_scales_as_dt_squared():
    # No damping, no friction, C¹ level-set interpolation (the bilinear ∇Φ jumps across
    # cells, which costs O(dt) per crossing): velocity Verlet's energy error is bounded
    # and O(dt²). Four disks bouncing in a box with gravity for the same simulated time.
    # dt ≤ 8e-7 s is far below the critical estimate (3.6e-4 s, `critical_dt`) and already
    # in the asymptotic range: errors 6.0e-7, 1.5e-7, 4.0e-8 (slope 1.96; with 4e-7, 2e-7,
    # 1e-7 the slope is 1.94 for twice the steps)
    dts = np.array([8e-7, 4e-7, 2e-7])
    n = (1.5e-3 / dts).astype(int)
    errs = np.array([_box_energy(dt, int(k)) for dt, k in zip(dts, n)])
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert errs.max() < 1e-3  # bounded, small
    assert 1.7 < slope < 2.3, (slope, errs)  # second order


def test_shear_spring_turns_with_a_pair_spinning_about_its_normal():
    # Two touching spheres spin together at Ω about their line of centres (the contact
    # normal): seen from the grains nothing changes, so their stored shear spring must
    # turn with them, by Ω t about n (the twist term of `laws.pair_law`, as YADE's
    # ScGeom). The grains are heavy (ρ = 1e6 kg/m³) so the normal force and the spring's
    # torque barely move them in 100 steps. The node law's normal wobbles by a few degrees
    # as the nodes turn past the contact, and projecting the spring onto the moving
    # tangent plane turns it by ≤ 3e-4 rad here (measured; 3e-3 rad with the point law's
    # single-node normal): 0.01 rad bounds that, where a spring fixed in the world frame
    # (no twist) is off by Ω t = 1 rad at the end.
    tmpl = sphere(R, n_nodes=402, density=1e6)
    omega, dt, n_steps = 1e4, 1e-6, 100
    x = np.array([[0.0, 0.0, 0.0], [2 * R - 2e-2 * R, 0.0, 0.0]])
    s = dem.init_state(x, tmpl, w=np.array([[omega, 0.0, 0.0], [omega, 0.0, 0.0]]))
    p = dem.make_params(3, dt=dt, k_n=1e9, mu=0.5, gravity=np.zeros(3))
    c = dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False).build(s, p)
    fn = float(dem.contact_forces(s, c, tmpl, p).normal[0])
    assert fn > 0  # the spheres touch
    ft0 = np.array([0.0, 1e-2 * fn, 0.0])  # ⊥ n = x̂, far below μ F_n
    c = c.replace(ft=c.ft.at[0].set(ft0))

    def body(carry, _):
        s, c = dem.step(*carry, tmpl, p)
        return (s, c), c.ft[0]

    (s, c), ft = jax.jit(lambda s, c: jax.lax.scan(body, (s, c), None, n_steps))(s, c)
    ft = np.asarray(ft)
    assert not bool(c.stale) and not bool(c.overflow)
    angle = np.unwrap(np.arctan2(ft[:, 2], ft[:, 1]))  # about +x, from +y towards +z
    want = omega * dt * np.arange(1, n_steps + 1)
    assert np.abs(angle - want).max() < 1e-2
    # the spring is only carried, not stretched: v_t at the contact is ~0 (spin about n);
    # the spring's own torque rolls the heavy grains a little (|ft| changed by 1.1e-4
    # relative, measured), so 1e-3 bounds it
    np.testing.assert_allclose(np.linalg.norm(ft, axis=1), np.linalg.norm(ft0), rtol=1e-3)


def test_torque_free_asymmetric_body():
    # A free rigid body with principal moments I = (1, 2, 3)·ρ k: ω_b(t) must follow
    # Euler's equations I ω̇ = (Iω) × ω and L_world must stay constant.
    base = sphere(R)
    inertia = np.array([1.0, 2.0, 3.0]) * 1e-6
    tmpl = make_template(np.asarray(base.phi[0]), np.asarray(base.origin[0]),
                         float(base.spacing[0]), np.asarray(base.nodes[0]),
                         np.asarray(base.node_weight[0]), float(base.volume[0]),
                         inertia, density=1.0, radius=R)
    w0 = np.array([1.0, 0.2, 0.6]) * 2.0
    s = dem.init_state([[0, 0, 0]], tmpl, w=[w0])
    dt, n = 1e-3, 5000
    p = dem.make_params(3, dt=dt, k_n=1.0, gravity=[0, 0, 0])
    s, _, traj = simulate(s, tmpl, p, n, every=50, skin=R)
    ts = dt * 50 * np.arange(1, n // 50 + 1)
    ref = solve_ivp(lambda t, w: np.cross(inertia * w, w) / inertia, (0, ts[-1]), w0,
                    t_eval=ts, rtol=1e-12, atol=1e-14, method="DOP853").y.T
    rel = np.abs(traj["w"][:, 0] - ref).max() / np.linalg.norm(w0)
    # Over t = 5 s (≈ 2 tumbling periods) with dt = 1e-3 s the splitting's O(dt²) phase
    # error is ~1e-5: the bound is 1e-4.
    assert rel < 1e-4, rel
    rots = jax.vmap(rotation_matrix)(jnp.asarray(traj["orientation"][:, 0]))
    L = np.einsum("tab,tb->ta", np.asarray(rots), inertia * traj["w"][:, 0])
    L0 = inertia * w0
    # Each sub-rotation conserves world L exactly: round-off only.
    assert np.abs(L - L0).max() < 1e-12 * np.linalg.norm(L0)


G = 9.81


def _incline(tmpl, theta, mu, n, dt, k, y0, d=2):
    g = np.zeros(d)
    g[0] = G * np.sin(theta)
    g[-1] = -G * np.cos(theta)
    p = dem.make_params(d, dt=dt, k_n=k, mu=mu, e_n=0.3, e_t=0.3, gravity=g,
                        walls=walls.plane(np.zeros(d), np.eye(d)[-1]))
    x0 = np.zeros((1, d))
    x0[0, -1] = y0
    s = dem.init_state(x0, tmpl)
    s, _, traj = simulate(s, tmpl, p, n, every=100, skin=4 * R)
    return traj, dt * 100 * np.arange(1, n // 100 + 1)


@pytest.fixture(scope="module")
def block():
    # 2D square of half-side R with lightly rounded corners; flat faces along the axes.
    t = rounded_polygon(4, R, 0.1 * R, n_nodes=400)
    nodes = np.asarray(t.nodes[0])
    assert abs(nodes[:, 1].min() + R) < 1e-9
    return t


@pytest.mark.parametrize("theta_deg,slides", [(20.0, False), (40.0, True)])
def test_block_on_incline(block, theta_deg, slides):
    # μ = 0.5 (26.6°): sticks at 20°, slides at 40° with a = g (sin θ − μ cos θ).
    mu = 0.5
    th = np.radians(theta_deg)
    k = 1e9
    m = float(block.mass[0])
    flat = 2 * (R - 0.1 * R)  # length of the flat bottom face
    delta0 = m * G * np.cos(th) / (k * flat)  # static overlap of the flat face
    traj, t = _incline(block, th, mu, 25000, 2e-6, k, R - delta0)
    x = traj["x"][:, 0, 0]
    if not slides:
        # Sticking: the centroid only moves elastically — the shear spring's deflection
        # F/K_t (K_t = k·flat) plus the tilt of the flat contact under the friction
        # moment (≈ 3.7× more for this geometry): ≈ 5× F/K_t at rest, up to twice that in
        # the overshoot of the suddenly applied load — and then stops.
        creep = m * G * np.sin(th) / (k * flat)
        assert np.abs(x).max() < 12 * creep
        half = len(x) // 2
        # Over the second half only the decaying elastic oscillation remains (< F/K_t);
        # a slide would have covered ~1e-3 m, frictionless ½ g sinθ t² ≈ 4e-3 m.
        assert abs(x[-1] - x[half]) < creep
        assert np.abs(traj["v"][-1, 0]).max() < 1e-3
    else:
        a = G * (np.sin(th) - mu * np.cos(th))
        sel = t > 0.02  # after the normal oscillation has damped out
        fit = np.polyfit(t[sel], x[sel], 2)
        # 1%: the fitted acceleration of ≈ 0.5 m of sliding vs the closed form.
        assert abs(2 * fit[0] - a) / a < 0.01, (2 * fit[0], a)


@pytest.mark.slow
@pytest.mark.parametrize("d", [2, 3])
def test_rolling_without_slip(d):
    # On a 30° incline with μ = 0.5 (> tan θ/(1 + mR²/I)) a disk rolls at
    # a = g sin θ / (1 + I/mR²): 2/3 g sin θ (disk), 5/7 g sin θ (sphere).
    th = np.radians(30.0)
    if d == 2:
        tmpl, k, frac, n, dt = disk(R, n_nodes=400), 1e9, 0.5, 15000, 2e-6
        m = float(tmpl.mass[0])
        delta0 = (m * G * np.cos(th) / (4 * np.sqrt(2) / 3 * k * np.sqrt(R))) ** (2 / 3)
    else:
        # Static overlap ≈ 0.012 R: ≈ 12 of the 2000 nodes in the contact cap.
        tmpl, k, frac, n, dt = sphere(R, n_nodes=2000), 2e8, 0.4, 6000, 5e-6
        m = float(tmpl.mass[0])
        delta0 = np.sqrt(m * G * np.cos(th) / (np.pi * k * R))
    traj, t = _incline(tmpl, th, 0.5, n, dt, k, R - delta0, d=d)
    x = traj["x"][:, 0, 0]
    sel = t > 0.008
    fit = np.polyfit(t[sel], x[sel], 2)
    a = G * np.sin(th) / (1 + frac)
    # 1%: node "bumps" as the contact moves over the discrete nodes average out.
    assert abs(2 * fit[0] - a) / a < 0.01, (2 * fit[0], a)
