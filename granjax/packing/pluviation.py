"""Pluviation: grains rain from a gas state into a box and settle under gravity (§5.2, capabilities P1).

The 2D setup of §5.2 / Table 5.1, every number a parameter of `Pluviation`
with the thesis value as default:

* grains start on a non-overlapping grid with spacing 6 m, 15 per row, each
  at a random orientation, with a random velocity of speed uniform in
  [−20, 20] m/s in a random direction and no spin;
* a box 108 m wide and 402 m high (900 grains of 10 shapes × 90, each of area
  6 m²), gravity 9.81 m/s²;
* density 2650 kg/m³, μ = 0.5, restitution 0.4 (normal) / 0.5 (shear);
* run until at rest (`granjax.dem.run`, capabilities D6).

**Stiffness (a documented deviation).** Table 5.1's k_n = 10¹¹ kg/s² is a
bare spring per node in the thesis code. granjax's node law is a traction
k_n·pen times the node's boundary length (force independent of node count),
so k_n here is a stiffness per unit contact length, N/m² (per unit thickness).
The default 10⁹ N/m² keeps overlaps below ~1 % of the grain radius under the
weight of the packing (φ and Z change by less than their seed-to-seed spread
when k_n is raised further; see docs/validation.md) and allows a time step
~10× larger than the thesis stiffness would. ``dt`` defaults to
``dt_fraction`` × `granjax.dem.critical_dt`.

3D: `Pluviation` with ``dim=3`` deposits grains from a 3D grid into a box
(width and depth ``box_width``), the counterpart of the YADE peer scenario.

Checkpoint and resume (X3): the run is split into segments of
``checkpoint_every`` steps; after each, ``on_checkpoint(PluviationCheckpoint)``
receives the state, the contact list (with its tangential history and
capacities), the step count, whether rest was reached (and then the contact
forces of the last step, which the measures use), the kinetic-energy history
and the simulated wall time so far. `pluviate(..., resume=checkpoint)` continues
from one and reaches exactly the same state as an uninterrupted run: both
rebuild the contact list at every segment start with the same capacities. A
checkpoint taken at rest resumes to the same `Packing` without another step
(same forces, φ, Z, steps, and the whole ``ke_history``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np
import jax
import jax.numpy as jnp
from flax import struct

from granjax import dem
from granjax.dem.integrate import rotation_matrix
from granjax.io.config import check_fields, param
from granjax.packing import measure


@dataclasses.dataclass(frozen=True)
class Pluviation:
    """Parameters of a pluviation run (SI units; defaults: §5.2, Table 5.1).

    Each field's range, unit and meaning are its `param` metadata: construction
    checks them (`granjax.io.config.check_fields`), and the ``setup:`` section of
    the packing jobs is this class (``granjax defaults packing`` lists them).
    """

    dim: int = param(2, choices=(2, 3), help="2 or 3 (the packing jobs take it from their shapes)")
    spacing: float = param(6.0, gt=0, unit="m", help="gas-state grid spacing")
    per_row: int = param(15, ge=1, help="grains per grid row (3D: per row and per column of a layer)")
    speed: float = param(20.0, ge=0, unit="m/s",
                         help="initial speeds uniform in [-speed, speed] in a uniformly random direction")
    box_width: float = param(108.0, gt=0, unit="m", help="inner box width (3D: width and depth)")
    box_height: float | None = param(402.0, gt=0, unit="m",
                                     help="inner box height; null: just above the top row of the gas state")
    bottom_gap: float = param(1.0, gt=0, help="clearance between the floor and the lowest row of grain "
                                              "centroids, in grid spacings")
    gravity: float = param(9.81, ge=0, unit="m/s^2", help="along -y (2D) / -z (3D)")
    k_n: float = param(1e9, gt=0, unit="N/m^2 (2D), N/m^3 (3D)",
                       help="normal traction stiffness (2D: per unit thickness)")
    k_s: float | None = param(None, ge=0, help="tangential stiffness (null: k_n, as Table 5.1)")
    mu: float = param(0.5, ge=0, help="friction coefficient")
    mu_wall: float | None = param(None, ge=0, help="grain-wall friction coefficient (null: mu)")
    e_n: float = param(0.4, gt=0, le=1, help="normal restitution")
    e_t: float = param(0.5, gt=0, le=1, help="shear restitution")
    local_damping: float = param(0.0, ge=0, lt=1, help="Cundall non-viscous damping (0: the thesis uses "
                                                       "restitution damping only)")
    global_damping: float = param(0.0, ge=0, unit="1/s", help="viscous damping of the grain velocities")
    dt: float | None = param(None, gt=0, unit="s", help="time step (null: dt_fraction x the critical dt)")
    dt_fraction: float = param(0.5, gt=0, le=1, help="dt / critical dt when dt is null")
    max_steps: int = param(200_000, ge=1, help="step limit (the run stops earlier at rest)")
    chunk: int = param(500, ge=1, help="steps per compiled chunk (rest and rebuild checks between chunks)")
    skin: float | None = param(None, gt=0, unit="m",
                               help="neighbour-list skin (null: 0.35 x the mean bounding radius; the list "
                                    "is rebuilt inside the chunk, so a thin skin keeps the pair list short)")
    checkpoint_every: int = param(5_000, ge=1, help="steps per segment (a checkpoint after each)")
    ke_ratio: float = param(1e-4, gt=0, help="rest: kinetic energy below ke_ratio N m g R (mean mass and "
                                             "bounding radius; the YADE peer criterion)")
    unbalanced: float = param(0.01, gt=0, help="rest: unbalanced-force ratio below this (Tu & Andrade 2008)")

    def __post_init__(self):
        check_fields(self)
        if self.per_row * self.spacing > self.box_width:
            raise ValueError(f"Pluviation: {self.per_row} grains per row at spacing {self.spacing} m "
                             f"need {self.per_row * self.spacing} m > box_width {self.box_width} m")


@struct.dataclass
class PluviationCheckpoint:
    """What a resumed pluviation needs (a pytree of arrays + static sizes)."""

    state: dem.State
    contacts: dem.Contacts
    steps: jnp.ndarray
    """[] int, steps done."""
    reached_rest: jnp.ndarray = struct.field(default_factory=lambda: np.asarray(False))
    """[] bool: the run was at rest at this checkpoint (a resume takes no further step)."""
    ke_history: jnp.ndarray = struct.field(default_factory=lambda: np.zeros(0))
    """[steps] kinetic energy after every step so far, J."""
    wall_s: jnp.ndarray = struct.field(default_factory=lambda: np.asarray(0.0))
    """[] wall time of the simulation so far (all sessions), s."""
    forces: dem.ContactForces | None = None
    """at rest: the contact forces of the last step (what `Packing.forces` holds); else None."""
    capacities: dem.Capacities = struct.field(pytree_node=False, default=dem.Capacities())
    """the contact list's buffer sizes at the checkpoint (a resumed run starts with them)."""


