"""The engine's reliability checks (issue 33): runaway and tunnelling stop a run, buffers
and the cell list are bounded, superposed grains fail the overlap check, `remove` takes
indices or a mask and nothing else, `checked_step` keeps `step`'s contract, bad inputs
get clear errors, and none of it changes a number of a valid run.

Most runs share one compiled chunk (the 9-disk pile of `_pile`, chunk `CHUNK`): the time
step, the thresholds and the start are traced, so they compile nothing new.
"""

import importlib
import warnings

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from granjax import dem
from granjax.dem import walls
from granjax.shape import disk, stack
from granjax.shape.outline import from_outline

run_mod = importlib.import_module("granjax.dem.run")
R = 0.01
CHUNK = 100
TMPL = disk(R, n_nodes=64)


def _pile():
    """tests/dem/test_run.py's pile: 9 disks in a box, just above the floor."""
    xs = [[(i - 1) * 2.3 * R + (0.2 * R if j % 2 else 0.0), R * 1.1 + j * 2.3 * R]
          for j in range(3) for i in range(3)]
    s = dem.init_state(np.array(xs), TMPL)
    p = dem.make_params(2, dt=5e-5, k_n=1e8, mu=0.5, e_n=0.4, e_t=0.5, local_damping=0.3,
                        walls=walls.box([-3.6 * R, 0.0], [3.6 * R, 20 * R]))
    return s, p


@pytest.fixture(scope="module")
def fall():
    """The pile falling and settling for 2000 steps, no runaway check tripped."""
    s, p = _pile()
    return s, p, dem.run(s, TMPL, p, chunk=CHUNK, n_steps=2000, rest=None, verbose=False)


# ---------------------------------------------------------------- item 3: runaway, tunnelling

def test_fast_grain_stops_in_its_first_step_naming_grain_speed_and_safe_dt():
    s, p = _pile()
    s = s.replace(v=s.v.at[4].set(jnp.array([1e5, 3e4])))  # issue 33's runaway grain
    with pytest.raises(dem.RunawayError, match="grain 4") as err:
        dem.run(s, TMPL, p, chunk=CHUNK, n_steps=2, rest=None, verbose=False,
                checks=dem.Checks(max_energy_growth=None))  # the tunnelling check alone
    e = err.value
    assert isinstance(e, FloatingPointError)  # every blow-up is one
    assert e.step == 1 and e.grain == 4  # stopped after the first step, not 10^10× later
    # What the chunk measured, recomputed from the returned state (after step 1):
    v = np.asarray(e.state.v)[4]
    w = abs(float(e.state.w[4]))
    moved = np.linalg.norm(np.asarray(e.state.x)[4] - np.asarray(s.x)[4])
    move = moved / R + float(p.dt) * w  # centre + the spin's arc at the bounding radius
    np.testing.assert_allclose(e.details["move"], move, rtol=1e-5)
    np.testing.assert_allclose(e.details["speed"], np.linalg.norm(v), rtol=1e-6)
    f = dem.Checks().max_move  # ½ radius per step
    assert e.details["move"] > f and e.details["moved"] and not e.details["grew"]
    # ≥ 1e5 m/s for 5e-5 s: 5 m = 500 radii in one step
    assert moved >= 0.9 * 1e5 * float(p.dt)
    # The message names the speed bound at this dt and the dt this speed needs.
    msg = str(e)
    safe = f * R / (np.linalg.norm(v) + w * R)
    assert f"{f * R / float(p.dt):.3g} m/s" in msg
    assert f"dt <= {safe:.3g} s" in msg
    assert f"critical_dt = {dem.critical_dt(TMPL, p):.3g} s" in msg


def test_unstable_dt_ends_in_floating_point_error_naming_the_grain():
    # issue 33, item 8: dt ≈ 9 × critical_dt with allow_unstable_dt used to end, after
    # 100 s, in a JAX broadcast error (the cell list's int32 cell count overflowed).
    s, p = _pile()
    p = p.replace(dt=jnp.asarray(1e-2))
    assert 1e-2 > 5 * dem.critical_dt(TMPL, p)
    with pytest.warns(RuntimeWarning, match="critical time step"):
        with pytest.raises(FloatingPointError, match=r"grain \d+") as err:
            dem.run(s, TMPL, p, chunk=CHUNK, n_steps=5, rest=None, verbose=False,
                    checks=dem.Checks(allow_unstable_dt=True))
    assert err.value.step <= 5  # within a few steps


