"""Static contact geometry: node-law convergence, level-set overlap of true disks/spheres,
action–reaction, history carry-over, YADE's one-sided (master–slave) point rule."""

import functools
import types

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from scipy.integrate import quad

from granjax import dem
from granjax.dem import lookup, narrow, walls
from granjax.dem.contacts import carry_history
from granjax.shape import disk, ellipse, ellipsoid, sphere, stack

R = 0.01
_forces = jax.jit(dem.contact_forces)


def _evaluate(state, tmpl, params, skin=R):
    bp = dem.BroadPhase(tmpl, skin=skin, verbose=False)
    c = bp.build(state, params)
    return _forces(state, c, tmpl, params), c


def test_node_law_converges_to_continuum_disk_on_wall():
    # Disk pressed δ = 0.02 R into a plane: F = 2 k R [R sin θ0 − (R − δ) θ0].
    # The node sum is a composite quadrature of a traction that vanishes linearly at
    # the edge of the wetted arc (a kink), so the error decays as h² = O(n⁻²).
    k, delta = 1e9, 0.02 * R
    th = np.arccos(1 - delta / R)
    exact = 2 * k * R * (R * np.sin(th) - (R - delta) * th)
    ns = np.array([100, 250, 630, 1600])
    err = []
    p = dem.make_params(2, dt=1e-7, k_n=k, gravity=[0, 0], walls=walls.plane([0, 0], [0, 1]))
    for n in ns:
        tmpl = disk(R, n_nodes=int(n))
        # Rotate by an irrational fraction of the node spacing so no node sits at the bottom.
        s = dem.init_state([[0, R - delta]], tmpl, orientation=[0.3183 * 2 * np.pi / n])
        cf, _ = _evaluate(s, tmpl, p)
        err.append(abs(float(cf.wall_normal[0, 0]) - exact) / exact)
    err = np.array(err)
    slope = np.polyfit(np.log(ns), np.log(err), 1)[0]
    # Expected rate −2; the kink position relative to the nodes makes the error
    # oscillate about the n⁻² envelope, so accept a fitted slope in [−2.6, −1.5].
    assert -2.6 < slope < -1.5, (slope, err)
    assert err[-1] < 1e-4


def test_node_law_sphere_on_plane_matches_continuum():
    # F = π k R δ² exactly for the linear traction; Fibonacci nodes are quasi-uniform,
    # so the error falls with n but irregularly: check 2% at 4000 nodes, 0.5% at 16000.
    k, delta = 1e9, 0.03 * R
    exact = np.pi * k * R * delta**2
    p = dem.make_params(3, dt=1e-7, k_n=k, gravity=[0, 0, 0],
                        walls=walls.plane([0, 0, 0], [0, 0, 1]))
    errs = []
    for n in (4000, 16000):
        tmpl = sphere(R, n_nodes=n)
        s = dem.init_state([[0, 0, R - delta]], tmpl)
        cf, _ = _evaluate(s, tmpl, p)
        errs.append(abs(float(cf.wall_normal[0, 0]) - exact) / exact)
    assert errs[0] < 0.02 and errs[1] < 0.005 and errs[1] < errs[0], errs


@pytest.mark.parametrize("d", [2, 3])
def test_level_set_overlap_matches_true_spheres(d):
    # Point law, two equal disks/spheres with the line of centres through node 0 of A
    # (so the deepest node is on that line): overlap = 2R − |x_B − x_A| up to the
    # (bi/tri)linear interpolation error of the exact SDF on a grid of h = R/40:
    # |err| ≤ h²/(2R) ≈ 3e-4 R ≪ the 0.02 R overlap (1.5%).
    tmpl = disk(R, n_nodes=64, spacing=R / 40) if d == 2 else sphere(R, n_nodes=400, spacing=R / 40)
    u = np.asarray(tmpl.nodes[0, 0]) / R
    overlap = 0.02 * R
    x = np.stack([np.zeros(d), (2 * R - overlap) * u])
    p = dem.make_params(d, dt=1e-7, k_n=1e5, gravity=np.zeros(d), law="point")
    cf, _ = _evaluate(dem.init_state(x, tmpl), tmpl, p)
    assert abs(float(cf.overlap[0]) - overlap) < (R / 40) ** 2 / (2 * R) + 1e-12
    f = np.asarray(cf.force[0])
    # Normal along the line of centres (pushing A away from B) to the interpolation accuracy.
    cosang = -f @ u / np.linalg.norm(f)
    assert cosang > 1 - 1e-4
    assert abs(np.linalg.norm(f) - 1e5 * float(cf.overlap[0])) < 1e-9 * np.linalg.norm(f)