@dataclasses.dataclass
class Packing:
    """A settled packing and its measures."""

    state: dem.State
    contacts: dem.Contacts
    templates: object
    params: dem.Params
    box: np.ndarray
    """[2, d] inner walls (lower, upper corner), m."""
    steps: int
    reached_rest: bool
    wall_time_s: float
    compile_time_s: float
    ke_history: np.ndarray
    forces: dem.ContactForces

    @property
    def n_grains(self) -> int:
        return int(self.state.x.shape[0])

    def touching_pairs(self) -> np.ndarray:
        """[K, 2] distinct grain pairs in contact (grain–grain)."""
        f = self.forces
        t = np.asarray(f.touching)
        return np.asarray(f.pairs)[t]

    def touching_wall(self) -> np.ndarray:
        """[N] bool grains touching any wall."""
        return np.asarray(self.forces.wall_touching).any(axis=1)

    def world_nodes(self):
        """([N, M, d] nodes in the world frame, [N, M] mask)."""
        tpl = self.templates
        ori = np.asarray(self.state.orientation)
        if self.state.dim == 3:
            ori = np.asarray(jax.vmap(rotation_matrix)(jnp.asarray(ori)))
        return measure.world_nodes(tpl.nodes, tpl.node_mask, self.state.template, self.state.x, ori)

    def measure(self, *, rve_diameter: float = 50.0, wall_margin: float = 0.0,
                core_margin: float | None = None) -> dict:
        """φ (set-Voronoi) and Z in the RVE (§5.2) and in the core region, plus counts.

        RVE (``phi``, ``Z``, ``n_rve``, ``n_phi``, ``n_phi_excluded``): the grains whose
        centroid lies within ``rve_diameter``/2 of the mean centroid and that neither touch
        a wall nor come within ``wall_margin`` of one (`measure.rve`); φ over those whose
        set-Voronoi cell is closed by neighbours (`measure.packing_fraction`).

        Core (``phi_core``, ``Z_core``, ``n_core``, ``n_core_phi``, ``n_core_phi_excluded``,
        ``core_margin``, ``core_lower``, ``core_upper``, ``free_surface``): the grains whose
        bounding sphere keeps ``core_margin`` (default: one mean grain diameter) from every
        wall and from the free surface (`measure.core_region`) — the bulk measure of small
        and 3D boxes, where every grain of the RVE may touch a wall or lie in the top layer.

        A NaN φ (no grain counted) gives a `RuntimeWarning` naming the grains left out and
        why. Grain–wall contacts don't count in Z.
        """
        x = np.asarray(self.state.x)
        active = np.asarray(self.state.active)
        radius = np.asarray(self.templates.radius)[np.asarray(self.state.template)]
        touching_wall = self.touching_wall()
        sel = measure.rve(x, active, diameter=rve_diameter, box=self.box, radius=radius,
                          wall_margin=wall_margin, touching_wall=touching_wall)
        nodes, mask = self.world_nodes()
        areas = np.asarray(self.templates.volume)[np.asarray(self.state.template)]
        pf = measure.packing_fraction(nodes, mask, areas, sel, centroids=x, box=self.box)
        pairs = self.touching_pairs()
        z = measure.coordination_number(pairs, self.n_grains, sel)
        core = measure.core_region(x, self.box, radius=radius, active=active, volume=areas,
                                   margin=core_margin)
        pf_core = (measure.packing_fraction(nodes, mask, areas, core.selection, centroids=x,
                                            box=self.box) if core.n else None)
        phi_core = float("nan") if pf_core is None else float(pf_core.phi)
        out = {"phi": float(pf.phi), "Z": z, "n_rve": int(sel.sum()),
               "n_phi": int(pf.n_counted), "n_phi_excluded": int(pf.n_excluded),
               "rve_diameter": float(rve_diameter),
               "phi_core": phi_core,
               "Z_core": measure.coordination_number(pairs, self.n_grains, core.selection),
               "n_core": core.n, "n_core_phi": 0 if pf_core is None else int(pf_core.n_counted),
               "n_core_phi_excluded": 0 if pf_core is None else int(pf_core.n_excluded),
               "core_margin": core.margin, "core_lower": core.lower.tolist(),
               "core_upper": core.upper.tolist(), "free_surface": core.surface}
        self._warn_nan(out, x, active, sel, pf, core, pf_core, touching_wall, rve_diameter,
                       wall_margin, radius)
        return out

    def _warn_nan(self, out, x, active, sel, pf, core, pf_core, touching_wall, rve_diameter,
                  wall_margin, radius):
        """The RuntimeWarnings of `measure`: which grains a NaN φ left out, and why."""
        import warnings

        d = x.shape[1]
        core_line = (f"the core measure gives phi_core = {out['phi_core']:.4f} over "
                     f"{out['n_core_phi']} grains ({core.describe()})")
        if np.isnan(out["phi"]):
            ball = measure.rve(x, active, diameter=rve_diameter)  # centroid in the ball only
            clear = measure.rve(x, active, diameter=rve_diameter, box=self.box, radius=radius,
                                wall_margin=wall_margin)
            why = measure.exclusions(ball, pf, near_wall=ball & ~clear,
                                     touching_wall=ball & clear & touching_wall)
            where = (f"the RVE ({'circle' if d == 2 else 'sphere'} of diameter {rve_diameter:g} m "
                     f"about the mean centroid)")
            cause = (f"no active grain has its centroid in {where}" if not ball.any() else
                     f"none of the {int(ball.sum())} active grains with centroid in {where} has a "
                     f"closed set-Voronoi cell away from the walls: {why.summary()}")
            warnings.warn(f"phi is NaN: {cause}; " + (core_line if np.isfinite(out["phi_core"]) else
                          "the core region gives no phi either (next warning)"),
                          RuntimeWarning, stacklevel=3)
        if np.isnan(out["phi_core"]):
            if core.n == 0:
                cause = (f"no grain's bounding sphere keeps {core.margin:.3g} m from every wall "
                         f"and from the free surface (the packing is "
                         f"{core.surface - float(self.box[0, -1]):.3g} m tall, the box "
                         f"{float(np.min(self.box[1, :-1] - self.box[0, :-1])):.3g} m wide; a core "
                         "grain needs about 3 grain diameters both ways): use more grains, a "
                         "wider box or a smaller core_margin")
            else:
                why = measure.exclusions(core.selection, pf_core)
                cause = f"no grain of the core has a closed set-Voronoi cell: {why.summary()}"
            warnings.warn(f"phi_core is NaN: {core.describe()}; {cause}", RuntimeWarning,
                          stacklevel=3)


