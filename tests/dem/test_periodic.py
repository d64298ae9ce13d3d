"""Periodic boundaries: collisions across the boundary, the periodic broad phase, grains that
cross the cell many times, a laterally periodic deposition on a floor, bad input, no retrace."""

import importlib

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from granjax import dem
from granjax.dem import broad, walls
from granjax.dem.lookup import phi_value
from granjax.dem.integrate import rotation_matrix
from granjax.shape import disk, ellipse, ellipsoid, sphere, stack

from .helpers import simulate

run_mod = importlib.import_module("granjax.dem.run")
R = 0.01


def _min_image(dx, period):
    per = np.asarray(period) > 0
    length = np.where(per, np.asarray(period, float), 1.0)
    return np.where(per, dx - length * np.round(dx / length), dx)


def _momenta_unfolded(traj, tmpl, tidx, d, period):
    """(p [T, d], L [T] or [T, 3]) of a pair with grain 1 unfolded to its image nearest grain 0."""
    m = np.asarray(tmpl.mass)[tidx]
    inertia = np.asarray(tmpl.inertia)[tidx]
    x = traj["x"].copy()
    x[:, 1] = x[:, 0] + _min_image(x[:, 1] - x[:, 0], period)
    v = traj["v"]
    p = (m[None, :, None] * v).sum(1)
    if d == 2:
        orb = (x[..., 0] * v[..., 1] - x[..., 1] * v[..., 0]) * m
        return p, (orb + inertia * traj["w"]).sum(1)
    rots = jax.vmap(jax.vmap(rotation_matrix))(jnp.asarray(traj["orientation"]))
    spin = np.einsum("tnab,tnb->tna", np.asarray(rots), inertia[None] * traj["w"])
    return p, (np.cross(x, m[None, :, None] * v) + spin).sum(1)