def test_node_law_two_disks_matches_lens_integral():
    # Two equal disks at distance D: each node of A at polar angle θ penetrates B by
    # R − |x_A(θ) − x_B|; the pair force along the centre line is
    # ∫ k pen (n_B · e) R dθ (both directions averaged = one direction by symmetry).
    k = 1e9
    D = 2 * R - 0.03 * R
    tmpl = disk(R, n_nodes=2000, spacing=R / 40)

    def integrand(th):
        pa = R * np.array([np.cos(th), np.sin(th)])
        r = pa - np.array([D, 0.0])
        dist = np.linalg.norm(r)
        return k * max(R - dist, 0.0) * (-r[0] / dist) * R

    th0 = np.arccos(D / (2 * R))
    exact = quad(integrand, -th0, th0, epsabs=0, epsrel=1e-12)[0]
    p = dem.make_params(2, dt=1e-7, k_n=k, gravity=[0, 0])
    cf, _ = _evaluate(dem.init_state([[0, 0], [D, 0]], tmpl, orientation=[0.1234, 0.777]), tmpl, p)
    fx = -float(cf.force[0, 0])
    # Node quadrature (≈ 60 wetted nodes, O(n⁻²)) and bilinear interpolation of the
    # SDF at h = R/40 (≈ 3e-4 R on a 0.03 R overlap, partly cancelling) — 1%.
    assert abs(fx - exact) / exact < 0.01
    assert abs(float(cf.force[0, 1])) < 1e-3 * fx


@pytest.mark.parametrize("d", [2, 3])
def test_action_reaction_exact(d, rng):
    # Several overlapping, differently shaped and rotated grains: the pair force is
    # applied +F / −F, so Σ forces = 0 and Σ (x × F + T) = 0 to round-off.
    if d == 2:
        tmpl = stack([disk(R), ellipse(1.6 * R, 0.8 * R)])
        x = np.array([[0, 0], [1.9 * R, 0.3 * R], [0.4 * R, 1.8 * R]])
        ori = rng.uniform(0, 2 * np.pi, 3)
    else:
        tmpl = stack([sphere(R), ellipsoid(1.5 * R, R, 0.7 * R)])
        x = np.array([[0, 0, 0], [1.8 * R, 0.3 * R, 0.1 * R], [0.3 * R, 1.7 * R, 0.2 * R]])
        q = rng.normal(size=(3, 4))
        ori = q / np.linalg.norm(q, axis=1, keepdims=True)
    s = dem.init_state(x, tmpl, orientation=ori, template=[0, 1, 1],
                       v=rng.normal(size=(3, d)) * 0.1)
    p = dem.make_params(d, dt=1e-7, k_n=1e9, mu=0.5, e_n=0.5, e_t=0.5, gravity=np.zeros(d))
    bp = dem.BroadPhase(tmpl, skin=R, verbose=False)
    c = bp.build(s, p)
    s1 = jax.jit(dem.refresh_forces)(s, c, tmpl, p)
    f = np.asarray(s1.force)
    t = np.asarray(s1.torque)
    scale = np.abs(f).max()
    assert scale > 0  # there are contacts
    assert np.abs(f.sum(0)).max() < 1e-12 * scale * 3
    xs = np.asarray(s1.x)
    tot = (xs[:, 0] * f[:, 1] - xs[:, 1] * f[:, 0] + t).sum() if d == 2 else (np.cross(xs, f) + t).sum(0)
    assert np.abs(tot).max() < 1e-12 * scale * R * 10


