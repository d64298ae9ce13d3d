"""Jammed packings in a periodic cell under a prescribed pressure, found by energy minimisation.

The standard protocol of jamming studies (O'Hern, Silbert, Liu & Nagel, PRE 68, 011306,
2003), with the cell size a degree of freedom: frictionless grains in a square (cubic)
periodic cell of side L, from a random dilute start, minimise the enthalpy

    H(s, a, ℓ) = U(x = L s, orientations, L) + p L^d,     L = L_ref e^ℓ,

over the scaled positions s, the orientations (2D angles; 3D rotation vectors a about a
reference quaternion) and ℓ, with FIRE 2.0 (`granjax.design.fire`). U is the engine's
node-law elastic energy (`granjax.dem.narrow.narrow_phase`, both directions, Σ ½ k_n pen² w
per node), so forces, torques and the cell's force are exact gradients. At the minimum every
net force and torque vanishes and the internal (virial) pressure equals p.

A jammed state is accepted when, in units of the force scale f = p r̄^(d−1) (r̄ the mean
bounding radius), the largest net force is below ``force_tol`` · f, the largest net torque
below ``force_tol`` · f r̄, and |P_int − p| < ``pressure_tol`` · p. Rattlers (grains with
fewer than d + 1 contacts, removed iteratively) carry no force and are excluded from Z.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import jax
import jax.numpy as jnp

from granjax import dem
from granjax.dem import batching
from granjax.design.cell import all_pairs, cell_contacts, first_capacities, grown, moved
from granjax.design.enthalpy import Layout, enthalpy_terms, orientation, rotvec_quat  # noqa: F401
from granjax.design.fire import FireParams, fire_init, fire_step

log = logging.getLogger("granjax.design")


@dataclass(frozen=True)
class JamSetup:
    """How a jammed packing is made (`jam`)."""

    pressure: float
    """prescribed pressure p (2D: force per length; the unit of k_n × length²)."""
    k_n: float = 1.0
    """node-law stiffness (traction per penetration)."""
    phi_init: float | None = None
    """packing fraction of the random start (default: where the grains' bounding spheres
    fill 35 % of the cell in 2D, 25 % in 3D; random sequential addition of bounding spheres
    jams at 54.7 % and 38 %)."""
    force_tol: float = 1e-6
    """largest net force / (p r̄^(d−1)) (and torque / (p r̄^d)) at the jammed state."""
    pressure_tol: float = 1e-6
    """|P_int − p| / p at the jammed state."""
    max_steps: int = 500_000
    """FIRE steps before the packing counts as not jammed."""
    chunk: int = 5_000
    """FIRE steps per compiled call (contact lists are rebuilt between calls)."""
    skin: float | None = None
    """contact-list skin (default 0.2 r̄)."""
    smooth: bool = True
    """C¹ Catmull-Rom level-set interpolation (continuous forces; needed for the Hessian)."""
    mu: float = 0.0
    """friction: only frictionless packings are energy minima (0 is the only value)."""
    rotations: bool = True
    """orientations are degrees of freedom (False for round grains, whose energy does not
    depend on them but for the discretisation: their torques are then ignored)."""

    def __post_init__(self):
        checks = {"pressure": self.pressure > 0, "k_n": self.k_n > 0,
                  "force_tol": self.force_tol > 0, "pressure_tol": self.pressure_tol > 0,
                  "max_steps": self.max_steps >= 1, "chunk": self.chunk >= 1}
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"JamSetup.{name} = {getattr(self, name)!r}: expected > 0")
        if self.phi_init is not None and not 0 < self.phi_init < 1:
            raise ValueError(f"JamSetup.phi_init = {self.phi_init!r}: expected in (0, 1)")
        if self.skin is not None and not self.skin > 0:
            raise ValueError(f"JamSetup.skin = {self.skin!r}: expected > 0 or None")
        if self.mu != 0.0:
            raise ValueError(f"JamSetup.mu = {self.mu!r}: only frictionless (mu = 0) packings are "
                             "found by energy minimisation")


@dataclass
class Jammed:
    """A jammed packing: the state (x = L s, orientations), the cell side, the contact list
    it was last evaluated with and how the minimisation went."""

    state: dem.State
    cell: float
    """side L of the square (cubic) periodic cell."""
    templates: Any
    params: dem.Params
    setup: JamSetup
    contacts: dem.Contacts
    image: jnp.ndarray
    """[P, d] integer image offsets: j acts from x_j + L · image."""
    steps: int
    converged: bool
    residual: dict
    """{"force", "torque", "pressure"}: the convergence measures at the end (see `JamSetup`)."""
    wall_time_s: float
    counts: tuple
    rebuilds: int = 0
    """contact-list rebuilds during the minimisation."""

    @property
    def n_grains(self) -> int:
        return int(self.state.x.shape[0])

    @property
    def dim(self) -> int:
        return int(self.state.x.shape[1])


def make_params(setup: JamSetup, dim: int) -> dem.Params:
    """Engine parameters of the jamming solver: the node law, no gravity, no walls."""
    return dem.make_params(dim, dt=1.0, k_n=setup.k_n, mu=0.0, e_n=1.0, e_t=1.0,
                           gravity=np.zeros(dim), law="node", smooth=setup.smooth)


# ---------------------------------------------------------------------------- the solver
def _force_scale(setup: JamSetup, r_mean: float, d: int) -> float:
    return setup.pressure * r_mean ** (d - 1)


def _fire_params(setup: JamSetup, templates, r_mean: float, d: int) -> FireParams:
    """Time steps from the contact stiffness at the target pressure (unit masses in the scaled
    degrees of freedom): a contact force f ~ p r̄^(d−1) of the node law on a round grain
    (2D F ≈ (4√2/3) k √R δ^1.5, 3D F ≈ π k R δ²) has stiffness k_c = dF/dδ, and a grain with
    ~2d contacts has ω² ≈ 2d k_c; dt_max = 0.5 / ω."""
    f = _force_scale(setup, r_mean, d)
    k = setup.k_n
    if d == 2:
        delta = (f / (4 * math.sqrt(2) / 3 * k * math.sqrt(r_mean))) ** (2 / 3)
        kc = 1.5 * f / delta
    else:
        delta = math.sqrt(f / (math.pi * k * r_mean))
        kc = 2 * f / delta
    dt_max = 0.5 / math.sqrt(2 * d * kc)
    return FireParams(dt_max=dt_max, dt_start=0.1 * dt_max, dt_min=1e-4 * dt_max)


_cell_contacts = jax.jit(cell_contacts, static_argnames=("caps",))


class _Fire(NamedTuple):
    """FireParams with traced time steps (inside the compiled solver)."""

    dt_max: Any
    dt_start: Any
    dt_min: Any
    n_delay: int
    f_inc: float
    f_dec: float
    alpha_start: float
    f_alpha: float


def _fire_arrays(fire: FireParams, dtype) -> dict:
    """The shape-dependent part of FireParams (the time steps), as arrays for the solver's ref."""
    return {k: jnp.asarray(getattr(fire, k), dtype) for k in ("dt_max", "dt_start", "dt_min")}


