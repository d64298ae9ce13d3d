"""Simulation state and parameters of the LS-DEM engine (capabilities D1–D8).

`State` holds the N grains (one code path for d = 2 and 3; d is read from the
arrays). `Params` holds the material and run constants as a traced pytree (so
the step differentiates w.r.t. stiffness or friction and vmaps over batches),
with the static choices (contact law, Hertz exponent, smoothing) as
``pytree_node=False`` metadata.
"""

from __future__ import annotations

import math

import numpy as np
import jax
import jax.numpy as jnp
from flax import struct

from granjax.dem import periodic as periodic_mod
from granjax.dem import walls as walls_mod
from granjax.dem.integrate import world_angular_velocity

LAWS = ("node", "point", "master_slave")


@struct.dataclass
class State:
    """N grains of one simulation (a pytree)."""

    x: jnp.ndarray
    """[N, d] centroid positions, m."""
    orientation: jnp.ndarray
    """[N] angle, rad (2D) or [N, 4] unit quaternion (w, x, y, z), body→world (3D)."""
    v: jnp.ndarray
    """[N, d] centroid velocities, m/s."""
    w: jnp.ndarray
    """[N] angular velocity, rad/s (2D) or [N, 3] **body-frame** (principal axes) ω_b (3D)."""
    template: jnp.ndarray
    """[N] int32 index into the GrainTemplates."""
    active: jnp.ndarray
    """[N] bool; inactive (removed) grains are frozen and touch nothing."""
    fixed: jnp.ndarray
    """[N] bool; fixed grains do not move but take part in contacts."""
    f_ext: jnp.ndarray
    """[N, d] external force per grain (besides gravity), N."""
    force: jnp.ndarray
    """[N, d] total force at the current configuration (last evaluation), N."""
    torque: jnp.ndarray
    """[N] (2D) or [N, 3] (3D, world frame) total torque about the centroid, N·m."""
    time: jnp.ndarray
    """[] simulated time, s."""

    @property
    def n_grains(self) -> int:
        return int(self.x.shape[0])

    @property
    def dim(self) -> int:
        return int(self.x.shape[-1])


@struct.dataclass
class Params:
    """Material and run constants (traced) plus static law choices."""

    dt: jnp.ndarray
    """time step, s."""
    k_n: jnp.ndarray
    """normal stiffness: traction per penetration^α (node law, N/m³ for α = 1) or N/m (point law)."""
    k_s: jnp.ndarray
    """tangential stiffness, same unit as k_n (K_t = k_s/k_n × contact stiffness)."""
    mu: jnp.ndarray
    """grain–grain Coulomb friction coefficient."""
    mu_wall: jnp.ndarray
    """grain–wall Coulomb friction coefficient."""
    e_n: jnp.ndarray
    """normal coefficient of restitution in (0, 1]."""
    e_t: jnp.ndarray
    """shear coefficient of restitution in (0, 1] (shear damping)."""
    global_damping: jnp.ndarray
    """viscous damping rate γ, s⁻¹: force −γ m v, torque −γ I ω (§4.1: 100 s⁻¹)."""
    local_damping: jnp.ndarray
    """Cundall non-viscous damping coefficient in [0, 1): F_k −= c |F_k| sign(v_k)."""
    gravity: jnp.ndarray
    """[d] gravitational acceleration, m/s²."""
    walls: walls_mod.Walls
    """analytic walls (W may be 0)."""
    law: str = struct.field(pytree_node=False, default="node")
    """"node" (traction × node weight, both directions averaged), "point" (deepest node of
    both directions, bare spring) or "master_slave" (YADE 2023's rule: the deepest of the
    smaller grain's nodes (the lower index's on a tie) in the other's level set, along its
    own normal)."""
    hertz_exponent: float = struct.field(pytree_node=False, default=1.0)
    """α in the traction k_n pen^α (1: linear)."""
    smooth: bool = struct.field(pytree_node=False, default=False)
    """C¹ Catmull-Rom level-set interpolation (for gradients)."""
    smooth_eps: float = struct.field(pytree_node=False, default=0.0)
    """softplus smoothing length of the contact activation, m (0: hard max(−Φ, 0))."""
    period: tuple | None = struct.field(pytree_node=False, default=None)
    """per axis the period L_a of a periodic box, m (0.0: that axis is not periodic); None: no
    periodic axis. Positions are not wrapped; pairs use the minimum image (`dem.periodic`)."""
    origin: tuple | None = struct.field(pytree_node=False, default=None)
    """[d] lower corner of the periodic cell, m (None when nothing is periodic)."""

    @property
    def dim(self) -> int:
        return int(self.gravity.shape[-1])