def test_history_carry_over_by_key():
    n = 10
    old = jnp.array([[0, 1], [0, 5], [2, 3], [4, 9], [n, n]], jnp.int32)
    ft = jnp.arange(10.0).reshape(5, 2) + 1
    new = jnp.array([[0, 5], [1, 2], [2, 3], [4, 9], [n, n], [n, n]], jnp.int32)
    out = np.asarray(carry_history(new, old, ft, n))
    np.testing.assert_array_equal(out, [[3, 4], [0, 0], [5, 6], [7, 8], [0, 0], [0, 0]])


@pytest.mark.parametrize("kind", ["ellipse", "stack2d", "ellipsoid"])
def test_batched_linear_lookup_equals_the_per_point_lookup(kind, rng):
    # The narrow phase's structure-of-arrays lookup (lookup.phi_lookup_linear) against
    # vmap(phi_value_and_grad), inside and outside the valid grids, with several templates
    # of different grid shapes, and its gradient with respect to the level-set values:
    # the same arithmetic in another order, so float64 round-off (1e-12 relative).
    from granjax.shape import ellipse, ellipsoid, three_disk_clump
    from granjax.shape.templates import stack

    r = 1e-3
    tm = {"ellipse": lambda: ellipse(2 * r, r, n_nodes=64),
          "stack2d": lambda: stack([ellipse(2 * r, r, n_nodes=64), three_disk_clump(r, n_nodes=60)]),
          "ellipsoid": lambda: ellipsoid(2 * r, r, r)}[kind]()
    d, nt = tm.dim, tm.n_templates
    y = jnp.asarray(rng.uniform(-4 * r, 4 * r, (2000, d)))  # beyond the grids too
    t = jnp.asarray(rng.integers(0, nt, 2000))
    tt = t if nt > 1 else jnp.zeros(2000, int)
    per_point = lambda tmpl: jax.vmap(lambda a, b: lookup.phi_value_and_grad(tmpl, a, b))(tt, y)
    batched = lambda tmpl: lookup.phi_lookup_linear(tmpl, t if nt > 1 else None, y)
    (va, ga), (vb, gb) = batched(tm), per_point(tm)
    outside = np.any(np.abs(np.asarray(y)) > 3 * r, 1)
    assert outside.sum() > 100
    np.testing.assert_allclose(np.asarray(va), np.asarray(vb), rtol=0, atol=1e-12 * r)
    np.testing.assert_allclose(np.asarray(ga), np.asarray(gb), rtol=0, atol=1e-12)
    loss = lambda f: lambda ph: jnp.sum(f(tm.replace(phi=ph))[1] ** 2) + jnp.sum(f(tm.replace(phi=ph))[0])
    da, db = jax.grad(loss(batched))(tm.phi), jax.grad(loss(per_point))(tm.phi)
    np.testing.assert_allclose(np.asarray(da), np.asarray(db), rtol=0, atol=1e-12 * np.abs(db).max())
    # the same with the coefficient table (one row of 2^d multilinear coefficients per
    # point: the same interpolant in another form), gradients included
    tabled = lambda tmpl: lookup.phi_lookup_linear(tmpl, t if nt > 1 else None, y,
                                                    lookup.coefficient_table(tmpl))
    vc, gc = tabled(tm)
    np.testing.assert_allclose(np.asarray(vc), np.asarray(vb), rtol=0, atol=1e-12 * r)
    np.testing.assert_allclose(np.asarray(gc), np.asarray(gb), rtol=0, atol=1e-12)
    dc = jax.grad(loss(tabled))(tm.phi)
    np.testing.assert_allclose(np.asarray(dc), np.asarray(db), rtol=0, atol=1e-12 * np.abs(db).max())


