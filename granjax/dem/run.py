"""The driver: `lax.scan` chunks, neighbour-list rebuilds, overflow recovery, run-to-rest.

`run` owns the host loop (DESIGN "Rules of the engine"): it builds the contact list
(`granjax.dem.broad.BroadPhase`), runs one jit-compiled chunk of up to ``chunk`` steps at a
time (`run_chunk`), and between chunks

* redoes the chunk with larger buffers when a buffer overflowed (logged with the needed
  size on the ``granjax.dem`` logger; never silent);
* rebuilds the contact list when a grain moved more than ~skin/2 and the chunk could not
  do it itself (inside the chunk the remaining steps are skipped as soon as the list goes
  stale and cannot be rebuilt, so no step ever runs on a stale list);
* raises `FloatingPointError` naming the first grain with a NaN/Inf, and its subclass
  `RunawayError` where the chunk's runaway checks failed (`Checks`: a grain that moved more
  than ``max_move`` × its radius in a step, or kinetic + elastic energy beyond
  ``max_energy_growth`` × what the start and the work of gravity and external forces
  supply; measured after every step inside the compiled chunk, which stops at the first
  failing step) or a buffer or the cell list would grow beyond ``max_buffer_growth`` ×
  its start (checked before it is allocated);
* checks rest (capabilities D6, `Rest`): kinetic energy below ``ke_threshold`` (default
  1e-4 · N · m̄ · |g| · R̄, YADE's ratio) and the unbalanced-force ratio
  mean_i|ΣF_i| / mean_c|F_c| below ``unbalanced_threshold`` (Tu & Andrade 2008), at
  ``checks`` consecutive checks. Both come from the chunk's last step: its kinetic energy
  and the forces it evaluated at the returned positions (YADE's convention:
  ``unbalancedForce()`` reads the forces of the last step).

A run compiles one program per (capacities, chunk length, dtype): the chunk. The forces
before the first step (and the initial overlap check and buffer needs) come from the same
program, run for one step with dt = 0. A contact-list build leaves the node and wall lists
whose buffers are already sized to the chunk's first step
(``BroadPhase.build(defer_lists=True)``), so a buffer growth compiles the chunk and
nothing else. `TRACE_COUNT` counts the chunk's traces.

The checks themselves (`Checks`, `RunawayError`, `ContactOverflowError`, the chunk's
`Guard` / `Runaway`, `check_inputs`, `check_overlaps`, `BufferBound`, `check_contacts`) live
in `granjax.dem.guards`; their names are importable from here too.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

import numpy as np
import jax
import jax.numpy as jnp

from granjax.dem import batching
from granjax.dem.broad import BroadPhase
from granjax.dem.contacts import Capacities, Contacts
from granjax.dem.guards import (BufferBound, Checks, Guard, Runaway, RunawayError,
                                _runaway_message, _watch, check_contacts, check_inputs,
                                check_overlaps, first_bad_grain)
from granjax.dem.pairlist import device_rebuild
from granjax.dem.state import Params, State, kinetic_energy
from granjax.dem.step import (ContactForces, contact_forces, energy, evaluate_forces,
                              refresh_forces, step, step_with_forces, unbalanced_ratio)

# re-exported: callers and tests import these from granjax.dem.run
from granjax.dem.guards import (CELL_FLOOR, ContactOverflowError, centre_depth,  # noqa: F401
                                dense_estimates)
from granjax.dem.lookup import phi_value  # noqa: F401
from granjax.dem.step import critical_dt  # noqa: F401

TRACE_COUNT = {"chunk": 0}


@dataclass(frozen=True)
class Rest:
    """When a run is at rest (capabilities D6): kinetic energy below ``ke_threshold`` and the
    unbalanced-force ratio below ``unbalanced_threshold`` at ``checks`` consecutive chunk
    ends. ``ke_threshold`` None: 1e-4 · Σm · |g| · R̄ (YADE's criterion)."""

    ke_threshold: float | None = None
    """J (2D: per unit thickness)."""
    unbalanced_threshold: float = 0.01
    """mean |net force| / mean |contact force| (Tu & Andrade 2008)."""
    checks: int = 1
    """consecutive chunk ends that must meet both criteria."""

    def __post_init__(self):
        if self.ke_threshold is not None and not self.ke_threshold > 0:
            raise ValueError(f"Rest.ke_threshold = {self.ke_threshold!r}: expected > 0 or None")
        if not self.unbalanced_threshold > 0:
            raise ValueError(f"Rest.unbalanced_threshold = {self.unbalanced_threshold!r}: "
                             "expected > 0")
        if int(self.checks) != self.checks or self.checks < 1:
            raise ValueError(f"Rest.checks = {self.checks!r}: expected an integer >= 1")


class RunStatus(enum.Enum):
    """How a `run` ended."""

    AT_REST = "at_rest"
    """rest was requested and reached."""
    NOT_AT_REST = "not_at_rest"
    """rest was requested but the step limit came first."""
    STEPS_DONE = "steps_done"
    """no rest detection (``rest=None``): the requested steps were run."""


@dataclass
class RunInfo:
    """What happened in a `run` call."""

    steps: int = 0
    status: RunStatus = RunStatus.STEPS_DONE
    ke_history: list = field(default_factory=list)
    unbalanced_history: list = field(default_factory=list)
    rebuilds: int = 0
    redone_chunks: int = 0
    capacities: Capacities = field(default_factory=Capacities)
    """the buffer sizes at the end of the run."""
    reallocations: list = field(default_factory=list)
    wall_time_s: float = 0.0
    broad_phase: BroadPhase | None = None
    max_move: float = 0.0
    """the largest move of a grain in one step / its bounding radius (`Checks.max_move`)."""
    max_energy_ratio: float = 0.0
    """the largest kinetic + elastic energy / (the start's + the work of gravity and f_ext
    since + the floor) after a step (`Checks.max_energy_growth`)."""
    #: When the run ended at rest: the contact forces of its last step, evaluated at the
    #: returned positions (those ``state.force`` holds; `contact_forces` at the returned
    #: state differs by the last half kick of the velocities in the contact damping and
    #: one spring increment). None otherwise.
    forces: ContactForces | None = None

    @property
    def reached_rest(self) -> bool:
        return self.status is RunStatus.AT_REST


class ChunkResult(NamedTuple):
    """What one compiled chunk returns (`run_chunk`)."""

    state: State
    contacts: Contacts
    done: jnp.ndarray
    """[] int32 steps done."""
    ke: jnp.ndarray
    """[n] kinetic energy after each of the n iterations, J."""
    nbrs: Any
    """the jax-md neighbour list (None without in-chunk rebuilds)."""
    rebuilt: jnp.ndarray
    """[] int32 in-chunk rebuilds."""
    unbalanced: jnp.ndarray
    """[] unbalanced-force ratio of the last step's forces (inf if no step was done)."""
    forces: ContactForces
    """the contact forces of the last step (zeros if no step was done)."""
    runaway: Runaway | None = None
    """what the runaway checks saw (None: no ``guard``)."""
    depth: jnp.ndarray | None = None
    """[P, 2] `centre_depth` of the last step's pairs at the returned state where
    ``guard.depth``, else zeros (None: no ``guard``)."""


def chunk_steps(state, contacts, templates, params, limit, rebuild=None, guard=None, *,
                n: int) -> ChunkResult:
    """Up to ``limit`` of ``n`` scanned steps; with ``rebuild`` = (nbrs, lo, hi) a stale list is
    rebuilt in place (`granjax.dem.pairlist.device_rebuild`), otherwise stepping stops when it
    goes stale. With a `Guard` the runaway checks run after every step and stepping stops
    after the first step that fails one (`ChunkResult.runaway`); they change no number."""
    TRACE_COUNT["chunk"] += 1
    radius = templates.culling_radius[state.template]
    zeros = lambda tree: jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), tree)
    _, _, cf0, fc0 = zeros(jax.eval_shape(step_with_forces, state, contacts, templates, params))

    def advance(sc):
        s, c, _, _ = sc
        return step_with_forces(s, c, templates, params)

    def body(carry, _):
        s, c, nb, done, blocked, rebuilt, cf, f_c, rec = carry
        if rebuild is not None:
            want = c.stale & ~c.overflow & ~blocked & (done < limit)
            c, nb, ok = batching.cond(
                want, lambda a: device_rebuild(*a, rebuild[1], rebuild[2], radius,
                                               period=params.period),
                lambda a: (a[1], a[2], jnp.ones((), bool)), (s, c, nb))
            blocked = blocked | ~ok
            rebuilt = rebuilt + (want & ok).astype(jnp.int32)
        go = ~(c.stale | c.overflow) & (done < limit)
        if guard is not None:
            go = go & ~rec.tripped
        s1, c, cf, f_c = batching.cond(go, advance, lambda sc: sc, (s, c, cf, f_c))
        ke = kinetic_energy(s1, templates)
        done = done + go.astype(jnp.int32)
        if guard is not None:
            rec = _watch(rec, s, s1, cf, ke, go, done, guard, templates, params)
        return (s1, c, nb, done, blocked, rebuilt, cf, f_c, rec), ke

    nb0 = None if rebuild is None else rebuild[0]
    zero = jnp.zeros((), jnp.int32)
    rec0 = None if guard is None else Runaway.zeros(state.x.dtype)
    (state, contacts, nb, done, _, rebuilt, cf, f_c, rec), ke = jax.lax.scan(
        body, (state, contacts, nb0, zero, jnp.zeros((), bool), zero, cf0, fc0, rec0), None,
        length=n)
    ratio = jnp.where(done > 0, unbalanced_ratio(f_c, state, templates, params, cf), jnp.inf)
    depth = None
    if guard is not None:
        shape = (cf.pairs.shape[0], 2)
        depth = batching.cond(guard.depth,
                             lambda a: centre_depth(a[0], a[1], a[2], templates),
                             lambda a: jnp.zeros(shape, state.x.dtype),
                             (state, cf.pairs, cf.shift))
    return ChunkResult(state=state, contacts=contacts, done=done, ke=ke, nbrs=nb,
                       rebuilt=rebuilt, unbalanced=ratio, forces=cf, runaway=rec, depth=depth)


