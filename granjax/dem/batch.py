"""Many independent simulations in one compiled program (SPEC X6): `run_batch`.

B members — each its own grains, templates, initial state, walls and material — run as one
`jax.vmap` of the run's chunk (`granjax.dem.run.chunk_steps`), compiled once for the batch:

* **Padding.** Members are padded to common sizes: templates to the batch's largest grid,
  node count, cover and template count (`batching.pad_templates`; no number changes), grains
  to the largest N with inactive grains (`batching.pad_state`: frozen, they touch nothing),
  contact buffers to the largest member's (`Capacities`, the elementwise maximum). Walls
  must be equal in number (their values may differ), as must the static options of
  `Params` (law, interpolation, period).
* **One broad phase per member, one cell box for all.** Each member keeps its own
  `BroadPhase` (built on the host), all with the same cutoff (the batch's largest culling
  radius) and cell box (the union of the members'), their jax-md lists at the batch's
  largest sizes, so the lists stack and the chunk rebuilds them in place for every member.
* **Branches stay branches.** The chunk's list rebuilds and the narrow phase's node-list
  rebuilds are `batching.cond`: taken for the whole batch when any member needs them, kept
  by the members that do.
* **Per member**: rest detection (`Rest`, as `run`), step limits, NaN and runaway reports
  naming the member and the grain, host rebuilds of a stale list. A member that finished
  (at rest, or its steps done) is *masked*: it takes no step, but under `vmap` its lanes
  still cost the work of a step while any member runs — until half the batch has finished,
  when the batch is cut to the members still running (``compact``; one compile per cut, at
  most log2 B of them).
* **Overflow** of any member's buffer grows that member's buffers (loudly, as `run`); the
  batch adopts the new maxima and redoes the chunk for every member from its start, so no
  contact is ever dropped.
* **Sharding.** ``devices`` (default: every local device): the batch axis is split over a
  one-axis `jax.sharding.Mesh` (``NamedSharding(mesh, P("batch"))``); B is padded to a
  multiple of the device count with copies of member 0 that never step. The same code runs
  on one CPU, several GPUs or a TPU.

Results equal B separate `run` calls to float round-off, not bit for bit: a member's
buffers are larger than its own run's (padding slots add exact zeros, but XLA fuses and
orders the sums of a batched program differently). `tests/dem/test_batch.py` states the
measured agreement.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np
import jax
import jax.numpy as jnp

from granjax.dem import batching
from granjax.dem import walls as walls_mod
from granjax.dem.broad import BroadPhase
from granjax.dem.contacts import Capacities, Contacts
from granjax.dem.contacts import BUFFERS
from granjax.dem.guards import (Checks, Guard, RunawayError, _runaway_message, check_inputs,
                                check_overlaps)
from granjax.dem.run import Rest, RunInfo, RunStatus, bound_compile_cache, chunk_steps
from granjax.dem.state import Params, State

BATCH_AXIS = "batch"


def _member_chunk(s, c, t, p, limit, rebuild, guard, *, n):
    with batching.batch_axis(BATCH_AXIS):
        return chunk_steps(s, c, t, p, limit, rebuild, guard, n=n)


@functools.partial(jax.jit, static_argnames=("n",))
def run_chunk_batch(states, contacts, templates, params, limits, rebuild, guard, *, n: int):
    """`chunk_steps` over a leading batch axis of every argument (one compiled program per
    batch size, capacities, chunk length and dtype)."""
    f = functools.partial(_member_chunk, n=n)
    return jax.vmap(f, axis_name=BATCH_AXIS)(states, contacts, templates, params, limits,
                                             rebuild, guard)


@dataclasses.dataclass
class BatchInfo:
    """What happened in a `run_batch` call: one `RunInfo` per member and the batch's totals."""

    members: list
    """[B] `RunInfo` of each member (steps, status, ke / unbalanced histories, rebuilds,
    forces at rest, unpadded)."""
    chunks: int = 0
    redone_chunks: int = 0
    capacities: Capacities = dataclasses.field(default_factory=Capacities)
    """the batch's common buffer sizes at the end."""
    n_grains: list = dataclasses.field(default_factory=list)
    """[B] each member's grain count (the batch is padded to their maximum)."""
    padded_grains: int = 0
    devices: int = 1
    """devices the batch axis was split over."""
    compactions: list = dataclasses.field(default_factory=list)
    """the batch sizes the batch was cut to when half its members had finished (`compact`)."""
    bytes_per_member: int = 0
    """device memory of a member's arrays (state, contacts, templates, params, neighbour
    list) at the end, bytes (the program's temporaries come on top)."""
    wall_time_s: float = 0.0

    @property
    def statuses(self) -> list:
        return [m.status for m in self.members]


