"""Culling: which nodes of which grain pairs (and grain–wall pairs) the contact laws evaluate.

The narrow phase's node list (`NodeList`) is built in three stages, two of cheap arithmetic
in the query grain's body frame and one level-set stage:

1. *blocks*: the nodes of a template form blocks of ``NODE_BLOCK`` consecutive nodes
   (`node_blocks`). A block's bounding sphere must reach the host's bounding sphere and one
   of its cover spheres; survivors are compacted (`compact_rows`) into the ``blocks``
   capacity.
2. *nodes* of the surviving blocks: inside the host's bounding sphere and a cover sphere;
   compacted into the ``cover`` capacity. A node that passes this test is in a block that
   passes the block test (triangle inequality), so the survivors and their order are those
   of a node-by-node test.
3. *level set*: Φ_host at each of those nodes (one linear lookup per node, at the build
   only); the nodes with Φ < margin + L·skin (`granjax.dem.lookup.lookup_lipschitz`) are
   compacted into the ``nodes`` capacity, which every step then looks up.

The wall phase culls the same blocks: (grain, wall, block) triples whose block centre is
within the block radius + margin + skin/2 of the wall (walls' signed distances are
1-Lipschitz) are compacted into the ``walls`` capacity, and their nodes within margin +
skin/2 of the wall into a `WallList`.

Both lists are reused while no body point has moved by more than skin/2 since the build
(`node_list_stale`, `wall_list_stale`).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import numpy as np
import jax
import jax.numpy as jnp

from granjax.dem import walls as walls_mod
from granjax.dem.contacts import NodeList, WallList
from granjax.dem.integrate import rotation_matrix
from granjax.dem.lookup import coefficient_table, phi_lookup_linear, use_coefficient_table
from granjax.dem.periodic import pair_shift
from granjax.shape.templates import NODE_BLOCK

SOFT_MARGIN = 40.0  # softplus(−40) ≈ 4e-18: culling beyond Φ > 40 ε drops nothing that matters


def frames(state):
    """[N, d, d] rotation matrices (body → world) of the grains."""
    return jax.vmap(rotation_matrix)(state.orientation)


def sq_dist(a, b):
    """|a − b|² over the last (coordinate) axis, summed component by component: an elementwise
    loop for XLA on the CPU, where a reduction over a trailing axis of 2 or 3 is not vectorised."""
    out = 0.0
    for k in range(a.shape[-1]):
        diff = a[..., k] - b[..., k]
        out = out + diff * diff
    return out


def rotate(r, v, transpose: bool = False):
    """R v (or Rᵀ v) for stacked R [..., d, d] and v [..., d], component by component."""
    d = v.shape[-1]
    el = (lambda a, b: r[..., b, a]) if transpose else (lambda a, b: r[..., a, b])
    return jnp.stack([sum(el(a, b) * v[..., b] for b in range(d)) for a in range(d)], -1)


def node_blocks(templates):
    """Nodes in blocks of B = NODE_BLOCK[d] consecutive nodes: ([T, K, B, d], mask [T, K, B],
    block centre [T, K, d], block radius [T, K]) with the bounding sphere of each block's real
    nodes (centre of their box, farthest node; a block without real nodes gets radius −1).
    Geometry for the culling only (no gradient flows through it)."""
    nodes = jax.lax.stop_gradient(templates.nodes)
    t, m, d = nodes.shape
    b = NODE_BLOCK[d]
    k = -(-m // b)
    nb = jnp.pad(nodes, ((0, 0), (0, k * b - m), (0, 0))).reshape(t, k, b, d)
    mb = jnp.pad(templates.node_mask, ((0, 0), (0, k * b - m))).reshape(t, k, b)
    big = jnp.asarray(jnp.finfo(nodes.dtype).max, nodes.dtype)
    lo = jnp.min(jnp.where(mb[..., None], nb, big), 2)
    hi = jnp.max(jnp.where(mb[..., None], nb, -big), 2)
    has = jnp.any(mb, 2)
    centre = jnp.where(has[..., None], 0.5 * (lo + hi), 0.0)
    r2 = jnp.max(jnp.where(mb, jnp.sum((nb - centre[:, :, None]) ** 2, -1), 0.0), 2)
    rho = jnp.where(has, jnp.sqrt(r2) * (1 + 1e-6), -1.0)  # (1e-6: round-off of the square root)
    return nb, mb, centre, rho


class PairFrames(NamedTuple):
    """Per pair and direction ([P, 2]: direction 0 queries i's nodes in j, 1 j's in i) what
    the culling needs, in the query grain's body frame (`pair_frames`)."""

    query: jnp.ndarray
    """[P, 2] query grain."""
    host: jnp.ndarray
    """[P, 2] host grain (whose level set the query's nodes are tested in)."""
    t_host: jnp.ndarray
    """[P, 2] host template."""
    t_query: jnp.ndarray
    """[P, 2] query template."""
    valid: jnp.ndarray
    """[P] a listed pair of active grains."""
    dvec: jnp.ndarray
    """[P, 2, d] host centroid R_qᵀ(x_h − x_q)."""
    reach: jnp.ndarray
    """[P, 2] host culling radius + margin."""
    cover: Any
    """(centres [P, 2, S, d], radii + margin [P, 2, S]) of the host's cover spheres, or None."""