def _fire_of(fire: FireParams, ref) -> _Fire:
    return _Fire(ref["dt"]["dt_max"], ref["dt"]["dt_start"], ref["dt"]["dt_min"], fire.n_delay,
                 fire.f_inc, fire.f_dec, fire.alpha_start, fire.f_alpha)


@functools.lru_cache(maxsize=16)
def _solver(layout: Layout, fire: FireParams, tol: tuple, rotations: bool):
    """The compiled minimiser: FIRE steps on the scaled degrees of freedom, the contact list
    rebuilt in the loop whenever it could be stale (`granjax.design.cell.moved`), until the
    packing is converged, a buffer overflows (the host grows it and calls again) or the step
    budget of the call is spent. The reference (cell side, orientations, positions of the
    build) moves with every rebuild: s is wrapped into the cell, a and ℓ are folded into the
    reference and restart at 0, and the velocities follow the new scaling.

    Compiled once per (layout, FIRE constants, tolerances, rotations): what depends on the
    grains' shape (time steps, skin, the largest radius, the templates) travels in ``ref``
    as arrays, so a shape optimisation loop does not recompile (only a buffer growth does)."""
    n, d, r = layout.n, layout.d, layout.r

    def energy_and_force(qt, ref):
        q = qt / ref["scale"]
        (h, _), grad = jax.value_and_grad(lambda qq: enthalpy_terms(qq, ref, layout)[:2],
                                          has_aux=True)(q)
        return h, -grad / ref["scale"] * ref["free"]

    def residual(st, ref):
        f = st.force
        fp = f[:n * d].reshape(n, d)
        fr = f[n * d:n * d + n * r].reshape(n, r)
        L = ref["cell_ref"] * jnp.exp(st.q[-1] / ref["scale"][-1])
        # scaled forces: the s-part × cell_ref / L is the physical force, the a-part × r̄ the torque
        force = jnp.max(jnp.sqrt(jnp.sum(fp * fp, -1))) * ref["cell_ref"] / L
        torque = jnp.max(jnp.sqrt(jnp.sum(fr * fr, -1))) * ref["r_mean"]
        # ∂H/∂ℓ = d V (p − P_int): the pressure residual
        pres = jnp.abs(f[-1] * ref["scale"][-1]) / (d * L ** d * ref["pressure"])
        return jnp.stack([force / ref["f_scale"], torque / (ref["f_scale"] * ref["r_mean"]), pres])

    def converged(st, ref):
        res = residual(st, ref)
        return (res[0] < tol[0]) & ((res[1] < tol[0]) | (not rotations)) & (res[2] < tol[1])

    def geometry(st, ref):
        s, a, ell = layout.unpack(st.q / ref["scale"])
        L = ref["cell_ref"] * jnp.exp(ell)
        return s, a, L, orientation(ref["ori_ref"], a, d)

    def rebuild(st, ref):
        s, _, L, ori = geometry(st, ref)
        s = jnp.mod(s, 1.0)
        x = L * s
        state = ref["state"].replace(x=x, orientation=ori)
        contacts, image = cell_contacts(state, L, ref["templates"], ref["params"], ref["cand"],
                                        ref["contacts"].capacities, ref["skin"])
        scale = layout.scale(L, ref["r_mean"], x.dtype)
        ratio = L / ref["cell_ref"]
        vr = jnp.concatenate([jnp.full(n * d, ratio), jnp.ones(n * r, x.dtype),
                              jnp.full(1, ratio)])
        new = {**ref, "state": state, "cell_ref": L, "ori_ref": ori, "x_ref": x,
               "contacts": contacts, "image": image, "scale": scale}
        q = layout.pack(s, jnp.zeros_like(st.q[n * d:n * d + n * r]).reshape(
            (n,) if d == 2 else (n, 3)), jnp.zeros((), x.dtype)) * scale
        e, f = energy_and_force(q, new)
        return st._replace(q=q, v=st.v * vr, force=f, energy=e), new

    def stale(st, ref):
        s, _, L, ori = geometry(st, ref)
        return moved(L * s, ori, L, ref["x_ref"], ref["ori_ref"], ref["cell_ref"], ref["radius"],
                     ref["r_max"], ref["skin"]) > ref["skin"]

    def run(st, ref, steps):
        last = st.it + steps

        def cond(c):
            st, ref, n_reb = c
            return ((st.it < last) & ~converged(st, ref) & ~ref["contacts"].overflow
                    & jnp.isfinite(st.energy))

        def body(c):
            st, ref, n_reb = c
            go = stale(st, ref)
            # (`batching.cond`: branches stay branches when `jam_batch` vmaps the loop)
            st, ref = batching.cond(go, rebuild, lambda a, b: (a, b), st, ref)
            # a rebuild that overflowed ends the call before its step (the host grows the buffer)
            st = batching.cond(ref["contacts"].overflow, lambda a: a,
                               lambda a: fire_step(a, energy_and_force, _fire_of(fire, ref), ref),
                               st)
            return st, ref, n_reb + go.astype(jnp.int32)

        st, ref, n_reb = jax.lax.while_loop(cond, body, (st, ref, jnp.zeros((), jnp.int32)))
        return st, ref, residual(st, ref), n_reb

    def start(state, L, ref, caps):
        """The reference and FIRE state of a fresh build at (state, L) with buffers ``caps``."""
        contacts, image = cell_contacts(state, L, ref["templates"], ref["params"], ref["cand"],
                                        caps, ref["skin"])
        scale = layout.scale(L, ref["r_mean"], state.x.dtype)
        ref = {**ref, "state": state, "cell_ref": L, "ori_ref": state.orientation, "x_ref": state.x,
               "contacts": contacts, "image": image, "scale": scale}
        q = layout.pack(state.x / L, jnp.zeros((n,) if d == 2 else (n, 3), state.x.dtype),
                        jnp.zeros((), state.x.dtype))
        return fire_init(q * scale, energy_and_force, _fire_of(fire, ref), ref), ref

    # compiled for `jam`; the plain functions for `jam_batch`, which vmaps and compiles them
    return (functools.partial(jax.jit, static_argnames="caps")(start), jax.jit(run),
            (start, run))