# ------------------------------------------------------------------ 1. collisions across the boundary
@pytest.mark.parametrize("d,glancing", [(2, False), (2, True), (3, True)])
def test_collision_across_the_boundary_equals_the_same_collision_inside(d, glancing):
    # test_dynamics' friction/damping/non-round collision, once straddling the periodic
    # boundary (both boundaries when glancing: the pair sits across a corner of the cell),
    # once shifted by L/2 into the middle of the cell, once in free space.
    if d == 2:
        tmpl = stack([disk(R, n_nodes=200), ellipse(1.5 * R, 0.7 * R, n_nodes=200)])
        ori = [0.3, 0.0]
        length = 16 * R  # ≥ 3 cutoffs = 3 × (2 × 1.5 R + 1.5 R) = 13.5 R
    else:
        tmpl = stack([sphere(R, n_nodes=600), ellipsoid(1.4 * R, R, 0.7 * R, n_nodes=600)])
        ori = [[1, 0, 0, 0], [1, 0, 0, 0]]
        length = 14 * R  # ≥ 3 × (2 × 1.4 R + 1.5 R) = 12.9 R
    period = (length,) * d
    b = 0.6 * R if glancing else 0.0
    x0 = np.full(d, length - 0.3 * R)
    x0[0] = length - 1.0 * R
    x1 = x0.copy()
    x1[0] += 2.6 * R  # bounding radii sum to 2.5 R: no initial overlap
    x1[1] += b
    across = np.stack([x0, np.mod(x1, length)])  # j wrapped into the cell: across the boundary
    middle = np.mod(across + 0.5 * length, length)
    assert np.all(np.abs(across[1] - across[0])[: 2 if glancing else 1] > 0.5 * length)
    assert np.all(np.abs(middle[1] - middle[0]) < 0.5 * length)
    v = np.zeros((2, d))
    v[0, 0] = 2.0
    v[1, 0] = -2.0
    w = np.array([20.0, -5.0]) if d == 2 else np.array([[0, 0, 20.0], [5.0, 0, 0]])
    kw = dict(dt=2e-7, k_n=2e10, mu=0.4, e_n=0.5, e_t=0.5, gravity=np.zeros(d))
    p_per = dem.make_params(d, period=period, **kw)
    p_free = dem.make_params(d, **kw)
    out = {}
    for name, x, p in (("across", across, p_per), ("middle", middle, p_per),
                       ("free", middle, p_free)):
        s = dem.init_state(x, tmpl, orientation=ori, template=[0, 1], v=v, w=w)
        out[name] = simulate(s, tmpl, p, 8000, every=40, skin=1.5 * R)[2]
    a, m_, f = out["across"], out["middle"], out["free"]
    assert np.abs(a["force"]).max() > 0 and not np.allclose(a["v"][-1], v)  # they collided
    # Tolerances. Positions: the drift x += v dt rounds at the scale of |x| ≲ L (not of the
    # relative vector), and the two placements put the grains at different |x|: ≤ ε L per
    # step, ≤ n ε L after n = 8000 steps (2.8e-13 m in 2D; measured ≤ 8e-14 m). Forces,
    # torques, velocities, spins inherit it through the contact stiffness (ΔF/F ≈ p Δx/δ for
    # F ∝ δ^p; δ_max ≈ 0.02 R in 2D, ≈ 1e-3 R in 3D): measured ≤ 6e-10 of each quantity's
    # scale; 1e-8 leaves a ×15 margin (the worst case 2 n ε L / δ_max, 5e-8 in 3D, assumes
    # roundings all of one sign and is never approached).
    n_steps, eps = 8000, np.finfo(float).eps
    pos_tol = n_steps * eps * length
    dyn = 1e-8
    fmax = np.abs(a["force"]).max()
    tmax = np.abs(a["torque"]).max()
    rel = lambda t: _min_image(t["x"][:, 1] - t["x"][:, 0], period)
    np.testing.assert_allclose(rel(a), rel(m_), rtol=0, atol=pos_tol)
    # The displacement of each grain is the same too (positions are never wrapped).
    np.testing.assert_allclose(a["x"] - across, m_["x"] - middle, rtol=0, atol=pos_tol)
    np.testing.assert_allclose(a["force"], m_["force"], rtol=0, atol=dyn * fmax)
    np.testing.assert_allclose(a["torque"], m_["torque"], rtol=0, atol=dyn * tmax)
    np.testing.assert_allclose(a["v"], m_["v"], rtol=0, atol=dyn * 2.0)  # speeds ~2 m/s
    np.testing.assert_allclose(a["w"], m_["w"], rtol=0, atol=dyn * 20.0)  # spins ~20 rad/s
    np.testing.assert_allclose(a["orientation"], m_["orientation"], rtol=0, atol=dyn)
    # In the middle of the cell the periodic run is the free-space run to round-off: no
    # image is used (round(dx / L) = 0, so the shift is exactly 0 and min-image is dx), but
    # the two are separate XLA programs (the periodic one has the shift), which XLA may fuse
    # and round differently. Measured: bit-identical in 2D, ≤ 3.6e-15 of each quantity's
    # scale in 3D (XLA's classic CPU fusion emitters, granjax.xla_defaults); 1e-12 leaves a ×300
    # margin and is 4 orders below the across-vs-middle tolerance above.
    for k in ("x", "v", "w", "orientation", "force", "torque"):
        np.testing.assert_allclose(m_[k], f[k], rtol=0, atol=1e-12 * np.abs(f[k]).max())
    # Momenta: linear exactly conserved (action–reaction); the angular momentum of the
    # isolated pair with j unfolded to its image nearest i, too (the same pair force at the
    # same contact point). Bounds of test_dynamics: a few 1e-13 from 8000 steps of round-off.
    mom, ang = _momenta_unfolded(a, tmpl, np.array([0, 1]), d, period)
    p_scale = float(np.asarray(tmpl.mass).sum()) * 2.0
    assert np.abs(mom - mom[0]).max() < 1e-12 * p_scale
    assert np.abs(ang - ang[0]).max() < 1e-12 * p_scale * R * 10


# ------------------------------------------------------------------ 2. broad phase = brute force
def _brute_pairs(x, radius, skin, period):
    n = x.shape[0]
    i, j = np.triu_indices(n, 1)
    dx = _min_image(x[j] - x[i], period)
    near = np.sum(dx * dx, -1) < (radius[i] + radius[j] + skin) ** 2
    return {(int(a), int(b)) for a, b in zip(i[near], j[near])}


def _listed(c, n):
    pr = np.asarray(c.pairs)
    return {(int(a), int(b)) for a, b in pr[pr[:, 0] < n]}


@pytest.mark.parametrize("d,periodic", [(2, (1, 1)), (3, (1, 1, 1)), (2, (1, 0)),
                                        (3, (1, 0, 1))])
