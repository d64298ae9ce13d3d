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
  consecutive checks.

The chunk function is compiled once per (capacity, node capacity, chunk
length, dtype); `TRACE_COUNT` counts its traces.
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
from granjax.dem.step import (ContactForces, _body_and_damping, _forces, contact_forces, critical_dt,
                              energy, refresh_forces, step)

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
    #: `contact_forces` at the returned state and contacts when the run ended at rest (the
    #: last rest check evaluated them: no separate compile of `contact_forces`); else None.
    forces: ContactForces | None = None


def _chunk(state, contacts, templates, params, limit, rebuild=None, *, n: int):
    """Up to ``limit`` of ``n`` scanned steps; with ``rebuild`` = (nbrs, lo, hi) a stale list is
    rebuilt in place (`contact.device_rebuild`), otherwise stepping stops when it goes stale."""
    TRACE_COUNT["chunk"] += 1
    radius = templates.culling_radius[state.template]

    def body(carry, _):
        s, c, nb, done, blocked, rebuilt = carry
        if rebuild is not None:
            want = c.stale & ~c.overflow & ~blocked & (done < limit)
            c, nb, ok = jax.lax.cond(
                want, lambda a: device_rebuild(*a, rebuild[1], rebuild[2], radius,
                                               period=params.period),
                lambda a: (a[1], a[2], jnp.ones((), bool)), (s, c, nb))
            blocked = blocked | ~ok
            rebuilt = rebuilt + (want & ok).astype(jnp.int32)
        go = ~(c.stale | c.overflow) & (done < limit)
        s, c = jax.lax.cond(go, lambda sc: step(sc[0], sc[1], templates, params),
                            lambda sc: sc, (s, c))
        return (s, c, nb, done + go.astype(jnp.int32), blocked, rebuilt), kinetic_energy(s, templates)

    nb0 = None if rebuild is None else rebuild[0]
    zero = jnp.zeros((), jnp.int32)
    (state, contacts, nb, done, _, rebuilt), ke = jax.lax.scan(
        body, (state, contacts, nb0, zero, jnp.zeros((), bool), zero), None, length=n)
    return state, contacts, done, ke, nb, rebuilt


_chunk_jit = jax.jit(_chunk, static_argnames=("n",))


def unbalanced_force_ratio(state: State, contacts: Contacts, templates, params: Params):
    """mean over free grains of |net force| / mean |contact force| over touching contacts.

    Net forces are evaluated without the global and local damping (which would
    hide an imbalance), with the stored tangential history.
    """
    return _evaluate(state, contacts, templates, params)[1]


def _evaluate(state: State, contacts: Contacts, templates, params: Params):
    """(state with refreshed force/torque, unbalanced-force ratio, ContactForces, (nodes, wall
    pairs) needed by the narrow / wall phase): one compile."""
    # One contact evaluation for both (two inlined copies of the narrow and wall phases
    # doubled this program's compile time: ~11 s against ~10 s for a whole step chunk).
    f_c, t_c, _, _, needed, _, cf = _forces(state, contacts, templates, params, increment=False,
                                             contact_sums=True)
    force, torque = _body_and_damping(f_c, t_c, state, templates, params)
    state = state.replace(force=force, torque=torque)
    p0 = params.replace(global_damping=jnp.zeros_like(params.global_damping),
                        local_damping=jnp.zeros_like(params.local_damping))
    force, _ = _body_and_damping(f_c, t_c, state, templates, p0)
    mobile = state.active & ~state.fixed
    net = jnp.sqrt(jnp.sum(force**2, -1))
    mean_net = jnp.sum(jnp.where(mobile, net, 0.0)) / jnp.maximum(jnp.sum(mobile), 1)
    fc = jnp.sqrt(jnp.sum(cf.force**2, -1))
    fw = jnp.sqrt(jnp.sum(cf.wall_force**2, -1))
    n_c = jnp.sum(cf.touching) + jnp.sum(cf.wall_touching)
    mean_c = (jnp.sum(jnp.where(cf.touching, fc, 0.0))
              + jnp.sum(jnp.where(cf.wall_touching, fw, 0.0))) / jnp.maximum(n_c, 1)
    ratio = jnp.where(mean_c > 0, mean_net / jnp.where(mean_c > 0, mean_c, 1.0), jnp.inf)
    return state, ratio, cf, needed


_evaluate_jit = jax.jit(_evaluate)

#: Compiled chunk / evaluation programs kept per process. Each compiled program holds ~1,000
#: memory mappings on the CPU backend (measured: a 3D settling run's process grew ~1k maps
#: per chunk compile); a long run whose buffers grow many times, or many runs of different
#: sizes in one process, would otherwise reach the kernel's limit (vm.max_map_count, 65,530
#: by default) and die with "LLVM compilation error: Cannot allocate memory". Past this
#: many entries the caches are cleared (the current shapes recompile once).
MAX_CACHED_PROGRAMS = 8


def _bound_compile_cache() -> bool:
    """Clear the chunk / evaluation compile caches if they hold more than MAX_CACHED_PROGRAMS."""
    cleared = False
    for fn in (_chunk_jit, _evaluate_jit, contact_forces, refresh_forces, energy):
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
    contacts = broad_phase.build(state, params, old=contacts)
    while True:  # the first evaluation must fit the buffers too (forces, overlap check)
        s0, _, cf, needed = _evaluate_jit(state, contacts, templates, params)
        if not _grow_buffers(broad_phase, *needed):
            break
        contacts = broad_phase.build(state, params, old=contacts)
    state = s0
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
        s1, c1, done, ke, nb1, rebuilt = _chunk_jit(state, contacts, templates, params, n,
                                                    broad_phase.device_carry(), n=chunk)
        if _grow_buffers(broad_phase, c1.n_nodes_needed, c1.n_walls_needed,
                         c1.n_blocks_needed, c1.n_cover_needed, c1.n_wall_nodes_needed):
            # redo the chunk from its start state with the larger buffers
            contacts = broad_phase.build(state, params, old=contacts)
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
        info.ke_history.extend(np.asarray(ke[:done]).tolist())
        if bool(contacts.stale):  # a rebuild the chunk could not do (a buffer must grow)
            contacts = broad_phase.build(state, params, old=contacts)
            info.rebuilds += 1
        ke_now = float(kinetic_energy(state, templates))
        unb = None
        if until_rest:
            if ke_now < ke_threshold:  # the force evaluation only when rest is possible
                _, unb, cf_rest, _ = _evaluate_jit(state, contacts, templates, params)
                unb = float(unb)
                if unb < unbalanced_threshold:
                    consecutive += 1
                    if consecutive >= rest_checks:
                        info.reached_rest = True
                        info.forces = cf_rest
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
