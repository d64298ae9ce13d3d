"""The narrow and wall phases' culling drops no node that can touch.

The culling (node blocks, the host's bounding sphere and its `solid_cover`) only decides
which nodes are looked up; a node it drops must not be able to penetrate. Checked against
the same evaluation with the culling switched off (a huge bounding radius and no cover,
so every node of every listed pair is looked up): the force sums contain the same nonzero
terms in the same order, so they agree to round-off of float64 sums.
"""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from granjax import dem
from granjax.dem import culling, lookup, narrow, walls
from granjax.shape import capsule, ellipse, ellipsoid, levelset, three_disk_clump
from granjax.shape.templates import NODE_BLOCK, block_order, stack

R = 1e-3


def _unculled(tmpl):
    """The same templates with culling that keeps every node (bounding radius ×1e3, no cover)."""
    return tmpl.replace(radius=tmpl.radius * 1e3, cover_center=None, cover_radius=None, reach=None)


def _full_contacts(c, tmpl):
    """``c`` with buffers for every node of every listed pair and no level-set test (lip 0):
    with `_unculled` templates the narrow phase then looks up every node."""
    total = c.capacity * 2 * tmpl.max_nodes
    k = -(-tmpl.max_nodes // NODE_BLOCK[tmpl.dim])
    return c.replace(capacities=c.capacities.replace(nodes=total, cover=total,
                                                     blocks=c.capacity * 2 * k),
                     nodes=c.nodes.replace(lip=jnp.zeros_like(c.nodes.lip)))


def _cluster(dim, n, rng, spread):
    """n grain centres on a jittered lattice of pitch `spread` (overlapping for elongated grains)."""
    side = int(np.ceil(n ** (1 / dim)))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * dim, indexing="ij"), -1).reshape(-1, dim)[:n]
    x = spread * (grid + 0.1 * rng.standard_normal(grid.shape))
    if dim == 2:
        ori = rng.uniform(0, 2 * np.pi, n)
    else:
        q = rng.standard_normal((n, 4))
        ori = q / np.linalg.norm(q, axis=1, keepdims=True)
    return x, ori


def _templates(kind):
    if kind == "ellipse":
        return ellipse(2 * R, R, n_nodes=96)
    if kind == "mixed2d":
        return stack([ellipse(2 * R, R, n_nodes=96), three_disk_clump(R, n_nodes=90)])
    return ellipsoid(2 * R, R, R, n_nodes=402, spacing=R / 5)


@pytest.mark.parametrize("kind,law", [("ellipse", "node"), ("mixed2d", "node"),
                                      ("ellipsoid", "node"), ("ellipsoid", "point"),
                                      ("mixed2d", "master_slave")])
def test_narrow_phase_culling_keeps_every_contributing_node(kind, law, rng):
    tmpl = _templates(kind)
    dim = tmpl.dim
    n = 9 if dim == 2 else 8
    x, ori = _cluster(dim, n, rng, 2.6 * R)
    tid = np.arange(n) % tmpl.n_templates
    s = dem.init_state(x, tmpl, orientation=ori, template=tid)
    p = dem.make_params(dim, dt=1e-7, k_n=1e9 if law == "node" else 1e4, law=law,
                        gravity=[0.0] * dim)
    bp = dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False)
    c = bp.build(s, p)
    assert c.nodes.one_sided == (law == "master_slave")
    culled = jax.jit(lambda st, cc: narrow.narrow_phase(st, cc, tmpl, p))(s, c)
    full_t = _unculled(tmpl)
    c_full = _full_contacts(c, tmpl)
    full = jax.jit(lambda st, cc: narrow.narrow_phase(st, cc, full_t, p))(s, c_full)
    touching = np.asarray(full.delta) > 0
    assert touching.sum() >= 4  # the lattice pitch makes several pairs overlap
    assert int(culled.nodes.count) < int(full.nodes.count) / 5  # the culling does cull
    assert int(culled.nodes.count) < int(culled.nodes.n_cover)  # and so does the level-set test
    # Same nonzero terms in the same order: float64 round-off only (1e-12 of the largest).
    for f in ("f_el", "delta", "torque_i", "torque_j", "energy", "k_eff", "point"):
        a, b = np.asarray(getattr(culled, f)), np.asarray(getattr(full, f))
        scale = np.abs(b).max()
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * scale, err_msg=f)