def pair_frames(state, pairs, templates, rot, margin, shift=None) -> PairFrames:
    """Per pair and direction (query q, host h; [P, 2] each) what the culling needs, in the
    query's body frame: the host centroid d = R_qᵀ(x_h − x_q) (periodic: j at x_j + s), the
    host's reach r_h + margin, and (if the templates carry a `solid_cover`) the host's cover
    sphere centres R_qᵀ(x_h + R_h c − x_q) [P, 2, S, d] and radii + margin [P, 2, S]."""
    n = state.n_grains
    i, j = pairs[:, 0], pairs[:, 1]
    valid = i < n
    ic, jc = jnp.minimum(i, n - 1), jnp.minimum(j, n - 1)
    valid = valid & state.active[ic] & state.active[jc]
    q = jnp.stack([ic, jc], 1)  # [P, 2] query grain
    hgr = jnp.stack([jc, ic], 1)  # host grain
    tq, th = state.template[q], state.template[hgr]
    rel = state.x[hgr] - state.x[q]  # [P, 2, d]
    if shift is not None:  # periodic: the image of j nearest i
        rel = rel + jnp.stack([shift, -shift], 1)
    rel = jax.lax.stop_gradient(rel)
    fq = jax.lax.stop_gradient(rot[q])
    dvec = jnp.einsum("pkba,pkb->pka", fq, rel)  # [P, 2, d]
    reach = jax.lax.stop_gradient(templates.culling_radius[th]) + margin
    cover = None
    if templates.cover_center is not None:
        fh = jax.lax.stop_gradient(rot[hgr])
        cc = templates.cover_center[th]  # [P, 2, S, d] host body frame
        a = jnp.einsum("pkba,pkbc->pkac", fq, fh)  # R_qᵀ R_h
        cq = dvec[:, :, None, :] + jnp.einsum("pkac,pksc->pksa", a, cc)
        cover = (cq, templates.cover_radius[th] + margin)
    return PairFrames(query=q, host=hgr, t_host=th, t_query=tq, valid=valid, dvec=dvec,
                      reach=reach, cover=cover)


def slave_direction(state, pairs, templates):
    """[P] int32 pair direction of the master–slave rule's slave (YADE 2023.02a's
    `Ig2_LevelSet_LevelSet_ScGeom`): 0 (i's nodes in Φ_j; pairs are i < j) unless i's
    template has the larger volume, then 1 (j's nodes in Φ_i): the smaller grain's nodes
    are tested, the lower index on a tie."""
    n = state.n_grains
    vol = jax.lax.stop_gradient(templates.volume)[state.template]
    i = jnp.minimum(pairs[:, 0], n - 1)
    j = jnp.minimum(pairs[:, 1], n - 1)
    return (vol[i] > vol[j]).astype(jnp.int32)


