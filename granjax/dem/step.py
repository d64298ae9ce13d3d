"""One LS-DEM time step: forces (contacts, walls, gravity, damping) and velocity Verlet.

``step(state, contacts, templates, params) -> (state, contacts)`` is pure and
jittable (brax / jax-md style): params is a traced pytree, so the step vmaps
over a leading batch axis of (state, contacts, params) and differentiates
w.r.t. stiffness, friction, level-set values and initial positions.

Order inside a step (capabilities D2–D3): half kick with the stored forces, drift
(translation; 2D angle / 3D principal-axis splitting rotation), contact
detection and forces at the new configuration with the half-step velocities
(tangential springs advance by v_t dt), damping, second half kick.
Damping: contact damping from the restitution coefficients (`laws`), global
viscous damping (−γ m v, −γ I ω) and Cundall's local non-viscous damping
(F_k −= c|F_k| sign v_k, per component, on the total force including gravity,
and the same on the world-frame torque).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import jax
import jax.numpy as jnp
from flax import struct

from granjax.dem import laws
from granjax.dem.contacts import Contacts, PairGeometry
from granjax.dem.narrow import narrow_phase, wall_phase
from granjax.dem.integrate import (cross, drift_rotation, kick_rotation, omega_cross,
                                   world_angular_velocity)
from granjax.dem.state import Params, State, check_templates


@struct.dataclass
class ContactForces:
    """Per-contact output of the force evaluation (capabilities D7)."""

    pairs: jnp.ndarray        # [P, 2] grain pairs (padding N)
    force: jnp.ndarray        # [P, d] total contact force on i (−force on j), N
    normal: jnp.ndarray       # [P] |F_n|, N
    tangential: jnp.ndarray   # [P] |F_t|, N
    point: jnp.ndarray        # [P, d] contact point, m
    overlap: jnp.ndarray      # [P] overlap, m
    touching: jnp.ndarray     # [P] bool
    wall_force: jnp.ndarray   # [N, W, d] force of each wall on each grain, N
    wall_normal: jnp.ndarray  # [N, W] |F_n| of each wall contact, N
    wall_point: jnp.ndarray   # [N, W, d]
    wall_overlap: jnp.ndarray  # [N, W] deepest node penetration, m
    wall_touching: jnp.ndarray  # [N, W] bool
    grain_normal: jnp.ndarray   # [N] F^n_i = Σ_j |F^n_ij| (grain–grain and walls), N
    elastic_energy: jnp.ndarray  # [] J
    shift: jnp.ndarray = None   # [P, d] image shift: j acts from x_j + shift (0 if not periodic)


class ForceEval(NamedTuple):
    """One force evaluation (`evaluate_forces`)."""

    force: jnp.ndarray
    """[N, d] net force (or the contact sums alone, ``contact_sums``), N."""
    torque: jnp.ndarray
    """[N] (2D) or [N, 3] net torque (world frame), N·m."""
    ft: jnp.ndarray
    """[P, d] the pairs' new tangential springs."""
    wall_ft: jnp.ndarray
    """[N, W, d] the walls' new tangential springs."""
    nodes: Any
    """the narrow phase's `NodeList` used (rebuilt where it was stale)."""
    wall_nodes: Any
    """the wall phase's `WallList` used (None: no walls)."""
    seen: dict
    """{buffer: [] int32} what the node-level buffers needed at this evaluation."""
    contacts: "ContactForces"
    """the per-contact output."""


def _masses(state, templates):
    m = templates.mass[state.template]
    inertia = templates.inertia[state.template]
    return m, inertia


