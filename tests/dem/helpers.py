"""Shared test helpers: a jit-compiled trajectory recorder over `granjax.dem.step`."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from granjax import dem


@partial(jax.jit, static_argnames=("n", "every"))
def _scan(state, contacts, templates, params, limit, n: int, every: int):
    """n steps (the first ``limit`` of them advance; the rest are skipped), recording every
    ``every``-th state."""
    def inner(carry, _):
        s, c, k = carry
        s, c = jax.lax.cond(k < limit, lambda sc: dem.step(*sc, templates, params),
                            lambda sc: sc, (s, c))
        return (s, c, k + 1), None

    def outer(carry, _):
        carry, _ = jax.lax.scan(inner, carry, None, length=every)
        s, c, _ = carry
        return carry, (s.x, s.v, s.w, s.orientation, s.force, s.torque)

    zero = jnp.zeros((), jnp.int32)
    (s, c, _), traj = jax.lax.scan(outer, (state, contacts, zero), None, length=n // every)
    return s, c, traj


def simulate(state, templates, params, n, *, every=1, skin=None, capacities=None):
    """Run n steps on one contact list; returns (state, contacts, traj dict of [n/every, ...]).

    The forces before the first step come from the same compiled program, run for one step
    with dt = 0 (as `dem.run` does): positions, velocities and springs do not move, and a
    test compiles one program instead of two (`refresh_forces` costs as much to compile as
    a step)."""
    r = float(np.max(np.asarray(templates.radius)))
    bp = dem.BroadPhase(templates, skin=skin or r, capacities=capacities, verbose=False)
    c = bp.build(state, params)
    p0 = params.replace(dt=jnp.zeros_like(params.dt))
    s0 = _scan(state, c, templates, p0, 1, n, every)[0]
    state = state.replace(force=s0.force, torque=s0.torque)
    s, c, traj = _scan(state, c, templates, params, n, n, every)
    # The fixed list must have stayed valid for the whole trajectory.
    assert not bool(c.overflow), "node buffer overflow in a test trajectory"
    assert not bool(c.stale), "a grain moved more than the skin allows in a test trajectory"
    keys = ("x", "v", "w", "orientation", "force", "torque")
    return s, c, {k: np.asarray(v) for k, v in zip(keys, traj)}