def cull_blocks(state, pairs, templates, rot, margin, shift=None, one_sided: bool = False):
    """(block mask [P, 2, K], `PairFrames`): the bounding sphere of a block of the query's
    nodes reaches the host (its bounding sphere and its cover). ``one_sided``: the slave
    direction only (`slave_direction`)."""
    pf = pair_frames(state, pairs, templates, rot, margin, shift)
    dvec, reach, cover = pf.dvec, pf.reach, pf.cover
    _, _, centre, rho = node_blocks(templates)
    cen, r = centre[pf.t_query], rho[pf.t_query]  # [P, 2, K, d], [P, 2, K]
    lim = reach[..., None] + r  # [P, 2, K]
    mask = sq_dist(cen, dvec[:, :, None, :]) < lim * lim
    if cover is not None:
        cq, cr = cover
        rr = cr[:, :, None, :] + r[..., None]  # [P, 2, K, S]
        d2 = sq_dist(cen[:, :, :, None, :], cq[:, :, None, :, :])
        mask = mask & jnp.any((d2 < rr * rr) & (rr > 0), -1)
    mask = mask & (r >= 0) & pf.valid[:, None, None]
    if one_sided:
        side = jnp.arange(2, dtype=jnp.int32)[None, :] == slave_direction(state, pairs,
                                                                          templates)[:, None]
        mask = mask & side[:, :, None]
    return mask, pf


def _node_test(p, nmask, dvec, reach, cover):
    """Node mask for query-frame nodes p [R, B, d] of rows with dvec [R, d], reach [R] and
    cover ([R, S, d], [R, S]) (or None): inside the host's bounding sphere and its cover."""
    ok = sq_dist(p, dvec[:, None, :]) < (reach * reach)[:, None]
    if cover is not None:
        cq, cr = cover
        d2 = sq_dist(p[:, :, None, :], cq[:, None, :, :])  # [R, B, S]
        ok = ok & jnp.any(d2 < (cr * cr)[:, None, :], -1)
    return ok & nmask


def count_culled(state, pairs, templates, smooth_margin: float = 0.0, period=None,
                 one_sided: bool = False, shift=None):
    """(blocks, nodes) that survive the narrow phase's culling (sizes its two buffers).
    ``shift`` [P, d]: the pairs' image shifts where the cell is not ``period`` (see
    `granjax.dem.narrow.narrow_phase`)."""
    if shift is None and period is not None:
        shift = pair_shift(state.x, pairs, period)
    bmask, pf = cull_blocks(state, pairs, templates, frames(state), smooth_margin, shift,
                            one_sided)
    tq, dvec, reach, cover = pf.t_query, pf.dvec, pf.reach, pf.cover
    nb, mb, _, _ = node_blocks(templates)
    p, _, k = bmask.shape
    b = nb.shape[2]
    rows = lambda a: jnp.repeat(a.reshape((p * 2,) + a.shape[2:]), k, axis=0)
    cov = None if cover is None else (rows(cover[0]), rows(cover[1]))
    pts = nb[tq].reshape(p * 2 * k, b, -1)
    nm = _node_test(pts, mb[tq].reshape(p * 2 * k, b), rows(dvec), rows(reach), cov)
    nm = nm & bmask.reshape(-1)[:, None]
    return jnp.sum(bmask).astype(jnp.int32), jnp.sum(nm).astype(jnp.int32)