def test_energy_growth_without_a_source_stops_the_run():
    s, p = _pile()
    p = p.replace(dt=jnp.asarray(1e-2))  # unstable: the contacts pump energy in
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with pytest.raises(dem.RunawayError, match="kinetic \\+ elastic energy") as err:
            dem.run(s, TMPL, p, chunk=CHUNK, n_steps=5, rest=None, verbose=False,
                    checks=dem.Checks(allow_unstable_dt=True, max_move=None))
    d = err.value.details
    assert d["grew"] and not d["moved"]
    assert d["energy"] > 10 * d["budget"]  # the default factor
    # the measured energy holds the returned state's kinetic energy (+ elastic ≥ 0)
    ke = float(dem.kinetic_energy(err.value.state, TMPL))
    assert ke <= d["energy"] * (1 + 1e-5)
    # the start supplies: its elastic energy (none: no contact) + gravity's work, Σ m g Δy
    m = float(TMPL.mass[0])
    work = -m * 9.81 * float(np.sum(np.asarray(err.value.state.x)[:, 1] - np.asarray(s.x)[:, 1]))
    np.testing.assert_allclose(d["budget"], work, rtol=1e-4)


def test_valid_fall_is_far_from_the_thresholds(fall):
    s0, p, (s, c, info) = fall
    assert info.status is dem.RunStatus.STEPS_DONE and info.steps == 2000
    # Before the first impact every grain falls freely, at 0.7 g under Cundall's local
    # damping (c = 0.3 acts on the total force, gravity included), so K = 0.7 W exactly;
    # the bottom row lands after 0.1 R, where W = 9 m g 0.1 R and the floor 1e-4 · 9 m g R.
    np.testing.assert_allclose(info.max_energy_ratio, 0.7 * 0.1 / (0.1 + 1e-4), rtol=1e-3)
    # The top row falls at most 4.7 R (from 5.7 R to resting on the floor): v ≤ √(2 g 4.7 R)
    # = 0.96 m/s, 4.8e-3 radii per step of 5e-5 s; rolling adds at most as much again
    # (|ω| r ≤ v without slip).
    v_max = np.sqrt(2 * 9.81 * 4.7 * R)
    assert 0 < info.max_move < 2 * v_max * float(p.dt) / R


def test_checks_change_no_number():
    # The chunk without runaway checks (guard None: the program before the checks) and
    # with them: two compiled programs, the same arithmetic, bit-identical states.
    s, p = _pile()
    s, c, info = dem.run(s, TMPL, p, n_steps=0, chunk=CHUNK, rest=None, verbose=False)
    carry = info.broad_phase.device_carry()
    guard = run_mod.Guard(max_move=jnp.asarray(0.25, s.x.dtype),
                          growth=jnp.asarray(10.0, s.x.dtype), floor=jnp.zeros((), s.x.dtype),
                          k0=jnp.zeros((), s.x.dtype), x0=s.x, depth=jnp.zeros((), bool))
    plain = run_mod.run_chunk(s, c, TMPL, p, CHUNK, carry, None, n=CHUNK)
    checked = run_mod.run_chunk(s, c, TMPL, p, CHUNK, carry, guard, n=CHUNK)
    assert int(plain.done) == int(checked.done) == CHUNK
    assert not bool(checked.runaway.tripped)
    for name in ("x", "v", "w", "orientation", "force", "torque"):
        np.testing.assert_array_equal(np.asarray(getattr(checked.state, name)),
                                      np.asarray(getattr(plain.state, name)), err_msg=name)
    np.testing.assert_array_equal(np.asarray(checked.ke), np.asarray(plain.ke))