def make_params(dim: int, *, dt: float, k_n: float, k_s: float | None = None, mu: float = 0.5,
                mu_wall: float | None = None, e_n: float = 1.0, e_t: float = 1.0,
                global_damping: float = 0.0, local_damping: float = 0.0, gravity=None,
                walls: walls_mod.Walls | None = None, law: str = "node",
                hertz_exponent: float = 1.0, smooth: bool = False,
                smooth_eps: float = 0.0, period=None, origin=None) -> Params:
    """Validated `Params` (units on each field of `Params`); gravity defaults to −9.81 along the last axis.

    Periodic boundaries: ``period`` = a scalar L (every axis periodic) or one entry per axis
    (the period, m; 0 or None: not periodic), e.g. ``period=(0.2, None)`` for a strip periodic
    in x over a floor; ``origin`` = the periodic cell's lower corner (default 0). Walls must
    be invariant along the periodic axes (`periodic.check_walls`: e.g. no plane normal to a
    periodic axis). The lower bound L_a ≥ 3 × (2 r_max + skin) depends on the templates and
    the skin and is checked when the contact list is built (`BroadPhase.build`).
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")

    def check(name, val, lo, hi, lo_open=False, hi_open=False):
        v = float(val)
        bad = (not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo)
               or (hi_open and v == hi))
        if bad:
            lb = "(" if lo_open else "["
            rb = ")" if hi_open else "]"
            raise ValueError(f"{name} = {val} is outside the valid range {lb}{lo}, {hi}{rb}")

    check("dt", dt, 0, math.inf, lo_open=True, hi_open=True)
    check("k_n", k_n, 0, math.inf, lo_open=True, hi_open=True)
    k_s = k_n if k_s is None else k_s
    check("k_s", k_s, 0, math.inf, hi_open=True)
    check("mu", mu, 0, math.inf, hi_open=True)
    mu_wall = mu if mu_wall is None else mu_wall
    check("mu_wall", mu_wall, 0, math.inf, hi_open=True)
    check("e_n", e_n, 0, 1, lo_open=True)
    check("e_t", e_t, 0, 1, lo_open=True)
    check("global_damping", global_damping, 0, math.inf, hi_open=True)
    check("local_damping", local_damping, 0, 1, hi_open=True)
    check("hertz_exponent", hertz_exponent, 1, 2.5)
    check("smooth_eps", smooth_eps, 0, math.inf, hi_open=True)
    if law not in LAWS:
        raise ValueError(f"law must be one of {LAWS}, got {law!r}")
    g = np.zeros(dim)
    g[-1] = -9.81
    g = np.asarray(g if gravity is None else gravity, dtype=np.float64)
    if g.shape != (dim,) or not np.all(np.isfinite(g)):
        raise ValueError(f"gravity must be a finite [{dim}] vector, got {gravity}")
    walls = walls_mod.none(dim) if walls is None else walls
    if walls.point.shape[-1] != dim:
        raise ValueError(f"walls are {walls.point.shape[-1]}-D but dim = {dim}")
    period, origin = periodic_mod.normalize(period, origin, dim)
    periodic_mod.check_walls(walls, period)
    f = lambda v: jnp.asarray(v, dtype=float)
    return Params(dt=f(dt), k_n=f(k_n), k_s=f(k_s), mu=f(mu), mu_wall=f(mu_wall), e_n=f(e_n),
                  e_t=f(e_t), global_damping=f(global_damping), local_damping=f(local_damping),
                  gravity=jnp.asarray(g, dtype=float), walls=walls, law=law,
                  hertz_exponent=float(hertz_exponent), smooth=bool(smooth),
                  smooth_eps=float(smooth_eps), period=period, origin=origin)


def init_state(x, templates, *, orientation=None, template=None, v=None, w=None,
               fixed=None, f_ext=None, active=None) -> State:
    """A `State` from positions x [N, d] (other fields default to rest, template 0, all active).

    Raises ValueError for NaN/Inf inputs, a dimension that differs from the
    templates', template indices out of range, or a bad orientation shape.
    Initial overlaps are checked by `run` (which has the contact machinery).
    """
    x = jnp.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"x must be [N, d] with d = 2 or 3, got shape {x.shape}")
    n, d = x.shape
    if n == 0:
        raise ValueError(f"x has no grains (shape {x.shape}): a state needs at least one grain")
    if templates.dim != d:
        raise ValueError(f"positions are {d}-D but the templates are {templates.dim}-D "
                         "(mixed dimensions)")
    orientation = (jnp.zeros(n) if d == 2 else jnp.tile(jnp.array([1.0, 0, 0, 0]), (n, 1))
                   ) if orientation is None else jnp.asarray(orientation, dtype=float)
    want = (n,) if d == 2 else (n, 4)
    if orientation.shape != want:
        raise ValueError(f"orientation must have shape {want} in {d}D, got {orientation.shape}")
    if d == 3:
        qn = jnp.linalg.norm(orientation, axis=1, keepdims=True)
        if not bool(jnp.all(qn > 0)):
            raise ValueError("orientation quaternions must be non-zero")
        orientation = orientation / qn
    template = jnp.zeros(n, jnp.int32) if template is None else jnp.asarray(template, jnp.int32)
    if template.shape != (n,) or int(template.min()) < 0 or int(template.max()) >= templates.n_templates:
        raise ValueError(f"template must be [N] ints in [0, {templates.n_templates}), got "
                         f"shape {template.shape}")
    v = jnp.zeros((n, d)) if v is None else jnp.asarray(v, dtype=float)
    wshape = (n,) if d == 2 else (n, 3)
    w = jnp.zeros(wshape) if w is None else jnp.asarray(w, dtype=float)
    f_ext = jnp.zeros((n, d)) if f_ext is None else jnp.asarray(f_ext, dtype=float)
    for name, arr, shape in (("v", v, (n, d)), ("w", w, wshape), ("f_ext", f_ext, (n, d))):
        if arr.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    for name, arr in (("x", x), ("orientation", orientation), ("v", v), ("w", w),
                      ("f_ext", f_ext)):
        if not bool(jnp.all(jnp.isfinite(arr))):
            raise ValueError(f"{name} contains NaN or Inf")
    fixed = jnp.zeros(n, bool) if fixed is None else jnp.asarray(fixed, bool)
    active = jnp.ones(n, bool) if active is None else jnp.asarray(active, bool)
    return State(x=x, orientation=orientation, v=v, w=w, template=template, active=active,
                 fixed=fixed, f_ext=f_ext, force=jnp.zeros((n, d)), torque=jnp.zeros(wshape),
                 time=jnp.zeros(()))


def grain_indices(state: State, indices) -> np.ndarray:
    """[K] int64 grain indices from ``indices``: integers (a scalar or a 1-D sequence, each in
    [0, N)) or an [N] bool mask (True: selected). Anything else is an error: a bool mask of
    another length, floats (not truncated), 2-D arrays, negative or too large indices."""
    n = state.n_grains
    arr = np.asarray(indices)
    if arr.dtype == bool:
        if arr.shape != (n,):
            raise ValueError(f"a boolean mask of grains must have shape ({n},), got {arr.shape}")
        return np.flatnonzero(arr).astype(np.int64)
    if arr.size == 0 and arr.ndim == 1:  # [] (numpy reads it as float64)
        return np.zeros(0, np.int64)
    if arr.dtype.kind not in "iu":
        raise TypeError(f"grain indices must be integers or an [{n}] bool mask, got dtype "
                        f"{arr.dtype} ({indices!r:.80})")
    if arr.ndim > 1:
        raise ValueError(f"grain indices must be a scalar or 1-D, got shape {arr.shape}")
    idx = np.atleast_1d(arr).astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise ValueError(f"grain indices must be in [0, {n}), got {idx.min()}..{idx.max()}")
    return idx


def remove(state: State, indices) -> State:
    """Deactivate grains (capabilities D5): same shapes, so nothing recompiles.

    ``indices``: integer indices (a scalar or 1-D, in [0, N)) or an [N] bool mask (True:
    removed); floats, masks of another length and other inputs raise (`grain_indices`)."""
    idx = grain_indices(state, indices)
    if not idx.size:
        return state
    active = state.active.at[idx].set(False)
    keep = active[:, None]
    return state.replace(active=active, v=jnp.where(keep, state.v, 0.0),
                         w=jnp.where(active if state.dim == 2 else keep, state.w, 0.0),
                         force=jnp.where(keep, state.force, 0.0),
                         torque=jnp.where(active if state.dim == 2 else keep, state.torque, 0.0))


def check_templates(templates) -> None:
    """ValueError naming the template and the quantity where a mass, inertia, volume or
    bounding radius is not finite and > 0 (the engine divides by them)."""
    for name in ("mass", "inertia", "volume", "radius"):
        a = np.asarray(getattr(templates, name), dtype=np.float64)
        bad = ~(np.isfinite(a) & (a > 0))
        if bad.any():
            t = int(np.flatnonzero(bad.reshape(a.shape[0], -1).any(1))[0])
            raise ValueError(f"template {t} has {name} {a[t].tolist()}: the engine needs every "
                             f"template's mass, inertia, volume and radius finite and > 0")


def kinetic_energy(state: State, templates) -> jnp.ndarray:
    """Total kinetic energy ½ Σ m v² + ½ Σ I ω² of the active grains, J (per unit thickness in 2D)."""
    m = templates.mass[state.template]
    inertia = templates.inertia[state.template]
    trans = 0.5 * m * jnp.sum(state.v**2, axis=-1)
    rot = 0.5 * (inertia * state.w**2 if state.dim == 2
                 else jnp.sum(inertia * state.w**2, axis=-1))
    return jnp.sum(jnp.where(state.active, trans + rot, 0.0))


def momentum(state: State, templates):
    """(linear momentum [d], angular momentum about the origin: scalar (2D) or [3] (3D)).

    With periodic axes the angular momentum is taken with the unwrapped positions as they
    are; a pair acting across the boundary changes it by s × F (s its image shift), as it
    should under periodic boundaries: only the linear momentum is conserved there (for an
    isolated pair, unfold j to the image nearest i to see L conserved).
    """
    m = templates.mass[state.template]
    inertia = templates.inertia[state.template]
    act = state.active
    p = jnp.where(act[:, None], m[:, None] * state.v, 0.0)
    if state.dim == 2:
        spin = inertia * state.w
        orb = state.x[:, 0] * p[:, 1] - state.x[:, 1] * p[:, 0]
        return p.sum(0), jnp.sum(jnp.where(act, orb + spin, 0.0))
    w_world = jax.vmap(world_angular_velocity)(state.orientation, inertia * state.w)
    orb = jnp.cross(state.x, p)
    return p.sum(0), jnp.sum(jnp.where(act[:, None], orb + w_world, 0.0), axis=0)