def compact_rows(flags, size: int):
    """Row-major positions of the True entries of ``flags`` [R, B] in ``size`` slots:
    (row [size], column [size], good [size]) — the order of ``jnp.nonzero`` on the flattened
    flags, found in two levels: a slot's row from the rows' running counts (its rows'
    starts scattered, then a running max), its column from the row's own running count.
    Only R entries are scattered instead of R·B, which is faster on the CPU at the narrow
    phase's sizes (benchmarks/bench_narrow.py)."""
    r, b = flags.shape
    cnt = jnp.sum(flags, 1, dtype=jnp.int32)
    incl = jnp.cumsum(cnt)
    start = incl - cnt
    tgt = jnp.where(cnt > 0, start, size)  # empty rows (and rows past the buffer) drop out
    owner = jnp.zeros(size, jnp.int32).at[tgt].set(jnp.arange(r, dtype=jnp.int32), mode="drop",
                                                   unique_indices=True)
    owner = jax.lax.cummax(owner)
    s = jnp.arange(size, dtype=jnp.int32)
    good = s < incl[-1]
    rank = s - start[owner]
    pre = jnp.cumsum(flags.astype(jnp.int32), 1)[owner]  # [size, B]
    col = jnp.sum(pre <= rank[:, None], 1, dtype=jnp.int32)
    return owner, jnp.minimum(col, b - 1), good


def listed_points(state, pairs, templates, rot, slot, node, shift=None):
    """For listed nodes (pair direction ``slot``, template ``node``): the query grain's
    template node p and its world-frame arm r = R_q p, the host-frame point
    y = R_hᵀ(x_q + r − x_h) (periodic: j at x_j + s), and the per-slot grain indices."""
    n = state.n_grains
    pair = slot // 2
    direction = slot % 2
    pi = jnp.minimum(pairs[:, 0], n - 1)
    pj = jnp.minimum(pairs[:, 1], n - 1)
    qh = jnp.stack([pi, pj], 1).reshape(-1)  # query grain of each pair direction
    hq = jnp.stack([pj, pi], 1).reshape(-1)  # host grain
    host = hq[slot]
    query = qh[slot]
    tq_s = None if templates.n_templates == 1 else state.template[qh][slot]
    th_s = None if templates.n_templates == 1 else state.template[hq][slot]
    p_s = templates.nodes[0][node] if tq_s is None else templates.nodes[tq_s, node]
    xq = state.x[query]
    x_h = state.x[host]
    if shift is not None:
        xq = xq + jnp.where((direction == 1)[:, None], shift[pair], 0.0)
        x_h = x_h + jnp.where((direction == 0)[:, None], shift[pair], 0.0)
    r_s = rotate(rot[query], p_s)  # the node about its grain's centre, world frame
    y_s = rotate(rot[host], xq + r_s - x_h, transpose=True)
    return dict(pair=pair, direction=direction, host=host, query=query, tq=tq_s, th=th_s,
                r=r_s, y=y_s)


class CulledNodes(NamedTuple):
    """The survivors of the three culling stages (`build_node_list`)."""

    slot: jnp.ndarray
    """[C] int32 pair direction 2p + a of each kept node."""
    node: jnp.ndarray
    """[C] int32 node index in the query grain's template."""
    good: jnp.ndarray
    """[C] bool: a kept node (False: padding)."""
    n_blocks: jnp.ndarray
    """[] int32 blocks that passed stage 1."""
    n_cover: jnp.ndarray
    """[] int32 nodes that passed stage 2."""
    count: jnp.ndarray
    """[] int32 nodes kept by stage 3."""