#: `chunk_steps`, compiled (one program per capacities, chunk length and dtype).
run_chunk = jax.jit(chunk_steps, static_argnames=("n",))


def unbalanced_force_ratio(state: State, contacts: Contacts, templates, params: Params):
    """mean over free grains of |net force| / mean |contact force| over touching contacts,
    evaluated at ``state`` with the stored tangential history.

    Net forces are taken without the global and local damping (which would hide an
    imbalance). `run`'s rest check computes the same ratio from the forces of its last
    step (`chunk_steps`) instead of evaluating them again.
    """
    ev = evaluate_forces(state, contacts, templates, params, increment=False, contact_sums=True)
    return unbalanced_ratio(ev.force, state, templates, params, ev.contacts)


#: Compiled programs kept per process, per function (the chunk, the public evaluations).
#: Each compiled program holds ~1,000 memory mappings on the CPU backend; a long run whose
#: buffers grow many times, or many runs of different sizes in one process, would
#: otherwise reach the kernel's limit (vm.max_map_count, 65,530 by default) and die with
#: "LLVM compilation error: Cannot allocate memory". Past this many entries the caches are
#: cleared (the current shapes recompile once).
MAX_CACHED_PROGRAMS = 8


def bound_compile_cache() -> bool:
    """Clear the chunk's and the public evaluations' compile caches where one holds more than
    MAX_CACHED_PROGRAMS."""
    cleared = False
    for fn in (run_chunk, contact_forces, refresh_forces, energy, step_program):
        size = getattr(fn, "_cache_size", None)  # jax.jit's cache size (JAX >= 0.4.26)
        if size is not None and size() > MAX_CACHED_PROGRAMS:
            fn.clear_cache()
            cleared = True
    return cleared


