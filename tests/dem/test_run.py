"""The driver: rest, overflow recovery, compile counts, removal, NaN stop, bad input, batches."""

import importlib
import warnings

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from granjax import dem
from granjax.dem import walls
from granjax.shape import disk, sphere, stack

run_mod = importlib.import_module("granjax.dem.run")
R = 0.01
FLOOR = 2  # walls.box order: x = lo, x = hi, y = lo (floor), y = hi


def _pile(n_side=3):
    tmpl = disk(R, n_nodes=64)
    xs = [[(i - 1) * 2.3 * R + (0.2 * R if j % 2 else 0.0), R * 1.1 + j * 2.3 * R]
          for j in range(n_side) for i in range(n_side)]
    s = dem.init_state(np.array(xs), tmpl)
    p = dem.make_params(2, dt=5e-5, k_n=1e8, mu=0.5, e_n=0.4, e_t=0.5, local_damping=0.3,
                        walls=walls.box([-3.6 * R, 0.0], [3.6 * R, 20 * R]))
    return s, tmpl, p


@pytest.fixture(scope="module")
def settled():
    s, tmpl, p = _pile()
    out = dem.run(s, tmpl, p, chunk=1000, max_steps=40000, verbose=False)
    return s, tmpl, p, out


def test_pile_reaches_rest(settled):
    s0, tmpl, p, (s, c, info) = settled
    assert info.reached_rest
    assert info.steps < 40000
    assert info.rebuilds >= 1  # the grains fell farther than the skin: the list was rebuilt
    # Re-evaluate the criteria independently at the final state.
    ke = float(dem.kinetic_energy(s, tmpl))
    m = float(tmpl.mass[0])
    assert ke < 1e-4 * 9 * m * 9.81 * R
    unb = float(jax.jit(dem.unbalanced_force_ratio)(s, c, tmpl, p))
    assert unb < 0.01
    # Global balance: the walls carry the pile's weight (floor + side-wall friction), up to
    # the residual net forces, whose sum is bounded by N · unb · mean|F_c|.
    cf = jax.jit(dem.contact_forces)(s, c, tmpl, p)
    # A build that leaves its lists to the program that uses them (`defer_lists`, what `run`
    # does once the buffers are sized) gives the same forces as lists built on the host,
    # and the same program serves both (equal pytree types: one compile).
    bp = info.broad_phase
    host = bp.build(s, p, old=c)
    deferred = bp.build(s, p, old=c, defer_lists=True)
    assert not bool(deferred.nodes.valid) and not bool(deferred.wall_nodes.valid)
    assert bool(host.nodes.valid) and bool(host.wall_nodes.valid)
    before = dem.contact_forces._cache_size()
    cf_host = dem.contact_forces(s, host, tmpl, p)
    cf_def = dem.contact_forces(s, deferred, tmpl, p)
    assert dem.contact_forces._cache_size() - before <= 1
    for name in ("force", "wall_force", "grain_normal", "touching"):  # the same lists: exact
        np.testing.assert_array_equal(np.asarray(getattr(cf_def, name)),
                                      np.asarray(getattr(cf_host, name)), err_msg=name)
    wall_up = np.asarray(cf.wall_force)[..., 1].sum()
    fc = np.concatenate([np.linalg.norm(np.asarray(cf.force), axis=-1)[np.asarray(cf.touching)],
                         np.linalg.norm(np.asarray(cf.wall_force), axis=-1)[np.asarray(cf.wall_touching)]])
    weight = 9 * m * 9.81
    assert abs(wall_up - weight) <= 9 * unb * fc.mean() + 1e-9 * weight
    assert np.asarray(cf.wall_force)[:, FLOOR, 1].sum() > 0.9 * weight  # mostly on the floor
    assert np.all(np.asarray(cf.grain_normal) > 0)


