"""Shared test helpers: a jit-compiled trajectory recorder over `granjax.dem.step`."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from granjax import dem


@partial(jax.jit, static_argnames=("n", "every"))
def _scan(state, contacts, templates, params, n: int, every: int):
    def inner(carry, _):
        s, c = carry
        return dem.step(s, c, templates, params), None

    def outer(carry, _):
        carry, _ = jax.lax.scan(inner, carry, None, length=every)
        s, c = carry
        return carry, (s.x, s.v, s.w, s.orientation, s.force, s.torque)

    (s, c), traj = jax.lax.scan(outer, (state, contacts), None, length=n // every)
    return s, c, traj


_refresh = jax.jit(dem.refresh_forces)


def simulate(state, templates, params, n, *, every=1, skin=None, capacity=None,
             node_capacity=None):
    """Run n steps on one contact list; returns (state, contacts, traj dict of [n/every, ...])."""
    r = float(np.max(np.asarray(templates.radius)))
    bp = dem.BroadPhase(templates, skin=skin or r, capacity=capacity,
                        node_capacity=node_capacity, verbose=False)
    c = bp.build(state, params)
    state = _refresh(state, c, templates, params)
    s, c, traj = _scan(state, c, templates, params, n, every)
    # The fixed list must have stayed valid for the whole trajectory.
    assert not bool(c.overflow), "node buffer overflow in a test trajectory"
    assert not bool(c.stale), "a grain moved more than the skin allows in a test trajectory"
    keys = ("x", "v", "w", "orientation", "force", "torque")
    return s, c, {k: np.asarray(v) for k, v in zip(keys, traj)}
