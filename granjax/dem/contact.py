"""Contact detection: broad phase (jax-md neighbour list) and narrow phase (nodes in Φ).

Broad phase (SPEC D1). jax-md's ``partition.neighbor_list`` (OrderedSparse,
cell list, free space) over the grain centroids with cutoff 2·max bounding
radius + skin gives candidate pairs i < j; they are pruned to bounding spheres
closer than r_i + r_j + skin and compacted into a `Contacts` list of fixed
capacity P, sorted by key i·N + j. A list built from positions x_ref stays
valid while no grain moved more than skin/2 (the step sets ``stale``). Overflow
is never silent: ``n_pairs_needed`` / ``n_nodes_needed`` record the sizes that
were needed, and the driver reallocates and redoes the chunk.

Narrow phase. For every candidate pair both directions are evaluated: each
node of A is mapped into B's body frame and looked up in Φ_B, and vice versa.
Nodes that cannot touch the partner (farther from its centroid than its
bounding radius, + a softplus margin) are culled first by cheap arithmetic,
and the survivors are compacted (``jnp.nonzero(size=node_capacity)``, order
preserved) before the gather-heavy interpolation, which reads one 2^d (or 4^d
for the C¹ interpolant) block of the flattened template grids per node.
A node with Φ_B < 0 penetrates by pen = −Φ_B and pushes A along ∇Φ_B (the
exact gradient of the interpolant, so the node law is conservative: force =
−∂E/∂x with E = ½ k_n pen² w). Node law: each direction contributes ½ of the
traction × weight sum; the pair force is computed once and applied +F to i and
−F to j, each node's force acting at its own contact point (the midpoint of
the penetration), so linear and angular momentum are conserved to round-off.
Reductions are ``segment_sum`` over the sorted survivor → pair keys.

Tangential history: ``ft`` [P, d] per pair slot (spring force on i) and
``wall_ft`` [N, W, d]; carried over by matching (i, j) keys (sorted keys +
``searchsorted``) when the list is rebuilt. Extension point for bonds (D9):
``bond`` is a free pytree slot (None here) meant for per-pair bond state laid
out like ``ft``; the same key matching can carry it over.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import jax
import jax.numpy as jnp
from flax import struct

from granjax.dem import laws
from granjax.dem import walls as walls_mod
from granjax.dem.integrate import cross, rotation_matrix

SOFT_MARGIN = 40.0  # softplus(−40) ≈ 4e-18: culling beyond Φ > 40 ε drops nothing that matters


@struct.dataclass
class Contacts:
    """Candidate pairs with tangential history and overflow bookkeeping (a pytree)."""

    pairs: jnp.ndarray
    """[P, 2] int32 grain indices i < j, sorted by i·N + j; padding rows are (N, N)."""
    ft: jnp.ndarray
    """[P, d] tangential spring force on grain i, N."""
    wall_ft: jnp.ndarray
    """[N, W, d] tangential spring force of each wall on each grain, N."""
    x_ref: jnp.ndarray
    """[N, d] positions when the list was built, m."""
    skin: jnp.ndarray
    """[] verlet skin, m."""
    n_pairs_needed: jnp.ndarray
    """[] int32 pairs found at the build (> P means overflow)."""
    n_nodes_needed: jnp.ndarray
    """[] int32 largest number of culled-in nodes seen since the build (> node_capacity: overflow)."""
    stale: jnp.ndarray
    """[] bool: a grain moved more than skin/2 since the build."""
    bond: Any = None
    """extension slot for per-pair bond state (D9); None: no bonds."""
    node_capacity: int = struct.field(pytree_node=False, default=1024)
    """size of the compacted node buffer of the narrow phase."""

    @property
    def capacity(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def overflow(self):
        return (self.n_pairs_needed > self.capacity) | (self.n_nodes_needed > self.node_capacity)


@struct.dataclass
class PairGeometry:
    """Elastic (normal) part of the contact forces, per pair slot or per grain–wall pair."""

    f_el: jnp.ndarray      # [..., d] elastic normal force on i (or on the grain), N
    k_eff: jnp.ndarray     # [...] dF/dδ, N/m
    delta: jnp.ndarray     # [...] overlap (deepest penetration), m
    point: jnp.ndarray     # [..., d] contact point, m
    torque_i: jnp.ndarray  # [...] or [..., 3] torque of f_el on i about x_i, N·m
    torque_j: jnp.ndarray  # same on j (zero for walls)
    energy: jnp.ndarray    # [...] elastic energy, J
    n_nodes: jnp.ndarray   # [] culled-in nodes (grain–grain only)


# ------------------------------------------------------------------------------ lookup
def _axis_weights(t, smooth: bool):
    if smooth:
        t2, t3 = t * t, t * t * t
        return jnp.stack([0.5 * (-t3 + 2 * t2 - t), 0.5 * (3 * t3 - 5 * t2 + 2),
                          0.5 * (-3 * t3 + 4 * t2 + t), 0.5 * (t3 - t2)])
    return jnp.stack([1.0 - t, t])


def phi_value(templates, t, y, smooth: bool = False):
    """Φ of template t at body-frame point y [d]: `granjax.shape.levelset.value` semantics.

    Reads one 2^d (4^d if smooth) block of ``templates.phi`` with a single
    dynamic slice (a slice gather under vmap) instead of 2^d scalar gathers.
    Outside the valid grid Φ continues as Φ(x_c) + |y − x_c|.
    """
    phi = templates.phi
    d = y.shape[0]
    n = templates.grid_shape[t]
    h = templates.spacing[t]
    u = (y - templates.origin[t]) / h
    u_c = jnp.clip(u, 0.0, (n - 1).astype(u.dtype))
    i0 = jnp.clip(jnp.floor(u_c), 0, n - 2).astype(jnp.int32)
    frac = u_c - i0
    width = 4 if smooth else 2
    if smooth:
        start = jnp.clip(i0 - 1, 0, n - 4)
    else:
        start = i0
    t = jnp.asarray(t, jnp.int32)
    block = jax.lax.dynamic_slice(phi, (t, *[start[k] for k in range(d)]), (1,) + (width,) * d)[0]
    value = block
    for k in range(d):
        w = _axis_weights(frac[k], smooth)
        if smooth:
            # Stencil index i0 + o − 1, clamped to the valid grid (levelset.value's border rule),
            # expressed relative to the block start.
            local = jnp.clip(i0[k] + jnp.arange(4) - 1, 0, n[k] - 1) - start[k]
            w = jnp.sum(w[:, None] * (local[:, None] == jnp.arange(4)[None, :]), axis=0)
        value = jnp.tensordot(w, value, axes=([0], [0]))
    sq = jnp.sum((u - u_c) ** 2)
    ok = sq > 0
    return value + h * jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def phi_value_and_grad(templates, t, y, smooth: bool = False):
    return jax.value_and_grad(lambda p: phi_value(templates, t, p, smooth))(y)


# ------------------------------------------------------------------------------ frames
def _frames(state):
    return jax.vmap(rotation_matrix)(state.orientation)


def _template_nodes(templates, tidx):
    """(nodes [..., M, d], weight [..., M], mask [..., M]) for template indices tidx [...]."""
    if templates.n_templates == 1:
        shp = tidx.shape
        m, d = templates.nodes.shape[1:]
        return (jnp.broadcast_to(templates.nodes[0], shp + (m, d)),
                jnp.broadcast_to(templates.node_weight[0], shp + (m,)),
                jnp.broadcast_to(templates.node_mask[0], shp + (m,)))
    return templates.nodes[tidx], templates.node_weight[tidx], templates.node_mask[tidx]


# ------------------------------------------------------------------------------ broad phase
def _prune_pairs(x, active, radius, cand, skin, capacity: int):
    """Candidate (i, j) [2, C] from jax-md → sorted pair list [capacity, 2] and the count needed."""
    n = x.shape[0]
    i, j = cand[0], cand[1]
    ok = (i < n) & (j < n)
    ic, jc = jnp.minimum(i, n - 1), jnp.minimum(j, n - 1)
    lo, hi = jnp.minimum(ic, jc), jnp.maximum(ic, jc)
    dx = x[hi] - x[lo]
    reach = radius[lo] + radius[hi] + skin
    ok = ok & (lo != hi) & active[lo] & active[hi] & (jnp.sum(dx * dx, -1) < reach * reach)
    big = jnp.asarray(n, jnp.int64 if jax.config.jax_enable_x64 else jnp.int32)
    key = jnp.where(ok, lo.astype(big.dtype) * big + hi, big * big)
    key = jnp.sort(key)
    needed = jnp.sum(ok).astype(jnp.int32)
    key = key[:capacity] if key.shape[0] >= capacity else jnp.concatenate(
        [key, jnp.full((capacity - key.shape[0],), big * big, key.dtype)])
    valid = key < big * big
    pairs = jnp.stack([jnp.where(valid, key // big, n), jnp.where(valid, key % big, n)], 1)
    return pairs.astype(jnp.int32), needed


def _pair_keys(pairs, n):
    dt = jnp.int64 if jax.config.jax_enable_x64 else jnp.int32
    return pairs[:, 0].astype(dt) * n + pairs[:, 1].astype(dt)


def carry_history(new_pairs, old_pairs, old_ft, n):
    """Tangential history for ``new_pairs`` taken from ``old_pairs`` by (i, j) key (0 if new)."""
    if old_pairs.shape[0] == 0:
        return jnp.zeros((new_pairs.shape[0], old_ft.shape[-1]), old_ft.dtype)
    ok_old = _pair_keys(old_pairs, n)
    nk = _pair_keys(new_pairs, n)
    pos = jnp.clip(jnp.searchsorted(ok_old, nk), 0, ok_old.shape[0] - 1)
    hit = (ok_old[pos] == nk) & (new_pairs[:, 0] < n)
    return jnp.where(hit[:, None], old_ft[pos], 0.0)


class BroadPhase:
    """Host-side owner of the jax-md neighbour list (free space, cell list, OrderedSparse).

    ``build(state, old)`` returns fresh `Contacts` (history carried over from
    ``old``); it reallocates the jax-md list when it overflows, loudly. The
    cell-list box covers the grains (or ``domain`` = (lo, hi), e.g. the walls'
    box) plus a cutoff; grains leaving it trigger a reallocation (positions are
    wrapped by jax-md's cell hash, so nothing is missed in between).
    """

    def __init__(self, templates, *, skin: float, capacity: int | None = None,
                 node_capacity: int | None = None, domain=None, verbose: bool = True):
        from jax_md import partition, space

        if not skin > 0:
            raise ValueError(f"skin must be > 0, got {skin}")
        self.templates = templates
        self.skin = float(skin)
        self.capacity = capacity
        self.node_capacity = node_capacity
        self.verbose = verbose
        self.r_max = float(np.max(np.asarray(templates.radius)))
        self.cutoff = 2 * self.r_max + self.skin
        self._displacement, _ = space.free()
        self._partition = partition
        self._fns = None
        self._nbrs = None
        self._lo = None
        self._box = None
        self.domain = None if domain is None else (np.asarray(domain[0], float),
                                                   np.asarray(domain[1], float))
        self.reallocations = []
        self._prune = jax.jit(_prune_pairs, static_argnames=("capacity",))
        self._count_nodes = jax.jit(count_culled_nodes, static_argnames=("smooth_margin",))

    def _allocate(self, x):
        lo = x.min(0) - self.cutoff
        hi = x.max(0) + self.cutoff
        if self.domain is not None:  # a known container: allocate once for all of it
            lo = np.minimum(lo, self.domain[0] - self.cutoff)
            hi = np.maximum(hi, self.domain[1] + self.cutoff)
        box = hi - lo
        box = np.maximum(box, 3.5 * self.cutoff)
        self._lo, self._box = jnp.asarray(lo), jnp.asarray(box)
        self._fns = self._partition.neighbor_list(
            self._displacement, self._box, self.cutoff, dr_threshold=0.0,
            capacity_multiplier=1.5, format=self._partition.OrderedSparse)
        self._nbrs = self._fns.allocate(x - self._lo)
        self._update = jax.jit(self._fns.update)

    def candidates(self, x):
        xs = np.asarray(x)
        if self._fns is None or np.any(xs < np.asarray(self._lo)) or np.any(
                xs >= np.asarray(self._lo + self._box)):
            self._allocate(xs)
            return self._nbrs.idx
        nbrs = self._update(jnp.asarray(x) - self._lo, self._nbrs)
        if bool(nbrs.did_buffer_overflow):
            old = self._nbrs.idx.shape[1]
            self._allocate(xs)
            if self.verbose:
                print(f"[granjax.dem] jax-md neighbour list overflowed (capacity {old}); "
                      f"reallocated with capacity {self._nbrs.idx.shape[1]}")
            return self._nbrs.idx
        self._nbrs = nbrs
        return nbrs.idx

    def build(self, state, params, old: Contacts | None = None) -> Contacts:
        n = state.n_grains
        radius = self.templates.radius[state.template]
        cand = self.candidates(state.x)
        cap = self.capacity
        if cap is None:
            _, needed = self._prune(state.x, state.active, radius, cand, self.skin, capacity=1)
            cap = max(int(math.ceil(1.25 * int(needed))) + 2, state.dim * n if n > 1 else 1)
            self.capacity = cap
        pairs, needed = self._prune(state.x, state.active, radius, cand, self.skin, capacity=cap)
        if int(needed) > cap:
            new_cap = int(math.ceil(1.25 * int(needed))) + 8
            print(f"[granjax.dem] contact list overflow: {int(needed)} pairs needed, capacity "
                  f"{cap}; reallocating with capacity {new_cap}")
            self.reallocations.append(("pairs", cap, new_cap))
            self.capacity = cap = new_cap
            pairs, needed = self._prune(state.x, state.active, radius, cand, self.skin,
                                        capacity=cap)
        d = state.dim
        w = params.walls.n_walls
        if old is not None and old.pairs.shape[0] > 0:
            ft = carry_history(pairs, old.pairs, old.ft, n)
            wall_ft = old.wall_ft
        else:
            ft = jnp.zeros((cap, d), state.x.dtype)
            wall_ft = jnp.zeros((n, w, d), state.x.dtype)
        margin = SOFT_MARGIN * params.smooth_eps
        if self.node_capacity is None:
            cnt = int(self._count_nodes(state, pairs, self.templates, smooth_margin=margin))
            self.node_capacity = max(int(math.ceil(1.5 * cnt)) + 64, 128)
        return Contacts(pairs=pairs, ft=ft, wall_ft=wall_ft, x_ref=state.x,
                        skin=jnp.asarray(self.skin, state.x.dtype),
                        n_pairs_needed=needed.astype(jnp.int32),
                        n_nodes_needed=jnp.zeros((), jnp.int32), stale=jnp.zeros((), bool),
                        bond=None if old is None else old.bond,
                        node_capacity=int(self.node_capacity))

    def grow_nodes(self, needed: int):
        new = int(math.ceil(1.5 * needed)) + 64
        print(f"[granjax.dem] narrow-phase node buffer overflow: {needed} nodes needed, "
              f"capacity {self.node_capacity}; reallocating with capacity {new}")
        self.reallocations.append(("nodes", self.node_capacity, new))
        self.node_capacity = new


# ------------------------------------------------------------------------------ narrow phase
def _query_nodes(state, pairs, templates, frames, margin):
    """Culling mask [P, 2, M] of the nodes of both directions (cheap, in the query's body frame).

    A node p of the query grain q can only be inside the host h if it lies within the
    host's bounding radius of h's centroid: |p − d|² < (r_h + margin)² with
    d = R_qᵀ (x_h − x_q), one dot product per node; the full transforms are done
    for the survivors only (after compaction).
    """
    n = state.n_grains
    i, j = pairs[:, 0], pairs[:, 1]
    valid = i < n
    ic, jc = jnp.minimum(i, n - 1), jnp.minimum(j, n - 1)
    valid = valid & state.active[ic] & state.active[jc]
    q = jnp.stack([ic, jc], 1)  # [P, 2] query grain
    hgr = jnp.stack([jc, ic], 1)  # host grain
    tq, th = state.template[q], state.template[hgr]
    nodes, weight, nmask = _template_nodes(templates, tq)
    dvec = jnp.einsum("pkba,pkb->pka", frames[q], state.x[hgr] - state.x[q])  # [P, 2, d]
    reach = templates.radius[th] + margin
    lim = reach * reach - jnp.sum(dvec * dvec, -1)  # [P, 2]
    node_sq = jnp.sum(nodes * nodes, -1)
    mask = (node_sq - 2.0 * jnp.einsum("pkmd,pkd->pkm", nodes, dvec) < lim[..., None])
    mask = mask & nmask & valid[:, None, None]
    return q, hgr, th, tq, weight, mask


def count_culled_nodes(state, pairs, templates, smooth_margin: float = 0.0):
    """Number of nodes that survive the narrow phase's culling (sizes the node buffer)."""
    *_, mask = _query_nodes(state, pairs, templates, _frames(state), smooth_margin)
    return jnp.sum(mask)


def narrow_phase(state, contacts: Contacts, templates, params) -> PairGeometry:
    """Elastic normal contact of every candidate pair (node or point law; SPEC D1–D2)."""
    frames = _frames(state)
    margin = SOFT_MARGIN * params.smooth_eps
    q, hgr, th, tq, weight, mask = _query_nodes(state, contacts.pairs, templates, frames, margin)
    p, _, m = mask.shape
    d = state.dim
    total = p * 2 * m
    cap = contacts.node_capacity
    mflat = mask.reshape(-1)
    count = jnp.sum(mflat).astype(jnp.int32)
    sel = jnp.nonzero(mflat, size=cap, fill_value=total)[0]
    good = sel < total
    selc = jnp.minimum(sel, total - 1)
    slot = selc // m  # index into [P * 2]
    pair = slot // 2
    direction = slot % 2
    w_s = weight.reshape(total)[selc]
    host = hgr.reshape(-1)[slot]
    query = q.reshape(-1)[slot]
    node = selc % m
    if templates.n_templates == 1:
        p_s = templates.nodes[0][node]
    else:
        p_s = templates.nodes[tq.reshape(-1)[slot], node]
    x_s = state.x[query] + jnp.einsum("sab,sb->sa", frames[query], p_s)
    y_s = jnp.einsum("sba,sb->sa", frames[host], x_s - state.x[host])
    if templates.n_templates == 1:
        phi_s, g_s = jax.vmap(lambda yy: phi_value_and_grad(templates, 0, yy, params.smooth))(y_s)
    else:
        th_s = th.reshape(-1)[slot]
        phi_s, g_s = jax.vmap(lambda t, yy: phi_value_and_grad(templates, t, yy, params.smooth)
                              )(th_s, y_s)
    n_s = jnp.einsum("sab,sb->sa", frames[host], g_s)  # world ∇Φ_host, outward of the host
    pen = jnp.where(good, laws.penetration(phi_s, params.smooth_eps), 0.0)
    sign = jnp.where(direction == 0, 1.0, -1.0)[:, None]
    xi = state.x[contacts.pairs[:, 0].clip(0, state.n_grains - 1)]
    xj = state.x[contacts.pairs[:, 1].clip(0, state.n_grains - 1)]
    seg = lambda v: jax.ops.segment_sum(v, pair, num_segments=p, indices_are_sorted=True)
    if params.law == "node":
        t, dtdp, e_dens = laws.traction(pen, params.k_n, params.hertz_exponent)
        active_w = jnp.where(good, 0.5 * w_s, 0.0)
        on = (jax.nn.sigmoid(-phi_s / params.smooth_eps) if params.smooth_eps > 0
              else (pen > 0).astype(pen.dtype))
        f_q = (t * active_w)[:, None] * n_s
        k_node = dtdp * on * active_w
        energy_node = e_dens * active_w
        c_s = x_s + 0.5 * pen[:, None] * n_s
        f_i = sign * f_q
        f_el = seg(f_i)
        fabs = laws.safe_sqrt(jnp.sum(f_q * f_q, -1))
        fsum = seg(fabs)
        point = seg(fabs[:, None] * c_s) / jnp.where(fsum > 0, fsum, 1.0)[:, None]
        ti = seg(cross(c_s - xi[pair], f_i))
        tj = seg(cross(c_s - xj[pair], -f_i))
        dmax = jax.ops.segment_max(pen, slot, num_segments=2 * p, indices_are_sorted=True)
        dmax = jnp.maximum(dmax, 0.0).reshape(p, 2)
        delta = dmax.mean(1)
        k_eff = seg(k_node)
        energy = seg(energy_node)
    else:  # point law: the single deepest node of both directions, bare spring k_n δ
        dmax = jax.ops.segment_max(pen, pair, num_segments=p, indices_are_sorted=True)
        dmax = jnp.maximum(dmax, 0.0)
        is_max = good & (pen > 0) & (pen >= dmax[pair])
        idx = jnp.arange(cap)
        first = jax.ops.segment_min(jnp.where(is_max, idx, cap), pair, num_segments=p,
                                    indices_are_sorted=True)
        has = first < cap
        fc = jnp.minimum(first, cap - 1)
        nn = n_s[fc]
        nlen = laws.safe_sqrt(jnp.sum(nn * nn, -1, keepdims=True))
        nhat = nn / jnp.where(nlen > 0, nlen, 1.0)
        delta = jnp.where(has, dmax, 0.0)
        f_i = (sign[fc] * params.k_n * delta[:, None]) * nhat
        f_el = jnp.where(has[:, None], f_i, 0.0)
        point = x_s[fc] + 0.5 * delta[:, None] * nhat
        ti = cross(point - xi, f_el)
        tj = cross(point - xj, -f_el)
        k_eff = jnp.where(has, params.k_n, 0.0)
        energy = 0.5 * params.k_n * delta * delta
    return PairGeometry(f_el=f_el, k_eff=k_eff, delta=delta, point=point, torque_i=ti,
                        torque_j=tj, energy=energy, n_nodes=count)


def wall_phase(state, templates, params) -> PairGeometry:
    """Elastic normal contact of every grain with every wall, [N, W] (same traction law)."""
    wl = params.walls
    n, d = state.x.shape
    nw = wl.n_walls
    frames = _frames(state)
    nodes, weight, nmask = _template_nodes(templates, state.template)
    xw = state.x[:, None, :] + jnp.einsum("nab,nmb->nma", frames, nodes)  # [N, M, d]
    s, nrm = jax.vmap(lambda wall: jax.vmap(jax.vmap(lambda p: walls_mod.signed_distance(wall, p)))
                      (xw))(wl)  # [W, N, M], [W, N, M, d]
    s = jnp.moveaxis(s, 0, 1)
    nrm = jnp.moveaxis(nrm, 0, 1)  # [N, W, M, d]
    ok = (nmask & state.active[:, None])[:, None, :]
    pen = jnp.where(ok, laws.penetration(s, params.smooth_eps), 0.0)
    xwb = xw[:, None]
    xc = state.x[:, None, None, :]
    if params.law == "node":
        t, dtdp, e_dens = laws.traction(pen, params.k_n, params.hertz_exponent)
        wgt = jnp.where(ok, weight[:, None, :], 0.0)
        on = (jax.nn.sigmoid(-s / params.smooth_eps) if params.smooth_eps > 0
              else (pen > 0).astype(pen.dtype))
        f = (t * wgt)[..., None] * nrm
        c = xwb + 0.5 * pen[..., None] * nrm
        f_el = f.sum(2)
        fabs = laws.safe_sqrt(jnp.sum(f * f, -1))
        fsum = fabs.sum(2)
        point = (fabs[..., None] * c).sum(2) / jnp.where(fsum > 0, fsum, 1.0)[..., None]
        ti = cross(c - xc, f).sum(2)
        k_eff = (dtdp * on * wgt).sum(2)
        energy = (e_dens * wgt).sum(2)
        delta = pen.max(2)
    else:
        k = jnp.argmax(pen, axis=2)  # [N, W]
        delta = jnp.take_along_axis(pen, k[..., None], 2)[..., 0]
        nk = jnp.take_along_axis(nrm, k[..., None, None], 2)[..., 0, :]
        xk = jnp.take_along_axis(jnp.broadcast_to(xwb, nrm.shape), k[..., None, None], 2)[..., 0, :]
        f_el = params.k_n * delta[..., None] * nk
        point = xk + 0.5 * delta[..., None] * nk
        ti = cross(point - state.x[:, None, :], f_el)
        k_eff = jnp.where(delta > 0, params.k_n, 0.0)
        energy = 0.5 * params.k_n * delta * delta
    del nw
    return PairGeometry(f_el=f_el, k_eff=k_eff, delta=delta, point=point, torque_i=ti,
                        torque_j=jnp.zeros_like(ti), energy=energy,
                        n_nodes=jnp.zeros((), jnp.int32))
