"""float32 variants of the core engine checks: momentum of a collision, restitution and energy
of an impact, static overlap under gravity, gradients, a run to rest.

Simulations run in float32 (JAX's default); the rest of the suite switches float64 on for the
whole session (tests/conftest.py), so these checks would otherwise never see the precision
users get. The `_float32` fixture below turns x64 off for this module only, and every grain,
template and parameter is built inside it (the engine takes its dtype from JAX's default).

Tolerances are float32's: eps = 2⁻²³ ≈ 1.2e-7, and a position x carries half an ulp
(≈ 4.7e-10 m at x ≈ 1 cm, ≈ 9e-10 m at 2–3 cm) of rounding per step; each bound below says
which of these it comes from, with the value measured (float32 and, for comparison, the
same scenario in float64) when the tests were written.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from granjax import dem
from granjax.dem import walls
from granjax.shape import disk, ellipse, ellipsoid, sphere, stack

R = 0.01
EPS = float(np.finfo(np.float32).eps)  # 1.19e-7
G = 9.81
#: steps per compiled chunk of `_advance`: every trajectory here is a whole number of chunks
#: of one program per set of shapes (a scenario's variants reuse it).
CHUNK = 1000


@pytest.fixture(scope="module", autouse=True)
def _float32():
    """x64 off while this module's fixtures and tests run, back on afterwards.

    `jax.enable_x64(False)` is a context manager (thread-local config), entered at the
    module's setup and left at its teardown: pytest tears a module fixture down before it
    sets up the next module's (also when an xdist worker interleaves files), so no other
    module runs under it. JAX keys its compiled programs on the x64 flag, so nothing
    compiled here is reused in float64 or vice versa.
    """
    before = bool(jax.config.jax_enable_x64)
    with jax.enable_x64(False):
        assert not jax.config.jax_enable_x64
        yield
    assert bool(jax.config.jax_enable_x64) == before


def _is_f32(*trees):
    leaves = [a for t in trees for a in jax.tree_util.tree_leaves(t)
              if hasattr(a, "dtype") and jnp.issubdtype(a.dtype, jnp.floating)]
    return bool(leaves) and all(a.dtype == jnp.float32 for a in leaves)


@partial(jax.jit, static_argnames="n")
def _advance(state, contacts, templates, params, limit, n=CHUNK):
    """n steps of `dem.step`, the first ``limit`` of which advance; records the state per step."""
    def body(carry, _):
        s, c, k = carry
        s, c = jax.lax.cond(k < limit, lambda sc: dem.step(*sc, templates, params),
                            lambda sc: sc, (s, c))
        return (s, c, k + 1), (s.x, s.v, s.w, s.orientation, s.force)

    (s, c, _), rec = jax.lax.scan(body, (state, contacts, jnp.zeros((), jnp.int32)), None,
                                  length=n)
    return s, c, rec


def _simulate(state, templates, params, n_steps, skin):
    """n_steps steps on one contact list (built once, with `BroadPhase(templates, skin=...)`).

    Returns (state, contacts, dict of per-step float64 copies of x, v, w, orientation, force).
    The forces before the first step come from a step with dt = 0 of the same program
    (nothing moves, the springs do not advance), as `dem.run` does.
    """
    c = dem.BroadPhase(templates, skin=skin).build(state, params)
    s0 = _advance(state, c, templates, params.replace(dt=jnp.zeros_like(params.dt)), 1)[0]
    s = state.replace(force=s0.force, torque=s0.torque)
    recs = []
    for k in range(0, n_steps, CHUNK):
        m = min(CHUNK, n_steps - k)
        s, c, rec = _advance(s, c, templates, params, m)
        recs.append([np.asarray(a[:m], np.float64) for a in rec])
    # the list must have stayed valid: no grain moved past the skin, no buffer overflowed
    assert not bool(c.stale) and not bool(c.overflow)
    assert _is_f32(s, params) and s.x.dtype == jnp.float32
    keys = ("x", "v", "w", "orientation", "force")
    return s, c, {k: np.concatenate([r[i] for r in recs]) for i, k in enumerate(keys)}


def test_the_module_runs_in_float32():
    # Everything the engine builds here is float32 (were x64 on, these would be float64 and
    # the tolerances below would test nothing about float32).
    tmpl = disk(R, n_nodes=32)
    s = dem.init_state([[0.0, 0.0]], tmpl, v=[[1.0, 0.0]])
    p = dem.make_params(2, dt=1e-6, k_n=1e9, walls=walls.plane([0, 0], [0, 1]))
    assert _is_f32(tmpl.phi, tmpl.nodes, tmpl.mass, tmpl.inertia, s, p)
    assert jnp.zeros(1).dtype == jnp.float32


# ---------------------------------------------------------------------------------------
# (a) momentum of a colliding pair


def _rotation(q):
    """[..., 4] unit quaternions (w, x, y, z), body → world, as [..., 3, 3] (numpy, float64)."""
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def _momenta(traj, tmpl, d):
    """Linear [T, d] and angular momentum about the origin [T] / [T, 3] of the pair, computed
    here in float64 from the recorded float32 states (not with `dem.momentum`)."""
    m = np.asarray(tmpl.mass, np.float64)
    inertia = np.asarray(tmpl.inertia, np.float64)
    x, v, w = traj["x"], traj["v"], traj["w"]
    p = (m[None, :, None] * v).sum(1)
    if d == 2:
        orb = m * (x[..., 0] * v[..., 1] - x[..., 1] * v[..., 0])
        return p, (orb + inertia * w).sum(1)
    spin = np.einsum("tnab,tnb->tna", _rotation(traj["orientation"]), inertia[None] * w)
    return p, (np.cross(x, m[None, :, None] * v) + spin).sum(1)


N_PAIR = 8000


@pytest.mark.parametrize("d", [2, 3])
def test_collision_conserves_momentum(d):
    # A glancing, frictional, damped collision of a round and an elongated grain that also
    # spin (tests/dem/test_dynamics.py's, in float32).
    if d == 2:
        tmpl = stack([disk(R, n_nodes=200), ellipse(1.5 * R, 0.7 * R, n_nodes=200)])
        ori = [0.3, 0.0]
        w = np.array([20.0, -5.0])
    else:
        tmpl = stack([sphere(R, n_nodes=600), ellipsoid(1.4 * R, R, 0.7 * R, n_nodes=600)])
        ori = [[1, 0, 0, 0], [1, 0, 0, 0]]
        w = np.array([[0, 0, 20.0], [5.0, 0, 0]])
    x = np.zeros((2, d))
    x[1, 0], x[1, 1] = 2.6 * R, 0.6 * R  # bounding radii sum to 2.5 R: no initial overlap
    v = np.zeros((2, d))
    v[0, 0], v[1, 0] = 2.0, -2.0
    s = dem.init_state(x, tmpl, orientation=ori, template=[0, 1], v=v, w=w)
    p = dem.make_params(d, dt=2e-7, k_n=2e10, mu=0.4, e_n=0.5, e_t=0.5, gravity=np.zeros(d))
    s, _, traj = _simulate(s, tmpl, p, N_PAIR, skin=1.5 * R)
    mom, ang = _momenta(traj, tmpl, d)
    # They collided and exchanged momentum: each grain's velocity changed by O(1) m/s, and
    # the damping took energy (so the check below is not one of two free flights).
    assert np.abs(traj["force"]).max() > 0
    assert np.abs(np.asarray(s.v, np.float64) - v).max() > 0.5
    p_scale = float(np.asarray(tmpl.mass, np.float64).sum()) * 2.0  # Σ m |v0|
    x_max = float(np.abs(traj["x"]).max())
    # Action–reaction is exact in the force evaluation, so what changes Σ m v and Σ x × m v
    # + I ω is the rounding of the stored float32 state: every step rounds each velocity
    # component by ≤ ½ ulp ≤ eps/2 relative (and each position by ≤ eps/2 × |x|, which
    # enters L through x × m v), with signs that vary from step to step: after n steps a
    # random walk of ≈ √n · eps/2 relative. The bound is 10 √n eps (20× that walk):
    # 1.1e-4 · p_scale; measured 5.9e-7 (2D) / 7.2e-7 (3D) for p and 3.0e-5 / 1.6e-6
    # p_scale·R for L, whose bound is 2.8e-4 p_scale·R (x_max = 2.6 R; float64: 1e-14).
    # A reaction force off by 0.1 % would
    # change p by ~1e-3 × the exchanged impulse (~p_scale/2): 5e-4 p_scale, over the bound.
    tol = 10 * np.sqrt(N_PAIR) * EPS
    assert np.abs(mom - mom[0]).max() < tol * p_scale
    assert np.abs(ang - ang[0]).max() < tol * p_scale * x_max
    # dem.momentum in float32 at the end state agrees with the float64 sums of the same
    # float32 state to its own rounding (a few eps of the scale; 1e-5 allowed).
    p_lib, l_lib = (np.asarray(a, np.float64) for a in dem.momentum(s, tmpl))
    np.testing.assert_allclose(p_lib, mom[-1], rtol=0, atol=1e-5 * p_scale)
    np.testing.assert_allclose(l_lib, ang[-1], rtol=0, atol=1e-5 * p_scale * x_max)


# ---------------------------------------------------------------------------------------
# (b) head-on impact on a wall: restitution and energy

V0 = 1.0
# tests/dem/test_impact.py's impacts: 2D disk of 400 nodes, deepest overlap ≈ 0.02 R;
# 3D sphere of 4000 nodes on a plane (F = π k_n R δ²), deepest overlap ≈ 0.03 R.
IMPACT = {2: dict(n_nodes=400, k_n=9.75e9, dt=2e-7, n_steps=6000),
          3: dict(n_nodes=4000, k_n=1.96e10, dt=5e-7, n_steps=3000)}


@pytest.fixture(scope="module")
def round_grains(_float32):
    """The disk and the sphere of the impact and settling tests (built in float32)."""
    return {2: disk(R, n_nodes=IMPACT[2]["n_nodes"]), 3: sphere(R, n_nodes=IMPACT[3]["n_nodes"])}


def _floor(d):
    return walls.plane(np.zeros(d), np.eye(d)[-1])


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("e", [0.1, 0.5, 1.0])
def test_impact_restitution_and_energy(round_grains, d, e):
    tmpl, cfg = round_grains[d], IMPACT[d]
    p = dem.make_params(d, dt=cfg["dt"], k_n=cfg["k_n"], e_n=e, mu=0.0, gravity=np.zeros(d),
                        walls=_floor(d))
    x0 = np.zeros((1, d))
    x0[0, -1] = 1.0005 * R
    v0 = np.zeros((1, d))
    v0[0, -1] = -V0
    s = dem.init_state(x0, tmpl, v=v0)
    s, _, traj = _simulate(s, tmpl, p, cfg["n_steps"], skin=R)
    on = np.flatnonzero(np.abs(traj["force"][:, 0, -1]) > 0)
    # It hit the wall, pressed in to the regime the node count was sized for (test_impact:
    # 0.02 R / 0.03 R) and had left it well before the end (free flight up at v_out).
    depth = R - traj["x"][:, 0, -1].min()
    assert on.size > 0 and on[-1] < cfg["n_steps"] - 100
    assert 0.005 * R < depth < 0.05 * R
    v_out = float(s.v[0, -1])
    # The requirement (test_impact, float64): the measured e within 1 % of the one
    # set. Measured (v_out/V0 − e)/e for e = 0.1 / 0.5 / 1: 2D 1.3e-3 / −7e-5 / 2e-5
    # (float64 1.1e-3 / −6e-5 / −2e-8), 3D −9.3e-3 / −2.4e-3 / −8e-5 (float64 −9.2e-3 /
    # −2.4e-3 / −3e-7): the step and node quadrature of the damping map, as in float64;
    # float32 moves them by ≤ 1.5e-4, 13× less than the 3D e = 0.1 case's margin.
    assert abs(v_out / V0 - e) / e < 0.01, v_out
    ke = 0.5 * float(tmpl.mass[0]) * np.sum(traj["v"][:, 0] ** 2, -1)
    w2 = np.asarray(tmpl.inertia[0], np.float64) * traj["w"][:, 0] ** 2
    ke_rot = 0.5 * (w2 if d == 2 else w2.sum(-1))
    # No friction and a head-on impact: a spin needs an off-centre net force. The disk's
    # nodes are symmetric about the axis of impact (one at the bottom), so only float32's
    # rounding of the node positions and sums is off-centre: a torque ≲ eps · F · R, a spin
    # ≲ 4 eps V0/R and ½ I ω² ≲ 1e-12 KE (measured 6e-21). The sphere's Fibonacci cap is
    # not symmetric: it spins up to 1e-6 / 5e-6 KE (e = 1 / 0.1), the same in float64.
    assert ke_rot.max() < (1e-12 if d == 2 else 1e-4) * ke[0]
    ke = ke + ke_rot
    if e == 1.0:
        # Elastic: velocity Verlet conserves the contact's energy to O(dt²) (float64:
        # 1e-7 / 6e-7), so what is left is float32's. Each step's overlap is read off a
        # position rounded by ≤ ½ ulp(x) ≈ 4.7e-10 m, an error of ulp/δ_max ≈ 5e-6 / 3e-6
        # relative on the force at the deepest point (δ_max ≈ 2e-4 / 3e-4 m); its work
        # adds up as a random walk over the ≈ 2900 / 1700 contact steps: √n · ulp/δ_max
        # ≈ 2.5e-4 / 1.3e-4. Measured: |KE_out/KE_in − 1| = 4e-5 / 1.6e-4. Bound 1e-3.
        assert abs(ke[-1] / ke[0] - 1) < 1e-3, ke[-1] / ke[0]


# ---------------------------------------------------------------------------------------
# (c) a disk settling on a floor: F = mg at the static overlap


def _disk_wall_force(k_n, delta):
    """Continuum force of the linear traction law, disk pressed δ into a plane (2D, per m)."""
    th = np.arccos(1 - delta / R)
    return 2 * k_n * R * (R * np.sin(th) - (R - delta) * th)


def test_disk_settles_on_the_floor_at_the_static_overlap(round_grains):
    # The impact test's disk (same shapes: its compiled program) released at rest touching
    # the floor, under gravity, with contact damping (e = 0.3) and friction: it sinks in,
    # oscillates, and the damping brings it to rest at the overlap δ0 where the wall
    # carries its weight, F(δ0) = mg. k_n = 1e8 N/m³ makes δ0 ≈ 5.7e-3 R (≈ 13 nodes wet).
    tmpl, k, dt = round_grains[2], 1e8, 1e-5
    p = dem.make_params(2, dt=dt, k_n=k, e_n=0.3, e_t=0.3, mu=0.5, walls=_floor(2))
    s = dem.init_state([[0.0, R]], tmpl)
    s, c, traj = _simulate(s, tmpl, p, 10 * CHUNK, skin=R)
    m = float(tmpl.mass[0])
    weight = m * G
    d0 = brentq(lambda dd: _disk_wall_force(k, dd) - weight, 1e-12, 0.5 * R)
    assert 3e-3 * R < d0 < 1e-2 * R
    y = float(s.x[0, 1])
    # It has settled: the kinetic energy is below dem.run's rest threshold 1e-4 m g R
    # (measured 8e-9 m g R) ...
    ke = 0.5 * m * float(np.sum(np.asarray(s.v, np.float64) ** 2))
    assert ke < 1e-4 * weight * R
    # ... and what speed is left is float32's standstill: once |v| dt < ½ ulp(y), the
    # position update y + v dt rounds back to y, the disk no longer moves and the dashpot
    # can take no more energy out (measured: v_y = −4.0e-5 m/s for ever, below
    # ½ ulp(y)/dt = 4.7e-5 m/s; float64 reaches 1e-13). Bound: ulp(y)/dt.
    ulp = float(np.spacing(np.float32(y)))
    assert np.abs(np.asarray(s.v)).max() <= ulp / dt
    # The last 2000 steps did not move it (it is not drifting or rolling away).
    assert np.abs(traj["x"][-2000:, 0] - traj["x"][-1, 0]).max() <= 2 * ulp
    cf = dem.contact_forces(s, c, tmpl, p)
    f_up = float(cf.wall_force[0, 0, 1])
    # At such a standstill the kick does not change v either: |F − mg| · dt/(2m) < ½ ulp(v)
    # gives |F − mg| ≲ m ulp(v)/dt ≈ 7e-8 mg, and the wall force is a float32 sum over
    # ≈ 13 node tractions (≤ 13 eps ≈ 1.5e-6 relative). Bound 1e-5; measured 8e-8.
    assert abs(f_up - weight) < 1e-5 * weight, f_up / weight
    assert float(cf.wall_force[0, 0, 0]) == pytest.approx(0.0, abs=1e-5 * weight)
    # The overlap where F = mg: the node quadrature of the wetted arc (float64: 4e-4 off
    # the continuum δ0) plus float32's standstill, which leaves the dashpot's force at the
    # stalled speed (≈ 300 N s/m × 4.7e-5 m/s ≈ 2e-3 mg) carried by the spring: δ off by
    # ≲ ⅔ × 2e-3 ≈ 1.2e-3 (F ∝ δ^1.5). Measured 8.8e-4. Bound 5e-3.
    assert abs((R - y) / d0 - 1) < 5e-3, (R - y) / d0


# ---------------------------------------------------------------------------------------
# (d) gradients of a short trajectory vs central differences

N_GRAD = 150


@pytest.fixture(scope="module")
def grad_setup(_float32):
    # tests/dem/test_grad.py's glancing, frictional, damped collision of two disks (smooth
    # interpolation, softplus activation), in contact from the start to the end, in float32.
    tmpl = disk(R, n_nodes=48, spacing=R / 8)
    s = dem.init_state([[0, 0], [1.95 * R, 0.4 * R]], tmpl, v=[[0.5, 0], [-0.5, 0]],
                       w=[3.0, 0.0])
    p = dem.make_params(2, dt=1e-6, k_n=1e9, mu=0.3, e_n=0.6, e_t=0.6, gravity=[0, 0],
                        smooth=True, smooth_eps=1e-4 * R)
    c = dem.BroadPhase(tmpl, skin=R).build(s, p)

    def quantity(k_n, v0, x0):
        pp = p.replace(k_n=k_n)

        def body(i, sc):  # iteration 0: dt = 0, the forces at t = 0 (one step body to compile)
            return dem.step(*sc, tmpl, pp.replace(dt=jnp.where(i == 0, 0.0, pp.dt)))

        st, _ = jax.lax.fori_loop(0, N_GRAD + 1, body, (s.replace(v=v0, x=x0), c))
        return st.v[0, 0] + 0.3 * st.v[0, 1] - 0.2 * st.v[1, 1] + 1e-3 * st.w[0]

    # One program for the values and the gradients: the differences call it too.
    vg = jax.jit(jax.value_and_grad(quantity, argnums=(0, 1, 2)))
    return vg, (p.k_n, s.v, s.x)


def test_gradients_match_central_differences(grad_setup):
    vg, (k_n, v0, x0) = grad_setup
    f0, (g_k, g_v, g_x) = vg(k_n, v0, x0)
    assert _is_f32(f0, g_k, g_v, g_x)
    f = lambda *a: float(vg(*a)[0])
    assert abs(float(f0)) > 0.1  # a non-trivial end state (0.386)
    # Directions: the stiffness, and the approach speed (the two grains' x velocities apart).
    dv = jnp.asarray([[1.0, 0.0], [-1.0, 0.0]], jnp.float32) / np.sqrt(2.0)
    ad_k = float(g_k) * float(k_n)  # d f / d ln k_n
    ad_v = float(jnp.vdot(g_v, dv))
    hk, hv = 0.05, 0.05  # relative step of k_n; step of the speed, m/s (10 % of 0.5 m/s)
    fd_k = (f(k_n * (1 + hk), v0, x0) - f(k_n * (1 - hk), v0, x0)) / (2 * hk)
    fd_v = (f(k_n, v0 + hv * dv, x0) - f(k_n, v0 - hv * dv, x0)) / (2 * hv)
    # float32 central differences: the end value carries ≈ 2e-6 of round-off (≈ 70 ulp of
    # f after 150 steps, measured from the spread of differences at small steps), which
    # the difference divides by 2h, and the truncation is O(h²). For k_n (d f/d ln k =
    # −0.085): 2e-6/(2 · 0.05 · 0.085) ≈ 2.4e-4 relative round-off plus 1.4e-4 truncation
    # (float64 at h = 5 %, the h² term measured at 10 %: 5.6e-4); measured 5e-4 at h = 3 %.
    # For the speed (d f/d v = 0.58, f nearly linear in v): 2e-6/(2 · 0.05 · 0.58) ≈ 3.5e-5,
    # truncation < 1e-6 (float64 at 10 %: 8e-7). Measured 4.1e-4 (k_n) and 3.8e-6 (speed);
    # bounds 2e-3 and 2e-4, ≈ 5× the estimates: a gradient 0.2 % / 0.02 % off fails.
    # (The float32 gradient itself equals float64's to 1.5e-6 / 4e-7 relative, measured.)
    assert abs(ad_k - fd_k) <= 2e-3 * abs(fd_k), (ad_k, fd_k)
    assert abs(ad_v - fd_v) <= 2e-4 * abs(fd_v), (ad_v, fd_v)
    assert abs(fd_k) > 0.01 and abs(fd_v) > 0.1
    # Grains apart (no contact anywhere): finite gradients, no NaN from a square root or a
    # division at zero overlap in float32.
    apart = x0.at[1, 0].add(0.5 * R)
    f1, grads = vg(k_n, v0, apart)
    assert np.isfinite(float(f1))
    for gr in grads:
        assert bool(jnp.all(jnp.isfinite(gr)))


# ---------------------------------------------------------------------------------------
# (e) dem.run to rest


def test_run_reaches_a_finite_rest_in_float32():
    # tests/dem/test_run.py's pile: 9 disks dropped into a box, run to rest by the driver.
    tmpl = disk(R, n_nodes=64)
    xs = [[(i - 1) * 2.3 * R + (0.2 * R if j % 2 else 0.0), 1.1 * R + j * 2.3 * R]
          for j in range(3) for i in range(3)]
    s0 = dem.init_state(np.array(xs), tmpl)
    p = dem.make_params(2, dt=5e-5, k_n=1e8, mu=0.5, e_n=0.4, e_t=0.5, local_damping=0.3,
                        walls=walls.box([-3.6 * R, 0.0], [3.6 * R, 20 * R]))
    n_max = 40000
    s, c, info = dem.run(s0, tmpl, p, n_steps=n_max, chunk=1000)
    assert _is_f32(s)
    # At rest well before the step limit (measured 6000 steps; float64 5000).
    assert info.reached_rest and info.steps < n_max
    for a in (s.x, s.v, s.w, s.orientation, s.force, s.torque):
        assert bool(jnp.all(jnp.isfinite(a)))
    # The criteria re-evaluated at the returned state: kinetic energy below the default
    # 1e-4 · N m g R (measured 2.6e-7 of it) and unbalanced-force ratio below 0.01
    # (measured 1.6e-3).
    m = float(tmpl.mass[0])
    weight = 9 * m * G
    ke = 0.5 * m * float(np.sum(np.asarray(s.v, np.float64) ** 2)) + 0.5 * float(
        tmpl.inertia[0]) * float(np.sum(np.asarray(s.w, np.float64) ** 2))
    assert ke == pytest.approx(float(dem.kinetic_energy(s, tmpl)), rel=1e-5)  # f32 sums
    assert ke < 1e-4 * weight * R
    unb = float(jax.jit(dem.unbalanced_force_ratio)(s, c, tmpl, p))
    assert unb < 0.01
    # The grains fell into a pile inside the box: three layers, the lowest on the floor,
    # no grain through a wall (overlaps ≤ 5 %, the driver's own initial tolerance).
    y = np.sort(np.asarray(s.x, np.float64)[:, 1])
    assert np.all(y[:3] < 1.05 * R) and np.all(y > 0.95 * R)
    assert np.all(np.abs(np.asarray(s.x, np.float64)[:, 0]) < 3.6 * R - 0.95 * R)
    # The walls carry the weight, up to the residual net forces, whose sum is bounded by
    # N · unb · mean |F_c| (test_run's bound; 2.3e-3 W here), plus the float32 sum of the
    # 15 contact forces (≤ 15 eps ≈ 2e-6 relative): 1e-5 W. Measured |up − W| = 1.8e-4 W.
    cf = dem.contact_forces(s, c, tmpl, p)
    wall_up = float(np.asarray(cf.wall_force, np.float64)[..., 1].sum())
    fc = np.concatenate([
        np.linalg.norm(np.asarray(cf.force, np.float64), axis=-1)[np.asarray(cf.touching)],
        np.linalg.norm(np.asarray(cf.wall_force, np.float64), axis=-1)[np.asarray(cf.wall_touching)]])
    assert abs(wall_up - weight) <= 9 * unb * fc.mean() + 1e-5 * weight
    assert np.all(np.asarray(cf.grain_normal) > 0)  # every grain rests on something