def _body_and_damping(force, torque, state: State, templates, params: Params):
    """Contact force / torque sums + gravity and external force − global and local damping,
    zero on fixed and inactive grains (the net force and torque the integrator uses)."""
    d = state.dim
    m, inertia = _masses(state, templates)
    w_world = jax.vmap(world_angular_velocity)(state.orientation, state.w)
    mobile = state.active & ~state.fixed
    force = force + m[:, None] * params.gravity + state.f_ext
    force = force - params.global_damping * m[:, None] * state.v
    rot_mom = (inertia * state.w if d == 2
               else jax.vmap(world_angular_velocity)(state.orientation, inertia * state.w))
    torque = torque - params.global_damping * rot_mom
    force = force - params.local_damping * jnp.abs(force) * jnp.sign(state.v)
    torque = torque - params.local_damping * jnp.abs(torque) * jnp.sign(w_world)
    keep = mobile[:, None]
    force = jnp.where(keep, force, 0.0)
    torque = jnp.where(mobile if d == 2 else keep, torque, 0.0)
    return force, torque


def evaluate_forces(state: State, contacts: Contacts, templates, params: Params,
                    increment: bool, contact_sums: bool = False) -> ForceEval:
    """The contact phases and the pair / wall laws at ``state`` (a `ForceEval`).

    With ``contact_sums`` the first two are the contact sums alone (no gravity, external
    force or damping: `_body_and_damping` adds those), so one evaluation serves several
    damping settings."""
    n, d = state.x.shape
    m, inertia = _masses(state, templates)
    w_world = jax.vmap(world_angular_velocity)(state.orientation, state.w)
    mobile = state.active & ~state.fixed
    inv_m = jnp.where(mobile, 1.0 / m, 0.0)
    pairs = contacts.pairs
    valid = pairs[:, 0] < n
    ic = jnp.minimum(pairs[:, 0], n - 1)
    jc = jnp.minimum(pairs[:, 1], n - 1)
    law = dict(k_ratio=params.k_s / params.k_n, e_n=params.e_n, e_t=params.e_t, dt=params.dt,
               increment=increment)

    # grain–grain (statically skipped for a single grain: no pairs can exist)
    if n > 1:
        g = narrow_phase(state, contacts, templates, params)
    else:
        npair = pairs.shape[0]
        z = jnp.zeros((npair,), state.x.dtype)
        zt = jnp.zeros((npair,) + (() if d == 2 else (3,)), state.x.dtype)
        zd = jnp.zeros((npair, d), state.x.dtype)
        g = PairGeometry(f_el=zd, k_eff=z, delta=z, point=zd, torque_i=zt, torque_j=zt,
                         energy=z, shift=zd, nodes=contacts.nodes)
    # periodic axes: j acts from its image nearest i (the narrow phase's per-pair shift)
    xj = state.x[jc] if params.period is None else state.x[jc] + g.shift
    vi = state.v[ic] + omega_cross(w_world[ic], g.point - state.x[ic])
    vj = state.v[jc] + omega_cross(w_world[jc], g.point - xj)
    inv_sum = inv_m[ic] + inv_m[jc]
    m_eff = jnp.where(inv_sum > 0, 1.0 / jnp.where(inv_sum > 0, inv_sum, 1.0), 0.0)
    nw = params.walls.n_walls
    if nw > 0:
        wg = wall_phase(state, templates, params, contacts.capacities.walls,
                        contacts.capacities.wall_nodes or None, contacts.wall_nodes)
        vw = state.v[:, None, :] + omega_cross(
            w_world[:, None] if d == 2 else w_world[:, None, :], wg.point - state.x[:, None, :])
        m_w = jnp.broadcast_to(jnp.where(mobile, m, 0.0)[:, None], (n, nw))
    # One vmapped law for the grain pairs and the (grain, wall) pairs together: the law is
    # the same per row but for μ, and one batch compiles to fewer fusions than two. Rows
    # of different dtypes (float32 grains under float64 params) keep their own batches, so
    # no row is computed at a promoted precision.
    npair = pairs.shape[0]
    law_rows = lambda *a: jax.vmap(lambda *r: laws.pair_law(*r[:-1], mu=r[-1], **law))(*a)
    # ω_a + ω_b turns the stored shear spring about the normal (3D twist, `pair_law`)
    rows = [(g.f_el, g.k_eff, g.delta, vi - vj, m_eff, contacts.ft, w_world[ic] + w_world[jc],
             jnp.broadcast_to(params.mu, (npair,)))]
    if nw > 0:
        flat = lambda a: a.reshape((n * nw,) + a.shape[2:])
        w_wall = jnp.broadcast_to(w_world[:, None], (n, nw) + w_world.shape[1:])
        rows.append((flat(wg.f_el), flat(wg.k_eff), flat(wg.delta), flat(vw), flat(m_w),
                     flat(contacts.wall_ft), flat(w_wall),
                     jnp.broadcast_to(params.mu_wall, (n * nw,))))
    if len(rows) == 2 and all(a.dtype == b.dtype for a, b in zip(*rows)):
        outs = law_rows(*(jnp.concatenate(a) for a in zip(*rows)))
        f_pair, ft, fn, fts = (a[:npair] for a in outs)
        f_w, wft, fnw, _ = (a[npair:].reshape((n, nw) + a.shape[1:]) for a in outs)
    else:
        f_pair, ft, fn, fts = law_rows(*rows[0])
        if nw > 0:
            f_w, wft, fnw, _ = (a.reshape((n, nw) + a.shape[1:]) for a in law_rows(*rows[1]))
    f_pair = jnp.where(valid[:, None], f_pair, 0.0)
    extra = f_pair - g.f_el
    t_i = g.torque_i + cross(g.point - state.x[ic], extra)
    t_j = g.torque_j + cross(g.point - xj, -extra)
    force = (jax.ops.segment_sum(f_pair, ic, num_segments=n, indices_are_sorted=True)
             - jax.ops.segment_sum(f_pair, jc, num_segments=n))
    torque = (jax.ops.segment_sum(t_i, ic, num_segments=n, indices_are_sorted=True)
              + jax.ops.segment_sum(t_j, jc, num_segments=n))
    fn_grain = (jax.ops.segment_sum(fn, ic, num_segments=n, indices_are_sorted=True)
                + jax.ops.segment_sum(fn, jc, num_segments=n))

    # grain–wall
    if nw > 0:
        t_w = wg.torque_i + cross(wg.point - state.x[:, None, :], f_w - wg.f_el)
        force = force + f_w.sum(1)
        torque = torque + t_w.sum(1)
        fn_grain = fn_grain + fnw.sum(1)
        e_wall = wg.energy.sum()
        wall_nodes = wg.nodes
    else:
        wg = None
        f_w = jnp.zeros((n, 0, d), state.x.dtype)
        fnw = jnp.zeros((n, 0), state.x.dtype)
        wft = contacts.wall_ft
        e_wall = 0.0
        wall_nodes = contacts.wall_nodes

    if not contact_sums:
        force, torque = _body_and_damping(force, torque, state, templates, params)
    out = ContactForces(
        pairs=pairs, force=f_pair, normal=fn, tangential=fts, point=g.point, overlap=g.delta,
        touching=fn > 0, wall_force=f_w, wall_normal=fnw,
        wall_point=wg.point if wg is not None else jnp.zeros((n, 0, d), state.x.dtype),
        wall_overlap=wg.delta if wg is not None else jnp.zeros((n, 0), state.x.dtype),
        wall_touching=fnw > 0, grain_normal=fn_grain,
        elastic_energy=g.energy.sum() + e_wall, shift=g.shift)
    zero = jnp.zeros((), jnp.int32)
    nl = g.nodes if n > 1 else None
    seen = {"nodes": zero if nl is None else nl.count,
            "blocks": zero if nl is None else nl.n_blocks,
            "cover": zero if nl is None or nl.n_cover is None else nl.n_cover,
            "walls": zero if wg is None else wg.nodes.n_triples,
            "wall_nodes": zero if wg is None else wg.nodes.count}
    return ForceEval(force=force, torque=torque, ft=ft, wall_ft=wft, nodes=g.nodes,
                     wall_nodes=wall_nodes, seen=seen, contacts=out)