def test_runaway_grain_cannot_grow_the_cell_list_without_bound():
    # With the in-chunk checks off, a grain thrown 5e4 m in one step would make the next
    # build allocate a cell list of ~2.5e7 cells (the walls' box and the grain, cells of
    # 2 r + skin): refused before it is allocated, naming the grain.
    s, p = _pile()
    s = s.replace(v=s.v.at[4].set(jnp.array([1e9, 0.0])))
    with pytest.raises(dem.RunawayError, match="cell list") as err:
        dem.run(s, TMPL, p, chunk=CHUNK, n_steps=2 * CHUNK, rest=None, verbose=False,
                checks=dem.Checks(max_move=None, max_energy_growth=None))
    assert err.value.grain == 4 and err.value.step == 1
    assert "grain 4" in str(err.value)


def test_buffer_growth_beyond_the_bound_is_refused(fall):
    _, p, (s, c, info) = fall
    bp = info.broad_phase
    bound = run_mod.BufferBound(bp, s, TMPL, p, 16.0)
    est = run_mod.dense_estimates(TMPL, s, p, bp.skin)
    # a dense packing of 9 disks of radius R, skin 0.2 R: ½ · 9 · 1.2 · (2.2 R)²/R² pairs
    assert est["pairs"] == int(np.ceil(0.5 * 9 * 1.2 * 2.2 ** 2))
    ref = bound.ref["nodes"]
    assert ref == max(bp.capacities.nodes, est["nodes"])
    caps = bp.capacities
    needs = c.needs.replace(nodes=jnp.asarray(2 * caps.nodes, jnp.int32))
    assert run_mod._grow_buffers(bp, c.replace(needs=needs), bound)  # within: grows
    grown = bp.capacities
    assert grown.nodes >= 2 * caps.nodes
    huge = c.needs.replace(nodes=jnp.asarray(16 * ref, jnp.int32))  # 1.5 × that is beyond
    with pytest.raises(dem.RunawayError, match="nodes buffer") as err:
        run_mod._grow_buffers(bp, c.replace(needs=huge), bound)
    assert f"16 × {ref}" in str(err.value)
    assert bp.capacities == grown  # refused: the sizes are those before the growth
    bp.capacities = caps  # (restore the fixture's broad phase)


# --------------------------------------------------------- item 4: superposed grains

def test_superposed_identical_grains_fail_the_overlap_check():
    # issue 33: two identical disks 0.02 R apart (98 % of their area shared). Their surface
    # nodes penetrate each other by only the centre offset, so the node test passed.
    s = dem.init_state([[0.0, 0.0], [0.02 * R, 0.0]], TMPL)
    p = dem.make_params(2, dt=1e-5, k_n=1e8, gravity=[0.0, 0.0])
    bp = dem.BroadPhase(TMPL, skin=0.2 * R, verbose=False)
    c = bp.build(s, p, defer_lists=True)
    first = run_mod.run_chunk(s, c, TMPL, p.replace(dt=jnp.zeros_like(p.dt)), 1,
                              bp.device_carry(), run_mod.Guard.off(s, depth=True), n=CHUNK)
    ok = np.asarray(first.forces.pairs)[:, 0] < 2
    assert np.asarray(first.forces.overlap)[ok].max() / R < 0.05  # the node test misses it
    # The ball about grain 0's centre inside both: min(−Φ_0(c_0), −Φ_1(c_0)) = min(R, R − d).
    np.testing.assert_allclose(np.asarray(first.depth)[ok].max(), 0.98 * R, rtol=1e-6)
    with pytest.raises(ValueError, match="grains 0 and 1 are superposed"):
        dem.run(s, TMPL, p, n_steps=1, chunk=CHUNK, verbose=False)