@pytest.mark.parametrize("kind", ["mixed2d", "ellipsoid"])
def test_one_sided_list_is_the_slave_half_of_the_two_sided_list(kind, rng):
    # law="master_slave" culls in only each pair's slave direction (`slave_direction`: the
    # smaller grain, the lower index on a tie). Its node list must be exactly the entries
    # of the two-sided list in those directions, in the same order (the compaction keeps
    # the order of the flags, and the two lists' flags agree on the slave directions).
    tmpl = _templates(kind)
    dim = tmpl.dim
    n = 9 if dim == 2 else 8
    x, ori = _cluster(dim, n, rng, 2.6 * R)
    s = dem.init_state(x, tmpl, orientation=ori, template=np.arange(n) % tmpl.n_templates)
    lists = {}
    for law in ("point", "master_slave"):
        p = dem.make_params(dim, dt=1e-7, k_n=1e4, law=law, gravity=[0.0] * dim)
        c = dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False).build(s, p)
        lists[law] = c
    two, one = lists["point"], lists["master_slave"]
    np.testing.assert_array_equal(np.asarray(two.pairs), np.asarray(one.pairs))
    side = np.asarray(culling.slave_direction(s, two.pairs, tmpl))
    slot, node = np.asarray(two.nodes.slot), np.asarray(two.nodes.node)
    keep = np.asarray(two.nodes.good) & (slot % 2 == side[slot // 2])
    k = int(np.asarray(one.nodes.good).sum())
    assert k == int(one.nodes.count) and k == int(keep.sum())
    np.testing.assert_array_equal(np.asarray(one.nodes.slot)[:k], slot[keep])
    np.testing.assert_array_equal(np.asarray(one.nodes.node)[:k], node[keep])
    # both sides occur in the two-sided list and the one-sided one drops about half
    assert 0.25 * two.nodes.count < k < 0.75 * two.nodes.count
    if kind == "mixed2d":  # the clump is the smaller grain: slaves on both sides
        assert 0 < side[np.asarray(two.pairs)[:, 0] < n].sum() < (np.asarray(two.pairs)[:, 0]
                                                                    < n).sum()


@pytest.mark.parametrize("kind", ["ellipse", "ellipsoid"])
def test_level_set_test_keeps_every_node_that_can_touch_before_the_list_goes_stale(kind, rng):
    """The node list's level-set stage (Φ < margin + L·skin at the build, `lookup_lipschitz`)
    lists every node that can touch while no grain has moved a body point by skin/2."""
    tmpl = _templates(kind)
    dim = tmpl.dim
    n = 9 if dim == 2 else 8
    x, ori = _cluster(dim, n, rng, 2.8 * R)
    s = dem.init_state(x, tmpl, orientation=ori)
    p = dem.make_params(dim, dt=1e-7, k_n=1e9, gravity=[0.0] * dim)
    bp = dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False)
    c = bp.build(s, p)
    skin = float(c.nodes.skin)
    lip = float(c.nodes.lip)
    assert 1.0 <= lip < 1.3  # the band's bound on a sampled distance (√d would be 1.41 / 1.73)
    # every grain moves (translation + rotation) by 0.45 skin at its bounding radius: still
    # a fresh list, the pairs closing in by up to 0.9 skin
    r = float(tmpl.radius[0])
    step = 0.45 * skin
    x1 = x - 0.5 * step * np.sign(x - x.mean(0)) / np.sqrt(dim)  # towards the centre, |Δx| = step/2
    if dim == 2:
        ori1 = ori + rng.choice([-1.0, 1.0], n) * 2 * np.arcsin(0.5 * 0.5 * step / r)
    else:
        axis = rng.standard_normal((n, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        half = np.arcsin(0.5 * 0.5 * step / r)  # chord 2 sin(θ/2) r = step / 2
        dq = np.concatenate([np.cos(half)[None].repeat(n)[:, None],
                             np.sin(half) * axis], 1)
        w0, v0 = dq[:, :1], dq[:, 1:]
        w1, v1 = ori[:, :1], ori[:, 1:]
        ori1 = np.concatenate([w0 * w1 - np.sum(v0 * v1, 1, keepdims=True),
                               w0 * v1 + w1 * v0 + np.cross(v0, v1)], 1)
    s1 = s.replace(x=jnp.asarray(x1), orientation=jnp.asarray(ori1))
    assert not bool(culling.node_list_stale(s1, c.nodes, tmpl))
    nphase = jax.jit(lambda st, cc: narrow.narrow_phase(st, cc, tmpl, p))
    moved = nphase(s1, c)
    assert int(moved.nodes.n_blocks) == int(c.nodes.n_blocks)  # the list was reused, not rebuilt
    full_t = _unculled(tmpl)
    fphase = jax.jit(lambda st, cc: narrow.narrow_phase(st, cc, full_t, p))
    full = fphase(s1, _full_contacts(c, tmpl))

    def touching_nodes(st, nl):
        pts = culling.listed_points(st, c.pairs, tmpl, culling.frames(st), nl.slot, nl.node)
        phi, _ = lookup.phi_lookup_linear(tmpl, pts["th"], pts["y"])
        return int(np.sum(np.asarray(nl.good) & (np.asarray(phi) < 0)))

    # nodes came into contact that were not touching at the build
    assert touching_nodes(s1, full.nodes) > touching_nodes(s, fphase(s, _full_contacts(c, tmpl)).nodes)
    # the same nonzero terms in the same order: float64 round-off of the sums (1e-12)
    for f in ("f_el", "delta", "torque_i", "energy"):
        a, b = np.asarray(getattr(moved, f)), np.asarray(getattr(full, f))
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max(), err_msg=f)
    # the check can fail: a cut at a tenth of L·skin misses nodes that touch after the move
    small = culling.fresh_node_list(s, c.pairs, tmpl, 0.0, None, skin, c.capacities.blocks,
                                    c.capacities.cover, c.capacities.nodes, 0.1 * lip)
    missed = nphase(s1, c.replace(nodes=small))
    assert np.abs(np.asarray(missed.f_el) - np.asarray(full.f_el)).max() > 1e-3 * np.abs(
        np.asarray(full.f_el)).max()


@pytest.mark.parametrize("make", [lambda: ellipse(3 * R, R, n_nodes=96),
                                  lambda: capsule(2 * R, 0.5 * R, n_nodes=90),
                                  lambda: ellipsoid(2 * R, R, 0.6 * R, spacing=R / 6)])
def test_solid_cover_contains_the_interpolated_solid(make, rng):
    tmpl = make()
    d = tmpl.dim
    centre, radius = np.asarray(tmpl.cover_center[0]), np.asarray(tmpl.cover_radius[0])
    assert centre.shape[0] > 1  # elongated grains get more than the bounding sphere
    shape = np.asarray(tmpl.grid_shape[0])
    lo = np.asarray(tmpl.origin[0])
    hi = lo + float(tmpl.spacing[0]) * (shape - 1)
    pts = rng.uniform(lo, hi, (40000, d))
    phi = jax.vmap(lambda y: levelset.value(tmpl.phi[0], tmpl.origin[0], tmpl.spacing[0], y,
                                            tmpl.grid_shape[0]))(jnp.asarray(pts))
    inside = np.asarray(phi) < 0
    assert inside.sum() > 1000
    d2 = np.sum((pts[:, None, :] - centre[None]) ** 2, -1)
    covered = np.any(d2 < radius[None] ** 2, 1)
    assert np.all(covered[inside])  # exact: cells with a corner Φ < 0 are inside a sphere
    # and tighter than the bounding sphere: its volume, sampled uniformly in the ball
    r = float(tmpl.radius[0])
    u = rng.uniform(-r, r, (40000, d))
    u = u[np.sum(u ** 2, -1) < r * r]
    in_cover = np.any(np.sum((u[:, None, :] - centre[None]) ** 2, -1) < radius[None] ** 2, 1)
    assert in_cover.mean() < 0.8


def _phi_at(tmpl, pts):
    return np.asarray(jax.vmap(lambda y: levelset.value(tmpl.phi[0], tmpl.origin[0], tmpl.spacing[0],
                                                        y, tmpl.grid_shape[0]))(jnp.asarray(pts)))


@pytest.mark.parametrize("make,circum", [(lambda: ellipse(2 * R, R, n_nodes=96), 2 * R),
                                         (lambda: capsule(2 * R, 0.5 * R, n_nodes=90), 1.5 * R),
                                         (lambda: ellipsoid(2 * R, R, 0.6 * R, spacing=R / 6), 2 * R)])
def test_culling_radius_bounds_the_interpolated_solid_tightly(make, circum, rng):
    """`solid_extent`: no point of the interpolated solid lies past the culling radius, and
    the bound is tight: these shapes are convex, so their interpolated solid lies inside the
    exact one (the linear interpolant of a convex Φ is ≥ Φ, Jensen) and the bound may pass
    the circumradius by its slack (0.01 h) only."""
    tmpl = make()
    d, h = tmpl.dim, float(tmpl.spacing[0])
    reach = float(tmpl.reach[0])
    assert reach >= float(tmpl.radius[0])
    assert reach <= circum + 0.0101 * h  # slack 0.01 h (+1 % of it for round-off of float64)
    # the solid's farthest points: sampled densely in the shell around the circumradius
    u = rng.standard_normal((200000, d))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pts = u * rng.uniform(circum - 2 * h, circum + 2 * h, (u.shape[0], 1))
    inside = _phi_at(tmpl, pts) < 0
    assert inside.sum() > 1000
    assert np.linalg.norm(pts[inside], axis=1).max() <= reach


def test_culling_keeps_the_nodes_of_a_partner_touching_past_the_farthest_node():
    """A grain whose nodes miss its tip: the interpolated solid reaches past the farthest node
    (the bounding radius), so culling at that radius would drop every node of a partner that
    touches the tip only. The culling radius (`solid_extent`) keeps them."""
    from granjax.shape.templates import make_template

    base = ellipsoid(2 * R, R, R, n_nodes=402, spacing=R / 5)
    nodes = np.asarray(base.nodes[0])
    axis = int(np.argmax(np.abs(nodes).max(0)))  # the long axis of the body frame
    keep = np.abs(nodes[:, axis]) < 0.9 * 2 * R  # no node on the caps past 1.8 R (farthest: 1.85 R)
    trimmed = make_template(np.asarray(base.phi[0]), np.asarray(base.origin[0]), float(base.spacing[0]),
                            nodes[keep], np.asarray(base.node_weight[0])[keep], float(base.volume[0]),
                            np.asarray(base.inertia[0]) / float(base.density[0]),
                            density=float(base.density[0]))
    r_nodes = float(trimmed.radius[0])
    assert r_nodes < 1.9 * R and float(trimmed.reach[0]) > 1.99 * R
    from granjax.shape import sphere

    tmpl = stack([trimmed, sphere(0.5 * R, n_nodes=200)])
    overlap = 0.05 * R  # the small sphere presses 0.05 R into the tip: its nodes sit past r_nodes
    x = np.zeros((2, 3))
    x[1, axis] = 2 * R + 0.5 * R - overlap
    s = dem.init_state(x, tmpl, orientation=np.tile([1.0, 0, 0, 0], (2, 1)), template=[0, 1])
    p = dem.make_params(3, dt=1e-7, k_n=1e9, gravity=[0.0] * 3)
    nphase = jax.jit(lambda st, cc, tt: narrow.narrow_phase(st, cc, tt, p))
    c = dem.BroadPhase(tmpl, skin=0.1 * R, verbose=False).build(s, p)
    culled = nphase(s, c, tmpl)
    full = nphase(s, _full_contacts(c, tmpl), _unculled(tmpl))
    f_full = np.asarray(full.f_el)
    assert np.abs(f_full).max() > 0  # they touch
    # the same nonzero terms in the same order: float64 round-off of the sums (1e-12)
    np.testing.assert_allclose(np.asarray(culled.f_el), f_full, rtol=0, atol=1e-12 * np.abs(f_full).max())
    # the check can fail: culled at the farthest node's radius, the contact is lost
    blind = tmpl.replace(reach=tmpl.radius, cover_radius=jnp.minimum(tmpl.cover_radius,
                                                                     tmpl.radius[:, None]))
    c_blind = dem.BroadPhase(blind, skin=0.1 * R, verbose=False).build(s, p)
    lost = np.asarray(nphase(s, c_blind, blind).f_el)
    assert np.abs(lost).max() < 0.5 * np.abs(f_full).max()


def test_solid_cover_of_a_round_grain_is_its_bounding_sphere():
    from granjax.shape import sphere

    t = sphere(R)
    np.testing.assert_array_equal(np.asarray(t.cover_center), np.zeros((1, 1, 3)))
    assert float(t.cover_radius[0, 0]) == float(t.reach[0])


def test_block_order_makes_compact_blocks(rng):
    from granjax.shape.templates import fibonacci_sphere

    nodes = fibonacci_sphere(402)
    perm = block_order(nodes, 16)
    assert sorted(perm.tolist()) == list(range(402))

    def mean_block_radius(p):
        r = []
        for k in range(0, p.shape[0] - 16 + 1, 16):
            b = p[k:k + 16]
            c = 0.5 * (b.min(0) + b.max(0))
            r.append(np.linalg.norm(b - c, axis=1).max())
        return np.mean(r)

    # 16 of 402 nodes cover 4 % of the unit sphere: a round patch would have radius 0.40;
    # bisection cuts boxes, not discs (measured 0.51); consecutive nodes of a random order
    # spread over the whole sphere (radius ~1)
    assert mean_block_radius(nodes[perm]) < 0.6
    assert mean_block_radius(nodes[rng.permutation(402)]) > 0.9
    # make_template keeps weights with their nodes
    from granjax.shape import sphere

    t = sphere(R, n_nodes=402)
    np.testing.assert_allclose(np.asarray(t.nodes[0]), R * nodes[perm], rtol=0, atol=1e-15)


def _wall_reference(s, tmpl, p):
    """Every node of every grain against every wall: (f_el [N, W, d], delta [N, W], energy)."""
    from granjax.dem import laws
    from granjax.dem.integrate import rotation_matrix

    rot = jax.vmap(rotation_matrix)(s.orientation)
    xw = s.x[:, None, :] + jnp.einsum("nab,mb->nma", rot, tmpl.nodes[0])  # [N, M, d]
    sd, nrm = jax.vmap(lambda wall: jax.vmap(jax.vmap(
        lambda y: walls.signed_distance(wall, y)))(xw))(p.walls)  # [W, N, M]
    pen = jnp.maximum(-sd, 0.0)
    if p.law == "node":
        t, _, e = laws.traction(pen, p.k_n, p.hertz_exponent)
        w = tmpl.node_weight[0]
        f = jnp.sum((t * w)[..., None] * nrm, 2)
        energy = jnp.sum(e * w, 2)
        delta = pen.max(2)
    else:
        k = jnp.argmax(pen, 2)
        delta = jnp.take_along_axis(pen, k[..., None], 2)[..., 0]
        nk = jnp.take_along_axis(nrm, k[..., None, None], 2)[..., 0, :]
        f = p.k_n * delta[..., None] * nk
        energy = 0.5 * p.k_n * delta ** 2
    return (np.asarray(jnp.transpose(f, (1, 0, 2))), np.asarray(delta.T), np.asarray(energy.T))


def test_wall_phase_culling_keeps_every_contributing_node(rng):
    tmpl = ellipsoid(2 * R, R, R, spacing=R / 5)
    n = 6
    x, ori = _cluster(3, n, rng, 4.5 * R)
    # even grains press into the floor by 2 % of R at their lowest node, odd ones float 0.3 R
    from granjax.dem.integrate import rotation_matrix

    low = np.array([np.min(np.asarray(rotation_matrix(jnp.asarray(q)) @ tmpl.nodes[0].T)[2])
                    for q in ori])
    x[:, 2] = -low + np.where(np.arange(n) % 2 == 0, -0.02, 0.3) * R
    box = walls.box([-3 * R, -3 * R, 0.0], [12 * R, 12 * R, 20 * R], open_top=True)
    k = -(-tmpl.max_nodes // NODE_BLOCK[3])
    for law in ("node", "point"):
        p = dem.make_params(3, dt=1e-7, k_n=1e9 if law == "node" else 1e4, law=law,
                            gravity=[0.0, 0.0, -9.81], walls=box)
        s = dem.init_state(x, tmpl, orientation=ori)
        culled = jax.jit(narrow.wall_phase, static_argnums=3)(s, tmpl, p, n * box.n_walls * k)
        assert int(culled.nodes.n_triples) < n * box.n_walls * k / 4  # the culling does cull
        f, delta, energy = _wall_reference(s, tmpl, p)
        assert np.sum(delta > 0) >= n // 2
        # float64 sums of the same nonzero terms (the reference sums in another order)
        for name, a, b in (("f_el", culled.f_el, f), ("delta", culled.delta, delta),
                           ("energy", culled.energy, energy)):
            np.testing.assert_allclose(np.asarray(a), b, rtol=0, atol=1e-12 * np.abs(b).max(),
                                       err_msg=name)


def test_wall_list_keeps_every_node_that_can_touch_before_it_goes_stale(rng):
    """The wall phase's node list (nodes within margin + skin/2 of their wall at the build)
    is exact while no body point has moved by skin/2 and no wall has changed."""
    tmpl = ellipsoid(2 * R, R, R, spacing=R / 5)
    n = 6
    x, ori = _cluster(3, n, rng, 4.5 * R)
    from granjax.dem.integrate import rotation_matrix

    low = np.array([np.min(np.asarray(rotation_matrix(jnp.asarray(q)) @ tmpl.nodes[0].T)[2])
                    for q in ori])
    # all grains hover 0.3 skin above the floor: none touches at the build
    skin = 0.2 * R
    x[:, 2] = -low + 0.3 * skin
    box = walls.box([-3 * R, -3 * R, 0.0], [12 * R, 12 * R, 20 * R], open_top=True)
    k = -(-tmpl.max_nodes // NODE_BLOCK[3])
    cap = n * box.n_walls * k
    p = dem.make_params(3, dt=1e-7, k_n=1e9, gravity=[0.0, 0.0, -9.81], walls=box)
    s = dem.init_state(x, tmpl, orientation=ori)
    wl = culling.fresh_wall_list(s, tmpl, box, 0.0, skin, cap, cap * NODE_BLOCK[3])
    assert 0 < int(wl.count) < cap  # nodes near the floor listed, most nodes not
    phase = jax.jit(narrow.wall_phase, static_argnums=(3, 4))
    assert float(np.max(np.asarray(phase(s, tmpl, p, cap, wl.row.shape[0], wl).delta))) == 0.0
    # every grain drops by 0.45 skin: the lowest nodes now press 0.15 skin into the floor
    s1 = s.replace(x=s.x - jnp.asarray([0.0, 0.0, 0.45 * skin]))
    assert not bool(culling.wall_list_stale(s1, wl, tmpl, box))
    moved = phase(s1, tmpl, p, cap, wl.row.shape[0], wl)
    assert int(moved.nodes.count) == int(wl.count)  # the list was reused, not rebuilt
    f, delta, energy = _wall_reference(s1, tmpl, p)
    assert np.sum(delta > 0) == n
    # float64 sums of the same nonzero terms (the reference sums in another order)
    for name, a, b in (("f_el", moved.f_el, f), ("delta", moved.delta, delta),
                       ("energy", moved.energy, energy)):
        np.testing.assert_allclose(np.asarray(a), b, rtol=0, atol=1e-12 * np.abs(b).max(),
                                   err_msg=name)
    # the check can fail: a list built with a tenth of the skin misses the new contacts
    thin = culling.fresh_wall_list(s, tmpl, box, 0.0, 0.1 * skin, cap, wl.row.shape[0])
    missed = phase(s1, tmpl, p, cap, wl.row.shape[0], thin.replace(skin=wl.skin))
    assert float(np.abs(np.asarray(missed.f_el) - f).max()) > 0.5 * np.abs(f).max()
    # a wall that moved makes the list stale
    raised = box.replace(point=box.point.at[0, 2].add(1e-3 * skin))
    assert bool(culling.wall_list_stale(s, wl, tmpl, raised))


def test_block_buffer_overflow_reallocates_and_matches(rng):
    tmpl = ellipse(2 * R, R, n_nodes=96)
    x, ori = _cluster(2, 9, rng, 2.6 * R)
    s = dem.init_state(x, tmpl, orientation=ori)
    p = dem.make_params(2, dt=1e-7, k_n=1e9, gravity=[0.0, 0.0])
    kw = dict(n_steps=40, rest=None, chunk=40, checks=dem.Checks(dt=False, overlap=False),
              verbose=False)
    small = dem.run(s, tmpl, p, capacities=dem.Capacities(blocks=1), **kw)
    info = small[2]
    assert any(r[0] == "blocks" and r[1] == 1 for r in info.reallocations)
    assert info.capacities.blocks > 1
    # A run that never overflows, with the buffers the recovered run ended with (so the
    # same compiled program: the comparison is of the recovery, not of two buffer sizes)
    big = dem.run(s, tmpl, p, capacities=info.capacities, **kw)
    assert big[2].reallocations == [] and big[2].redone_chunks == 0
    np.testing.assert_array_equal(np.asarray(small[0].x), np.asarray(big[0].x))