# The public evaluations are compiled (one program per shape): called op by op, as
# host-side code does (a packing's final measurement), each call would compile every
# primitive of the narrow phase separately.
@jax.jit
def refresh_forces(state: State, contacts: Contacts, templates, params: Params) -> State:
    """Recompute ``state.force``/``torque`` at the current configuration without advancing springs."""
    ev = evaluate_forces(state, contacts, templates, params, increment=False)
    return state.replace(force=ev.force, torque=ev.torque)


@jax.jit
def contact_forces(state: State, contacts: Contacts, templates, params: Params) -> ContactForces:
    """Per-contact forces, contact points, overlaps and per-grain F^n_i = Σ_j |F^n_ij| (capabilities D7).

    Evaluated at the given state with the stored tangential history (not advanced).
    """
    return evaluate_forces(state, contacts, templates, params, increment=False).contacts


def unbalanced_ratio(f_c, state: State, templates, params: Params, cf: ContactForces):
    """mean over free grains of |contact sum + gravity + external force| (no global or local
    damping, which would hide an imbalance) / mean |F_c| over touching grain and wall
    contacts; inf when nothing touches."""
    m, _ = _masses(state, templates)
    mobile = state.active & ~state.fixed
    force = jnp.where(mobile[:, None], f_c + m[:, None] * params.gravity + state.f_ext, 0.0)
    net = jnp.sqrt(jnp.sum(force**2, -1))
    mean_net = jnp.sum(jnp.where(mobile, net, 0.0)) / jnp.maximum(jnp.sum(mobile), 1)
    fc = jnp.sqrt(jnp.sum(cf.force**2, -1))
    fw = jnp.sqrt(jnp.sum(cf.wall_force**2, -1))
    n_c = jnp.sum(cf.touching) + jnp.sum(cf.wall_touching)
    mean_c = (jnp.sum(jnp.where(cf.touching, fc, 0.0))
              + jnp.sum(jnp.where(cf.wall_touching, fw, 0.0))) / jnp.maximum(n_c, 1)
    return jnp.where(mean_c > 0, mean_net / jnp.where(mean_c > 0, mean_c, 1.0), jnp.inf)