def test_periodic_broad_phase_equals_brute_force_minimum_image(d, periodic):
    rng = np.random.default_rng(7 + d + sum(periodic))
    if d == 2:
        tmpl = stack([disk(0.8 * R, n_nodes=16), disk(R, n_nodes=16), disk(1.3 * R, n_nodes=16)])
        length, n = 20 * R, 60
    else:
        tmpl = stack([sphere(0.8 * R, n_nodes=30), sphere(R, n_nodes=30),
                      sphere(1.3 * R, n_nodes=30)])
        length, n = 12 * R, 80
    skin = 0.5 * R  # cutoff 2 × 1.3 R + 0.5 R = 3.1 R; 3 cutoffs = 9.3 R < L
    period = tuple(length * k for k in periodic)
    origin = rng.uniform(-5 * R, 5 * R, d)
    x = origin + rng.uniform(0, length, (n, d))  # (overlaps do not matter to the broad phase)
    # Positions are not wrapped in the state: move some grains by whole periods.
    jumps = rng.integers(-3, 4, (n, d)) * np.asarray(period)
    x = x + jumps
    tidx = rng.integers(0, 3, n)
    s = dem.init_state(x, tmpl, template=tidx)
    p = dem.make_params(d, dt=1e-6, k_n=1e8, gravity=np.zeros(d), period=period,
                        origin=origin)
    radius = np.asarray(tmpl.culling_radius)[tidx]  # what the broad phase prunes with
    bp = dem.BroadPhase(tmpl, skin=skin, verbose=False)
    c = bp.build(s, p)
    want = _brute_pairs(x, radius, skin, period)
    assert _listed(c, n) == want  # exact set equality
    # Pairs that straddle the boundary are among them (raw distance ≠ minimum image).
    wrapped = origin + np.mod(x - origin, np.where(np.asarray(period) > 0, period, np.inf))
    straddle = [(i, j) for i, j in want
                if np.any(np.abs(wrapped[j] - wrapped[i]) > 0.5 * length)]
    assert len(straddle) >= 1
    # The in-chunk rebuild (jax-md update on wrapped positions) finds the same set after a
    # move that carries grains across the boundary.
    s1 = s.replace(x=s.x + jnp.asarray(rng.normal(scale=1.5 * R, size=x.shape)))
    nb, lo, hi = bp.device_carry()
    dev, _, ok = jax.jit(broad.device_rebuild, static_argnames=("period",))(
        s1, c, nb, lo, hi, tmpl.culling_radius[s1.template], period=p.period)
    assert bool(ok)
    assert _listed(dev, n) == _brute_pairs(np.asarray(s1.x), radius, skin, period)
    assert _listed(bp.build(s1, p, old=c), n) == _listed(dev, n)


