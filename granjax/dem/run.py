"""The driver: `lax.scan` chunks, neighbour-list rebuilds, overflow recovery, run-to-rest.

`run` owns the host loop (DESIGN "Rules of the engine"): it builds the contact list
(`granjax.dem.broad.BroadPhase`), runs one jit-compiled chunk of up to ``chunk`` steps at a
time (`run_chunk`), and between chunks

* redoes the chunk with larger buffers when a buffer overflowed (logged with the needed
  size on the ``granjax.dem`` logger; never silent);
* rebuilds the contact list when a grain moved more than ~skin/2 and the chunk could not
  do it itself (inside the chunk the remaining steps are skipped as soon as the list goes
  stale and cannot be rebuilt, so no step ever runs on a stale list);
* raises `FloatingPointError` naming the first grain with a NaN/Inf;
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
"""

from __future__ import annotations

import enum
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

import numpy as np
import jax
import jax.numpy as jnp

from granjax.dem.broad import BroadPhase, device_rebuild
from granjax.dem.contacts import Capacities, Contacts
from granjax.dem.state import Params, State, kinetic_energy
from granjax.dem.step import (ContactForces, contact_forces, critical_dt, energy,
                              evaluate_forces, refresh_forces, step_with_forces,
                              unbalanced_ratio)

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


@dataclass(frozen=True)
class Checks:
    """Input checks of `run`: the time step against `critical_dt` (an error, or a warning
    with ``allow_unstable_dt``) and the initial overlaps (an error above ``overlap_tol`` ×
    the smaller radius)."""

    dt: bool = True
    allow_unstable_dt: bool = False
    overlap: bool = True
    overlap_tol: float = 0.05

    def __post_init__(self):
        if not self.overlap_tol >= 0:
            raise ValueError(f"Checks.overlap_tol = {self.overlap_tol!r}: expected >= 0")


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


def chunk_steps(state, contacts, templates, params, limit, rebuild=None, *,
                n: int) -> ChunkResult:
    """Up to ``limit`` of ``n`` scanned steps; with ``rebuild`` = (nbrs, lo, hi) a stale list is
    rebuilt in place (`granjax.dem.broad.device_rebuild`), otherwise stepping stops when it
    goes stale."""
    TRACE_COUNT["chunk"] += 1
    radius = templates.culling_radius[state.template]
    zeros = lambda tree: jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), tree)
    _, _, cf0, fc0 = zeros(jax.eval_shape(step_with_forces, state, contacts, templates, params))

    def advance(sc):
        s, c, _, _ = sc
        return step_with_forces(s, c, templates, params)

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
    ratio = jnp.where(done > 0, unbalanced_ratio(f_c, state, templates, params, cf), jnp.inf)
    return ChunkResult(state=state, contacts=contacts, done=done, ke=ke, nbrs=nb,
                       rebuilt=rebuilt, unbalanced=ratio, forces=cf)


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
    for fn in (run_chunk, contact_forces, refresh_forces, energy):
        size = getattr(fn, "_cache_size", None)  # jax.jit's cache size (JAX >= 0.4.26)
        if size is not None and size() > MAX_CACHED_PROGRAMS:
            fn.clear_cache()
            cleared = True
    return cleared


def first_bad_grain(state: State) -> np.ndarray:
    """Indices of the grains whose position, velocity, orientation or spin is NaN/Inf."""
    bad = ~np.isfinite(np.asarray(state.x)).all(1) | ~np.isfinite(np.asarray(state.v)).all(1)
    w = np.asarray(state.w).reshape(state.n_grains, -1)
    q = np.asarray(state.orientation).reshape(state.n_grains, -1)
    bad |= ~np.isfinite(w).all(1) | ~np.isfinite(q).all(1)
    return np.flatnonzero(bad)


