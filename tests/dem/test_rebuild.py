"""The contact-list rebuild inside the compiled chunk and the compacted wall phase."""

import importlib

import pytest

import numpy as np
import jax
import jax.numpy as jnp

from granjax import dem
from granjax.dem import broad, culling, narrow, sizing, walls
from granjax.shape import disk, ellipse

run_mod = importlib.import_module("granjax.dem.run")
R = 0.01


def _gas(n_side=5, seed=0, speed=0.05):
    rng = np.random.default_rng(seed)
    tmpl = ellipse(1.4 * R, 0.7 * R, n_nodes=48)
    g = np.arange(n_side) * 3.2 * R
    x = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    s = dem.init_state(x, tmpl, orientation=rng.uniform(0, 2 * np.pi, len(x)),
                       v=rng.normal(scale=speed, size=(len(x), 2)))
    p = dem.make_params(2, dt=2e-5, k_n=1e8, mu=0.5, e_n=0.5, e_t=0.5, gravity=[0, -9.81],
                        walls=walls.box([-2 * R, -2 * R], [16 * R, 16 * R]))
    return s, tmpl, p


def test_device_rebuild_equals_host_build_and_carries_history():
    s, tmpl, p = _gas()
    bp = dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False)
    c0 = bp.build(s, p)
    # Give every listed pair a distinct tangential history, then move the grains.
    n = s.n_grains
    valid = np.asarray(c0.pairs[:, 0]) < n
    ft = jnp.where(jnp.asarray(valid)[:, None],
                   jnp.arange(c0.capacity, dtype=s.x.dtype)[:, None] * jnp.ones((1, 2)), 0.0)
    c0 = c0.replace(ft=ft)
    rng = np.random.default_rng(3)
    s1 = s.replace(x=s.x + jnp.asarray(rng.normal(scale=0.4 * R, size=s.x.shape)))
    nb, lo, hi = bp.device_carry()
    radius = tmpl.culling_radius[s1.template]
    dev, nb1, ok = jax.jit(broad.device_rebuild)(s1, c0, nb, lo, hi, radius)
    host = bp.build(s1, p, old=c0)
    assert bool(ok)
    np.testing.assert_array_equal(np.asarray(dev.pairs), np.asarray(host.pairs))
    np.testing.assert_array_equal(np.asarray(dev.ft), np.asarray(host.ft))  # same key matching
    np.testing.assert_array_equal(np.asarray(dev.x_ref), np.asarray(s1.x))
    assert int(dev.needs.pairs) == int(host.needs.pairs) and not bool(dev.stale)
    # Pairs kept across the rebuild kept their history; new pairs start at zero.
    old = {tuple(k): float(f[0]) for k, f in zip(np.asarray(c0.pairs), np.asarray(ft)) if k[0] < n}
    for k, f in zip(np.asarray(dev.pairs), np.asarray(dev.ft)):
        if k[0] < n:
            assert f[0] == old.get(tuple(k), 0.0)


def test_device_rebuild_refuses_when_a_buffer_must_grow():
    s, tmpl, p = _gas()
    # A pair list sized for the gas (an automatic one has room for a dense packing).
    needed = int(dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False).build(s, p).needs.pairs)
    bp = dem.BroadPhase(tmpl, skin=0.5 * R, capacities=dem.Capacities(pairs=needed + 2),
                        verbose=False)
    c0 = bp.build(s, p)
    # Squeeze the grains together: more pairs than the list's capacity.
    s1 = s.replace(x=0.5 * s.x)
    nb, lo, hi = bp.device_carry()
    dev, _, ok = jax.jit(broad.device_rebuild)(s1, c0.replace(stale=jnp.ones((), bool)), nb,
                                                 lo, hi, tmpl.culling_radius[s1.template])
    assert not bool(ok)
    np.testing.assert_array_equal(np.asarray(dev.pairs), np.asarray(c0.pairs))  # untouched
    assert bool(dev.stale)  # still stale: the host must rebuild (and reallocate)