def gas_state(templates, counts, setup: Pluviation, *, seed: int):
    """Initial gas state: positions [N, d], orientations, velocities, template indices, box [2, d].

    Grains of the T templates (``counts[t]`` of each) are shuffled over the
    cells of a grid with ``per_row`` columns (and ``per_row`` rows per layer in
    3D), centred in the box, the lowest row ``bottom_gap`` spacings above the floor.
    """
    counts = np.asarray(counts, dtype=np.int64)
    if counts.ndim != 1 or counts.shape[0] != templates.n_templates or np.any(counts < 0):
        raise ValueError(f"counts must be [{templates.n_templates}] non-negative grain counts per "
                         f"template, got {counts.tolist()}")
    n = int(counts.sum())
    if n == 0:
        raise ValueError("pluviate needs at least one grain (counts sum to 0)")
    d = setup.dim
    if templates.dim != d:
        raise ValueError(f"Pluviation.dim = {d} but the templates are {templates.dim}-D")
    r_max = float(np.max(np.asarray(templates.radius)[counts > 0]))
    if 2 * r_max >= setup.spacing:
        raise ValueError(f"grid spacing {setup.spacing} m must exceed the largest grain diameter "
                         f"{2 * r_max:.3g} m (grains would overlap in the gas state)")
    rng = np.random.default_rng(seed)
    template = rng.permutation(np.repeat(np.arange(templates.n_templates), counts))
    k = np.arange(n)
    s = setup.spacing
    per = setup.per_row
    x0 = 0.5 * setup.box_width - 0.5 * (per - 1) * s
    if d == 2:
        x = np.stack([x0 + (k % per) * s, setup.bottom_gap * s + (k // per) * s], axis=1)
        angle = rng.uniform(0, 2 * np.pi, n)
        direction = rng.uniform(0, 2 * np.pi, n)
        dirs = np.stack([np.cos(direction), np.sin(direction)], axis=1)
        orientation = angle
    else:
        layer = per * per
        x = np.stack([x0 + (k % per) * s, x0 + ((k // per) % per) * s,
                      setup.bottom_gap * s + (k // layer) * s], axis=1)
        q = rng.normal(size=(n, 4))
        orientation = q / np.linalg.norm(q, axis=1, keepdims=True)
        dirs = rng.normal(size=(n, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    speed = rng.uniform(-setup.speed, setup.speed, n)
    v = speed[:, None] * dirs
    top = float(x[:, -1].max()) + s
    height = top if setup.box_height is None else float(setup.box_height)
    if height < top - 0.5 * s + r_max:
        raise ValueError(f"box_height {height} m is below the top of the gas state "
                         f"({top - 0.5 * s + r_max:.4g} m for {n} grains at {per} per row)")
    hi = np.full(d, setup.box_width)
    hi[-1] = height
    box = np.stack([np.zeros(d), hi])
    return x, orientation, v, template, box


def make_params(templates, setup: Pluviation, box) -> dem.Params:
    """Engine parameters of a pluviation (box walls, gravity, Table 5.1 material)."""
    g = np.zeros(setup.dim)
    g[-1] = -setup.gravity
    walls = dem.walls.box(box[0], box[1])
    kw = dict(k_n=setup.k_n, k_s=setup.k_s, mu=setup.mu, mu_wall=setup.mu_wall, e_n=setup.e_n,
              e_t=setup.e_t, global_damping=setup.global_damping,
              local_damping=setup.local_damping, gravity=g, walls=walls)
    dt = setup.dt
    if dt is None:
        probe = dem.make_params(setup.dim, dt=1.0, **kw)
        dt = setup.dt_fraction * dem.critical_dt(templates, probe)
    return dem.make_params(setup.dim, dt=dt, **kw)


def pluviate(templates, counts, *, seed: int, setup: Pluviation | None = None,
             resume: PluviationCheckpoint | None = None,
             on_checkpoint: Callable[[PluviationCheckpoint], None] | None = None,
             progress: Callable[[dict], None] | None = None, verbose: bool = False) -> Packing:
    """Rain grains into a box and run to rest (§5.2); returns the settled `Packing`.

    Args:
      templates: `GrainTemplates` of the T shapes.
      counts: [T] number of grains of each shape (e.g. 90 each for 10 shapes).
      seed: seeds positions-to-shape assignment, orientations and velocities (P4).
      setup: `Pluviation` parameters (default: Table 5.1).
      resume: a checkpoint from an earlier call with the same arguments (one taken at rest
        gives the same `Packing` without another step).
      on_checkpoint: called after every ``checkpoint_every`` steps, and at rest.
      progress: called after every chunk with the engine's progress dict (+ "max_steps",
        "ke_threshold", "unbalanced_threshold": the rest criteria).
    """
    setup = Pluviation() if setup is None else setup
    x, orientation, v, template, box = gas_state(templates, counts, setup, seed=seed)
    params = make_params(templates, setup, box)
    if resume is None:
        state = dem.init_state(x, templates, orientation=orientation, v=v, template=template)
        contacts, steps = None, 0
        # Every buffer automatic: the engine sizes them for the packing the gas heads for
        # (`granjax.dem.sizing`), which spares the run the growth-and-recompile steps of
        # its loud overflow recovery.
        capacities = dem.Capacities()
    else:
        state, contacts = resume.state, resume.contacts
        steps = int(resume.steps)
        if steps > setup.max_steps:
            raise ValueError(f"the checkpoint is at step {steps}, past max_steps = {setup.max_steps}")
        c = resume.capacities  # (0: not recorded, sized again)
        capacities = c.replace(cover=c.cover or None, blocks=c.blocks or None,
                               walls=c.walls or None, wall_nodes=c.wall_nodes or None)
    r_mean = float(np.mean(np.asarray(templates.radius)[np.asarray(state.template)]))
    skin = 0.35 * r_mean if setup.skin is None else setup.skin
    m = np.asarray(templates.mass)[np.asarray(state.template)]
    ke_threshold = setup.ke_ratio * m.sum() * max(setup.gravity, 1e-12) * r_mean
    # One broad phase for all segments (its jitted helpers compile once). It
    # only proposes candidates; the contact list each segment starts from is a
    # function of (state, previous list, capacities), as after a resume.
    broad_phase = dem.BroadPhase(templates, skin=skin, capacities=capacities,
                                 domain=(box[0], box[1]), verbose=verbose)
    t0 = time.perf_counter()
    wall_before = 0.0 if resume is None else float(resume.wall_s)
    chunk_times: list[float] = []
    ke_hist: list[float] = [] if resume is None else np.asarray(resume.ke_history).tolist()
    reached = False if resume is None else bool(resume.reached_rest)
    forces = None if resume is None else resume.forces
    while steps < setup.max_steps and not reached:
        n = min(setup.checkpoint_every, setup.max_steps - steps)
        last = [time.perf_counter()]

        def report(info, _base=steps):
            now = time.perf_counter()
            chunk_times.append(now - last[0])
            last[0] = now
            if progress is not None:
                progress({**info, "steps": _base + info["steps"], "max_steps": setup.max_steps,
                          "ke_threshold": ke_threshold, "unbalanced_threshold": setup.unbalanced})

        state, contacts, info = dem.run(
            state, templates, params, contacts=contacts, n_steps=n,
            rest=dem.Rest(ke_threshold=ke_threshold, unbalanced_threshold=setup.unbalanced),
            chunk=setup.chunk, broad_phase=broad_phase, progress=report, verbose=verbose)
        steps += info.steps
        ke_hist.extend(info.ke_history)
        reached = info.status is dem.RunStatus.AT_REST
        # At rest the driver returns its last step's forces at this state (no extra compile).
        forces = info.forces if reached else None
        if on_checkpoint is not None:
            on_checkpoint(PluviationCheckpoint(
                state=state, contacts=contacts, steps=jnp.asarray(steps),
                reached_rest=np.asarray(reached), ke_history=np.asarray(ke_hist, dtype=np.float64),
                wall_s=np.asarray(wall_before + time.perf_counter() - t0, dtype=np.float64),
                forces=forces, capacities=contacts.capacities))
    # Compile time is not separable inside the driver; estimate it as the first
    # chunk's time minus the second's (same code, similar physics: both in free fall);
    # ≈ 0 when the chunk was already compiled (a later seed of the same job).
    compile_s = max(0.0, chunk_times[0] - chunk_times[1]) if len(chunk_times) > 1 else float("nan")
    if forces is None:  # not at rest (or a checkpoint at rest from before forces were kept)
        forces = dem.contact_forces(state, contacts, templates, params)
    return Packing(state=state, contacts=contacts, templates=templates, params=params, box=box,
                   steps=steps, reached_rest=reached, wall_time_s=wall_before + time.perf_counter() - t0,
                   compile_time_s=compile_s, ke_history=np.asarray(ke_hist), forces=forces)