def _check_cell(L: float, r_max: float, skin: float, n: int, d: int, when: str) -> None:
    """ValueError when the cell is too small for one image per pair: two images of a grain are
    L apart, so both can be within the pair reach 2 r_max + skin of a grain once L ≤ 2 ×
    that reach, and the contact list (one image offset per pair) would miss a contact."""
    reach = 2 * r_max + skin
    if L <= 2 * reach:
        need = int(math.ceil(n * (2.2 * reach / L) ** d))
        raise ValueError(f"the periodic cell (side {L:.4g} at {when}) is not larger than 2 × the "
                         f"pair reach 2 r_max + skin = {reach:.4g}: a pair could touch through two "
                         f"periodic images; use more grains (about {need} or more for these "
                         "shapes)")


def random_start(templates, counts, setup: JamSetup, key):
    """(x [N, d], orientation, template [N], cell side L) of a random dilute start at
    ``phi_init``: template indices shuffled, orientations uniform, positions by random
    sequential addition — uniform in the cell, a position rejected while its bounding sphere
    overlaps a placed one (minimum image). A start with deep overlaps would not do: the node
    law's energy of two grains falls again as their centres approach (all nodes of two
    superposed identical grains lie on the other's surface), so they could merge."""
    counts = np.asarray(counts, np.int64)
    if counts.ndim != 1 or counts.shape[0] != templates.n_templates or np.any(counts < 0):
        raise ValueError(f"counts must be [{templates.n_templates}] non-negative grain counts, "
                         f"got {counts.tolist()}")
    n = int(counts.sum())
    d = templates.dim
    if n < 2:
        raise ValueError(f"a jammed packing needs at least 2 grains, got counts {counts.tolist()}")
    k1, k2, k3 = jax.random.split(key, 3)
    template = np.asarray(jax.random.permutation(k1, np.repeat(np.arange(templates.n_templates),
                                                               counts)))
    vol = float(np.sum(np.asarray(templates.volume)[template]))
    radius = np.asarray(templates.radius)[template]
    ball = float(np.sum(np.pi * radius ** 2 if d == 2 else 4.0 / 3.0 * np.pi * radius ** 3))
    fill = 0.35 if d == 2 else 0.25
    phi0 = setup.phi_init if setup.phi_init is not None else fill * vol / ball
    if phi0 * ball / vol > (0.5 if d == 2 else 0.35):
        raise ValueError(f"JamSetup.phi_init = {phi0}: the bounding spheres would fill "
                         f"{phi0 * ball / vol:.2f} of the cell, too close to random sequential "
                         f"addition's limit; use phi_init <= {(0.5 if d == 2 else 0.35) * vol / ball:.3f}")
    L = (vol / phi0) ** (1.0 / d)
    rng = np.random.default_rng(np.asarray(jax.random.bits(k2, (2,))).tolist())
    x = np.zeros((n, d))
    for i in range(n):
        for _ in range(10_000):
            cand = rng.uniform(0.0, L, d)
            dx = x[:i] - cand
            dx -= L * np.round(dx / L)
            if not np.any(np.sum(dx * dx, 1) < (radius[:i] + radius[i]) ** 2):
                break
        else:
            raise ValueError(f"no room for grain {i} at phi_init = {phi0} (random sequential "
                             "addition of the bounding spheres failed): lower JamSetup.phi_init")
        x[i] = cand
    if d == 2:
        ori = np.asarray(jax.random.uniform(k3, (n,), minval=0.0, maxval=2 * np.pi))
    else:
        qq = np.asarray(jax.random.normal(k3, (n, 4)))
        ori = qq / np.linalg.norm(qq, axis=1, keepdims=True)
    return x, ori, template, L