def _as_list(value, b: int, name: str) -> list:
    if isinstance(value, (list, tuple)):
        if len(value) != b:
            raise ValueError(f"run_batch: {len(value)} {name} for {b} states")
        return list(value)
    return [value] * b


def max_capacities(caps) -> Capacities:
    """The elementwise maximum of `Capacities` (None and 0 alike: 0)."""
    return Capacities(**{k: max(int(getattr(c, k) or 0) for c in caps) for k in BUFFERS})


def _domain(state: State, params: Params):
    """The box a member's grains live in: its walls' enclosed domain where they bound an axis,
    the extent of its active grains elsewhere."""
    x = np.asarray(state.x)[np.asarray(state.active)]
    lo, hi = x.min(0), x.max(0)
    if params.walls.n_walls:
        w_lo, w_hi = walls_mod.enclosed_domain(params.walls)
        lo = np.where(np.isfinite(w_lo), np.fmin(w_lo, lo), lo)
        hi = np.where(np.isfinite(w_hi), np.fmax(w_hi, hi), hi)
    return lo, hi


class BatchBroadPhase:
    """One `BroadPhase` per member, kept stackable: equal cutoff, cell box, jax-md list sizes
    and buffer capacities (`harmonize`)."""

    def __init__(self, templates: list, *, skin: float, domain, capacities=None,
                 node_skin: float | None = None, compact: bool = True, verbose: bool = False):
        r_cut = max(float(np.max(np.asarray(t.culling_radius))) for t in templates)
        self.members = [BroadPhase(t, skin=skin, capacities=capacities, domain=domain,
                                   cutoff_radius=r_cut, node_skin=node_skin, verbose=verbose)
                        for t in templates]
        self.cutoff = self.members[0].cutoff
        self.reallocations = []

    @property
    def capacities(self) -> Capacities:
        return max_capacities([bp.capacities for bp in self.members])

    def build(self, b: int, state, params, old=None) -> Contacts:
        return self.members[b].build(state, params, old=old, defer_lists=True)

    def harmonize(self, states, params, contacts: list) -> list:
        """Bring every member to the batch's largest buffers and one jax-md list signature;
        returns the contact lists (rebuilt where a member's capacities changed)."""
        while True:
            caps = self.capacities
            changed = False
            for b, bp in enumerate(self.members):
                if bp.capacities != caps or contacts[b].capacities != contacts[0].capacities:
                    if bp.capacities != caps:
                        self.reallocations.append((b, bp.capacities, caps))
                    bp.capacities = caps
                    contacts[b] = self.build(b, states[b], params[b], old=contacts[b])
                    changed = True
            if not changed:
                break
        sigs = [bp.list_signature() for bp in self.members]
        if any(s != sigs[0] for s in sigs):
            boxes = [(np.asarray(bp._lo), np.asarray(bp._lo + bp._box)) for bp in self.members]
            lo = np.min([a for a, _ in boxes], 0)
            hi = np.max([z for _, z in boxes], 0)
            if any(not (np.array_equal(a, lo) and np.array_equal(z, hi)) for a, z in boxes):
                for b, bp in enumerate(self.members):  # one cell box: the union
                    bp.domain = (lo + bp.cutoff, hi - bp.cutoff)
                    bp.allocate(np.asarray(states[b].x))
            sizes = np.max([bp.list_sizes() for bp in self.members], 0)
            for b, bp in enumerate(self.members):
                if bp.list_sizes() != tuple(sizes) or bp.list_signature() != \
                        self.members[0].list_signature():
                    bp.resize_list(np.asarray(states[b].x), *sizes)
        return contacts

    def device_carry(self):
        return batching.stack([bp.device_carry() for bp in self.members], "neighbour lists")