def check_inputs(state: State, templates, params: Params, checks: Checks = Checks()):
    """Dimension / NaN / time-step checks of `run` (ValueError with the reason)."""
    if not (state.dim == templates.dim == params.dim):
        raise ValueError(f"mixed dimensions: state {state.dim}-D, templates {templates.dim}-D, "
                         f"params (gravity) {params.dim}-D")
    bad = first_bad_grain(state)
    if bad.size:
        raise ValueError(f"state has NaN/Inf for grain {int(bad[0])}")
    for name in ("dt", "k_n", "k_s", "mu", "e_n", "e_t", "global_damping", "local_damping"):
        if not np.all(np.isfinite(np.asarray(getattr(params, name)))):
            raise ValueError(f"params.{name} is NaN/Inf")
    if checks.dt:
        dtc = critical_dt(templates, params)
        if float(params.dt) > dtc:
            msg = (f"dt = {float(params.dt):.3e} s exceeds the critical time step estimate "
                   f"{dtc:.3e} s (stiffest contact, smallest mass; see step.critical_dt)")
            if not checks.allow_unstable_dt:
                raise ValueError(msg + "; pass checks=Checks(allow_unstable_dt=True) to run anyway")
            warnings.warn(msg, RuntimeWarning)


def _grow_buffers(broad_phase: BroadPhase, contacts: Contacts) -> bool:
    """Grow the buffers that the needs of ``contacts`` overflow (`BroadPhase.grow`)."""
    bound_compile_cache()  # checked every chunk: growths add programs for new shapes
    return broad_phase.grow(contacts.needs.to_host())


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
      checks: input checks (`Checks`: time step, initial overlaps).
      contacts: a contact list to continue from (its tangential history is carried over).
      broad_phase: a `BroadPhase` to reuse (its compiled helpers and buffer sizes).
      progress: called after each chunk with a dict (steps, ke, unbalanced, rebuilds,
        capacity).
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
    # The forces at the start (the first half kick uses them), the initial overlap check and
    # the buffer needs: one step of the chunk program with dt = 0 (positions, velocities and
    # springs do not move; the returned contacts are dropped), so a run compiles one program.
    p_eval = params.replace(dt=jnp.zeros_like(params.dt))
    while True:  # the first evaluation must fit the buffers too
        first = run_chunk(state, contacts, templates, p_eval, 1, broad_phase.device_carry(),
                          n=chunk)
        if not _grow_buffers(broad_phase, first.contacts):
            break
        contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
    if int(first.done) != 1:
        raise RuntimeError("the initial force evaluation did not run on a fresh contact list "
                           f"(stale={bool(first.contacts.stale)}, "
                           f"overflow={bool(first.contacts.overflow)})")
    state = state.replace(force=first.state.force, torque=first.state.torque)
    if checks.overlap:
        check_overlaps(state, first.forces, templates, checks.overlap_tol)
    ke_threshold = None if rest is None else rest.ke_threshold
    if rest is not None and ke_threshold is None:
        m = np.asarray(templates.mass)[np.asarray(state.template)]
        g = float(np.linalg.norm(np.asarray(params.gravity)))
        ke_threshold = 1e-4 * m.sum() * max(g, 1e-12) * r_mean
    info = RunInfo(broad_phase=broad_phase,
                   status=RunStatus.STEPS_DONE if rest is None else RunStatus.NOT_AT_REST)
    consecutive = 0
    while info.steps < limit:
        n = min(chunk, limit - info.steps)
        out = run_chunk(state, contacts, templates, params, n, broad_phase.device_carry(),
                        n=chunk)
        if _grow_buffers(broad_phase, out.contacts):
            # redo the chunk from its start state with the larger buffers
            contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
            info.redone_chunks += 1
            continue
        done = int(out.done)
        bad = first_bad_grain(out.state)
        if bad.size:
            raise FloatingPointError(f"NaN/Inf in the state of grain {int(bad[0])} after step "
                                     f"{info.steps + done}")
        state, contacts = out.state, out.contacts
        broad_phase.accept(out.nbrs)
        info.steps += done
        info.rebuilds += int(out.rebuilt)
        ke = np.asarray(out.ke)
        info.ke_history.extend(ke[:done].tolist())
        if bool(contacts.stale):  # a rebuild the chunk could not do (a buffer must grow)
            contacts = broad_phase.build(state, params, old=contacts, defer_lists=True)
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