def _grow_buffers(broad_phase: BroadPhase, contacts: Contacts,
                  bound: BufferBound | None = None) -> bool:
    """Grow the buffers that the needs of ``contacts`` overflow (`BroadPhase.grow`); with a
    ``bound``, a `RunawayError` before a buffer beyond it is allocated."""
    bound_compile_cache()  # checked every chunk: growths add programs for new shapes
    before = broad_phase.capacities
    grew = broad_phase.grow(contacts.needs.to_host())
    if grew and bound is not None:
        try:
            bound.check(broad_phase.capacities)
        except RunawayError:
            broad_phase.capacities = before  # (nothing of the refused size was allocated)
            raise
    return grew


def run(state: State, templates, params: Params, *, n_steps: int | None = None,
        rest: Rest | None = Rest(), max_steps: int = 10**6, chunk: int = 500,
        skin: float | None = None, capacities: Capacities | None = None,
        checks: Checks = Checks(), contacts: Contacts | None = None,
        broad_phase: BroadPhase | None = None, progress: Callable | None = None,
        verbose: bool = True):
    """Run to rest and/or for ``n_steps`` steps; returns (state, contacts, RunInfo).

    Args:
      n_steps: step limit (None: ``max_steps``).
      rest: the rest criteria (`Rest`); the run stops at rest. None: no rest detection.
      chunk: steps per compiled `lax.scan` chunk (rest / rebuild checks in between).
      skin: verlet skin, m (default 0.2 × mean bounding radius).
      capacities: initial buffer sizes (`Capacities`; None entries are sized from the
        first build). Ignored when ``broad_phase`` is given (it holds its own).
      checks: input and runaway checks (`Checks`: time step, initial overlaps, tunnelling,
        energy growth, buffer growth).
      contacts: a contact list to continue from (its tangential history is carried over).
      broad_phase: a `BroadPhase` to reuse (its compiled helpers and buffer sizes).
      progress: called after each chunk with a dict (steps, ke, unbalanced, rebuilds,
        capacity).

    Raises:
      ValueError: bad inputs (`check_inputs`) or initial overlaps (`check_overlaps`).
      FloatingPointError: NaN/Inf in the state, naming the first such grain; its subclass
        `RunawayError` for a grain that moved too far in a step, energy grown without a
        source, or a buffer or the cell list grown beyond its bound (`Checks`).
    """
    t0 = time.perf_counter()
    bound_compile_cache()
    check_inputs(state, templates, params, checks)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    limit = max_steps if n_steps is None else int(n_steps)
    if limit < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    r_mean = float(np.mean(np.asarray(templates.radius)[np.asarray(state.template)]))
    if skin is None:
        skin = 0.2 * r_mean
    if broad_phase is None:
        broad_phase = BroadPhase(templates, skin=skin, capacities=capacities, verbose=verbose)
    contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
    bound = None
    if checks.max_buffer_growth is not None:
        bound = BufferBound(broad_phase, state, templates, params, checks.max_buffer_growth)
    # The forces at the start (the first half kick uses them), the initial overlap check and
    # the buffer needs: one step of the chunk program with dt = 0 (positions, velocities and
    # springs do not move; the returned contacts are dropped), so a run compiles one program.
    p_eval = params.replace(dt=jnp.zeros_like(params.dt))
    while True:  # the first evaluation must fit the buffers too
        first = run_chunk(state, contacts, templates, p_eval, 1, broad_phase.device_carry(),
                          Guard.off(state, depth=checks.overlap), n=chunk)
        if not _grow_buffers(broad_phase, first.contacts, bound):
            break
        contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
        if bound is not None:
            bound.check(broad_phase.capacities)
    if int(first.done) != 1:
        raise RuntimeError("the initial force evaluation did not run on a fresh contact list "
                           f"(stale={bool(first.contacts.stale)}, "
                           f"overflow={bool(first.contacts.overflow)})")
    state = state.replace(force=first.state.force, torque=first.state.torque)
    if checks.overlap:
        check_overlaps(state, first.forces, templates, checks.overlap_tol, first.depth)
    m = np.asarray(templates.mass)[np.asarray(state.template)]
    g = float(np.linalg.norm(np.asarray(params.gravity)))
    # the default rest threshold, YADE's 1e-4 · Σm · |g| · R̄ (also the energy check's floor)
    ke_scale = 1e-4 * m[np.asarray(state.active)].sum() * g * r_mean
    ke_threshold = None if rest is None else rest.ke_threshold
    if rest is not None and ke_threshold is None:
        ke_threshold = 1e-4 * m.sum() * max(g, 1e-12) * r_mean
    dtype = state.x.dtype
    off = jnp.asarray(jnp.inf, dtype)
    guard = Guard(
        max_move=off if checks.max_move is None else jnp.asarray(checks.max_move, dtype),
        growth=(off if checks.max_energy_growth is None
                else jnp.asarray(checks.max_energy_growth, dtype)),
        floor=jnp.asarray(ke_scale, dtype),
        k0=(first.ke[0] + first.forces.elastic_energy).astype(dtype),  # (dt = 0: the start's)
        x0=state.x, depth=jnp.zeros((), bool))
    info = RunInfo(broad_phase=broad_phase,
                   status=RunStatus.STEPS_DONE if rest is None else RunStatus.NOT_AT_REST)
    consecutive = 0
    while info.steps < limit:
        n = min(chunk, limit - info.steps)
        out = run_chunk(state, contacts, templates, params, n, broad_phase.device_carry(),
                        guard, n=chunk)
        if _grow_buffers(broad_phase, out.contacts, bound):
            # redo the chunk from its start state with the larger buffers
            contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
            if bound is not None:
                bound.check(broad_phase.capacities)
            info.redone_chunks += 1
            continue
        done = int(out.done)
        bad = first_bad_grain(out.state)
        if bad.size:
            raise FloatingPointError(f"NaN/Inf in the state of grain {int(bad[0])} after step "
                                     f"{info.steps + done}")
        rw = jax.device_get(out.runaway._asdict())
        info.max_move = max(info.max_move, float(rw["max_move"]))
        info.max_energy_ratio = max(info.max_energy_ratio, float(rw["max_ratio"]))
        if rw["tripped"]:
            raise RunawayError(_runaway_message(rw, info.steps + done, templates, params,
                                                out.state, checks),
                               state=out.state, step=info.steps + done, grain=int(rw["grain"]),
                               details={k: v.item() for k, v in rw.items()})
        state, contacts = out.state, out.contacts
        broad_phase.accept(out.nbrs)
        info.steps += done
        info.rebuilds += int(out.rebuilt)
        ke = np.asarray(out.ke)
        info.ke_history.extend(ke[:done].tolist())
        if bool(contacts.stale):  # a rebuild the chunk could not do (a buffer must grow)
            if bound is not None:
                bound.check_cells(state, info.steps)
            contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
            if bound is not None:
                bound.check(broad_phase.capacities)
            info.rebuilds += 1
        ke_now = float(ke[-1])  # the returned state's (no step after `done` moves anything)
        unb = None
        if rest is not None:
            if ke_now < ke_threshold and done > 0:  # the last step's forces: no re-evaluation
                unb = float(out.unbalanced)
                if unb < rest.unbalanced_threshold:
                    consecutive += 1
                    if consecutive >= rest.checks:
                        info.status = RunStatus.AT_REST
                        info.forces = out.forces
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
    info.capacities = contacts.capacities
    info.reallocations = list(broad_phase.reallocations)
    info.wall_time_s = time.perf_counter() - t0
    return state, contacts, info


