"""The driver: `lax.scan` chunks, neighbour-list rebuilds, overflow recovery, run-to-rest.

`run` owns the host loop (DESIGN "Rules of the engine"): it builds the contact
list (`contact.BroadPhase`), runs one jit-compiled chunk of up to ``chunk``
steps at a time, and between chunks

* redoes the chunk with a larger buffer when the narrow-phase node buffer
  overflowed (reported on stdout with the needed size; never silent);
* rebuilds the contact list when a grain moved more than ~skin/2 (inside the
  chunk the remaining steps are skipped as soon as that happens, so no step
  ever runs on a stale list);
* raises `FloatingPointError` naming the first grain with a NaN/Inf;
* checks rest (SPEC D6): kinetic energy below ``ke_threshold`` (default
  1e-4 · N · m̄ · |g| · R̄, YADE's ratio in ../shared/peers/yade) and the
  unbalanced-force ratio mean_i|ΣF_i| / mean_c|F_c| below
  ``unbalanced_threshold`` (Tu & Andrade 2008), at ``rest_checks``
  consecutive checks. Both come from the chunk's last step: its kinetic energy
  and the forces it evaluated at the returned positions (YADE's convention:
  ``unbalancedForce()`` reads the forces of the last step).

A run compiles one program per (capacities, chunk length, dtype): the chunk. The
forces before the first step (and the initial overlap check and buffer needs)
come from the same program, run for one step with dt = 0. A contact-list build leaves
the node and wall lists whose buffers are already sized (every build but a new broad
phase's first, and that one too for the sizes the caller gave) to the chunk's first
step (``BroadPhase.build(defer_lists=True)``), so a buffer growth compiles the chunk
and nothing else. `TRACE_COUNT` counts the
chunk's traces.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import jax
import jax.numpy as jnp

from granjax.dem.contact import BroadPhase, Contacts, device_rebuild
from granjax.dem.state import Params, State, kinetic_energy
from granjax.dem.step import (ContactForces, _forces, _step, _unbalanced_ratio, contact_forces,
                              critical_dt, energy, refresh_forces)

TRACE_COUNT = {"chunk": 0}


@dataclass
class RunInfo:
    """What happened in a `run` call."""

    steps: int = 0
    reached_rest: bool = False
    ke_history: list = field(default_factory=list)
    unbalanced_history: list = field(default_factory=list)
    rebuilds: int = 0
    redone_chunks: int = 0
    capacity: int = 0
    node_capacity: int = 0
    cover_capacity: int = 0
    block_capacity: int = 0
    wall_capacity: int = 0
    wall_node_capacity: int = 0
    reallocations: list = field(default_factory=list)
    wall_time_s: float = 0.0
    broad_phase: BroadPhase | None = None
    #: When the run ended at rest: the contact forces of its last step, evaluated at the
    #: returned positions (those ``state.force`` holds; `contact_forces` at the returned
    #: state differs by the last half kick of the velocities in the contact damping and
    #: one spring increment). None otherwise.
    forces: ContactForces | None = None


def _chunk(state, contacts, templates, params, limit, rebuild=None, *, n: int):
    """Up to ``limit`` of ``n`` scanned steps; with ``rebuild`` = (nbrs, lo, hi) a stale list is
    rebuilt in place (`contact.device_rebuild`), otherwise stepping stops when it goes stale.

    Returns (state, contacts, steps done, kinetic energy after each of the n iterations,
    neighbour list, in-chunk rebuilds, unbalanced-force ratio of the last step's forces,
    ContactForces of the last step); the last two are zeros / inf if no step was done."""
    TRACE_COUNT["chunk"] += 1
    radius = templates.culling_radius[state.template]
    zeros = lambda tree: jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), tree)
    _, _, cf0, fc0 = zeros(jax.eval_shape(_step, state, contacts, templates, params))

    def advance(sc):
        s, c, _, _ = sc
        return _step(s, c, templates, params)

    def body(carry, _):
        s, c, nb, done, blocked, rebuilt, cf, f_c = carry
        if rebuild is not None:
            want = c.stale & ~c.overflow & ~blocked & (done < limit)
            c, nb, ok = jax.lax.cond(
                want, lambda a: device_rebuild(*a, rebuild[1], rebuild[2], radius,
                                               period=params.period),
                lambda a: (a[1], a[2], jnp.ones((), bool)), (s, c, nb))
            blocked = blocked | ~ok
            rebuilt = rebuilt + (want & ok).astype(jnp.int32)
        go = ~(c.stale | c.overflow) & (done < limit)
        s, c, cf, f_c = jax.lax.cond(go, advance, lambda sc: sc, (s, c, cf, f_c))
        return ((s, c, nb, done + go.astype(jnp.int32), blocked, rebuilt, cf, f_c),
                kinetic_energy(s, templates))

    nb0 = None if rebuild is None else rebuild[0]
    zero = jnp.zeros((), jnp.int32)
    (state, contacts, nb, done, _, rebuilt, cf, f_c), ke = jax.lax.scan(
        body, (state, contacts, nb0, zero, jnp.zeros((), bool), zero, cf0, fc0), None, length=n)
    ratio = jnp.where(done > 0, _unbalanced_ratio(f_c, state, templates, params, cf), jnp.inf)
    return state, contacts, done, ke, nb, rebuilt, ratio, cf


_chunk_jit = jax.jit(_chunk, static_argnames=("n",))


def unbalanced_force_ratio(state: State, contacts: Contacts, templates, params: Params):
    """mean over free grains of |net force| / mean |contact force| over touching contacts,
    evaluated at ``state`` with the stored tangential history.

    Net forces are taken without the global and local damping (which would hide an
    imbalance). `run`'s rest check computes the same ratio from the forces of its last
    step (`_chunk`) instead of evaluating them again.
    """
    f_c, _, _, _, _, _, cf = _forces(state, contacts, templates, params, increment=False,
                                     contact_sums=True)
    return _unbalanced_ratio(f_c, state, templates, params, cf)


#: Compiled programs kept per process, per function (the chunk, the public evaluations). Each compiled program holds ~1,000
#: memory mappings on the CPU backend (measured: a 3D settling run's process grew ~1k maps
#: per chunk compile); a long run whose buffers grow many times, or many runs of different
#: sizes in one process, would otherwise reach the kernel's limit (vm.max_map_count, 65,530
#: by default) and die with "LLVM compilation error: Cannot allocate memory". Past this
#: many entries the caches are cleared (the current shapes recompile once).
MAX_CACHED_PROGRAMS = 8


def _bound_compile_cache() -> bool:
    """Clear the chunk's and the public evaluations' compile caches where one holds more than
    MAX_CACHED_PROGRAMS."""
    cleared = False
    for fn in (_chunk_jit, contact_forces, refresh_forces, energy):
        size = getattr(fn, "_cache_size", None)  # jax.jit's cache size (JAX >= 0.4.26)
        if size is not None and size() > MAX_CACHED_PROGRAMS:
            fn.clear_cache()
            cleared = True
    return cleared


def _first_bad_grain(state: State):
    bad = ~np.isfinite(np.asarray(state.x)).all(1) | ~np.isfinite(np.asarray(state.v)).all(1)
    w = np.asarray(state.w).reshape(state.n_grains, -1)
    q = np.asarray(state.orientation).reshape(state.n_grains, -1)
    bad |= ~np.isfinite(w).all(1) | ~np.isfinite(q).all(1)
    return np.flatnonzero(bad)


def check_inputs(state: State, templates, params: Params, *, check_dt: bool = True,
                 allow_unstable_dt: bool = False):
    """Dimension / NaN / time-step checks shared by `run` (ValueError with the reason)."""
    if not (state.dim == templates.dim == params.dim):
        raise ValueError(f"mixed dimensions: state {state.dim}-D, templates {templates.dim}-D, "
                         f"params (gravity) {params.dim}-D")
    bad = _first_bad_grain(state)
    if bad.size:
        raise ValueError(f"state has NaN/Inf for grain {int(bad[0])}")
    for name in ("dt", "k_n", "k_s", "mu", "e_n", "e_t", "global_damping", "local_damping"):
        if not np.all(np.isfinite(np.asarray(getattr(params, name)))):
            raise ValueError(f"params.{name} is NaN/Inf")
    if check_dt:
        dtc = critical_dt(templates, params)
        if float(params.dt) > dtc:
            msg = (f"dt = {float(params.dt):.3e} s exceeds the critical time step estimate "
                   f"{dtc:.3e} s (stiffest contact, smallest mass; see step.critical_dt)")
            if not allow_unstable_dt:
                raise ValueError(msg + "; pass allow_unstable_dt=True to run anyway")
            warnings.warn(msg, RuntimeWarning)


def _grow_buffers(broad_phase: BroadPhase, n_nodes, n_walls, n_blocks=None,
                  n_cover=None, n_wall_nodes=None) -> bool:
    """Grow the narrow-phase node list / block / cover and wall-phase triple / node buffers
    that ``n_nodes`` / ``n_blocks`` / ``n_cover`` / ``n_walls`` / ``n_wall_nodes`` overflow
    (`BroadPhase.grow`)."""
    _bound_compile_cache()  # checked every chunk: growths add programs for new shapes
    return broad_phase.grow(int(n_nodes), None if n_blocks is None else int(n_blocks),
                            int(n_walls), None if n_cover is None else int(n_cover),
                            None if n_wall_nodes is None else int(n_wall_nodes))


def check_overlaps(state: State, cf, templates, tol: float):
    """ValueError if an initial grain–grain or grain–wall overlap exceeds tol × the smaller radius."""
    r = np.asarray(templates.radius)[np.asarray(state.template)]
    pairs = np.asarray(cf.pairs)
    n = state.n_grains
    ok = pairs[:, 0] < n
    if ok.any():
        pr = pairs[ok]
        rel = np.asarray(cf.overlap)[ok] / np.minimum(r[pr[:, 0]], r[pr[:, 1]])
        k = int(np.argmax(rel))
        if rel[k] > tol:
            raise ValueError(f"initial overlap of grains {pr[k, 0]} and {pr[k, 1]} is "
                             f"{rel[k]:.3g} × the smaller radius (tolerance {tol})")
    if cf.wall_overlap.size:
        rel = np.asarray(cf.wall_overlap) / r[:, None]
        if rel.size and rel.max() > tol:
            g, w = np.unravel_index(int(np.argmax(rel)), rel.shape)
            raise ValueError(f"initial overlap of grain {g} with wall {w} is {rel.max():.3g} × "
                             f"its radius (tolerance {tol})")


def run(state: State, templates, params: Params, *, contacts: Contacts | None = None,
        broad_phase: BroadPhase | None = None, n_steps: int | None = None,
        until_rest: bool = True, chunk: int = 500, skin: float | None = None,
        ke_threshold: float | None = None, unbalanced_threshold: float = 0.01,
        rest_checks: int = 1, max_steps: int = 10**6, progress: Callable | None = None,
        check_dt: bool = True, allow_unstable_dt: bool = False, overlap_tol: float = 0.05,
        check_overlap: bool = True, capacity: int | None = None,
        node_capacity: int | None = None, wall_capacity: int | None = None,
        block_capacity: int | None = None, cover_capacity: int | None = None,
        wall_node_capacity: int | None = None, verbose: bool = True):
    """Run to rest and/or for ``n_steps`` steps; returns (state, contacts, RunInfo).

    Args:
      n_steps: step limit (None: ``max_steps``). until_rest: stop at rest (D6).
      chunk: steps per compiled `lax.scan` chunk (rest / rebuild checks in between).
      skin: verlet skin, m (default 0.2 × mean bounding radius).
      ke_threshold: rest kinetic energy, J (default 1e-4·N·m̄·|g|·R̄).
      unbalanced_threshold: rest unbalanced-force ratio.
      progress: called after each chunk with a dict (steps, ke, unbalanced, rebuilds).
      check_dt / allow_unstable_dt: error (or warn) if dt exceeds `critical_dt`.
      overlap_tol: allowed initial overlap / radius. capacity, node_capacity,
      cover_capacity, block_capacity, wall_capacity, wall_node_capacity: initial buffer
      sizes (default: sized from the first build).
    """
    t0 = time.perf_counter()
    _bound_compile_cache()
    check_inputs(state, templates, params, check_dt=check_dt, allow_unstable_dt=allow_unstable_dt)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    limit = max_steps if n_steps is None else int(n_steps)
    if limit < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    r_mean = float(np.mean(np.asarray(templates.radius)[np.asarray(state.template)]))
    if skin is None:
        skin = 0.2 * r_mean
    if broad_phase is None:
        broad_phase = BroadPhase(templates, skin=skin, capacity=capacity,
                                 node_capacity=node_capacity, wall_capacity=wall_capacity,
                                 block_capacity=block_capacity,
                                 cover_capacity=cover_capacity,
                                 wall_node_capacity=wall_node_capacity, verbose=verbose)
    contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
    # The forces at the start (the first half kick uses them), the initial overlap check and
    # the buffer needs: one step of the chunk program with dt = 0 (positions, velocities and
    # springs do not move; the returned contacts are dropped), so a run compiles one program.
    p_eval = params.replace(dt=jnp.zeros_like(params.dt))
    while True:  # the first evaluation must fit the buffers too
        s0, c0, done0, _, _, _, _, cf = _chunk_jit(state, contacts, templates, p_eval, 1,
                                                   broad_phase.device_carry(), n=chunk)
        if not _grow_buffers(broad_phase, c0.n_nodes_needed, c0.n_walls_needed,
                             c0.n_blocks_needed, c0.n_cover_needed, c0.n_wall_nodes_needed):
            break
        contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
    if int(done0) != 1:
        raise RuntimeError("the initial force evaluation did not run on a fresh contact list "
                           f"(stale={bool(c0.stale)}, overflow={bool(c0.overflow)})")
    state = state.replace(force=s0.force, torque=s0.torque)
    if check_overlap:
        check_overlaps(state, cf, templates, overlap_tol)
    if ke_threshold is None:
        m = np.asarray(templates.mass)[np.asarray(state.template)]
        g = float(np.linalg.norm(np.asarray(params.gravity)))
        ke_threshold = 1e-4 * m.sum() * max(g, 1e-12) * r_mean
    info = RunInfo(broad_phase=broad_phase)
    consecutive = 0
    while info.steps < limit:
        n = min(chunk, limit - info.steps)
        s1, c1, done, ke, nb1, rebuilt, unb_last, cf_last = _chunk_jit(
            state, contacts, templates, params, n, broad_phase.device_carry(), n=chunk)
        if _grow_buffers(broad_phase, c1.n_nodes_needed, c1.n_walls_needed,
                         c1.n_blocks_needed, c1.n_cover_needed, c1.n_wall_nodes_needed):
            # redo the chunk from its start state with the larger buffers
            contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
            info.redone_chunks += 1
            continue
        done = int(done)
        bad = _first_bad_grain(s1)
        if bad.size:
            raise FloatingPointError(f"NaN/Inf in the state of grain {int(bad[0])} after step "
                                     f"{info.steps + done}")
        state, contacts = s1, c1
        broad_phase.accept(nb1)
        info.steps += done
        info.rebuilds += int(rebuilt)
        ke = np.asarray(ke)
        info.ke_history.extend(ke[:done].tolist())
        if bool(contacts.stale):  # a rebuild the chunk could not do (a buffer must grow)
            contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
            info.rebuilds += 1
        ke_now = float(ke[-1])  # the returned state's (no step after `done` moves anything)
        unb = None
        if until_rest:
            if ke_now < ke_threshold and done > 0:  # the last step's forces: no re-evaluation
                unb = float(unb_last)
                if unb < unbalanced_threshold:
                    consecutive += 1
                    if consecutive >= rest_checks:
                        info.reached_rest = True
                        info.forces = cf_last
                else:
                    consecutive = 0
            else:
                consecutive = 0
            info.unbalanced_history.append(float("nan") if unb is None else unb)
        if progress is not None:
            progress({"steps": info.steps, "ke": ke_now, "unbalanced": unb,
                      "rebuilds": info.rebuilds, "capacity": contacts.capacity})
        if info.reached_rest:
            break
    info.capacity = contacts.capacity
    info.node_capacity = contacts.node_capacity
    info.cover_capacity = contacts.cover_capacity
    info.block_capacity = contacts.block_capacity
    info.wall_capacity = contacts.wall_capacity
    info.wall_node_capacity = contacts.wall_node_capacity
    info.reallocations = list(broad_phase.reallocations)
    info.wall_time_s = time.perf_counter() - t0
    return state, contacts, info
