"""The pair list as pure functions: jax-md candidates pruned into a sorted, fixed-capacity list
(`prune_pairs`), and the contact-list rebuild inside a compiled chunk (`device_rebuild`).

`granjax.dem.broad.BroadPhase` (the host-side owner of the jax-md list and of the buffer
sizes) builds with `prune_pairs`; `granjax.dem.run`'s chunk rebuilds a stale list in place
with `device_rebuild`. With periodic axes the bounding-sphere test uses the minimum image.
`granjax.dem.broad` re-exports both names.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from granjax.dem import periodic as periodic_mod
from granjax.dem.contacts import Contacts, carry_history


def prune_pairs(x, active, radius, cand, skin, capacity: int, period=None):
    """Candidate (i, j) [2, C] from jax-md → sorted pair list [capacity, 2] and the count needed.

    With periodic axes the bounding-sphere test uses the minimum-image distance.
    """
    n = x.shape[0]
    i, j = cand[0], cand[1]
    ok = (i < n) & (j < n)
    ic, jc = jnp.minimum(i, n - 1), jnp.minimum(j, n - 1)
    lo, hi = jnp.minimum(ic, jc), jnp.maximum(ic, jc)
    dx = periodic_mod.min_image(x[hi] - x[lo], period)
    reach = radius[lo] + radius[hi] + skin
    ok = ok & (lo != hi) & active[lo] & active[hi] & (jnp.sum(dx * dx, -1) < reach * reach)
    big = jnp.asarray(n, jnp.int64 if jax.config.jax_enable_x64 else jnp.int32)
    key = jnp.where(ok, lo.astype(big.dtype) * big + hi, big * big)
    key = jnp.sort(key)
    needed = jnp.sum(ok).astype(jnp.int32)
    key = key[:capacity] if key.shape[0] >= capacity else jnp.concatenate(
        [key, jnp.full((capacity - key.shape[0],), big * big, key.dtype)])
    valid = key < big * big
    pairs = jnp.stack([jnp.where(valid, key // big, n), jnp.where(valid, key % big, n)], 1)
    return pairs.astype(jnp.int32), needed


def device_rebuild(state, contacts: Contacts, nbrs, lo, hi, radius, period=None):
    """The contact-list rebuild of `BroadPhase.build` inside a compiled chunk (pure, jittable).

    Returns (contacts, nbrs, ok). On ``ok`` the list is rebuilt at ``state.x``
    with the tangential history carried over by (i, j) key; otherwise (the
    jax-md buffer or the pair capacity would overflow, or an active grain left
    the cell box) both are returned unchanged and the host must rebuild.
    The other needs keep their maxima since the last host build (a conservative
    overflow check). ``period`` (static, = ``params.period``): along periodic axes
    the positions are wrapped into the cell box for jax-md, so a grain never leaves it there.
    """
    x = state.x
    n = x.shape[0]
    box_ok = (x >= lo) & (x < hi)
    if period is not None:
        box_ok = box_ok | jnp.asarray(periodic_mod.periodic_axes(period))
    inside = jnp.all(jnp.where(state.active[:, None], box_ok, True))
    nb = nbrs.update(periodic_mod.to_cell(x, lo, period))
    cap = contacts.capacity
    pairs, needed = prune_pairs(x, state.active, radius, nb.idx, contacts.skin, capacity=cap,
                                period=period)
    ok = inside & (jnp.asarray(nb.did_buffer_overflow) == 0) & (needed <= cap)
    ft = carry_history(pairs, contacts.pairs, contacts.ft, n)
    new = contacts.replace(pairs=pairs, ft=ft, x_ref=x,
                           needs=contacts.needs.replace(pairs=needed.astype(jnp.int32)),
                           stale=jnp.zeros((), bool))
    if contacts.nodes is not None:  # the node list indexes the old pairs: the next step rebuilds it
        new = new.replace(nodes=contacts.nodes.replace(valid=jnp.zeros((), bool)))
    pick = lambda a, b: jax.tree_util.tree_map(lambda u, v: jnp.where(ok, u, v), a, b)
    return pick(new, contacts), pick(nb, nbrs), ok
