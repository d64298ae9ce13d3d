"""The narrow phase's node list (`contacts.NodeList`): culled once, reused while it is valid.

The list holds the nodes that passed the culling with an extra margin (its skin). It may
be reused only while no body point of any grain moved more than skin/2 since it was built;
rotations count (a node at distance r turns by 2 sin(θ/2) r). These tests check the
compaction that builds it, the displacement bound, and that a stale list is rebuilt, so
that the forces always equal those of a list culled at the current configuration.
"""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from granjax import dem
from granjax.dem import broad, contacts as contacts_mod, culling, narrow
from granjax.dem.integrate import rotation_matrix
from granjax.shape import ellipse

R = 1e-3
FIELDS = ("f_el", "delta", "torque_i", "torque_j", "energy", "k_eff", "point")


@pytest.mark.parametrize("density", [0.0, 0.05, 0.3, 1.0])
@pytest.mark.parametrize("size", [7, 64, 400])
def test_compact_rows_equals_nonzero(density, size, rng):
    # Two-level compaction against jnp.nonzero on the flattened flags: same positions in the
    # same order, the same truncation to the first `size` when there are more (size 7, 64).
    flags = rng.random((37, 9)) < density
    flags[5] = False  # an empty row inside
    row, col, good = jax.jit(culling.compact_rows, static_argnums=1)(jnp.asarray(flags), size)
    ref = np.flatnonzero(flags.reshape(-1))[:size]
    assert int(np.sum(good)) == ref.size
    np.testing.assert_array_equal(np.asarray(row)[:ref.size], ref // 9)
    np.testing.assert_array_equal(np.asarray(col)[:ref.size], ref % 9)
    assert not np.any(np.asarray(good)[ref.size:])


def test_rotation_chord_is_the_largest_body_point_displacement(rng):
    # |(R1 − R0) v| ≤ chord·|v| with equality for the worst v: the largest singular value of
    # R1 − R0 (3D quaternions, 2D angles). rtol 1e-10: float64 SVD against the closed form
    # (both ~1e-15 relative; the margin covers the square root near θ = 0).
    q0 = rng.standard_normal((20, 4))
    q1 = q0 + 0.3 * rng.standard_normal((20, 4))
    q0 /= np.linalg.norm(q0, axis=1, keepdims=True)
    q1 /= np.linalg.norm(q1, axis=1, keepdims=True)
    chord = np.asarray(culling.rotation_chord(jnp.asarray(q1), jnp.asarray(q0)))
    for k in range(20):
        diff = np.asarray(rotation_matrix(jnp.asarray(q1[k])) - rotation_matrix(jnp.asarray(q0[k])))
        np.testing.assert_allclose(chord[k], np.linalg.svd(diff, compute_uv=False)[0], rtol=1e-10)
    a0, a1 = rng.uniform(-4, 4, 20), rng.uniform(-4, 4, 20)
    chord = np.asarray(culling.rotation_chord(jnp.asarray(a1), jnp.asarray(a0)))
    for k in range(20):
        diff = np.asarray(rotation_matrix(jnp.asarray(a1[k])) - rotation_matrix(jnp.asarray(a0[k])))
        np.testing.assert_allclose(chord[k], np.linalg.svd(diff, compute_uv=False)[0], rtol=1e-10)


def _pair(angle_a):
    """Two 2:1 ellipses: A at the origin turned by angle_a, B at (3.2 R, 0) lying along x.
    At angle_a = π/2 A's flat side faces B (gap 0.2 R); at 0 its tip overlaps B by 0.8 R."""
    tmpl = ellipse(2 * R, R, n_nodes=96)
    s = dem.init_state(np.array([[0.0, 0.0], [3.2 * R, 0.0]]), tmpl,
                       orientation=np.array([angle_a, 0.0]))
    p = dem.make_params(2, dt=1e-7, k_n=1e9, gravity=[0.0, 0.0])
    return tmpl, s, p


def test_a_rotation_into_contact_rebuilds_the_node_list():
    tmpl, s0, p = _pair(0.5 * np.pi)
    bp = dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False)
    c0 = bp.build(s0, p)
    phase = jax.jit(lambda st, cc: narrow.narrow_phase(st, cc, tmpl, p))
    assert float(phase(s0, c0).delta[0]) == 0.0  # apart
    # Turn A by π/2 about its centre: no centre moves, but A's tip sweeps into B.
    s1 = s0.replace(orientation=jnp.array([0.0, 0.0]))
    got = phase(s1, c0)
    ref = phase(s1, dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False).build(s1, p))
    assert float(ref.delta[0]) > 0.5 * R  # deep contact (0.8 R by construction)
    for f in FIELDS:  # the same nodes in the same order: float64 round-off
        a, b = np.asarray(getattr(got, f)), np.asarray(getattr(ref, f))
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max(), err_msg=f)
    np.testing.assert_array_equal(np.asarray(got.nodes.q_ref), [0.0, 0.0])  # rebuilt here
    # Control: the old list wrongly trusted at the new orientation misses A's tip nodes
    # (half the contact), so the agreement above is the rebuild's doing.
    trusted = c0.replace(nodes=c0.nodes.replace(q_ref=s1.orientation))
    wrong, right = np.asarray(phase(s1, trusted).f_el[0]), np.asarray(ref.f_el[0])
    assert np.linalg.norm(wrong - right) > 0.2 * np.linalg.norm(right)


def test_small_motions_reuse_the_node_list_and_give_the_same_forces():
    tmpl, s0, p = _pair(0.0)  # in contact
    bp = dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False)
    c0 = bp.build(s0, p)
    skin = float(c0.nodes.skin)
    assert skin == pytest.approx(broad.NODE_SKIN_FRACTION * 0.2 * 2 * R)  # 5 % of r = 2R
    phase = jax.jit(lambda st, cc: narrow.narrow_phase(st, cc, tmpl, p))
    # move B by 0.2 skin and turn A so that its tip (2R from the centre) moves 0.2 skin
    s1 = s0.replace(x=s0.x.at[1, 0].add(-0.2 * skin),
                    orientation=jnp.array([0.2 * skin / (2 * R), 0.0]))
    got = phase(s1, c0)
    np.testing.assert_array_equal(np.asarray(got.nodes.x_ref), np.asarray(s0.x))  # reused
    np.testing.assert_array_equal(np.asarray(got.nodes.slot), np.asarray(c0.nodes.slot))
    ref = phase(s1, dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False).build(s1, p))
    for f in FIELDS:  # listed nodes beyond reach add exact zeros: the same sums
        a, b = np.asarray(getattr(got, f)), np.asarray(getattr(ref, f))
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max(), err_msg=f)
    # one more step past skin/2 (0.6 skin in all) and the list is rebuilt
    s2 = s1.replace(x=s1.x.at[1, 0].add(-0.4 * skin))
    np.testing.assert_array_equal(np.asarray(phase(s2, c0).nodes.x_ref), np.asarray(s2.x))


def test_a_removed_grain_leaves_the_node_list():
    tmpl, s0, p = _pair(0.0)
    c0 = dem.BroadPhase(tmpl, skin=0.5 * R, verbose=False).build(s0, p)
    phase = jax.jit(lambda st, cc: narrow.narrow_phase(st, cc, tmpl, p))
    assert float(phase(s0, c0).delta[0]) > 0
    gone = phase(dem.remove(s0, [1]), c0)  # same positions: only the active flag changed
    assert float(gone.delta[0]) == 0.0
    np.testing.assert_array_equal(np.asarray(gone.f_el), 0.0)