#: `step`, compiled (`checked_step`).
step_program = jax.jit(step)


def checked_step(state: State, contacts: Contacts, templates, params: Params,
                 broad_phase: BroadPhase | None = None):
    """`step` that never drops a contact silently; returns (state, contacts). Host code (not
    jittable): one compiled step (`step_program`) and a device → host read of two flags
    per call.

    Without ``broad_phase``: a RuntimeError if ``contacts`` is stale, a
    `ContactOverflowError` (each buffer, its need and capacity) if a buffer overflowed
    before or in the step (`check_contacts`). With the ``broad_phase`` that built
    ``contacts``, as `run` does: a stale list is rebuilt before the step; where a buffer
    overflowed (at the build or in the step) the buffers grow (`BroadPhase.grow`, logged)
    and the step is redone from ``state`` on a list rebuilt there; a list the step left
    stale is rebuilt at the new state.
    """
    if broad_phase is not None:
        if bool(contacts.overflow) and _grow_buffers(broad_phase, contacts):
            contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
        elif bool(contacts.stale):
            contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
    check_contacts(contacts)
    while True:
        s1, c1 = step_program(state, contacts, templates, params)
        if broad_phase is None or not bool(c1.overflow):
            break
        if not _grow_buffers(broad_phase, c1):
            break  # (nothing grew: check_contacts raises below)
        contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
    check_contacts(c1, stale=False)
    if broad_phase is not None and bool(c1.stale):
        c1 = broad_phase.build(s1, params, old=c1, defer_lists=True)
    return s1, c1