@pytest.mark.slow
def test_overflow_recovers_and_compiles_once_per_capacity(settled, monkeypatch):
    s0, tmpl, p, (s_ref, _, info_ref) = settled
    before = run_mod.TRACE_COUNT["chunk"]
    bp = dem.BroadPhase(tmpl, skin=0.2 * R, capacities=dem.Capacities(pairs=1, nodes=4),
                        verbose=False)
    host_lists = {"nodes": 0, "walls": 0}  # host-side list builds (each a program to compile)

    def counted(kind, fn):
        def call(*a, **k):
            host_lists[kind] += 1
            return fn(*a, **k)
        return call

    bp._node_list = counted("nodes", bp._node_list)
    bp._wall_list = counted("walls", bp._wall_list)
    s1, c1, info = dem.run(s0, tmpl, p, chunk=1000, max_steps=40000, broad_phase=bp)
    kinds = [r[0] for r in info.reallocations]
    assert "pairs" in kinds and "nodes" in kinds  # both overflows happened, loudly recorded
    assert info.redone_chunks >= 1
    # Only the first build sized a list on the host (the wall list; the node list's size was
    # given); every rebuild after a growth left both to the chunk (`defer_lists`).
    assert host_lists == {"nodes": 0, "walls": 1}
    # One trace per (pair, node, block and wall capacity, neighbour-list) combination:
    # the initial one plus one per recorded reallocation at most (static shapes and the
    # jax-md list's cell box; nothing else retraces).
    traces = run_mod.TRACE_COUNT["chunk"] - before
    assert 2 <= traces <= 1 + len(info.reallocations)
    # The recovered run is the same computation as one that never overflowed
    # (deterministic reductions; the overflowed chunk is redone from its start state).
    if (info.capacities.pairs, info.capacities.nodes, info.capacities.blocks) == (
            info_ref.capacities.pairs, info_ref.capacities.nodes, info_ref.capacities.blocks):
        np.testing.assert_allclose(np.asarray(s1.x), np.asarray(s_ref.x), atol=1e-12)
    assert info.reached_rest
    # Same capacities again: no new compilation.
    mid = run_mod.TRACE_COUNT["chunk"]
    again = dict(chunk=1000, n_steps=2000, rest=None, verbose=False,
                 capacities=info.capacities.replace(wall_nodes=info.capacities.wall_nodes or None))
    s_again = dem.run(s0, tmpl, p, **again)[0]
    assert run_mod.TRACE_COUNT["chunk"] == mid
    # Every growth compiles new shapes, and on the CPU each program holds ~1,000 memory
    # maps: a long run must not keep them all (a 3D settling benchmark that regrew its
    # buffers ~40 times died at the kernel's map limit). With the bound at 1 the cached
    # programs (one per capacity above) are dropped: the same run compiles once more,
    # keeps at most 2 programs and computes exactly the same thing.
    assert run_mod.run_chunk._cache_size() > 1
    monkeypatch.setattr(run_mod, "MAX_CACHED_PROGRAMS", 1)
    s_bounded = dem.run(s0, tmpl, p, **again)[0]
    assert run_mod.TRACE_COUNT["chunk"] > mid  # dropped, so compiled again
    assert run_mod.run_chunk._cache_size() <= 2
    np.testing.assert_array_equal(np.asarray(s_bounded.x), np.asarray(s_again.x))


def test_removal_without_recompiling(settled):
    _, tmpl, p, (s, c, info) = settled
    top = int(np.argmax(np.asarray(s.x)[:, 1]))
    s2 = dem.remove(s, [top])
    # Warm-up with the settled pile's shapes (an earlier test may have evicted them).
    dem.run(s, tmpl, p, contacts=c, broad_phase=info.broad_phase, chunk=1000, n_steps=1000,
            rest=None, verbose=False)
    before = run_mod.TRACE_COUNT["chunk"]
    s3, c3, info3 = dem.run(s2, tmpl, p, contacts=c, broad_phase=info.broad_phase, chunk=1000,
                            max_steps=20000, verbose=False)
    assert run_mod.TRACE_COUNT["chunk"] == before  # same shapes: nothing recompiled
    assert info3.reached_rest
    np.testing.assert_array_equal(np.asarray(s3.x)[top], np.asarray(s.x)[top])  # frozen
    cf = info3.forces  # the last step's forces at the returned state (no second program)
    pairs = np.asarray(cf.pairs)[np.asarray(cf.touching)]
    assert top not in pairs  # a removed grain touches nothing
    m = float(tmpl.mass[0])
    wall_up = np.asarray(cf.wall_force)[..., 1].sum()
    # The walls now carry 8 grains' weight (within the 1% rest imbalance, generously 3%).
    assert abs(wall_up - 8 * m * 9.81) / (8 * m * 9.81) < 0.03


