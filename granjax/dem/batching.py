"""The pieces of a batched run that are not the driver: a branch that stays a branch under the
batch's `vmap` (`cond`), the batch axis it reads (`batch_axis`), and the padding and stacking
of B independent members into one set of arrays (`pad_templates`, `pad_state`, `stack`,
`unstack`, `member`, `put_member`).

Why `cond`: under `jax.vmap` a `lax.cond` whose predicate differs per member becomes a
``select`` that evaluates both branches for every member: the contact-list rebuild of a run's
chunk and the node-list rebuild of the narrow phase would then run at every step. Inside
`granjax.dem.batch.run_batch`'s program (traced under ``with batch_axis(name)``) `cond`
reduces the predicate over the batch axis (``psum``): the branch is taken, for every member,
when any member needs it, and each member keeps the branch's result only where its own
predicate holds (a ``where``). Outside a batch it is `jax.lax.cond`, unchanged.

A rule for code traced under `batch_axis`: it must not call a function that is itself
``jax.jit``-compiled and also called outside a batch. Such a function's trace would be cached
with the batch's ``psum`` in it, and a later call outside the batch would reuse that trace.
Nothing on the step's path is (the engine's public jitted evaluations are called from the
host only).
"""

from __future__ import annotations

import contextlib

import numpy as np
import jax
import jax.numpy as jnp

_AXES: list[str] = []


@contextlib.contextmanager
def batch_axis(name: str):
    """Trace the enclosed code as one member of a batch mapped over axis ``name``
    (`jax.vmap(..., axis_name=name)`): `cond` reduces its predicate over that axis."""
    _AXES.append(name)
    try:
        yield
    finally:
        _AXES.pop()


def cond(pred, true_fn, false_fn, *operands):
    """`jax.lax.cond(pred, true_fn, false_fn, *operands)` that stays a branch under a batch.

    Inside `batch_axis`: the branch runs when ``pred`` holds for any member of the batch, and
    each member takes ``true_fn``'s result where its own ``pred`` holds, ``false_fn``'s
    otherwise (both are evaluated inside the taken branch; ``false_fn`` is meant to be cheap,
    typically the identity). The values are those of `jax.lax.cond` per member."""
    if not _AXES:
        return jax.lax.cond(pred, true_fn, false_fn, *operands)
    pred = jnp.asarray(pred)
    any_member = jax.lax.psum(pred.astype(jnp.int32), _AXES[-1]) > 0

    def both(*ops):
        a, b = true_fn(*ops), false_fn(*ops)
        return jax.tree_util.tree_map(lambda u, v: jnp.where(pred, u, v), a, b)

    return jax.lax.cond(any_member, both, false_fn, *operands)


def stack(trees, what: str = "members"):
    """B pytrees of equal structure → one pytree with a leading axis B (host numpy → device)."""
    trees = list(trees)
    defs = [jax.tree_util.tree_structure(t) for t in trees]
    for b, d in enumerate(defs):
        if d != defs[0]:
            raise ValueError(f"cannot batch {what}: member {b}'s structure differs from member "
                             f"0's (static sizes or options differ):\n  {d}\n  vs {defs[0]}")
    shapes0 = [jnp.shape(a) for a in jax.tree_util.tree_leaves(trees[0])]
    for b, t in enumerate(trees[1:], 1):
        for k, a in enumerate(jax.tree_util.tree_leaves(t)):
            if jnp.shape(a) != shapes0[k]:
                raise ValueError(f"cannot batch {what}: member {b}'s array {k} has shape "
                                 f"{jnp.shape(a)}, member 0's {shapes0[k]}")
    return jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *trees)


def member(tree, b: int):
    """Member ``b`` of a batched pytree."""
    return jax.tree_util.tree_map(lambda a: a[b], tree)


def unstack(tree, n: int):
    """A batched pytree → a list of its ``n`` first members."""
    return [member(tree, b) for b in range(n)]


def put_member(tree, b: int, value):
    """The batched pytree with member ``b`` replaced by ``value`` (same structure)."""
    return jax.tree_util.tree_map(lambda a, v: a.at[b].set(v), tree, value)


def pad_templates(templates):
    """B `GrainTemplates` → B `GrainTemplates` of equal array shapes: grids, node counts and
    cover spheres padded to the largest of the batch (`granjax.shape.stack`), and each
    member's T padded to the largest T by repeating its last template (no grain uses it)."""
    from granjax.shape.templates import stack as stack_templates

    templates = list(templates)
    counts = [t.n_templates for t in templates]
    t_max = max(counts)
    joint = stack_templates(templates)
    out, start = [], 0
    for k in counts:
        idx = np.concatenate([np.arange(start, start + k), np.full(t_max - k, start + k - 1)])
        out.append(joint[idx])
        start += k
    return out


def pad_state(state, n: int, lo, hi):
    """``state`` padded to ``n`` grains with inactive ones (frozen; they touch nothing). The
    padding grains sit one per cell of a lattice over the box [lo, hi] (they are hashed into
    the broad phase's cell list like any grain; spread out, they add at most one per cell)."""
    from granjax.dem.state import State

    n0, d = state.n_grains, state.dim
    k = n - n0
    if k < 0:
        raise ValueError(f"pad_state: the state has {n0} grains, more than {n}")
    if k == 0:
        return state
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    side = int(np.ceil(k ** (1.0 / d) - 1e-9))
    while side ** d < k:
        side += 1
    grid = np.stack(np.unravel_index(np.arange(k), (side,) * d), 1)
    x = lo + (grid + 0.5) / side * (hi - lo)
    dtype = state.x.dtype
    pad = lambda a, fill: jnp.concatenate([a, jnp.broadcast_to(jnp.asarray(fill, a.dtype),
                                                              (k,) + a.shape[1:])])
    q0 = 0.0 if d == 2 else jnp.asarray([1.0, 0.0, 0.0, 0.0], dtype)
    return State(x=jnp.concatenate([state.x, jnp.asarray(x, dtype)]),
                 orientation=pad(state.orientation, q0), v=pad(state.v, 0.0),
                 w=pad(state.w, 0.0), template=pad(state.template, 0),
                 active=pad(state.active, False), fixed=pad(state.fixed, False),
                 f_ext=pad(state.f_ext, 0.0), force=pad(state.force, 0.0),
                 torque=pad(state.torque, 0.0), time=state.time)