def test_in_chunk_rebuilds_reproduce_the_host_rebuild_path():
    # The same 600 steps once with rebuilds inside the chunk and once stopping at every
    # stale list for a host rebuild: identical pair lists at every step → identical states
    # (deterministic reductions), to round-off. Speeds ~0.5 m/s: several skins in 12 ms.
    s, tmpl, p = _gas(speed=0.5)
    bp = dem.BroadPhase(tmpl, skin=0.3 * R, verbose=False)
    c = bp.build(s, p)
    # the forces before the first step from the same program run for one step with dt = 0,
    # as `dem.run` does (nothing moves): one program to compile, not two
    s0 = run_mod.run_chunk(s, c, tmpl, p.replace(dt=jnp.zeros_like(p.dt)), 1,
                            bp.device_carry(), n=600)[0]
    s = s.replace(force=s0.force, torque=s0.torque)
    s_dev, c_dev, done, _, _, rebuilt, *_ = run_mod.run_chunk(s, c, tmpl, p, 600,
                                                           bp.device_carry(), n=600)
    assert int(done) == 600 and int(rebuilt) >= 3  # the gas moved several skins
    bp2 = dem.BroadPhase(tmpl, skin=0.3 * R, verbose=False)
    c2 = bp2.build(s, p)
    s2, steps, host_rebuilds = s, 0, 0
    while steps < 600:
        s2, c2, k, *_ = run_mod.run_chunk(s2, c2, tmpl, p, 600 - steps, None, n=600)
        steps += int(k)
        if bool(c2.stale):
            c2 = bp2.build(s2, p, old=c2)
            host_rebuilds += 1
    assert host_rebuilds == int(rebuilt)
    np.testing.assert_allclose(np.asarray(s_dev.x), np.asarray(s2.x), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(s_dev.v), np.asarray(s2.v), rtol=0, atol=1e-9)


def test_wall_phase_evaluates_only_blocks_within_reach_and_overflows_loudly():
    from granjax.shape.templates import NODE_BLOCK

    tmpl = disk(R, n_nodes=64)
    # grain 0 presses the floor, grain 1 touches nothing, grain 2 is in a corner (2 walls)
    x = [[5 * R, 0.99 * R], [5 * R, 5 * R], [0.995 * R, 0.995 * R]]
    s = dem.init_state(x, tmpl)
    box = walls.box([0, 0], [10 * R, 10 * R])
    p = dem.make_params(2, dt=1e-6, k_n=1e8, gravity=[0, 0], walls=box)
    # Triples (grain, wall, block of 8 nodes) within reach: a block's bounding sphere (8
    # of 64 nodes on the circle: chord half-length R sin(7π/64), centre at R cos(7π/64)
    # from the grain's) reaches a wall it is closer to than its radius. By hand: counted
    # from the block geometry in numpy.
    k = 64 // NODE_BLOCK[2]
    nodes = np.asarray(tmpl.nodes[0]).reshape(k, NODE_BLOCK[2], 2)
    centre = 0.5 * (nodes.min(1) + nodes.max(1))
    rho = np.linalg.norm(nodes - centre[:, None], axis=-1).max(1)
    expect = 0
    for xi in np.asarray(x):
        c = xi + centre  # orientation 0
        dist = np.stack([c[:, 0], c[:, 1], 10 * R - c[:, 0], 10 * R - c[:, 1]], 1)
        expect += int(np.sum(dist < rho[:, None]))
    needed = int(jax.jit(culling.count_wall_candidates)(s, tmpl, box, 0.0))
    assert needed == expect and 0 < needed < 3 * 4 * k
    # (compiled: op by op every primitive of the wall phase compiles on its own, ~30 s)
    wall_phase = jax.jit(narrow.wall_phase, static_argnums=3)
    full = wall_phase(s, tmpl, p, 3 * 4 * k)  # room for every triple
    tight = wall_phase(s, tmpl, p, needed)  # exactly the triples within reach
    assert int(tight.nodes.n_triples) == needed
    for a, b in ((full.f_el, tight.f_el), (full.torque_i, tight.torque_i),
                 (full.delta, tight.delta), (full.energy, tight.energy)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    f = np.asarray(tight.f_el)
    assert f[0, 2, 1] > 0 and np.all(f[1] == 0)  # floor pushes grain 0 up; grain 1 free
    assert f[2, 0, 0] > 0 and f[2, 2, 1] > 0  # corner grain: left wall and floor
    # Too small a buffer: the run reports it, reallocates, and ends like a roomy run.
    out_small = dem.run(s, tmpl, p, n_steps=50, rest=None, chunk=50,
                        capacities=dem.Capacities(walls=1), verbose=False)
    grown = [r for r in out_small[2].reallocations if r[0] == "walls"]
    assert grown and grown[0][1] == 1 and grown[0][2] >= int(np.ceil(1.5 * needed)) + 16
    # The roomy run starts with the grown buffer (room for every triple in reach from the
    # start; it reuses the programs compiled for it) and never reallocates.
    out_big = dem.run(s, tmpl, p, n_steps=50, rest=None, chunk=50,
                      capacities=dem.Capacities(walls=out_small[2].capacities.walls), verbose=False)
    assert out_big[2].capacities.walls >= needed and not out_big[2].reallocations
    np.testing.assert_allclose(np.asarray(out_small[0].x), np.asarray(out_big[0].x),
                               rtol=0, atol=1e-15)


def test_automatic_buffers_of_a_gas_have_room_for_its_packing():
    # The 25 ellipses of the gas, then packed aligned on the 2a × 2b rectangular lattice
    # (touching along both axes, φ = π/4): the automatic pair list sized from the gas
    # holds every pair in reach of the packing, so a run that packs does not reallocate
    # it (each reallocation recompiles the chunk). A user-given capacity is kept.
    s, tmpl, p = _gas()
    bp = dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False)
    gas = bp.build(s, p)
    g = np.arange(5)
    packed = np.stack(np.meshgrid(2.8 * R * g, 1.4 * R * g), -1).reshape(-1, 2)
    s_packed = s.replace(x=jnp.asarray(packed), orientation=jnp.zeros(25))
    need = int(dem.BroadPhase(tmpl, skin=0.5 * R, capacities=dem.Capacities(pairs=1),
                              verbose=False).build(s_packed, p).needs.pairs)
    assert int(gas.needs.pairs) < need <= gas.capacity
    assert gas.capacities.blocks >= sizing.BLOCKS_PER_PAIR[2] * gas.capacity
    # The node-level buffers too (`sizing.gas_sizes`): every block, cover node, listed
    # node, wall triple and wall node the packing needs fits the gas's buffers (each
    # growth on the way would recompile the chunk). The packing, shifted onto the floor
    # and against the left wall, touches two walls. Room at most 4 × the need: the 2D
    # constants (sizing.GAS_*) leave 1.1–1.7 × room on their calibration's rest states,
    # this small packing adds the fixed minimums (64 wall triples), and a buffer is also
    # evaluated every step, so room beyond that is cost.
    on_walls = s_packed.replace(x=s_packed.x + jnp.asarray([-0.6 * R, -1.3 * R]))
    bp_packed = dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False)
    packed = bp_packed.build(on_walls, p)
    # the gas is one at the node level (floors), the packing is not (sized from its needs)
    assert bp.gas is not None and bp_packed.gas is None
    reach = culling.SOFT_MARGIN * float(p.smooth_eps) + 0.5 * R  # as the build counts them
    walls_need = int(jax.jit(culling.count_wall_candidates)(on_walls, tmpl, p.walls, reach))
    for need, room in ((packed.needs.blocks, gas.capacities.blocks),
                       (packed.needs.cover, gas.capacities.cover),
                       (packed.needs.nodes, gas.capacities.nodes),
                       (walls_need, gas.capacities.walls),
                       (packed.needs.wall_nodes, gas.capacities.wall_nodes)):
        assert 0 < int(need) <= room <= 4 * int(need), (int(need), room)
    room = int(gas.needs.pairs) + 3  # < the dense estimate: kept as given
    assert dem.BroadPhase(tmpl, skin=0.5 * R, capacities=dem.Capacities(pairs=room),
                          verbose=False).build(s, p).capacity == room < gas.capacity