def _unpad_forces(forces, n: int):
    pairs = jnp.where(forces.pairs >= n, n, forces.pairs)
    cut = lambda a: a[:n]
    return forces.replace(pairs=pairs, wall_force=cut(forces.wall_force),
                          wall_normal=cut(forces.wall_normal), wall_point=cut(forces.wall_point),
                          wall_overlap=cut(forces.wall_overlap),
                          wall_touching=cut(forces.wall_touching),
                          grain_normal=cut(forces.grain_normal))


def _unpad_state(state: State, n: int) -> State:
    cut = lambda a: a[:n]
    return state.replace(x=cut(state.x), orientation=cut(state.orientation), v=cut(state.v),
                         w=cut(state.w), template=cut(state.template), active=cut(state.active),
                         fixed=cut(state.fixed), f_ext=cut(state.f_ext), force=cut(state.force),
                         torque=cut(state.torque))


def _shard(tree, sharding):
    return tree if sharding is None else jax.device_put(tree, sharding)


def run_batch(states, templates, params, *, n_steps: int | None = None,
              rest: Rest | None = Rest(), max_steps: int = 10**6, chunk: int = 500,
              skin: float | None = None, capacities: Capacities | None = None,
              checks: Checks = Checks(), devices=None, domain=None, progress=None,
              node_skin: float | None = None, compact: bool = True, verbose: bool = False):
    """Run B independent simulations as one batch; returns ([B] states, BatchInfo).

    Args:
      states: [B] `State` (grain counts may differ).
      templates: [B] `GrainTemplates`, or one shared by every member.
      params: [B] `Params`, or one shared (equal static options and wall counts).
      n_steps, rest, max_steps, chunk, checks: as `run`, per member (a member stops at its
        own rest); ``rest`` may be a list, one `Rest` per member.
      skin: verlet skin, m (default 0.2 × the batch's mean bounding radius).
      capacities: initial buffer sizes for every member (None: sized from the first builds).
      devices: devices to split the batch axis over (default: every local device; one
        device: no sharding).
      domain: (lo, hi) a box holding every member's grains (default: the union of the
        members' walls' enclosed domains and grain extents); the common cell box.
      progress: called after each chunk with a dict (chunk, steps [B], done members).
      compact: when half the batch's slots or more hold finished members, continue with the
        others alone (a smaller batch: one more compile; the numbers agree to round-off, XLA
        compiling another batch size its own way). False: finished members stay in the
        batch, masked, to the end.
      node_skin: the node lists' extra culling margin, m (default: each member's
        `BroadPhase` rule, as its own `run`). A node list that any member needs rebuilt is
        rebuilt for all (the vmap's lanes); a 4× larger margin did not make a 3D batch
        cheaper (benchmarks.md, "Batched packings").

    Returns the states unpadded (each member's own N) in input order; each member's
    `RunInfo.forces` holds the contact forces of its last step at the returned positions
    (at rest or not; unpadded likewise).
    """
    t0 = time.perf_counter()
    bound_compile_cache()
    states = list(states)
    B = len(states)
    if B == 0:
        raise ValueError("run_batch needs at least one state")
    tpl = _as_list(templates, B, "templates")
    prm = _as_list(params, B, "params")
    rests = _as_list(rest, B, "rest criteria")
    if rest is not None and any(r is None for r in rests):
        raise ValueError("run_batch: rest criteria for every member or for none")
    rest = rests[0]
    dims = {s.dim for s in states}
    if len(dims) != 1:
        raise ValueError(f"run_batch: members of mixed dimension {sorted(dims)}")
    for b in range(B):
        try:
            check_inputs(states[b], tpl[b], prm[b], checks)
        except ValueError as e:
            raise ValueError(f"batch member {b}: {e}") from None
    statics = {(p.law, p.hertz_exponent, p.smooth, p.smooth_eps, p.period, p.origin,
                p.walls.n_walls) for p in prm}
    if len(statics) != 1:
        raise ValueError("run_batch: the members' static options differ (law, hertz_exponent, "
                         f"smooth, smooth_eps, period, origin, wall count): {sorted(statics, key=str)}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    limit = max_steps if n_steps is None else int(n_steps)
    if limit < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    devices = list(jax.local_devices() if devices is None else devices)
    n_dev = len(devices)
    n_own = [s.n_grains for s in states]
    n_max = max(n_own)
    # padding of the batch axis to a multiple of the devices: copies of member 0, never stepped
    n_total = -(-B // n_dev) * n_dev
    tpl = batching.pad_templates(tpl)
    r_all = np.concatenate([np.asarray(t.radius)[np.asarray(s.template)]
                            for t, s in zip(tpl, states)])
    if skin is None:
        skin = 0.2 * float(np.mean(r_all))
    if domain is None:
        boxes = [_domain(s, p) for s, p in zip(states, prm)]
        domain = (np.min([a for a, _ in boxes], 0), np.max([z for _, z in boxes], 0))
    lo, hi = (np.asarray(domain[0], float), np.asarray(domain[1], float))
    states = [batching.pad_state(s, n_max, lo, hi) for s in states]
    states += [states[0]] * (n_total - B)
    tpl += [tpl[0]] * (n_total - B)
    prm += [prm[0]] * (n_total - B)
    bbp = BatchBroadPhase(tpl, skin=skin, domain=(lo, hi), capacities=capacities,
                          node_skin=node_skin, verbose=verbose)
    contacts = [bbp.build(b, states[b], prm[b]) for b in range(n_total)]
    contacts = bbp.harmonize(states, prm, contacts)

    sharding = None
    if n_dev > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        sharding = NamedSharding(Mesh(np.asarray(devices), (BATCH_AXIS,)),
                                 PartitionSpec(BATCH_AXIS))
    put = functools.partial(_shard, sharding=sharding)
    T = put(batching.stack(tpl, "templates"))
    P = put(batching.stack(prm, "params"))
    S = put(batching.stack(states, "states"))
    C = put(batching.stack(contacts, "contact lists"))
    P_eval = P.replace(dt=jnp.zeros_like(P.dt))
    dtype = states[0].x.dtype

    def rebuild_first(S_host):
        nonlocal C
        cs = [bbp.build(b, S_host[b], prm[b], old=batching.member(C, b))
              for b in range(n_total)]
        C = put(batching.stack(bbp.harmonize(S_host, prm, cs), "contact lists"))

    def grow(out_contacts) -> bool:
        needs = jax.device_get(out_contacts.needs)
        grew = False
        for b in range(len(bbp.members)):
            need = {k: int(np.asarray(getattr(needs, k))[b]) for k in BUFFERS}
            grew |= bbp.members[b].grow(need)
        return grew

    guard0 = put(batching.stack([Guard.off(s, depth=checks.overlap) for s in states], "guards"))
    while True:  # the forces at the start: one step of dt = 0 (as `run`)
        first = run_chunk_batch(S, C, T, P_eval, put(jnp.ones(n_total, jnp.int32)),
                                put(bbp.device_carry()), guard0, n=chunk)
        if not grow(first.contacts):
            break
        rebuild_first(states)
    S = S.replace(force=first.state.force, torque=first.state.torque)
    host_first = jax.device_get((first.forces, first.depth, first.ke))
    m_all = [np.asarray(t.mass)[np.asarray(s.template)] for t, s in zip(tpl, states)]
    g_all = [float(np.linalg.norm(np.asarray(p.gravity))) for p in prm]
    r_mean = [float(np.mean(np.asarray(t.radius)[np.asarray(s.template)[:n]]))
              for t, s, n in zip(tpl, states, n_own + [n_own[0]] * (n_total - B))]
    guards, ke_thr = [], []
    for b in range(n_total):
        fb = batching.member(host_first[0], b)
        if checks.overlap and b < B:
            try:
                check_overlaps(batching.member(S, b), fb, tpl[b], checks.overlap_tol,
                               host_first[1][b])
            except ValueError as e:
                raise ValueError(f"batch member {b}: {e}") from None
        act = np.asarray(states[b].active)
        scale = 1e-4 * m_all[b][act].sum() * g_all[b] * r_mean[b]
        guards.append(Guard(
            max_move=jnp.asarray(np.inf if checks.max_move is None else checks.max_move, dtype),
            growth=jnp.asarray(np.inf if checks.max_energy_growth is None
                               else checks.max_energy_growth, dtype),
            floor=jnp.asarray(scale, dtype),
            k0=jnp.asarray(host_first[2][b, 0] + fb.elastic_energy, dtype),
            x0=states[b].x, depth=jnp.zeros((), bool)))
        t_rest = None if rest is None else rests[min(b, B - 1)].ke_threshold
        if rest is not None and t_rest is None:
            t_rest = 1e-4 * m_all[b][act].sum() * max(g_all[b], 1e-12) * r_mean[b]
        ke_thr.append(t_rest)
    G = put(batching.stack(guards, "guards"))
    status0 = RunStatus.STEPS_DONE if rest is None else RunStatus.NOT_AT_REST
    infos = [RunInfo(status=status0) for _ in range(B)]
    steps = np.zeros(B, np.int64)
    consecutive = np.zeros(B, np.int64)
    finished = np.zeros(B, bool)
    # slot b of the batch holds member who[b] (-1: a copy that pads B to the devices), whose
    # data are those of member src[b]
    who = list(range(B)) + [-1] * (n_total - B)
    src = list(range(B)) + [0] * (n_total - B)
    final = [None] * B
    binfo = BatchInfo(members=infos, n_grains=n_own, padded_grains=n_max, devices=n_dev)
    take = lambda tree, idx: jax.tree_util.tree_map(lambda a: a[np.asarray(idx)], tree)

    def rebuild_all(S_host):
        nonlocal C
        cs = [bbp.build(b, S_host[b], prm[src[b]], old=batching.member(C, b))
              for b in range(len(who))]
        C = put(batching.stack(bbp.harmonize(S_host, [prm[k] for k in src], cs),
                               "contact lists"))

    while not finished.all():
        live = [b for b, m in enumerate(who) if m >= 0 and not finished[m]]
        if compact and len(live) <= len(who) // 2 and len(who) > n_dev:
            # half the slots or more hold finished members: keep the others (one compile of
            # the smaller batch instead of masked lanes until the end)
            for b, m in enumerate(who):
                if m >= 0 and finished[m] and final[m] is None:
                    final[m] = batching.member(S, b)
            keep = live + [live[0]] * (-(-len(live) // n_dev) * n_dev - len(live))
            S, C, T, P, G = (put(take(tree, keep)) for tree in (S, C, T, P, G))
            bbp.members = [bbp.members[b] for b in keep]
            src = [src[b] for b in keep]
            who = [who[b] for b in live] + [-1] * (len(keep) - len(live))
            binfo.compactions.append(len(keep))
        lim = np.array([0 if m < 0 or finished[m] else min(chunk, limit - steps[m])
                        for m in who], np.int32)
        out = run_chunk_batch(S, C, T, P, put(jnp.asarray(lim)), put(bbp.device_carry()), G,
                              n=chunk)
        binfo.chunks += 1
        if grow(out.contacts):
            rebuild_all([batching.member(S, b) for b in range(len(who))])
            binfo.redone_chunks += 1
            continue
        host = jax.device_get({"done": out.done, "ke": out.ke, "unb": out.unbalanced,
                               "rebuilt": out.rebuilt, "stale": out.contacts.stale,
                               "rw": out.runaway._asdict(), "x": out.state.x, "v": out.state.v,
                               "w": out.state.w, "q": out.state.orientation})
        for b, m in enumerate(who):
            if m < 0:
                continue
            bad = ~(np.isfinite(host["x"][b]).all(-1) & np.isfinite(host["v"][b]).all(-1)
                    & np.isfinite(host["w"][b].reshape(n_max, -1)).all(-1)
                    & np.isfinite(host["q"][b].reshape(n_max, -1)).all(-1))
            if bad.any():
                raise FloatingPointError(
                    f"NaN/Inf in batch member {m}, grain {int(np.flatnonzero(bad)[0])}, after "
                    f"step {int(steps[m] + host['done'][b])}")
            rw = {k: v[b] for k, v in host["rw"].items()}
            if rw["tripped"]:
                sb = batching.member(out.state, b)
                raise RunawayError(f"batch member {m}: " + _runaway_message(
                    rw, int(steps[m] + host["done"][b]), tpl[m], prm[m], sb, checks),
                    state=sb, step=int(steps[m] + host["done"][b]), grain=int(rw["grain"]),
                    details={k: np.asarray(v).item() for k, v in rw.items()})
        S, C = out.state, out.contacts
        nbrs = out.nbrs
        for b in range(len(who)):
            bbp.members[b].accept(batching.member(nbrs, b))
        for b, m in enumerate(who):
            if m < 0 or finished[m]:
                continue
            info, done = infos[m], int(host["done"][b])
            info.max_move = max(info.max_move, float(host["rw"]["max_move"][b]))
            info.max_energy_ratio = max(info.max_energy_ratio, float(host["rw"]["max_ratio"][b]))
            steps[m] += done
            info.steps = int(steps[m])
            info.rebuilds += int(host["rebuilt"][b])
            ke = host["ke"][b]
            info.ke_history.extend(ke[:done].tolist())
            ke_now = float(ke[-1])
            if rest is not None:
                unb = None
                if ke_now < ke_thr[m] and done > 0:
                    unb = float(host["unb"][b])
                    if unb < rests[m].unbalanced_threshold:
                        consecutive[m] += 1
                        if consecutive[m] >= rests[m].checks:
                            info.status = RunStatus.AT_REST
                    else:
                        consecutive[m] = 0
                else:
                    consecutive[m] = 0
                info.unbalanced_history.append(float("nan") if unb is None else unb)
            if info.status is RunStatus.AT_REST or steps[m] >= limit:
                finished[m] = True
                info.forces = _unpad_forces(batching.member(out.forces, b), n_own[m])
        stale = [b for b, m in enumerate(who) if m >= 0 and host["stale"][b] and not finished[m]]
        if stale:  # rebuilds the chunk could not do (a buffer must grow, a grain left the box)
            S_host = [batching.member(S, b) for b in range(len(who))]
            cs = [batching.member(C, b) for b in range(len(who))]
            for b in stale:
                cs[b] = bbp.build(b, S_host[b], prm[src[b]], old=cs[b])
                infos[who[b]].rebuilds += 1
            C = put(batching.stack(bbp.harmonize(S_host, [prm[k] for k in src], cs),
                                   "contact lists"))
        if progress is not None:
            progress({"chunk": binfo.chunks, "steps": steps.tolist(),
                      "done_members": int(finished.sum()), "members": B})
    for b, m in enumerate(who):
        if m >= 0 and final[m] is None:
            final[m] = batching.member(S, b)
    out_states = [_unpad_state(final[m], n_own[m]) for m in range(B)]
    binfo.capacities = bbp.capacities
    leaves = jax.tree_util.tree_leaves((S, C, T, P, bbp.device_carry()))
    binfo.bytes_per_member = int(sum(a.nbytes for a in leaves) // len(who))
    binfo.wall_time_s = time.perf_counter() - t0
    for info in infos:
        info.capacities = binfo.capacities
        info.wall_time_s = binfo.wall_time_s
    return out_states, binfo
