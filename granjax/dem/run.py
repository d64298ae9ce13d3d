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
"""

from __future__ import annotations

import enum
import math
import numbers
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

import numpy as np
import jax
import jax.numpy as jnp

from granjax.dem import sizing
from granjax.dem.broad import BroadPhase, device_rebuild
from granjax.dem.contacts import BUFFERS, Capacities, Contacts
from granjax.dem.integrate import rotation_matrix
from granjax.dem.lookup import phi_value
from granjax.dem.state import Params, State, check_templates, kinetic_energy
from granjax.dem.step import (ContactForces, contact_forces, critical_dt, energy,
                              evaluate_forces, refresh_forces, step, step_with_forces,
                              unbalanced_ratio)
from granjax.shape.templates import NODE_BLOCK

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
    """The checks of `run`: its inputs, the initial overlaps, and per chunk the runaway
    checks (each threshold None: that check is off).

    At the start: the time step against `critical_dt` (an error, or a warning with
    ``allow_unstable_dt``); the templates' mass properties; the initial overlaps (an
    error above ``overlap_tol`` × the smaller radius, by the deepest node's penetration
    or by the largest ball about either grain's centre inside both grains, which catches
    superposed grains).

    In every chunk, inside the compiled program (a `RunawayError` names the grain, its
    speed and the time steps that would be safe):

    * tunnelling: no grain may move more than ``max_move`` × its bounding radius in one
      step (centre displacement + the spin's arc at that radius, |ω| r dt);
    * energy: kinetic + elastic energy may not exceed ``max_energy_growth`` × (that energy
      at the start + the work gravity and the external forces did since) + 1e-4 · Σm·|g|·R̄
      (the default rest threshold's scale): nothing else feeds a run;

    and on the host, before a buffer is allocated: no buffer may grow beyond
    ``max_buffer_growth`` × the larger of its size at the start and a dense packing's
    estimate (`granjax.dem.sizing`), nor the cell list beyond that factor × its cells at
    the start (at least `CELL_FLOOR` cells).
    """

    dt: bool = True
    allow_unstable_dt: bool = False
    overlap: bool = True
    overlap_tol: float = 0.05
    max_move: float | None = 0.5
    """largest move per step, × the grain's bounding radius. Two grains approaching each
    other at ½ r per step close by r in one step: from touching to a centre inside the
    other before a contact force has acted (tunnelling). The default pluviation's fastest
    grains (≈ 100 m/s after a 360 m fall, dt = ½ critical_dt) move 0.13 r per step."""
    max_energy_growth: float | None = 10.0
    """kinetic + elastic energy / (the start's + the work of gravity and f_ext since).
    Velocity Verlet's energy error at dt = 0.9 × the critical step of a contact is a
    factor 1/(1 − 0.9²) ≈ 5 at most; a runaway grows without bound."""
    max_buffer_growth: float | None = 16.0
    """largest buffer / max(its size at the start, a dense packing's estimate). The dense
    estimates' calibration covers flat-faced grains within 4×, and a growth adds 1.5 × the
    need: a valid run stays within 6×."""

    def __post_init__(self):
        if not self.overlap_tol >= 0:
            raise ValueError(f"Checks.overlap_tol = {self.overlap_tol!r}: expected >= 0")
        for name, lo in (("max_move", 0.0), ("max_energy_growth", 1.0),
                         ("max_buffer_growth", 1.0)):
            v = getattr(self, name)
            number = isinstance(v, numbers.Real) and not isinstance(v, bool)
            if v is not None and not (number and v > lo):
                raise ValueError(f"Checks.{name} = {v!r}: expected a number > {lo:g} or None")


class RunawayError(FloatingPointError):
    """A run blew up: a grain moved too far in one step (tunnelling), the energy grew
    without a source, or a buffer or the cell list grew without bound (`Checks`). A
    `FloatingPointError`, as NaN/Inf in the state is: ``except FloatingPointError`` catches
    every blow-up of a run. ``state`` is the state after the step that tripped the check
    (None for a buffer), ``step`` the run's step count then, ``grain`` the grain named,
    ``details`` what the chunk's checks measured (`Runaway`'s fields; None for a buffer)."""

    def __init__(self, message: str, *, state: State | None = None, step: int | None = None,
                 grain: int | None = None, details: dict | None = None):
        super().__init__(message)
        self.state, self.step, self.grain, self.details = state, step, grain, details


class ContactOverflowError(RuntimeError):
    """A contact buffer of a `step` was too small: contacts were dropped (`checked_step`,
    `check_contacts`). ``needs`` / ``capacities``: {buffer: size} of the buffers that
    overflowed."""

    def __init__(self, message: str, needs: dict, capacities: dict):
        super().__init__(message)
        self.needs, self.capacities = needs, capacities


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


class Guard(NamedTuple):
    """The inputs of a chunk's runaway checks (`chunk_steps`, `Checks`): traced arrays, so
    other thresholds or another start compile nothing."""

    max_move: jnp.ndarray
    """[] the largest move per step / bounding radius (inf: off)."""
    growth: jnp.ndarray
    """[] kinetic + elastic energy may not exceed growth × (k0 + work) + floor (inf: off)."""
    floor: jnp.ndarray
    """[] J (2D: per unit thickness)."""
    k0: jnp.ndarray
    """[] kinetic + elastic energy at the run's start, J."""
    x0: jnp.ndarray
    """[N, d] the positions at the run's start (the work of gravity and f_ext since), m."""
    depth: jnp.ndarray
    """[] bool: measure the containment depth of the last step's pairs (`centre_depth`)."""

    @classmethod
    def off(cls, state: State, depth: bool = False) -> "Guard":
        """No runaway check (the chunk's arithmetic is the same)."""
        inf = jnp.asarray(jnp.inf, state.x.dtype)
        zero = jnp.zeros((), state.x.dtype)
        return cls(max_move=inf, growth=inf, floor=zero, k0=zero, x0=state.x,
                   depth=jnp.asarray(bool(depth), dtype=bool))


class Runaway(NamedTuple):
    """What a chunk's runaway checks saw (`ChunkResult.runaway`; [] each)."""

    tripped: jnp.ndarray
    """a check failed; the chunk stopped after that step."""
    moved: jnp.ndarray
    """the tunnelling check failed."""
    grew: jnp.ndarray
    """the energy check failed."""
    step: jnp.ndarray
    """int32 steps of the chunk done when it failed (0: none failed)."""
    grain: jnp.ndarray
    """int32 the grain that moved most in that step."""
    move: jnp.ndarray
    """its move in that step / its bounding radius."""
    speed: jnp.ndarray
    """its speed after that step, m/s."""
    spin: jnp.ndarray
    """its |ω| after that step, rad/s."""
    energy: jnp.ndarray
    """kinetic + elastic energy after that step, J."""
    budget: jnp.ndarray
    """the start's kinetic + elastic energy + the work of gravity and f_ext since, J."""
    max_move: jnp.ndarray
    """the largest move / radius of any grain in any step of the chunk."""
    max_ratio: jnp.ndarray
    """the largest energy / (budget + floor) after any step of the chunk."""

    @classmethod
    def zeros(cls, dtype) -> "Runaway":
        f = jnp.zeros((), dtype)
        i = jnp.zeros((), jnp.int32)
        b = jnp.zeros((), bool)
        return cls(tripped=b, moved=b, grew=b, step=i, grain=i, move=f, speed=f, spin=f,
                   energy=f, budget=f, max_move=f, max_ratio=f)


def _watch(rec: Runaway, s0: State, s1: State, cf, ke, go, step_no, guard: Guard, templates,
           params: Params) -> Runaway:
    """`Runaway` updated with the step s0 → s1 (``go``: the step ran)."""
    r = templates.radius[s1.template]
    dx = jnp.sqrt(jnp.sum((s1.x - s0.x) ** 2, -1))
    spin = jnp.abs(s1.w) if s1.dim == 2 else jnp.sqrt(jnp.sum(s1.w ** 2, -1))
    move = jnp.where(s1.active, dx / r + jnp.abs(params.dt) * spin, 0.0)
    g = jnp.argmax(move)
    mobile = s1.active & ~s1.fixed
    load = templates.mass[s1.template][:, None] * params.gravity + s1.f_ext
    work = jnp.sum(jnp.where(mobile[:, None], load * (s1.x - guard.x0), 0.0))
    energy = ke + cf.elastic_energy
    budget = guard.k0 + work
    moved = go & (move[g] > guard.max_move)
    grew = go & (guard.growth < jnp.inf) & (
        energy > guard.growth * jnp.maximum(budget, 0.0) + guard.floor)
    first = (moved | grew) & ~rec.tripped
    scale = jnp.maximum(budget, 0.0) + guard.floor
    ratio = jnp.where(scale > 0, energy / jnp.where(scale > 0, scale, 1.0), 0.0)
    pick = lambda new, old: jnp.where(first, new, old)
    return Runaway(
        tripped=rec.tripped | first, moved=rec.moved | (first & moved),
        grew=rec.grew | (first & grew), step=pick(step_no, rec.step),
        grain=pick(g.astype(jnp.int32), rec.grain), move=pick(move[g], rec.move),
        speed=pick(jnp.sqrt(jnp.sum(s1.v[g] ** 2)), rec.speed), spin=pick(spin[g], rec.spin),
        energy=pick(energy, rec.energy), budget=pick(budget, rec.budget),
        max_move=jnp.where(go, jnp.maximum(rec.max_move, move[g]), rec.max_move),
        max_ratio=jnp.where(go, jnp.maximum(rec.max_ratio, ratio), rec.max_ratio))


def centre_depth(state: State, pairs, shift, templates):
    """[P, 2] for each pair (i, j) the radius of the largest ball about i's centre (column 0)
    and about j's (column 1) that lies inside both grains, min(−Φ_i(c), −Φ_j(c)), clipped
    at 0 (0 for padding). Φ is a signed distance, so that ball lies in the intersection: a
    lower bound of the overlap's depth that a node's penetration can miss (two identical
    grains nearly superposed: their surface nodes penetrate by about the centre offset).
    ``shift`` [P, d]: j acts from x_j + shift (`ContactForces.shift`; None: 0)."""
    n, d = state.x.shape
    npair = pairs.shape[0]
    valid = pairs[:, 0] < n
    i = jnp.minimum(pairs[:, 0], n - 1)
    j = jnp.minimum(pairs[:, 1], n - 1)
    t = state.template
    rot = jax.vmap(rotation_matrix)(state.orientation)  # body → world
    xj = state.x[j] if shift is None else state.x[j] + shift
    body = lambda k, v: jnp.einsum("pab,pa->pb", rot[k], v)  # world offset → k's body frame
    n_t = templates.phi.shape[0]
    # one batch of lookups: i's centre in j, j's centre in i, every template at its centre
    tid = jnp.concatenate([t[j], t[i], jnp.arange(n_t, dtype=t.dtype)])
    y = jnp.concatenate([body(j, state.x[i] - xj), body(i, xj - state.x[i]),
                         jnp.zeros((n_t, d), state.x.dtype)])
    phi = jax.vmap(lambda tt, yy: phi_value(templates, tt, yy))(tid, y)
    own = phi[2 * npair:]
    about_i = jnp.minimum(-own[t[i]], -phi[:npair])
    about_j = jnp.minimum(-own[t[j]], -phi[npair:2 * npair])
    depth = jnp.stack([about_i, about_j], -1)
    return jnp.where(valid[:, None], jnp.maximum(depth, 0.0), 0.0)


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
    rebuilt in place (`granjax.dem.broad.device_rebuild`), otherwise stepping stops when it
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
            c, nb, ok = jax.lax.cond(
                want, lambda a: device_rebuild(*a, rebuild[1], rebuild[2], radius,
                                               period=params.period),
                lambda a: (a[1], a[2], jnp.ones((), bool)), (s, c, nb))
            blocked = blocked | ~ok
            rebuilt = rebuilt + (want & ok).astype(jnp.int32)
        go = ~(c.stale | c.overflow) & (done < limit)
        if guard is not None:
            go = go & ~rec.tripped
        s1, c, cf, f_c = jax.lax.cond(go, advance, lambda sc: sc, (s, c, cf, f_c))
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
        depth = jax.lax.cond(guard.depth,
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


def first_bad_grain(state: State) -> np.ndarray:
    """Indices of the grains whose position, velocity, orientation or spin is NaN/Inf."""
    bad = ~np.isfinite(np.asarray(state.x)).all(1) | ~np.isfinite(np.asarray(state.v)).all(1)
    w = np.asarray(state.w).reshape(state.n_grains, -1)
    q = np.asarray(state.orientation).reshape(state.n_grains, -1)
    bad |= ~np.isfinite(w).all(1) | ~np.isfinite(q).all(1)
    return np.flatnonzero(bad)


def check_inputs(state: State, templates, params: Params, checks: Checks = Checks()):
    """Grain count / dimension / template / NaN / time-step checks of `run` (ValueError with
    the reason)."""
    if state.n_grains == 0:
        raise ValueError(f"the state has no grains (x has shape {tuple(state.x.shape)}): a run "
                         "needs at least one grain")
    if not (state.dim == templates.dim == params.dim):
        raise ValueError(f"mixed dimensions: state {state.dim}-D, templates {templates.dim}-D, "
                         f"params (gravity) {params.dim}-D")
    check_templates(templates)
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
            warnings.warn(msg + "; a run that blows up ends in a FloatingPointError "
                          "(RunawayError) naming the grain", RuntimeWarning)


#: Cells of the jax-md cell list that are never an error (`Checks.max_buffer_growth`):
#: 2^20 cells of a few int32 slots each, tens of MB.
CELL_FLOOR = 2 ** 20


def _cells(lo, hi, cutoff: float, periodic) -> float:
    """Cells of the cell list of box [lo, hi) (`BroadPhase.allocate`'s rule: ≥ 3.5 cutoffs a
    side; the periodic axes count as they are)."""
    box = np.maximum(np.asarray(hi, float) - np.asarray(lo, float), 3.5 * cutoff)
    box = np.where(periodic, np.asarray(hi, float) - np.asarray(lo, float), box)
    return float(np.prod(np.floor(box / cutoff)))


class BufferBound:
    """The bound `Checks.max_buffer_growth` puts on a run's buffers and cell list: each buffer
    at most ``factor`` × max(its size at the start, a dense packing's estimate), the cell
    list at most ``factor`` × its cells at the start (at least `CELL_FLOOR`). Checked
    before anything of that size is allocated: a runaway ends in a `RunawayError` naming the
    buffer, not in an exhausted memory."""

    def __init__(self, broad_phase: BroadPhase, state: State, templates, params: Params,
                 factor: float):
        self.factor = float(factor)
        caps = broad_phase.capacities
        est = dense_estimates(templates, state, params, broad_phase.skin)
        self.ref = {k: max(int(getattr(caps, k) or 0), est[k]) for k in BUFFERS}
        nb, lo, hi = broad_phase.device_carry()
        self.cutoff = broad_phase.cutoff
        d = state.dim
        self.periodic = (np.zeros(d, bool) if params.period is None
                         else np.array([bool(p) for p in params.period]))
        self.cells0 = _cells(np.asarray(lo), np.asarray(hi), self.cutoff, self.periodic)
        self.domain = broad_phase.domain
        self.box = (np.asarray(lo), np.asarray(hi))

    def check(self, capacities: Capacities) -> None:
        """RunawayError if a buffer of ``capacities`` is beyond its bound."""
        for k in BUFFERS:
            size = getattr(capacities, k)
            limit = self.factor * self.ref[k]
            if size is not None and size > limit:
                raise RunawayError(
                    f"the {k} buffer would grow to {size} slots, beyond "
                    f"Checks.max_buffer_growth = {self.factor:g} × {self.ref[k]} (the larger of "
                    f"its size at the start and a dense packing's estimate): a runaway, or "
                    f"grains far denser than a packing; raise the bound or give "
                    f"Capacities({k}=...) to run anyway")

    def check_cells(self, state: State, steps: int | None = None) -> None:
        """RunawayError if the cell box a build at ``state`` would allocate (`BroadPhase`:
        the grains + a cutoff, and the walls' box) has more cells than the bound."""
        x = np.asarray(state.x, float)
        lo0, hi0 = self.box
        out = ((x < lo0) | (x >= hi0)) & ~self.periodic
        if not out.any():  # inside the current box: no new cell list
            return
        lo = np.where(self.periodic, lo0, x.min(0) - self.cutoff)
        hi = np.where(self.periodic, hi0, x.max(0) + self.cutoff)
        if self.domain is not None:
            lo = np.where(self.periodic, lo, np.fmin(lo, self.domain[0] - self.cutoff))
            hi = np.where(self.periodic, hi, np.fmax(hi, self.domain[1] + self.cutoff))
        cells = _cells(lo, hi, self.cutoff, self.periodic)
        limit = max(self.factor * self.cells0, CELL_FLOOR)
        if cells > limit:
            centre = 0.5 * (lo0 + hi0)
            g = int(np.argmax(np.max(np.abs(x - centre) - 0.5 * (hi0 - lo0), axis=1)))
            raise RunawayError(
                f"the cell list would grow to {cells:.3g} cells, beyond "
                f"Checks.max_buffer_growth = {self.factor:g} × its {self.cells0:.0f} cells at "
                f"the start (at least {CELL_FLOOR}): grain {g} is at {x[g].tolist()}, outside "
                f"the start's box [{lo0.tolist()}, {hi0.tolist()}] by far (a runaway grain, or grains "
                f"spreading without walls; put walls around them or raise the bound)",
                state=state, step=steps, grain=g)


def dense_estimates(templates, state: State, params: Params, skin: float) -> dict:
    """{buffer: the size the automatic rules give a dense packing of these grains}
    (`granjax.dem.sizing`: the dense pair slots and, from them, the node-level floors)."""
    d = state.dim
    one_sided = params.law == "master_slave"
    pairs = sizing.dense_pairs(templates, state, skin)
    gas = sizing.gas_sizes(templates, state, pairs, one_sided)
    blocks = sizing.first_blocks(0, pairs, d, one_sided, gas)
    cover = sizing.first_cover(0, 0, blocks, gas)
    nodes = sizing.first_nodes(0, 0, blocks, cover, gas)
    w = params.walls.n_walls
    slots = state.n_grains * w * -(-templates.max_nodes // NODE_BLOCK[d])
    walls = sizing.first_walls(0, slots, gas) if w else 0
    most = walls * NODE_BLOCK[d]
    wall_nodes = sizing.first_wall_nodes(0, walls, most, gas) if w else 0
    return {"pairs": pairs, "nodes": nodes, "cover": cover, "blocks": blocks, "walls": walls,
            "wall_nodes": wall_nodes}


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


def check_overlaps(state: State, cf, templates, tol: float, depth=None):
    """ValueError if an initial grain–grain or grain–wall overlap exceeds tol × the smaller
    radius: the deepest node's penetration (``cf.overlap``), or for grain pairs the largest
    ball about either centre inside both grains (``depth``, `centre_depth` of ``cf.pairs``;
    None: computed here), which catches superposed and contained grains."""
    r = np.asarray(templates.radius)[np.asarray(state.template)]
    pairs = np.asarray(cf.pairs)
    n = state.n_grains
    ok = pairs[:, 0] < n
    if ok.any():
        pr = pairs[ok]
        r_min = np.minimum(r[pr[:, 0]], r[pr[:, 1]])
        if depth is None:
            depth = jax.jit(centre_depth)(state, cf.pairs, cf.shift, templates)
        dep = np.asarray(depth)[ok]
        rel_d = dep.max(1) / r_min
        k = int(np.argmax(rel_d))
        if rel_d[k] > tol:
            c = int(np.argmax(dep[k]))
            a, b = (pr[k, 0], pr[k, 1]) if c == 0 else (pr[k, 1], pr[k, 0])
            raise ValueError(f"grains {pr[k, 0]} and {pr[k, 1]} are superposed: the centre of "
                             f"grain {a} is inside grain {b}, {rel_d[k]:.3g} × the smaller radius "
                             f"deep (the largest ball about it inside both; tolerance {tol}); "
                             "move them apart")
        rel = np.asarray(cf.overlap)[ok] / r_min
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


def _runaway_message(rw: dict, steps: int, templates, params: Params, state: State,
                     checks: Checks) -> str:
    """The `RunawayError` message of a tripped chunk (``rw``: `Runaway` on the host)."""
    g = int(rw["grain"])
    r = float(np.asarray(templates.radius)[int(np.asarray(state.template)[g])])
    dt = float(params.dt)
    speed, spin = float(rw["speed"]), float(rw["spin"])
    f = checks.max_move if checks.max_move is not None else Checks.max_move
    rate = speed + spin * r  # the fastest body point's speed, m/s
    safe = f * r / rate if rate > 0 else math.inf
    try:
        dtc = f"{critical_dt(templates, params):.3g} s"
    except ValueError as e:
        dtc = f"unknown ({e})"
    motion = f"it moves at {speed:.3g} m/s and spins at {spin:.3g} rad/s"
    bounds = (f"At dt = {dt:.3g} s a grain of its size may move at {f * r / dt:.3g} m/s at most "
              f"(Checks.max_move = {f:g} × its radius per step); its speed needs dt <= "
              f"{safe:.3g} s; critical_dt = {dtc}")
    if rw["moved"]:
        head = (f"runaway in step {steps}: grain {g} (bounding radius {r:.3g} m) moved "
                f"{float(rw['move']):.3g} × its radius in one step, beyond Checks.max_move = "
                f"{checks.max_move:g} (contacts cannot stop it: it tunnels through grains and "
                f"walls); {motion}")
    else:
        head = (f"runaway in step {steps}: kinetic + elastic energy "
                f"{float(rw['energy']):.3g} J is beyond Checks.max_energy_growth = "
                f"{checks.max_energy_growth:g} × the {float(rw['budget']):.3g} J that the start "
                f"and the work of gravity and f_ext since supply; the grain that moved most in "
                f"that step is grain {g} (bounding radius {r:.3g} m): {motion}")
    return (f"{head}. {bounds}. Nothing in a valid run feeds it: check the initial velocities, "
            "f_ext, dt and the stiffness (Checks(max_move=None, max_energy_growth=None) turns "
            "these checks off)")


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


def check_contacts(contacts: Contacts, *, stale: bool = True) -> None:
    """The contract of `step` kept on the host (a device → host transfer): a
    `ContactOverflowError` naming every buffer that overflowed, its need and its capacity,
    where ``contacts.overflow`` (contacts were dropped: the steps since the first overflow
    are wrong); with ``stale``, a RuntimeError where ``contacts.stale`` (the pair list must
    be rebuilt before the next step). Call it after a jitted loop over `step`: both flags
    are sticky until the next build."""
    if bool(contacts.overflow):
        needs = contacts.needs.to_host()
        caps = contacts.capacities.as_dict()
        over = [k for k in BUFFERS if needs[k] > (caps[k] or 0)]
        what = "; ".join(f"{k}: {needs[k]} needed, capacity {caps[k]}" for k in over)
        raise ContactOverflowError(
            f"contact buffer overflow ({what}): the contacts beyond a capacity were dropped "
            "from the forces since the first overflowing step. Grow the buffers "
            "(broad_phase.grow(contacts.needs.to_host()), then broad_phase.build) and redo those "
            "steps, as dem.run does; checked_step(..., broad_phase=bp) does it per step",
            {k: needs[k] for k in over}, {k: caps[k] for k in over})
    if stale and bool(contacts.stale):
        raise RuntimeError("the contact list is stale (a grain moved more than half the skin "
                           "since it was built): rebuild it before the next step with "
                           "broad_phase.build(state, params, old=contacts), or pass "
                           "broad_phase= to checked_step")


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