def step(state: State, contacts: Contacts, templates, params: Params):
    """Advance one time step (velocity Verlet); returns (state, contacts). Pure, jittable.

    The contract (what `granjax.dem.run` does for you, and a loop of your own over `step`
    must do): `step` checks nothing and grows nothing, it sets two flags on the returned
    contacts, both sticky until the next `BroadPhase.build`:

    * ``contacts.overflow``: a buffer was too small in this step or an earlier one since
      the build (``contacts.needs`` holds what each needed, ``contacts.capacities`` what it
      has); the contacts beyond a capacity were **dropped** from the forces, so every step
      from the first overflowing one is wrong. Grow the buffers
      (``broad_phase.grow(contacts.needs.to_host())``), rebuild the list at the state
      *before* that step and redo the steps, as `run` does.
    * ``contacts.stale``: a grain moved more than half the skin since the build; the pair
      list may miss pairs from now on: rebuild it (``broad_phase.build(state, params,
      old=contacts)``, which carries the tangential history over) before the next step.
      The node and wall lists are rebuilt inside `step` itself.

    `granjax.dem.checked_step` is `step` with this contract kept on the host (it raises,
    or with a ``broad_phase`` grows and rebuilds as `run` does); inside a jitted loop, test
    the flags after the loop (`granjax.dem.check_contacts`). Nor does `step` check the
    time step, NaN/Inf or runaway motion; `run` does (`granjax.dem.Checks`).
    """
    return step_with_forces(state, contacts, templates, params)[:2]