def build_node_list(state, pairs, templates, margin, shift, block_capacity: int,
                    cover_capacity: int, node_capacity: int, phi_cut=None,
                    one_sided: bool = False):
    """The narrow phase's culling: the `CulledNodes` that may touch their host within
    ``margin`` (see `granjax.dem.narrow.narrow_phase`); ``shift`` [P, d] or
    None. ``phi_cut``: also drop the nodes whose host Φ (linear lookup) is ≥ phi_cut.
    ``one_sided``: only the slave direction of each pair (`slave_direction`)."""
    rot = frames(state)
    bmask, pf = cull_blocks(state, pairs, templates, rot, margin, shift, one_sided)
    tq, dvec, reach, cover = pf.t_query, pf.dvec, pf.reach, pf.cover
    nb, mb, _, _ = node_blocks(templates)
    p, _, kb = bmask.shape
    bsz = nb.shape[2]
    m = templates.max_nodes
    d = state.dim
    # stage 1: compact the blocks that can reach their host
    n_blocks = jnp.sum(bmask).astype(jnp.int32)
    brow, bk, bgood = compact_rows(bmask.reshape(p * 2, kb), block_capacity)
    tq_b = tq.reshape(-1)[brow]
    cov_b = None if cover is None else (cover[0].reshape((p * 2,) + cover[0].shape[2:])[brow],
                                        cover[1].reshape(p * 2, -1)[brow])
    nmask = _node_test(nb[tq_b, bk], mb[tq_b, bk] & bgood[:, None], dvec.reshape(-1, d)[brow],
                       reach.reshape(-1)[brow], cov_b)  # [bcap, B]
    # stage 2: compact the nodes inside the host's bounding sphere and cover
    n_cover = jnp.sum(nmask).astype(jnp.int32)
    bslot, col, good = compact_rows(nmask, cover_capacity)
    slot = brow[bslot]  # index into [P * 2]
    node = jnp.minimum(bk[bslot] * bsz + col, m - 1)
    if phi_cut is None:
        keep = good
    else:  # stage 3: the host's level set at the node (one lookup per node, at the build)
        pts = listed_points(jax.lax.stop_gradient(state), pairs, templates,
                            jax.lax.stop_gradient(rot), slot, node,
                            None if shift is None else jax.lax.stop_gradient(shift))
        table = (coefficient_table(templates)
                 if use_coefficient_table(templates, cover_capacity) else None)
        phi_s, _ = phi_lookup_linear(templates, pts["th"], pts["y"], table)
        keep = good & (jax.lax.stop_gradient(phi_s) < phi_cut)
    # stage 3 (or the identity): compact the nodes kept into the list
    count = jnp.sum(keep).astype(jnp.int32)
    row, _, good = compact_rows(keep[:, None], node_capacity)
    return CulledNodes(slot=slot[row], node=node[row], good=good, n_blocks=n_blocks,
                       n_cover=n_cover, count=count)


def rotation_chord(q, q_ref):
    """2 sin(θ/2) of the rotation θ from q_ref to q (2D angles or 3D unit quaternions): the
    largest displacement of a body point at unit distance from the centre."""
    if q.ndim == 1:
        return 2.0 * jnp.abs(jnp.sin(0.5 * (q - q_ref)))
    c = jnp.abs(jnp.sum(q * q_ref, -1))
    return 2.0 * jnp.sqrt(jnp.maximum(1.0 - c * c, 0.0))


def node_list_stale(state, nodes: NodeList, templates):
    """[] bool: ``nodes`` cannot be trusted at ``state`` (see `NodeList`)."""
    x = jax.lax.stop_gradient(state.x)
    q = jax.lax.stop_gradient(state.orientation)
    r = templates.culling_radius[state.template]
    moved = (jnp.sqrt(sq_dist(x, nodes.x_ref))
             + rotation_chord(q, nodes.q_ref) * r)
    moved = jnp.max(jnp.where(state.active, moved, 0.0))
    return ~nodes.valid | jnp.any(state.active != nodes.active_ref) | (moved > 0.5 * nodes.skin)