def jam(templates, counts, *, setup: JamSetup, key=None, init: Jammed | None = None,
        capacities: dem.Capacities | None = None, progress=None) -> Jammed:
    """A jammed packing of ``counts[t]`` grains of each template under ``setup.pressure``.

    ``key``: a `jax.random` key for the random start; ``init``: start from an earlier
    packing's state and cell instead (same grain count and template indices; e.g. to follow
    a packing as its shape changes). The result says whether it converged (`Jammed.converged`)
    within ``setup.max_steps``; `measures` gives φ, Z, the pressure and the stress.
    ``capacities``: the contact buffers to start with (default: ``init``'s, or sized for the
    start by `granjax.design.cell.first_capacities`); passing the previous packing's keeps a
    loop over shapes on one compiled minimiser (a buffer that overflows still grows).
    ``progress``: called after every ``setup.chunk`` steps with a dict (steps, residual,
    cell, rebuilds).
    """
    t0 = time.perf_counter()
    prep = _prepare(templates, counts, setup, key, init, capacities)
    start, run, _ = prep["solver"]
    state, Lj, base, caps = prep["state"], prep["L"], prep["base"], prep["caps"]
    layout, n, d, r_max, skin = prep["layout"], prep["n"], prep["d"], prep["r_max"], prep["skin"]
    st, ref = start(state, Lj, base, caps=caps)
    steps, rebuilds, growths = 0, 0, []
    res = np.full(3, np.inf)
    converged = False
    while steps < setup.max_steps:
        before = int(st.it)
        st, ref, res, n_reb = run(st, ref, min(setup.chunk, setup.max_steps - steps))
        res = np.asarray(res)
        steps += int(st.it) - before
        rebuilds += int(n_reb)
        if not np.isfinite(float(st.energy)):
            raise FloatingPointError(f"the jamming minimisation diverged after {steps} steps "
                                     f"(enthalpy {float(st.energy)}); lower JamSetup.pressure")
        if bool(ref["contacts"].overflow):  # grow, rebuild at the current state, go on
            needs = ref["contacts"].needs.to_host()
            caps = grown(ref["contacts"].capacities, needs)
            growths.append((needs, caps))
            log.info("jam: buffers grown to %s", caps)
            s, a, ell = layout.unpack(st.q / ref["scale"])
            L_now = ref["cell_ref"] * jnp.exp(ell)
            now = ref["state"].replace(x=L_now * jnp.mod(s, 1.0),
                                       orientation=orientation(ref["ori_ref"], a, d))
            v = st.v
            st, ref = start(now, L_now, base, caps=caps)
            st = st._replace(v=v)  # (same scaled units: the reference is the current state)
            continue
        _, _, ell_now = layout.unpack(st.q / ref["scale"])
        _check_cell(float(ref["cell_ref"] * jnp.exp(ell_now)), r_max, skin, n, d,
                    f"step {steps}")
        if progress is not None:
            progress({"steps": steps, "residual": res.tolist(), "rebuilds": rebuilds,
                      "cell": float(ref["cell_ref"])})
        if res[0] < setup.force_tol and (res[1] < setup.force_tol or not setup.rotations) \
                and res[2] < setup.pressure_tol:
            converged = True
            break
    return _finish(prep, st, ref, res, steps, rebuilds, converged, t0)