@pytest.mark.parametrize("d", [2, 3])
def test_coefficient_table_reproduces_every_cells_corner_values(d, rng):
    # Σ_S c_S Π_{k∈S} f_k at the 2^d corners f ∈ {0, 1}^d of every cell equals the grid's
    # corner values (the Möbius inversion is exact up to float64 sums of 2^d terms: 1e-15
    # of values of order 1), and the 2D coefficients are the textbook bilinear ones.
    shape = (2, 5, 6, 4)[: d + 1]
    phi = rng.normal(size=shape)
    tmpl = types.SimpleNamespace(phi=jnp.asarray(phi))
    table = np.asarray(lookup.coefficient_table(tmpl)).reshape(shape + (2 ** d,))
    offs = list(np.ndindex(*(2,) * d))
    cells = (slice(None),) + tuple(slice(0, n - 1) for n in shape[1:])
    for corner in offs:
        val = sum(table[cells + (a,)] * np.prod([corner[k] for k in range(d) if o[k]])
                  for a, o in enumerate(offs))
        want = phi[(slice(None),) + tuple(slice(c, c + n - 1) for c, n in zip(corner, shape[1:]))]
        np.testing.assert_allclose(val, want, rtol=0, atol=1e-13)
    if d == 2:
        p00, p01, p10, p11 = phi[:, :-1, :-1], phi[:, :-1, 1:], phi[:, 1:, :-1], phi[:, 1:, 1:]
        np.testing.assert_allclose(table[:, :-1, :-1, 3], p11 - p10 - p01 + p00, atol=1e-13)
        np.testing.assert_allclose(table[:, :-1, :-1, 1], p01 - p00, atol=1e-13)
        np.testing.assert_allclose(table[:, :-1, :-1, 2], p10 - p00, atol=1e-13)


@pytest.mark.parametrize("dim", [2, 3])
def test_node_law_pair_sums_equal_a_per_node_reference(dim, monkeypatch):
    # The narrow phase reduces per-node columns in one segment sum per pair direction and
    # derives τ_j and the contact point from them; here every node of both directions is
    # summed directly: F_i = Σ f_i, τ_i = Σ (c − x_i) × f_i, τ_j = Σ (c − x_j) × (−f_i),
    # point = Σ |f| c / Σ |f|, with c = node + ½ pen n (same law, independent algebra).
    # Both ways of evaluating the lookup are checked: fused into its consumers (small node
    # buffers) and once inside a conditional (`_evaluate_once`, large buffers).
    from granjax.dem.integrate import cross, rotation_matrix

    if dim == 2:
        tmpl = stack([ellipse(1.5 * R, 0.7 * R, n_nodes=120), disk(R, n_nodes=120)])
        x = np.array([[0.0, 0.0], [2.2 * R, 0.4 * R]])
        ori = [0.3, 1.1]
    else:
        tmpl = stack([ellipsoid(1.5 * R, R, 0.7 * R, n_nodes=402), sphere(R, n_nodes=402)])
        x = np.array([[0.0, 0.0, 0.0], [1.6 * R, 0.3 * R, 0.2 * R]])  # < 0.7 R + R apart
        q = np.array([[0.9, 0.2, -0.3, 0.1], [1.0, 0.0, 0.0, 0.0]])
        ori = q / np.linalg.norm(q, axis=1, keepdims=True)
    s = dem.init_state(x, tmpl, orientation=ori, template=[0, 1])
    p = dem.make_params(dim, dt=1e-7, k_n=1e9, gravity=[0.0] * dim)
    bp = dem.BroadPhase(tmpl, skin=R, verbose=False)
    c = bp.build(s, p)
    geoms, grads = [], []
    for threshold in (10**9, 0):  # fused lookup, then the conditional for any buffer size
        monkeypatch.setattr(narrow, "EVALUATE_ONCE_MIN_NODES", threshold)
        geoms.append(jax.jit(lambda st, cc: narrow.narrow_phase(st, cc, tmpl, p))(s, c))
        energy = lambda xx: narrow.narrow_phase(s.replace(x=xx), c, tmpl, p).energy.sum()
        grads.append(np.asarray(jax.jit(jax.grad(energy))(s.x)))
    # the same function either way, so the same gradient (round-off: sums in another order)
    assert np.abs(grads[0]).max() > 0
    np.testing.assert_allclose(grads[1], grads[0], rtol=0, atol=1e-12 * np.abs(grads[0]).max())
    k = int(np.argmax(np.asarray(c.pairs)[:, 0] == 0))  # the slot of pair (0, 1)
    assert tuple(np.asarray(c.pairs)[k]) == (0, 1)

    rot = [np.asarray(rotation_matrix(jnp.asarray(o))) for o in s.orientation]
    xs = np.asarray(s.x)
    f_i, tau_i, tau_j, wsum, csum = np.zeros(dim), 0.0, 0.0, 0.0, np.zeros(dim)
    for a, b, sign in ((0, 1, 1.0), (1, 0, -1.0)):  # query a in host b; force on grain 0
        ta, tb = int(s.template[a]), int(s.template[b])
        m = np.asarray(tmpl.node_mask[ta])
        nodes = np.asarray(tmpl.nodes[ta])[m]
        w = np.asarray(tmpl.node_weight[ta])[m]
        world = xs[a] + nodes @ rot[a].T
        y = (world - xs[b]) @ rot[b]
        phi, grad = jax.vmap(lambda yy: lookup.phi_value_and_grad(tmpl, tb, yy))(jnp.asarray(y))
        pen = np.maximum(-np.asarray(phi), 0.0)
        n = np.asarray(grad) @ rot[b].T
        f = sign * (p.k_n * pen * 0.5 * w)[:, None] * n
        cpt = world + 0.5 * pen[:, None] * n
        f_i = f_i + f.sum(0)
        tau_i = tau_i + np.asarray(cross(jnp.asarray(cpt - xs[0]), jnp.asarray(f))).sum(0)
        tau_j = tau_j + np.asarray(cross(jnp.asarray(cpt - xs[1]), jnp.asarray(-f))).sum(0)
        fa = np.linalg.norm(f, axis=1)
        wsum, csum = wsum + fa.sum(), csum + (fa[:, None] * cpt).sum(0)
    assert np.linalg.norm(f_i) > 0 and wsum > 0  # the grains overlap
    # float64: sums of ~100 nodes in another order → round-off, 1e-12 of each quantity's scale
    scale_f, scale_t = np.abs(f_i).max(), np.abs(f_i).max() * R
    for g in geoms:
        np.testing.assert_allclose(np.asarray(g.f_el)[k], f_i, rtol=0, atol=1e-12 * scale_f)
        np.testing.assert_allclose(np.asarray(g.torque_i)[k], tau_i, rtol=0,
                                   atol=1e-12 * scale_t)
        np.testing.assert_allclose(np.asarray(g.torque_j)[k], tau_j, rtol=0,
                                   atol=1e-12 * scale_t)
        np.testing.assert_allclose(np.asarray(g.point)[k], csum / wsum, rtol=0, atol=1e-12 * R)
    assert np.abs(tau_i).max() > 1e-3 * scale_t  # a non-round pair: the torques are not ~0