def test_containment_depth_ignores_a_centroid_outside_its_own_grain():
    # A C-shaped grain (300° of an annulus, radii R and 0.6 R) has its centroid in its hole,
    # 0.156 R from the ring's centre; a disk of radius 0.3 R centred there contains that
    # centroid but touches nothing (its far side is 0.46 R < 0.6 R from the ring's centre).
    ang = np.radians(np.linspace(30, 330, 60))
    outline = np.concatenate([np.c_[np.cos(ang), np.sin(ang)] * R,
                              np.c_[np.cos(ang[::-1]), np.sin(ang[::-1])] * 0.6 * R])
    tm = stack([from_outline(outline, n_nodes=120), disk(0.3 * R, n_nodes=32)])
    assert float(run_mod.phi_value(tm, 0, jnp.zeros(2))) > 0  # the C's centroid: outside it
    s = dem.init_state([[0.0, 0.0], [0.0, 0.0]], tm, template=[0, 1])
    pairs = jnp.array([[0, 1]], jnp.int32)
    depth = jax.jit(run_mod.centre_depth)
    np.testing.assert_array_equal(np.asarray(depth(s, pairs, None, tm)), 0.0)
    swapped = s.replace(template=jnp.array([1, 0], jnp.int32))  # (the C as grain j)
    np.testing.assert_array_equal(np.asarray(depth(swapped, pairs, None, tm)), 0.0)
    # The disk centred in the ring's thickest part: the ball about its centre inside both
    # has the ring's half thickness, 0.2 R (the grid node deepest in the C, in its frame).
    t_shape = tuple(int(k) for k in np.asarray(tm.grid_shape[0]))
    phi0 = np.asarray(tm.phi[0])[tuple(slice(k) for k in t_shape)]
    k = np.unravel_index(int(np.argmin(phi0)), phi0.shape)
    deepest = np.asarray(tm.origin[0]) + float(tm.spacing[0]) * np.asarray(k)
    s2 = s.replace(x=s.x.at[1].set(jnp.asarray(deepest)))
    d2 = np.asarray(depth(s2, pairs, None, tm))
    np.testing.assert_allclose(d2[0, 1], -phi0.min(), rtol=1e-5)  # min(0.3 R, −Φ_C)
    np.testing.assert_allclose(d2[0, 1], 0.2 * R, rtol=0.05)
    assert d2[0, 0] == 0.0  # (the C's centroid is in no solid of its own)
    # Turned by 1 rad with the disk carried along: the same depth (body-frame lookups).
    th = 1.0
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    s3 = s2.replace(x=s2.x.at[1].set(jnp.asarray(rot @ deepest)),
                    orientation=jnp.array([th, 0.0]))
    np.testing.assert_allclose(np.asarray(depth(s3, pairs, None, tm)), d2, rtol=1e-4, atol=1e-9)


# ------------------------------------------------------------------ item 5: dem.remove

def test_remove_takes_indices_or_a_mask_and_nothing_else():
    s, _ = _pile()
    mask = np.zeros(9, bool)
    mask[[2, 5]] = True
    gone = lambda st: np.flatnonzero(~np.asarray(st.active)).tolist()
    assert gone(dem.remove(s, mask)) == [2, 5]  # was [0, 1]: the mask read as indices
    assert gone(dem.remove(s, jnp.asarray(mask))) == [2, 5]
    assert gone(dem.remove(s, [5, 2])) == [2, 5]
    assert gone(dem.remove(s, np.int64(7))) == [7]
    assert gone(dem.remove(s, [])) == []
    with pytest.raises(TypeError, match="integers or an \\[9\\] bool mask"):
        dem.remove(s, [1.7])  # was grain 1, silently
    with pytest.raises(ValueError, match="shape \\(9,\\)"):
        dem.remove(s, mask[:5])
    with pytest.raises(ValueError, match="1-D"):
        dem.remove(s, [[1, 2]])
    with pytest.raises(ValueError, match="in \\[0, 9\\)"):
        dem.remove(s, [9])
    with pytest.raises(ValueError, match="in \\[0, 9\\)"):
        dem.remove(s, [-1])
    removed = dem.remove(s.replace(v=s.v + 1.0), mask)
    np.testing.assert_array_equal(np.asarray(removed.v)[mask], 0.0)  # frozen
    np.testing.assert_array_equal(np.asarray(removed.v)[~mask], 1.0)


# ------------------------------------------------------- item 7: the contract of step

def _approach():
    """Two disks 0.1 R apart closing at 2 m/s (contact after 50 steps of 1e-5 s)."""
    s = dem.init_state([[0.0, 0.0], [2.1 * R, 0.0]], TMPL, v=[[1.0, 0.0], [-1.0, 0.0]])
    p = dem.make_params(2, dt=1e-5, k_n=1e8, e_n=0.5, gravity=[0.0, 0.0])
    return s, p