# ------------------------------------------------------------------ 3a. many crossings, analytic contact
def test_pair_crossing_the_cell_many_times_collides_at_the_analytic_time():
    # Two disks in a strip periodic in x (y free), both drifting at ~80 m/s (≈ 6 crossings
    # of the 8 R cell before they touch), closing at 1 m/s; the pair also starts and
    # collides across the boundary. Point law, e = 1, μ = 0: a head-on linear-spring
    # impact of equal masses, so contact starts when the gap closes, lasts π √(m / 2k),
    # and the velocities are exchanged.
    tmpl = disk(R, n_nodes=400)  # nodes 0 and 200 sit on the line of centres (angles 0, π)
    length = 8 * R  # ≥ 3 × (2 R + 0.2 R) = 6.6 R
    k = 1e6
    m = float(tmpl.mass[0])
    t_c = np.pi * np.sqrt(m / (2 * k))
    dt = t_c / 400
    gap, v_rel, v_b = 0.5 * R, 1.0, 80.0
    t0 = gap / v_rel  # analytic first contact for exact circles
    x_b0 = R - v_b * t0  # contact point at x ≡ 0 (on the boundary) at t0
    x_b0 = np.mod(x_b0, length)
    x_a0 = np.mod(x_b0 - 2 * R - gap, length)
    x = np.array([[x_a0, 0.0], [x_b0, 0.0]])
    v = np.array([[v_b + v_rel, 0.0], [v_b, 0.0]])
    s = dem.init_state(x, tmpl, v=v)
    p = dem.make_params(2, dt=dt, k_n=k, e_n=1.0, mu=0.0, gravity=[0, 0], law="point",
                        period=(length, 0.0))
    # The level set's own first-contact distance: node (R, 0) of A enters Φ_B at centre
    # distance 2R − Φ(−R, 0) (|∇Φ| = 1), node (−R, 0) of B enters Φ_A at 2R − Φ(R, 0).
    phi_l = float(phi_value(tmpl, 0, jnp.array([-R, 0.0])))
    phi_r = float(phi_value(tmpl, 0, jnp.array([R, 0.0])))
    d_c = 2 * R - min(phi_l, phi_r)
    n_first = int(np.ceil((2 * R + gap - d_c) / (v_rel * dt)))  # first step with d < d_c
    kw = dict(rest=None, chunk=500, verbose=False)
    before = run_mod.TRACE_COUNT["chunk"]
    s1, c1, i1 = dem.run(s, tmpl, p, n_steps=n_first - 2, **kw)
    # No interaction before contact: forces exactly zero, velocities untouched.
    assert np.all(np.asarray(s1.force) == 0) and np.all(np.asarray(s1.v) == v)
    s2, c2, i2 = dem.run(s1, tmpl, p, n_steps=3, contacts=c1, broad_phase=i1.broad_phase, **kw)
    f2 = np.asarray(s2.force)
    assert f2[1, 0] > 0 and f2[0, 0] < 0 and f2[0, 0] == -f2[1, 0]  # touching now
    # The analytic time: t0 to within the level set's offset from the exact circle
    # (|Φ(±R, 0)| / v_rel, |Φ| ≲ 1e-5 R here) plus the ±1 step bracket used above.
    t_first = n_first * dt
    assert abs(t_first - t0) <= max(abs(phi_l), abs(phi_r)) / v_rel + 2 * dt
    n_rest = int(np.ceil(1.5 * t_c / dt))
    s3, c3, i3 = dem.run(s2, tmpl, p, n_steps=n_rest, contacts=c2, broad_phase=i2.broad_phase,
                         checks=dem.Checks(overlap=False), **kw)
    # The chunk was compiled once for all three calls and all in-chunk rebuilds.
    assert run_mod.TRACE_COUNT["chunk"] - before <= 1
    assert i1.rebuilds + i2.rebuilds + i3.rebuilds > 100  # every ~0.1 R of drift
    assert all(r[0] != "cell box" for r in i3.reallocations)
    travelled = float(s3.x[1, 0] - x_b0)
    assert travelled > 5 * length  # crossed the cell more than five times
    assert np.all(np.asarray(s3.force) == 0)  # separated again
    # Exchange of velocities: the Verlet error of an elastic linear spring at t_c / dt = 400
    # is ~(dt ω)² ≈ 1e-4 of the relative speed; 2e-3 as in test_impact's point-law test.
    vf = np.asarray(s3.v)
    assert abs(vf[0, 0] - v_b) < 2e-3 * v_rel and abs(vf[1, 0] - (v_b + v_rel)) < 2e-3 * v_rel
    assert abs(vf[:, 0].sum() - (2 * v_b + v_rel)) < 1e-12 * v_b  # momentum to round-off
    # Galilean check against the same collision at rest in free space (same step count):
    # the point law's deepest-node normal comes from the interpolated grid gradient, which
    # deflects the disks slightly (|v_y| ≈ 0.02 m/s, the same in free space), so compare
    # with that run. Round-off: positions ~0.6 m instead of ~0.03 m, ~1e-16 × 0.6 m against
    # overlaps ~6e-4 m over ~400 contact steps → far below 1e-9 m/s.
    ref = dem.init_state(np.array([[0.0, 0.0], [2 * R + gap, 0.0]]), tmpl,
                         v=np.array([[v_rel, 0.0], [0.0, 0.0]]))
    p_free = dem.make_params(2, dt=dt, k_n=k, e_n=1.0, mu=0.0, gravity=[0, 0], law="point")
    n_all = i1.steps + i2.steps + i3.steps
    ref, _, _ = dem.run(ref, tmpl, p_free, n_steps=n_all, **kw)
    np.testing.assert_allclose(vf - [v_b, 0.0], np.asarray(ref.v), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(s3.w), np.asarray(ref.w), rtol=0, atol=1e-9 / R)