def step_with_forces(state: State, contacts: Contacts, templates, params: Params):
    """`step`, also returning the step's (ContactForces, contact force sums [N, d]) at the new
    positions (the run driver's rest check and final forces come from them; unused, they
    are dead code under jit)."""
    dt = params.dt
    h = 0.5 * dt
    m, inertia = _masses(state, templates)
    mobile = state.active & ~state.fixed
    d = state.dim
    mob_v = mobile[:, None]
    mob_w = mobile if d == 2 else mobile[:, None]
    v_h = jnp.where(mob_v, state.v + h * state.force / m[:, None], 0.0)
    w_h = jax.vmap(kick_rotation, in_axes=(0, 0, 0, 0, None))(
        state.orientation, state.w, state.torque, inertia, h)
    w_h = jnp.where(mob_w, w_h, 0.0)
    x1 = jnp.where(mob_v, state.x + dt * v_h, state.x)
    q1, w_h = jax.vmap(drift_rotation, in_axes=(0, 0, 0, None))(
        state.orientation, w_h, inertia, dt)
    q1 = jnp.where(mob_w if d == 3 else mobile, q1, state.orientation)
    mid = state.replace(x=x1, orientation=q1, v=v_h, w=w_h)
    ev = evaluate_forces(mid, contacts, templates, params, True, contact_sums=True)
    f_c, cf = ev.force, ev.contacts
    force, torque = _body_and_damping(f_c, ev.torque, mid, templates, params)
    v1 = jnp.where(mob_v, v_h + h * force / m[:, None], 0.0)
    w1 = jax.vmap(kick_rotation, in_axes=(0, 0, 0, 0, None))(q1, w_h, torque, inertia, h)
    w1 = jnp.where(mob_w, w1, 0.0)
    # Unwrapped positions (periodic axes included: the state is never wrapped), so the
    # displacement since the build is the true one even for a grain that crossed the cell.
    moved = jnp.max(jnp.sum((x1 - contacts.x_ref) ** 2, -1))
    contacts = contacts.replace(
        ft=ev.ft, wall_ft=ev.wall_ft, nodes=ev.nodes, wall_nodes=ev.wall_nodes,
        needs=contacts.needs.raised(**ev.seen),
        stale=contacts.stale | (moved > (0.5 * contacts.skin) ** 2))
    state = state.replace(x=x1, orientation=q1, v=v1, w=w1, force=force, torque=torque,
                          time=state.time + dt)
    return state, contacts, cf, f_c


@jax.jit
def energy(state: State, contacts: Contacts, templates, params: Params):
    """(kinetic, gravitational potential, elastic contact energy), J (2D: per unit thickness).

    Gravitational potential is −Σ m g·x; elastic is the node-law energy
    Σ ½ k_n pen² w (both directions halved) of grain–grain and wall contacts.
    """
    from granjax.dem.state import kinetic_energy

    m = templates.mass[state.template]
    pot = -jnp.sum(jnp.where(state.active, m * (state.x @ params.gravity), 0.0))
    el = contact_forces(state, contacts, templates, params).elastic_energy
    return kinetic_energy(state, templates), pot, el


def critical_dt(templates, params: Params, *, contact_fraction: float = 0.1) -> float:
    """Critical time step estimate 2/ω_max of the stiffest single contact, s (capabilities D3).

    k_eff: point law k_n; node law α k_n pen_ref^{α−1} × (``contact_fraction`` of
    the grain's total node weight), pen_ref = 0.05 R_min. ω_max² = k_eff (2/m +
    R²/I) with the smallest mass and inertia and the largest radius (translation
    of two equal grains plus the rotation a contact at the bounding radius
    drives). Also dt < 2/γ for the global viscous damping.
    """
    check_templates(templates)  # (a ValueError naming the template, not a ZeroDivisionError)
    m = float(np.min(np.asarray(templates.mass)))
    inertia = float(np.min(np.asarray(templates.inertia)))
    r = float(np.max(np.asarray(templates.radius)))
    kn = float(params.k_n)
    if params.law in ("point", "master_slave"):
        k = kn
    else:
        wsum = float(np.max(np.asarray(templates.node_weight).sum(1)))
        alpha = params.hertz_exponent
        pen = 0.05 * float(np.min(np.asarray(templates.radius)))
        k = alpha * kn * pen ** (alpha - 1.0) * contact_fraction * wsum
    omega = math.sqrt(k * (2.0 / m + r * r / inertia))
    dt = 2.0 / omega
    gd = float(params.global_damping)
    if gd > 0:
        dt = min(dt, 2.0 / gd)
    return dt
