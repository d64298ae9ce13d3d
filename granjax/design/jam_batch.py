"""Many jammed packings at once (SPEC X6 for shape design): `jam_batch`.

B shapes (templates of equal array shapes, e.g. one `granjax.design.shapes` family at B
parameter values: a GA generation) jammed with the same grain counts and setup, as one vmap
of `jam`'s compiled minimiser. Each member starts from its own random start (the same key),
keeps its own time steps, skin and reference, and stops at its own convergence (a converged
member is masked while the others run); the minimiser's contact-list rebuilds stay branches
under the vmap (`granjax.dem.batching.cond`). Buffers are the batch's largest; when one
member overflows, every member's buffers grow and every member restarts FIRE at its current
state (velocities kept), as `jam` does for itself. Without a growth, each member follows the
trajectory its own `jam` would with the same buffers (to round-off).
"""

from __future__ import annotations

import time

import numpy as np
import jax
import jax.numpy as jnp

from granjax.dem import batching
from granjax.dem.batch import BATCH_AXIS, max_capacities
from granjax.dem.contacts import BUFFERS
from granjax.design.cell import grown
from granjax.design.jam import JamSetup, Jammed, _check_cell, _finish, _prepare, orientation

_PROGRAMS: dict = {}


def _programs(solver, caps):
    """(vmapped start, vmapped run) of a solver, compiled once per buffer sizes."""
    key = (id(solver), caps)
    if key not in _PROGRAMS:
        start_fn, run_fn = solver[2]

        def member_run(st, ref, steps):
            with batching.batch_axis(BATCH_AXIS):
                return run_fn(st, ref, steps)

        vstart = jax.jit(jax.vmap(lambda s, L, r: start_fn(s, L, r, caps)))
        vrun = jax.jit(jax.vmap(member_run, in_axes=(0, 0, None), axis_name=BATCH_AXIS))
        _PROGRAMS[key] = (solver, vstart, vrun)  # (the solver kept alive: its id stays its own)
    return _PROGRAMS[key][1:]


def jam_batch(templates, counts, *, setup: JamSetup, key, capacities=None,
              progress=None) -> list[Jammed]:
    """Jammed packings of every template set in ``templates`` ([B] `GrainTemplates` of equal
    array shapes) with the same ``counts`` and ``setup``; returns [B] `Jammed` (input order).
    ``capacities``: the contact buffers to start with (default: the largest member's
    `first_capacities`). ``progress``: called after every ``setup.chunk`` steps with a dict
    (steps [B], converged members)."""
    t0 = time.perf_counter()
    templates = list(templates)
    B = len(templates)
    if B == 0:
        raise ValueError("jam_batch needs at least one template set")
    preps = []
    for b, tpl in enumerate(templates):
        try:
            preps.append(_prepare(tpl, counts, setup, key, None, capacities))
        except ValueError as e:
            raise ValueError(f"jam_batch member {b}: {e}") from None
    solver = preps[0]["solver"]
    if any(p["solver"] is not solver for p in preps):
        raise ValueError("jam_batch: the members need different solvers (grain counts or "
                         "dimensions differ)")
    layout, n, d = preps[0]["layout"], preps[0]["n"], preps[0]["d"]
    caps = capacities if capacities is not None else max_capacities([p["caps"] for p in preps])
    base = batching.stack([p["base"] for p in preps], "templates (equal array shapes needed)")
    vstart, vrun = _programs(solver, caps)
    st, ref = vstart(batching.stack([p["state"] for p in preps]),
                     jnp.stack([p["L"] for p in preps]), base)
    steps = np.zeros(B, np.int64)
    rebuilds = np.zeros(B, np.int64)
    done = np.zeros(B, bool)
    res = np.full((B, 3), np.inf)
    while not done.all() and steps.max() < setup.max_steps:
        before = np.asarray(st.it)
        st, ref, res, n_reb = vrun(st, ref, min(setup.chunk, setup.max_steps - int(steps.max())))
        res = np.asarray(res)
        steps += np.asarray(st.it) - before
        rebuilds += np.asarray(n_reb)
        energy = np.asarray(st.energy)
        if not np.isfinite(energy).all():
            b = int(np.flatnonzero(~np.isfinite(energy))[0])
            raise FloatingPointError(f"jam_batch member {b}: the jamming minimisation diverged "
                                     f"after {int(steps[b])} steps; lower JamSetup.pressure")
        over = np.asarray(ref["contacts"].overflow)
        if over.any():  # grow every member's buffers, restart each at its current state
            needs = jax.device_get(ref["contacts"].needs)
            caps = max_capacities([grown(caps, {k: int(np.asarray(getattr(needs, k))[b])
                                           for k in BUFFERS}) for b in np.flatnonzero(over)]
                             + [caps])
            vstart, vrun = _programs(solver, caps)
            s, a, ell = jax.vmap(layout.unpack)(st.q / ref["scale"])
            L_now = ref["cell_ref"] * jnp.exp(ell)
            x_now = L_now.reshape((B,) + (1,) * (s.ndim - 1)) * jnp.mod(s, 1.0)
            ori_now = jax.vmap(lambda o, aa: orientation(o, aa, d))(ref["ori_ref"], a)
            v = st.v
            st, ref = vstart(ref["state"].replace(x=x_now, orientation=ori_now), L_now, base)
            st = st._replace(v=v)
            continue
        _, _, ell_now = jax.vmap(layout.unpack)(st.q / ref["scale"])
        cells = np.asarray(ref["cell_ref"] * jnp.exp(ell_now))
        for b, p in enumerate(preps):
            try:
                _check_cell(float(cells[b]), p["r_max"], p["skin"], n, d, f"step {int(steps[b])}")
            except ValueError as e:
                raise ValueError(f"jam_batch member {b}: {e}") from None
        done = ((res[:, 0] < setup.force_tol)
                & ((res[:, 1] < setup.force_tol) | (not setup.rotations))
                & (res[:, 2] < setup.pressure_tol))
        if progress is not None:
            progress({"steps": steps.tolist(), "converged": int(done.sum()), "members": B})
    return [_finish(preps[b], batching.member(st, b), batching.member(ref, b), res[b],
                    int(steps[b]), int(rebuilds[b]), bool(done[b]), t0) for b in range(B)]