def _prepare(templates, counts, setup: JamSetup, key, init, capacities) -> dict:
    """What a minimisation starts from (`jam`, `jam_batch`): the state (random start or
    ``init``), the cell, the solver's shape-dependent reference ``base``, the buffers, the
    compiled solver."""
    d = templates.dim
    if init is None:
        if key is None:
            raise ValueError("jam needs a key (random start) or init (a Jammed to start from)")
        x, ori, template, L = random_start(templates, counts, setup, key)
        state = dem.init_state(x, templates, orientation=ori, template=template)
    else:
        state, L = init.state, float(init.cell)
        if tuple(np.asarray(counts).tolist()) != tuple(init.counts):
            raise ValueError(f"init was jammed with counts {list(init.counts)}, not {list(counts)}")
        if init.state.dim != d:
            raise ValueError(f"init is {init.state.dim}-D but the templates are {d}-D")
    counts = tuple(int(c) for c in np.asarray(counts).tolist())
    n = state.n_grains
    dtype = state.x.dtype
    r_mean = float(np.mean(np.asarray(templates.radius)[np.asarray(state.template)]))
    skin = setup.skin if setup.skin is not None else 0.2 * r_mean
    params = make_params(setup, d)
    layout = Layout(n, d)
    fire = _fire_params(setup, templates, r_mean, d)
    r_max = float(np.max(np.asarray(templates.culling_radius)))
    _check_cell(L, r_max, skin, n, d, "the start")
    solver = _solver(layout, dataclasses.replace(fire, dt_max=1.0, dt_start=1.0, dt_min=0.0),
                     (setup.force_tol, setup.pressure_tol), setup.rotations)
    cand = all_pairs(n)
    state = state.replace(x=jnp.asarray(np.mod(np.asarray(state.x) / L, 1.0) * L, dtype))
    Lj = jnp.asarray(L, dtype)
    if capacities is None:
        capacities = init.contacts.capacities if init is not None else None
    caps = (capacities if capacities is not None
            else first_capacities(state, Lj, templates, params, cand, skin))
    base = {"templates": templates, "params": params, "cand": cand,
            "radius": jnp.asarray(templates.culling_radius)[state.template],
            "r_mean": jnp.asarray(r_mean, dtype), "pressure": jnp.asarray(setup.pressure, dtype),
            "f_scale": jnp.asarray(_force_scale(setup, r_mean, d), dtype),
            "free": layout.free(setup.rotations, dtype), "dt": _fire_arrays(fire, dtype),
            "skin": jnp.asarray(skin, dtype), "r_max": jnp.asarray(r_max, dtype)}
    return {"state": state, "L": Lj, "base": base, "caps": caps, "layout": layout, "n": n,
            "d": d, "r_max": r_max, "skin": skin, "dtype": dtype, "params": params,
            "cand": cand, "counts": counts, "templates": templates, "setup": setup,
            "solver": solver}