def test_nan_stops_the_run_with_the_grain_index():
    s, tmpl, p = _pile()
    s = s.replace(f_ext=s.f_ext.at[4, 0].set(1e307))
    with pytest.raises(FloatingPointError, match="grain 4"):
        dem.run(s, tmpl, p, chunk=200, n_steps=400, rest=None, verbose=False)


def test_bad_inputs():
    s, tmpl, p = _pile()
    with pytest.raises(ValueError, match="initial overlap of grains"):
        dem.run(s.replace(x=s.x.at[1].set(s.x[0] + jnp.array([1.5 * R, 0.0]))), tmpl, p,
                n_steps=1, verbose=False)
    with pytest.raises(ValueError, match="exceeds the critical time step"):
        dem.run(s, tmpl, p.replace(dt=jnp.asarray(1.0)), n_steps=1, verbose=False)
    with pytest.warns(RuntimeWarning, match="critical time step"):
        run_mod.check_inputs(s, tmpl, p.replace(dt=jnp.asarray(1.0)),
                             dem.Checks(allow_unstable_dt=True))
    with pytest.raises(ValueError, match="mixed dimension"):
        stack([disk(R), sphere(R)])
    with pytest.raises(ValueError, match="templates are 2-D"):
        dem.init_state(np.zeros((2, 3)), tmpl)
    p3 = dem.make_params(3, dt=1e-5, k_n=1e8)
    with pytest.raises(ValueError, match="mixed dimensions"):
        dem.run(s, tmpl, p3, n_steps=1, verbose=False)
    with pytest.raises(ValueError, match="x contains NaN"):
        dem.init_state(np.array([[0.0, np.nan]]), tmpl)
    with pytest.raises(ValueError, match="grain 2"):
        dem.run(s.replace(v=s.v.at[2, 1].set(jnp.nan)), tmpl, p, n_steps=1, verbose=False)
    with pytest.raises(ValueError, match="k_n"):
        dem.make_params(2, dt=1e-5, k_n=float("nan"))
    with pytest.raises(ValueError, match="e_n"):
        dem.make_params(2, dt=1e-5, k_n=1.0, e_n=1.5)


def test_vmapped_batch_equals_individual_runs():
    # Three independent two-disk collisions with different restitution and stiffness,
    # as one vmapped computation with a leading batch axis.
    tmpl = disk(R, n_nodes=64)
    es, ks = [0.2, 0.6, 1.0], [1e9, 2e9, 3e9]
    bp = dem.BroadPhase(tmpl, skin=R, verbose=False)
    states, conts, params = [], [], []
    for e, k in zip(es, ks):
        s = dem.init_state([[0, 0], [2.05 * R, 0.3 * R]], tmpl, v=[[1.0, 0], [-1.0, 0]])
        p = dem.make_params(2, dt=2e-7, k_n=k, e_n=e, mu=0.3, gravity=[0, 0])
        c = bp.build(s, p)
        states.append(dem.refresh_forces(s, c, tmpl, p))
        conts.append(c)
        params.append(p)
    stack_tree = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)

    def n_steps(s, c, p):
        return jax.lax.fori_loop(0, 3000, lambda _, sc: dem.step(*sc, tmpl, p), (s, c))

    batched = jax.jit(jax.vmap(n_steps))(stack_tree(states), stack_tree(conts), stack_tree(params))
    single = jax.jit(n_steps)
    for b in range(3):
        sb, _ = single(states[b], conts[b], params[b])
        np.testing.assert_allclose(np.asarray(batched[0].v[b]), np.asarray(sb.v), atol=1e-12)
    # The batch members really differ (stiffness and restitution change the collision).
    v_out = np.asarray(batched[0].v)[:, 0, 0]
    assert np.ptp(v_out) > 0.05
