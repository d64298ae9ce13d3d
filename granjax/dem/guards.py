"""The checks of a run: its inputs, the initial overlaps, runaways, buffer bounds, overflows.

`granjax.dem.run.run` calls them (DESIGN "Rules of the engine"); each failure is a clear
error, never a silent result:

* `check_inputs`: grain count, dimensions, templates, NaN/Inf, the time step against
  `critical_dt` (`Checks.dt`, `Checks.allow_unstable_dt`);
* `check_overlaps`: the initial grain–grain and grain–wall overlaps, by the deepest node and
  by the largest ball about a centre inside both grains (`centre_depth`);
* the runaway checks inside the compiled chunk (`Guard` in, `Runaway` out, `_watch` per
  step): tunnelling (`Checks.max_move`) and energy growth (`Checks.max_energy_growth`),
  reported as a `RunawayError` (`_runaway_message`); NaN/Inf in the state
  (`first_bad_grain`, a `FloatingPointError`);
* `BufferBound`: buffers and the cell list bounded before allocation
  (`Checks.max_buffer_growth`, `dense_estimates`, `CELL_FLOOR`);
* `check_contacts`: the contract of `step` on the host (`ContactOverflowError`).

`granjax.dem.run` re-exports every public name here.
"""

from __future__ import annotations

import math
import numbers
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import jax
import jax.numpy as jnp

from granjax.dem import sizing
from granjax.dem.broad import BroadPhase
from granjax.dem.contacts import BUFFERS, Capacities, Contacts
from granjax.dem.integrate import rotation_matrix
from granjax.dem.lookup import phi_value
from granjax.dem.state import Params, State, check_templates
from granjax.dem.step import critical_dt
from granjax.shape.templates import NODE_BLOCK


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