def fresh_node_list(state, pairs, templates, margin, shift, skin, block_capacity: int,
                    cover_capacity: int, node_capacity: int, lip=None,
                    one_sided: bool = False) -> NodeList:
    """A `NodeList` built at ``state`` with culling margin ``margin`` + ``skin`` (and, with
    a Lipschitz bound ``lip`` > 0, the level-set test Φ < margin + lip·skin); ``one_sided``:
    the slave direction of each pair only (``law="master_slave"``)."""
    skin = jnp.asarray(skin, state.x.dtype)
    lip = jnp.zeros((), state.x.dtype) if lip is None else jnp.asarray(lip, state.x.dtype)
    # lip ≤ 0: no level-set test (an infinite cut); the comparison keeps the cut finite
    # wherever it is used, so no inf·0
    cut = jnp.where(lip > 0, margin + lip * skin, jnp.inf)
    c = build_node_list(state, pairs, templates, margin + skin, shift, block_capacity,
                        cover_capacity, node_capacity, phi_cut=cut, one_sided=one_sided)
    return NodeList(slot=c.slot, node=c.node, good=c.good, x_ref=jax.lax.stop_gradient(state.x),
                    q_ref=jax.lax.stop_gradient(state.orientation), active_ref=state.active,
                    valid=jnp.ones((), bool), count=c.count, n_blocks=c.n_blocks, skin=skin,
                    n_cover=c.n_cover, lip=lip, one_sided=one_sided)


def wall_reach(state, templates, walls, margin):
    """[N, W, K] bool: block k of grain i can reach wall w (its bounding sphere's centre is
    closer than its radius + margin to the wall surface, or behind it).

    Every wall's signed distance is 1-Lipschitz (planes, cylinders, and frustums, whose
    distance is measured along the generator's normal), so a node within ρ_k of the block
    centre c_k has s ≥ s(c_k) − ρ_k: blocks that fail the test hold no node within the
    margin of the wall.
    """
    _, _, centre, rho = node_blocks(templates)
    rot = jax.lax.stop_gradient(frames(state))
    x = jax.lax.stop_gradient(state.x)
    cen = x[:, None, :] + rotate(rot[:, None], centre[state.template])  # [N, K, d]
    s, _ = jax.vmap(lambda wall: jax.vmap(jax.vmap(lambda p: walls_mod.signed_distance(wall, p)))(
        cen))(walls)  # [W, N, K]
    r = rho[state.template]  # [N, K]
    ok = (s < (r + margin)[None]) & (r >= 0)[None] & state.active[None, :, None]
    return jnp.transpose(ok, (1, 0, 2))


def count_wall_candidates(state, templates, walls, margin):
    """Number of (grain, wall, node block) triples within reach (sizes the wall-phase buffer)."""
    if walls.n_walls == 0:
        return jnp.zeros((), jnp.int32)
    return jnp.sum(wall_reach(state, templates, walls, margin)).astype(jnp.int32)


def fresh_wall_list(state, templates, walls, margin, skin, capacity: int,
                    node_capacity: int) -> WallList:
    """A `WallList` built at ``state`` with culling margin ``margin`` + ``skin``/2: the
    (grain, wall, node block) triples within reach compacted into ``capacity`` slots, and
    their nodes within the margin of their wall into ``node_capacity`` slots."""
    skin = jnp.asarray(skin, state.x.dtype)
    n, d = state.x.shape
    nw = walls.n_walls
    within = wall_reach(state, templates, walls, margin + 0.5 * skin)  # [N, W, K]
    kb = within.shape[2]
    n_triples = jnp.sum(within).astype(jnp.int32)
    cap = max(min(int(capacity), n * nw * kb), 1)
    trow, bk, tgood = compact_rows(within.reshape(n * nw, kb), cap)  # trow = g·W + w
    nb, mb, _, _ = node_blocks(templates)
    gi = trow // nw
    tg = state.template[gi]
    rot = jax.lax.stop_gradient(frames(state))
    x = jax.lax.stop_gradient(state.x)
    xw = x[gi][:, None, :] + rotate(rot[gi][:, None], nb[tg, bk])  # [cap, B, d]
    wall_k = jax.tree_util.tree_map(lambda a: a[trow % nw], walls)
    s, _ = jax.vmap(lambda wall, pts: jax.vmap(lambda p: walls_mod.signed_distance(wall, p))(pts)
                    )(wall_k, xw)  # [cap, B]
    keep = mb[tg, bk] & tgood[:, None] & (jax.lax.stop_gradient(s) < margin + 0.5 * skin)
    count = jnp.sum(keep).astype(jnp.int32)
    slot, col, good = compact_rows(keep, node_capacity)
    bsz = nb.shape[2]
    node = jnp.minimum(bk[slot] * bsz + col, templates.max_nodes - 1)
    row = jnp.where(good, trow[slot], n * nw)
    return WallList(row=row, node=node, good=good, x_ref=x,
                    q_ref=jax.lax.stop_gradient(state.orientation), active_ref=state.active,
                    walls_ref=walls, valid=jnp.ones((), bool), count=count,
                    n_triples=n_triples, skin=skin)