def test_checked_step_raises_or_grows_where_step_drops_contacts():
    s0, p = _approach()
    small = dem.Capacities(nodes=4)
    bp = dem.BroadPhase(TMPL, skin=0.2 * R, capacities=small, verbose=False)
    c0 = bp.build(s0, p)
    assert not bool(c0.overflow)  # nothing within the node skin yet
    n_steps = 90  # each grain moves 0.09 R < skin/2: the pair list stays valid
    # A loop over the compiled step: the contacts beyond 4 nodes are dropped, with a flag.
    s_drop, c_drop = s0, c0
    first_over = None
    for k in range(n_steps):
        s_drop, c_drop = run_mod.step_program(s_drop, c_drop, TMPL, p)
        if first_over is None and bool(c_drop.overflow):
            first_over = k
    assert bool(c_drop.overflow) and not bool(c_drop.stale)
    assert 40 < first_over < n_steps  # (the disks touch after ~50 steps)
    with pytest.raises(dem.ContactOverflowError, match="nodes: \\d+ needed, capacity 4") as err:
        dem.check_contacts(c_drop)
    assert err.value.needs["nodes"] > 4 == err.value.capacities["nodes"]
    # checked_step without a broad phase raises at the first overflowing step
    # (the step that overflowed raises, not the next: the last result returned is valid)
    s, c = s0, c0
    with pytest.raises(dem.ContactOverflowError, match="nodes"):
        for k in range(n_steps):
            s, c = dem.checked_step(s, c, TMPL, p)
    assert k == first_over and not bool(c.overflow)
    # with it, the buffers grow and the overflowing step is redone, as run does
    s, c = s0, c0
    for _ in range(n_steps):
        s, c = dem.checked_step(s, c, TMPL, p, broad_phase=bp)
    assert bp.capacities.nodes > 4 and not bool(c.overflow)
    # ... which is the loop on a list large enough from the start, to the bit
    big = dem.BroadPhase(TMPL, skin=0.2 * R, capacities=bp.capacities, verbose=False)
    s_ref, c_ref = s0, big.build(s0, p)
    for _ in range(n_steps):
        s_ref, c_ref = run_mod.step_program(s_ref, c_ref, TMPL, p)
    assert not bool(c_ref.overflow)
    for name in ("x", "v", "force"):
        np.testing.assert_array_equal(np.asarray(getattr(s, name)),
                                      np.asarray(getattr(s_ref, name)), err_msg=name)
    # The dropped contacts mattered: 4 of the touching nodes push the disks apart.
    assert abs(float(s_drop.v[0, 0]) - float(s_ref.v[0, 0])) > 1e-3
    # A stale list: an error without a broad phase, rebuilt with one.
    stale = c.replace(stale=jnp.ones((), bool))
    with pytest.raises(RuntimeError, match="stale"):
        dem.checked_step(s, stale, TMPL, p)
    s2, c2 = dem.checked_step(s, stale, TMPL, p, broad_phase=bp)
    assert not bool(c2.stale)


# ------------------------------------------------------------------ item 8: bad inputs

def test_zero_grains_and_bad_mass_properties_are_clear_errors():
    s, p = _pile()
    with pytest.raises(ValueError, match="no grains"):
        dem.init_state(np.zeros((0, 2)), TMPL)
    empty = jax.tree_util.tree_map(lambda a: a[:0] if a.ndim else a, s)
    with pytest.raises(ValueError, match="no grains"):
        dem.run(empty, TMPL, p, n_steps=1, verbose=False)
    for name, scale in (("mass", -1.0), ("mass", 0.0), ("inertia", -1.0), ("inertia", 0.0)):
        bad = TMPL.replace(**{name: getattr(TMPL, name) * scale})
        with pytest.raises(ValueError, match=f"template 0 has {name}"):
            dem.run(s, bad, p, n_steps=1, verbose=False)
        with pytest.raises(ValueError, match=f"template 0 has {name}"):
            dem.critical_dt(bad, p)
    two = stack([TMPL, TMPL])
    bad = two.replace(mass=two.mass.at[1].set(-1.0))
    with pytest.raises(ValueError, match="template 1 has mass"):
        dem.run(s, bad, p, n_steps=1, verbose=False)
    for kw in (dict(max_move=0.0), dict(max_energy_growth=1.0), dict(max_buffer_growth=0.5),
               dict(max_move="1")):
        with pytest.raises(ValueError, match="Checks.max_"):
            dem.Checks(**kw)