# ------------------------------------------------------------------ 3b. deposition in a periodic strip
def test_laterally_periodic_deposition_settles_and_the_floor_carries_the_weight():
    # Two rows of 8 disks in a strip periodic in x over a floor (no side walls); the
    # bottom row starts with a disk centred on the boundary, the offset upper row rests in
    # the dips, some of them across the boundary.
    rng = np.random.default_rng(11)
    tmpl = disk(R, n_nodes=64)
    length = 8 * 2.2 * R
    xs = [[(i * 2.2 + (1.1 if j % 2 else 0.0)) * R + rng.uniform(-0.05, 0.05) * R,
           1.1 * R + j * 2.3 * R] for j in range(2) for i in range(8)]
    n = len(xs)
    s = dem.init_state(np.mod(np.array(xs), [length, np.inf]), tmpl,
                       v=np.column_stack([rng.uniform(-0.05, 0.05, n), np.zeros(n)]))
    p = dem.make_params(2, dt=5e-5, k_n=1e8, mu=0.5, e_n=0.4, e_t=0.5, local_damping=0.3,
                        walls=walls.plane([0.0, 0.0], [0.0, 1.0]), period=(length, None))
    s1, c1, info = dem.run(s, tmpl, p, chunk=1000, max_steps=40000, verbose=False)
    assert info.reached_rest and info.steps < 40000
    # The forces of the run's last step, at the returned positions (`RunInfo.forces`; the
    # rest check's ratio below comes from the same forces): no second program to compile.
    # tests/dem/test_run.py checks `contact_forces` / `unbalanced_force_ratio` themselves.
    cf = info.forces
    touching = np.asarray(cf.touching)
    shift = np.asarray(cf.shift)
    across = touching & (np.abs(shift[:, 0]) > 0)
    assert across.sum() >= 1  # contacts through the boundary carry load
    np.testing.assert_allclose(np.abs(shift[across, 0]), length, rtol=1e-15)
    # Global balance as in test_run's pile: the floor carries the weight up to the residual
    # net forces, whose sum is bounded by N · unb · mean|F_c| (unb < 0.01 at rest).
    unb = info.unbalanced_history[-1]
    assert unb < 0.01
    fc = np.concatenate([np.linalg.norm(np.asarray(cf.force), axis=-1)[touching],
                         np.linalg.norm(np.asarray(cf.wall_force), axis=-1)[
                             np.asarray(cf.wall_touching)]])
    weight = n * float(tmpl.mass[0]) * 9.81
    floor_up = np.asarray(cf.wall_force)[..., 1].sum()
    assert abs(floor_up - weight) <= n * unb * fc.mean() + 1e-9 * weight
    # Periodic Love–Weber: Σ_i V_i σ_i = Σ_c ℓ_c ⊗ f_c + Σ_walls (x_c − x_i) ⊗ f_w, with ℓ_c
    # the minimum-image vector from i to j (the two contact arms differ by it); a branch
    # vector of j taken without its image would be off by L for the pairs across.
    sig = np.asarray(dem.grain_stress(s1, cf, tmpl))
    total = (float(tmpl.volume[0]) * sig).sum(0)
    xs1 = np.asarray(s1.x)
    pr = np.asarray(cf.pairs)
    ok = pr[:, 0] < n
    ell = _min_image(xs1[pr[ok, 1]] - xs1[pr[ok, 0]], p.period)
    f = np.asarray(cf.force)[ok]
    arm_w = np.asarray(cf.wall_point) - xs1[:, None, :]
    want = (np.einsum("ca,cb->ab", ell, f)
            + np.einsum("nwa,nwb->ab", arm_w, np.asarray(cf.wall_force)))
    scale = np.abs(np.einsum("ca,cb->ab", np.abs(ell), np.abs(f))).max()
    np.testing.assert_allclose(total, want, rtol=0, atol=1e-12 * scale)  # round-off
    assert total[1, 1] < 0  # compression
    # antisymmetric part = the grains' unbalanced contact moments: bounded at rest by
    # N · unb · mean|F_c| · (arm ≤ R), the same residual bound as the force balance.
    assert abs(total[0, 1] - total[1, 0]) <= n * unb * fc.mean() * R