def wall_list_stale(state, wl: WallList, templates, walls):
    """[] bool: ``wl`` cannot be trusted at ``state`` with ``walls`` (see `WallList`)."""
    changed = jnp.zeros((), bool)
    for a, b in zip(jax.tree_util.tree_leaves(walls), jax.tree_util.tree_leaves(wl.walls_ref)):
        changed = changed | jnp.any(a != b)
    return node_list_stale(state, wl, templates) | changed


#: `unbuilt`'s list shapes by abstract signature: tracing a builder for them costs a trace
#: per list and `dem.run` call, for the same shapes.
UNBUILT_SHAPES: dict = {}


def _abstract_key(fresh, args, kw):
    """What the shapes of ``fresh(*args, **kw)`` depend on: the pytree structure (static
    fields included), each leaf's type, shape and dtype, the keywords other than the
    scalars ``skin`` and ``lip`` (their values set no shape; their types are kept), and
    whether 64-bit types are on."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    sig = tuple((type(v), np.shape(v), str(getattr(v, "dtype", "")), getattr(v, "weak_type", None))
                for v in leaves)
    kws = tuple(sorted((k, type(v)) if k in ("skin", "lip") else (k, v) for k, v in kw.items()))
    return fresh, treedef, sig, kws, bool(jax.config.jax_enable_x64)


def unbuilt(fresh, *args, **kw):
    """The list ``fresh(*args, **kw)`` would build (`fresh_node_list`, `fresh_wall_list`;
    ``skin`` and, for the node list, ``lip`` given by keyword), unbuilt: its leaves' shapes
    and dtypes (`jax.eval_shape`: traced, not compiled, once per abstract signature) filled
    with zeros, so ``valid`` is False and the needs 0, with the skin and the Lipschitz
    bound that the in-program rebuild reads. Its pytree type equals a built list's, so a
    program compiled for one serves the other."""
    key = _abstract_key(fresh, args, kw)
    shapes = UNBUILT_SHAPES.get(key)
    if shapes is None:
        shapes = jax.eval_shape(functools.partial(fresh, **kw), *args)
        if len(UNBUILT_SHAPES) >= 64:  # bounded: a long study sees many buffer sizes
            UNBUILT_SHAPES.clear()
        UNBUILT_SHAPES[key] = shapes
    out = jax.tree_util.tree_map(lambda sd: jnp.asarray(np.zeros(sd.shape, sd.dtype)), shapes)
    out = out.replace(skin=jnp.asarray(np.asarray(kw["skin"], shapes.skin.dtype)))
    if "lip" in kw:
        lip = 0.0 if kw["lip"] is None else kw["lip"]
        out = out.replace(lip=jnp.asarray(np.asarray(lip, shapes.lip.dtype)))
    return out


def cut(a, k: int):
    """The first k entries of a device array, cut on the host: an eager slice would compile
    one small program per shape, and each compiled program holds ~1,000 memory maps on the
    CPU (a long test session reached the kernel's limit)."""
    return jnp.asarray(np.asarray(a)[:k])