def _trilinear_and_grad(tmpl, y):
    """Numpy reference: the (bi/tri)linear interpolant of template 0's Φ and its gradient at
    body-frame points y [M, d] inside the grid (YADE's lookup, peer README §3.1)."""
    phi = np.asarray(tmpl.phi[0])
    org, h = np.asarray(tmpl.origin[0]), float(tmpl.spacing[0])
    d = y.shape[1]
    g = (y - org) / h
    i0 = np.clip(np.floor(g).astype(int), 0, np.array(phi.shape) - 2)
    t = g - i0
    val, grad = np.zeros(len(y)), np.zeros_like(y)
    for off in np.ndindex(*(2,) * d):
        w = [t[:, k] if o else 1 - t[:, k] for k, o in enumerate(off)]
        c = phi[tuple(i0[:, k] + o for k, o in enumerate(off))]
        val += functools.reduce(np.multiply, w) * c
        for k in range(d):
            dw = [(1.0 if off[k] else -1.0) / h if m == k else w[m] for m in range(d)]
            grad[:, k] += functools.reduce(np.multiply, dw) * c
    return val, grad


@pytest.mark.parametrize("sizes", ["equal", "mixed"])
def test_master_slave_law_matches_a_numpy_reference_of_yades_rule(sizes, rng):
    # law="master_slave" is YADE 2023's Ig2_LevelSet_LevelSet_ScGeom: the slave S (the
    # grain of smaller volume, the lower index on a tie) has its nodes tested in Φ of the
    # other; the deepest carries −k δ n̂ on S, n̂ = R_S ∇̂Φ_S at that node, at
    # C = x_node − δ/2 n̂. Reference: the rule re-implemented here with numpy (trilinear Φ
    # and its gradient, quaternion rotations) on overlapping ellipsoids in random
    # orientations, of one size or two (0.8×: slaves of both indices); the same float64
    # arithmetic in another order, so 1e-9 relative.
    parts = [ellipsoid(1.5 * R, R, 0.7 * R, n_nodes=400)]
    tid = np.zeros(4, int)
    if sizes == "mixed":
        parts.append(ellipsoid(1.2 * R, 0.8 * R, 0.56 * R, n_nodes=400))
        tid = np.array([0, 1, 1, 0])  # pairs (0, 1), (0, 2): slave j; (1, 3), (2, 3): slave i
    tmpl = stack(parts)
    x = np.array([[0, 0, 0], [1.7 * R, 0.2 * R, 0.1 * R], [0.2 * R, 1.6 * R, -0.2 * R],
                  [1.6 * R, 1.7 * R, 0.3 * R]])
    q = rng.normal(size=(4, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    k = 1e5
    p = dem.make_params(3, dt=1e-7, k_n=k, mu=0.0, e_n=1.0, gravity=np.zeros(3),
                        law="master_slave")
    cf, _ = _evaluate(dem.init_state(x, tmpl, orientation=q, template=tid), tmpl, p)

    def rot(qq):
        w, a, b, c = qq
        return np.array([[1 - 2 * (b * b + c * c), 2 * (a * b - w * c), 2 * (a * c + w * b)],
                         [2 * (a * b + w * c), 1 - 2 * (a * a + c * c), 2 * (b * c - w * a)],
                         [2 * (a * c - w * b), 2 * (b * c + w * a), 1 - 2 * (a * a + b * b)]])

    vol = [float(t.volume[0]) for t in parts]
    pairs = np.asarray(cf.pairs)
    seen = {0: 0, 1: 0}  # contacts by the slave's side (0: i, 1: j)
    for row, (i, j) in enumerate(pairs):
        if i >= len(x):
            continue
        side = int(vol[tid[i]] > vol[tid[j]])
        s_, h_ = (i, j) if side == 0 else (j, i)
        nodes = np.asarray(parts[tid[s_]].nodes[0])
        rs, rh = rot(q[s_]), rot(q[h_])
        xw = x[s_] + nodes @ rs.T
        val, _ = _trilinear_and_grad(parts[tid[h_]], (xw - x[h_]) @ rh)
        kmin = int(np.argmin(val))
        if val[kmin] >= 0:  # no node of the slave inside the other: no force at all
            assert np.all(np.asarray(cf.force[row]) == 0), (i, j)
            continue
        seen[side] += 1
        delta = -val[kmin]
        _, gs = _trilinear_and_grad(parts[tid[s_]], nodes[kmin:kmin + 1])
        n = rs @ gs[0]
        n /= np.linalg.norm(n)
        f_i = -k * delta * n * (1 if side == 0 else -1)  # −k δ n̂ acts on the slave
        np.testing.assert_allclose(float(cf.overlap[row]), delta, rtol=1e-9)
        np.testing.assert_allclose(np.asarray(cf.force[row]), f_i, rtol=1e-9,
                                   atol=1e-12 * k * delta)
        np.testing.assert_allclose(np.asarray(cf.point[row]), xw[kmin] - 0.5 * delta * n,
                                   rtol=0, atol=1e-12 * R)
    assert seen[0] >= 2, f"the arrangement should give two contacts with slave i: {seen}"
    if sizes == "mixed":
        assert seen[1] >= 1, f"the arrangement should give a contact with slave j: {seen}"


@pytest.mark.parametrize("smaller", ["A", "B"])
def test_master_slave_law_tests_the_smaller_grains_nodes_in_either_order(smaller):
    # The disks of the test below, one of them 0.9× the other: the smaller grain is the
    # slave whatever its index. B (a node 0.05 R into A) smaller: the overlap is found in
    # both orders; A smaller (its nodes ≥ 0.16 R outside B): in neither. Tolerance: the
    # bilinear error h²/(2 r) of the exact SDF, as below, at the smaller radius r = 0.9 R.
    big, small = disk(R, n_nodes=6, spacing=R / 40), disk(0.9 * R, n_nodes=6, spacing=R / 40)
    ta, tb = (big, small) if smaller == "B" else (small, big)
    tmpl = stack([ta, tb])
    angle = lambda t: float(np.arctan2(*np.asarray(t.nodes[0, 0])[::-1]))
    ori_a = np.pi / 6 - angle(ta)  # A: nodes at ±30° about +x (a face towards B)
    ori_b = np.pi - angle(tb)      # B: node 0 at −x (a vertex towards A)
    delta = 0.05 * R
    ra, rb = (R, 0.9 * R) if smaller == "B" else (0.9 * R, R)
    xa, xb = [0.0, 0.0], [ra + rb - delta, 0.0]
    tol = (R / 40) ** 2 / (2 * 0.9 * R) + 1e-12
    p = dem.make_params(2, dt=1e-7, k_n=1e5, gravity=[0, 0], law="master_slave")
    for order in ((0, 1), (1, 0)):  # A is grain 0, then grain 1
        xs = np.array([[xa, xb][o] for o in order])
        ori = np.array([[ori_a, ori_b][o] for o in order])
        st = dem.init_state(xs, tmpl, orientation=ori, template=np.array(order))
        cf, _ = _evaluate(st, tmpl, p)
        ov = float(cf.overlap[0])
        if smaller == "B":
            assert abs(ov - delta) < tol, (order, ov)
            f_a = np.asarray(cf.force[0]) * (1 if order == (0, 1) else -1)
            assert f_a[0] < 0 and abs(f_a[1]) < 0.025 * abs(f_a[0])  # pushes A along −x
            np.testing.assert_allclose(np.linalg.norm(f_a), 1e5 * ov, rtol=1e-12)
        else:
            assert ov == 0.0 and np.all(np.asarray(cf.force[0]) == 0.0), (order, ov)


@pytest.mark.parametrize("smooth", [False, True])
def test_master_slave_law_misses_an_overlap_only_the_higher_index_grain_sees(smooth):
    # Two disks with six nodes each: B's node pokes 0.05 R into A's face midway between two
    # of A's nodes, which stay 0.19 R outside B. The point law (both directions) finds the
    # overlap; the master–slave rule tests only the lower index's nodes, so it sees it only
    # when B has the lower index — YADE's hidden overlaps. Overlap to the bilinear error
    # h²/(2R) of the exact SDF at h = R/40 (3e-4 R), as in the test above; the C¹
    # interpolant (``smooth``) is at least as close on a smooth SDF.
    tmpl = disk(R, n_nodes=6, spacing=R / 40)
    a0 = float(np.arctan2(*np.asarray(tmpl.nodes[0, 0])[::-1]))  # node 0's polar angle
    ori_a = np.pi / 6 - a0   # A: nodes at ±30° about +x (a face towards B)
    ori_b = np.pi - a0       # B: node 0 at −x (a vertex towards A)
    delta = 0.05 * R
    xa, xb = [0.0, 0.0], [2 * R - delta, 0.0]
    tol = (R / 40) ** 2 / (2 * R) + 1e-12
    for law in ("point", "master_slave"):
        p = dem.make_params(2, dt=1e-7, k_n=1e5, gravity=[0, 0], law=law, smooth=smooth)
        for order in ((0, 1), (1, 0)):  # A is grain 0, then grain 1
            xs = np.array([[xa, xb][o] for o in order])
            ori = np.array([[ori_a, ori_b][o] for o in order])
            cf, _ = _evaluate(dem.init_state(xs, tmpl, orientation=ori), tmpl, p)
            sees = law == "point" or order == (1, 0)
            ov = float(cf.overlap[0])
            if sees:
                assert abs(ov - delta) < tol, (law, order, ov)
                f_a = np.asarray(cf.force[0]) * (1 if order == (0, 1) else -1)
                # pushes A away (−x); the normal is the gradient of the bilinear interpolant,
                # whose direction is off the radial one by O(h/R) = 2.5 % at most
                assert f_a[0] < 0 and abs(f_a[1]) < 0.025 * abs(f_a[0])
                np.testing.assert_allclose(np.linalg.norm(f_a), 1e5 * ov, rtol=1e-12)
            else:
                assert ov == 0.0 and np.all(np.asarray(cf.force[0]) == 0.0), (law, order, ov)