# ------------------------------------------------------------------ 4. bad input
def test_bad_periodic_input_is_a_clear_error():
    tmpl = disk(R, n_nodes=32)
    s = dem.init_state(np.array([[0.0, 0.0], [3 * R, 0.0]]), tmpl)
    kw = dict(dt=1e-6, k_n=1e8, gravity=[0, 0])
    # cutoff = 2 R + skin (run's default skin 0.2 R) = 2.2 R → L ≥ 6.6 R
    p = dem.make_params(2, period=(6 * R, 0.0), **kw)
    with pytest.raises(ValueError, match=r"axis 0 is 0\.06 m.*>= 0\.066 m"):
        dem.run(s, tmpl, p, n_steps=1, verbose=False)
    with pytest.raises(ValueError, match="axis 1"):
        dem.BroadPhase(tmpl, skin=R, verbose=False).build(
            s, dem.make_params(2, period=(20 * R, 8 * R), **kw))  # 3 × 3 R = 9 R > 8 R
    for bad in (np.nan, -R, np.inf):
        with pytest.raises(ValueError, match="axis 1"):
            dem.make_params(2, period=(10 * R, bad), **kw)
    with pytest.raises(ValueError, match="2 entries"):
        dem.make_params(2, period=(10 * R, 10 * R, 10 * R), **kw)
    with pytest.raises(ValueError, match="origin"):
        dem.make_params(2, period=10 * R, origin=[0.0, np.nan], **kw)
    # A plane normal to a periodic axis would be crossed by the images: refused.
    with pytest.raises(ValueError, match="wall 0.*periodic axis 0"):
        dem.make_params(2, period=(10 * R, 0), walls=walls.box([0, 0], [10 * R, 10 * R]), **kw)
    with pytest.raises(ValueError, match="periodic axis 0"):  # a tilted plane too
        dem.make_params(2, period=(10 * R, 0), walls=walls.plane([0, 0], [0.1, 1.0]), **kw)
    with pytest.raises(ValueError, match="circle"):
        dem.make_params(2, period=(10 * R, 0), walls=walls.cylinder([0, 0], [0, 1], 5 * R), **kw)
    # Allowed: a floor under an x-periodic strip; a 3D pipe periodic along its axis.
    dem.make_params(2, period=(10 * R, 0), walls=walls.plane([0, 0], [0, 1.0]), **kw)
    dem.make_params(3, dt=1e-6, k_n=1e8, period=(0, 0, 10 * R),
                    walls=walls.cylinder([0, 0, 0], [0, 0, 1], 5 * R))
    with pytest.raises(ValueError, match="cylinder"):  # periodic across the pipe: refused
        dem.make_params(3, dt=1e-6, k_n=1e8, period=(10 * R, 0, 0),
                        walls=walls.cylinder([0, 0, 0], [0, 0, 1], 5 * R))
    # Non-periodic params are exactly the old ones (same static metadata, same compile).
    p0 = dem.make_params(2, period=(0, None), **kw)
    assert p0.period is None and p0.origin is None


# ------------------------------------------------------------------ 5. no retrace across rebuilds
def test_periodic_chunk_is_reused_across_rebuilds():
    # A fully periodic 2D gas: many in-chunk rebuilds with grains wrapping round the cell,
    # one trace of the chunk; a second run with the same capacities compiles nothing.
    rng = np.random.default_rng(5)
    tmpl = ellipse(1.4 * R, 0.7 * R, n_nodes=48)
    length = 20 * R
    g = (np.arange(5) + 0.5) * 4 * R
    x = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    s = dem.init_state(x, tmpl, orientation=rng.uniform(0, 2 * np.pi, len(x)),
                       v=rng.normal(scale=1.0, size=(len(x), 2)))
    p = dem.make_params(2, dt=2e-5, k_n=1e8, mu=0.5, e_n=0.5, e_t=0.5, gravity=[0, 0],
                        period=length)
    before = run_mod.TRACE_COUNT["chunk"]
    s1, c1, info = dem.run(s, tmpl, p, n_steps=2000, rest=None, chunk=1000, verbose=False)
    traces = run_mod.TRACE_COUNT["chunk"] - before
    assert info.rebuilds >= 10
    assert np.any(np.abs(np.asarray(s1.x) - x) > 0.5 * R)
    assert not any(r[0] == "cell box" for r in info.reallocations)  # never leaves the cell
    assert traces <= 1 + len(info.reallocations)
    # Grains crossed the cell's boundary and kept their unwrapped coordinates.
    assert np.any(np.floor(np.asarray(s1.x) / length) != 0)
    # Same start, same capacities again (as in test_run): no new compilation, same result
    # (the jax-md list's sizes depend on the start state, so the same one is used).
    mid = run_mod.TRACE_COUNT["chunk"]
    caps = info.capacities.replace(wall_nodes=info.capacities.wall_nodes or None)
    s2, _, info2 = dem.run(s, tmpl, p, n_steps=2000, rest=None, chunk=1000, capacities=caps,
                           verbose=False)
    assert info2.rebuilds == info.rebuilds and not info2.reallocations
    assert run_mod.TRACE_COUNT["chunk"] == mid
    # The chunks that overflowed were redone from their start state: bit-reproducible.
    np.testing.assert_array_equal(np.asarray(s2.x), np.asarray(s1.x))