def test_automatic_buffers_grow_together_and_by_the_measured_node_density():
    s, tmpl, p = _gas()
    bp = dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False)
    c = bp.build(s, p)
    ncap, bcap, wcap = c.capacities.nodes, c.capacities.blocks, c.capacities.walls
    # Nodes overflow at 2 nodes per block in reach: the node buffer becomes that density ×
    # the block buffer; the wall buffer, filled over 3/4, grows in the same reallocation;
    # the block buffer (half full) is kept.
    assert not bp.grow({"nodes": ncap, "blocks": bcap // 2, "walls": wcap})  # nothing overflows
    assert bp.grow({"nodes": ncap + 1, "blocks": bcap // 2, "walls": int(0.8 * wcap) + 1})
    assert bp.capacities.blocks == bcap
    assert bp.capacities.nodes == max(int(np.ceil(1.5 * (ncap + 1))) + 64,
                                   int(np.ceil((ncap + 1) / (bcap // 2) * bcap)))
    assert bp.capacities.walls == max(int(np.ceil(1.5 * (int(0.8 * wcap) + 1))) + 16, 2 * wcap)
    assert [r[0] for r in bp.reallocations] == ["nodes", "walls"]
    # User-given sizes grow only when they overflow, to 1.5 × the need.
    user = dem.BroadPhase(tmpl, skin=0.5 * R,
                          capacities=dem.Capacities(nodes=100, blocks=50, walls=40),
                          verbose=False)
    user.build(s, p)
    assert user.grow({"nodes": 101, "blocks": 49, "walls": 39})
    assert (user.capacities.nodes, user.capacities.blocks, user.capacities.walls) == (
        int(np.ceil(1.5 * 101)) + 64, 50, 40)


@pytest.mark.parametrize("dim, periodic", [(2, False), (3, True)])
def test_host_sized_list_equals_jax_md_allocate(dim, periodic):
    # `BroadPhase._sized_list` sizes jax-md's list with numpy on the host instead of calling
    # jax-md's op-by-op `allocate`. With the same extra capacity and no dense-packing floor
    # the sizes must be exactly allocate's (cell capacity: the fullest cell of jax-md's hash
    # × 1.5 + extra; pair capacity: the pairs within the cutoff × 1.5 + N × extra, from a
    # k-d tree with the minimum image on the periodic axis), and the list the same pairs.
    from granjax.shape import sphere

    rng = np.random.default_rng(3)
    tmpl = disk(R, n_nodes=32) if dim == 2 else sphere(R, n_nodes=50)
    n, length = 80, (20 if dim == 2 else 10) * R  # ~2–4 partners within the cutoff each
    x = rng.uniform(0, length, (n, dim))  # a random gas (overlaps do not matter here)
    p = dem.make_params(dim, dt=1e-5, k_n=1e6,
                        period=(length,) + (None,) * (dim - 1) if periodic else None)
    bp = dem.BroadPhase(tmpl, skin=0.2 * R, verbose=False)
    bp.set_period(p, dim)
    bp.allocate(x)  # the cell box and jax-md's functions
    ours = bp.sized_list(x, 2, 0.0, {})
    ref = bp.jax_md_allocate(x, extra_capacity=2)
    assert not bool(ours.did_buffer_overflow) and not bool(ref.did_buffer_overflow)
    assert ours.cell_list_capacity == ref.cell_list_capacity
    assert ours.max_occupancy == ref.max_occupancy
    listed = lambda nb: {tuple(c) for c in np.asarray(nb.idx).T if c[0] < n}
    assert listed(ours) == listed(ref)
    assert len(listed(ours)) > n // 2  # enough pairs within the cutoff to mean something


def test_unbuilt_lists_reuse_their_traced_shapes_exactly():
    # `_unbuilt` traces a list builder once per abstract signature and reuses the shapes.
    # A reused entry must be exactly what tracing the builder again gives (pytree type,
    # every leaf's shape and dtype), carry the skin and Lipschitz bound of *this* call, and
    # a new capacity must give a new entry: exact checks, no tolerance.
    s, tmpl, p = _gas()
    bp = dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False)
    c = bp.build(s, p)
    s2 = s.replace(x=s.x + 0.1 * R)  # other values, same signature
    kw = dict(block_capacity=c.capacities.blocks, cover_capacity=c.capacities.cover,
              node_capacity=c.capacities.nodes)
    args = lambda st: (st, c.pairs, tmpl, 0.0, None)
    culling.UNBUILT_SHAPES.clear()
    a = culling.unbuilt(culling.fresh_node_list, *args(s), skin=0.1 * R, lip=1.0, **kw)
    assert len(culling.UNBUILT_SHAPES) == 1
    b = culling.unbuilt(culling.fresh_node_list, *args(s2), skin=0.2 * R, lip=2.0, **kw)
    assert len(culling.UNBUILT_SHAPES) == 1  # reused
    ref = jax.eval_shape(lambda st: culling.fresh_node_list(*args(st), skin=0.2 * R, lip=2.0,
                                                            **kw), s2)
    assert jax.tree.structure(b) == jax.tree.structure(ref)
    for x, y in zip(jax.tree.leaves(b), jax.tree.leaves(ref)):
        assert (x.shape, x.dtype) == (y.shape, y.dtype)
    as_dtype = lambda v, leaf: float(np.asarray(v, leaf.dtype))
    assert float(a.skin) == as_dtype(0.1 * R, a.skin) and float(b.skin) == as_dtype(0.2 * R, b.skin)
    assert float(a.lip) == 1.0 and float(b.lip) == 2.0
    assert not bool(b.valid) and int(b.count) == 0
    kw["node_capacity"] += 8
    d = culling.unbuilt(culling.fresh_node_list, *args(s), skin=0.1 * R, lip=1.0, **kw)
    assert len(culling.UNBUILT_SHAPES) == 2 and d.slot.shape[0] == b.slot.shape[0] + 8