def _finish(prep, st, ref, res, steps, rebuilds, converged, t0) -> Jammed:
    """The `Jammed` of a minimisation's last FIRE state and reference."""
    layout, d, dtype, setup = prep["layout"], prep["d"], prep["dtype"], prep["setup"]
    templates, params, cand, skin = prep["templates"], prep["params"], prep["cand"], prep["skin"]
    s, a, ell = layout.unpack(st.q / ref["scale"])
    L = float(ref["cell_ref"] * jnp.exp(ell))
    state = ref["state"].replace(x=jnp.asarray(L * np.mod(np.asarray(s), 1.0), dtype),
                                 orientation=orientation(ref["ori_ref"], a, d))
    # the final contact list, at the final state
    caps = ref["contacts"].capacities
    contacts, image = _cell_contacts(state, jnp.asarray(L, dtype), templates, params, cand,
                                     caps, jnp.asarray(skin, dtype))
    if bool(contacts.overflow):
        caps = grown(caps, contacts.needs.to_host())
        contacts, image = _cell_contacts(state, jnp.asarray(L, dtype), templates, params, cand,
                                         caps, jnp.asarray(skin, dtype))
    residual = {"force": float(res[0]), "torque": float(res[1]) if setup.rotations else 0.0,
                "pressure": float(res[2])}
    if not converged:
        log.warning("jam: not converged in %d steps (residuals %s)", steps, residual)
    return Jammed(state=state, cell=L, templates=templates, params=params, setup=setup,
                  contacts=contacts, image=image, steps=steps, converged=converged,
                  residual=residual, wall_time_s=time.perf_counter() - t0,
                  counts=prep["counts"], rebuilds=rebuilds)


def reference_aux(jammed: Jammed, templates=None) -> dict:
    """The enthalpy's ``aux`` at the jammed state (reference = the state itself: q = (s, 0, 0)),
    with ``templates`` in place of the jammed ones when given (a changed shape)."""
    st = jammed.state
    d = jammed.dim
    dtype = st.x.dtype
    return {"state": st, "templates": jammed.templates if templates is None else templates,
            "params": jammed.params, "contacts": jammed.contacts, "image": jammed.image,
            "cell_ref": jnp.asarray(jammed.cell, dtype), "ori_ref": st.orientation,
            "pressure": jnp.asarray(jammed.setup.pressure, dtype)}


def reference_q(jammed: Jammed):
    """The flat degrees of freedom of the jammed state in its own reference: (s, 0, 0)."""
    n, d = jammed.n_grains, jammed.dim
    dtype = jammed.state.x.dtype
    return Layout(n, d).pack(jammed.state.x / jammed.cell,
                             jnp.zeros((n,) if d == 2 else (n, 3), dtype), jnp.zeros((), dtype))


__all__ = ["JamSetup", "Jammed", "Layout", "enthalpy_terms", "jam", "make_params", "random_start",
           "reference_aux", "reference_q", "rotvec_quat"]

