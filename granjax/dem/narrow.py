"""Narrow phase and wall phase: the elastic normal contact of every listed grain pair and every
grain–wall pair (capabilities D1–D2), from the nodes of the node lists (`granjax.dem.culling`).

For every listed node of a pair direction the query grain's node is mapped into the host's
body frame and looked up in Φ_host (`granjax.dem.lookup`); a node with Φ < 0 penetrates by
pen = −Φ and is pushed along ∇Φ_host (the exact gradient of the interpolant, so the node
law is conservative: force = −∂E/∂x with E = ½ k_n pen² w). A wall node penetrates by
−s, its signed distance, and is pushed along the wall's normal.

Both phases share one node-law reducer (`node_law_sums`: each node's traction × weight
and its moments, reduced per pair by one sorted segment sum) and one point-law selector
(`deepest_nodes`: the deepest node of each pair, the first on ties).

Node law: each direction contributes ½ of the traction × weight sum; the pair force is
computed once and applied +F to i and −F to j, each node's force acting at its own
contact point (the midpoint of the penetration), so linear and angular momentum are
conserved to round-off. Point laws (``"point"``, ``"master_slave"``): the single deepest
node carries a bare linear spring k_n δ (`granjax.dem.laws`).

Periodic axes (``Params.period``): j is taken at its image nearest i, x_j + s, with the
per-pair image shift s computed once per evaluation (`granjax.dem.periodic.pair_shift`)
and returned in `PairGeometry.shift`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from granjax.dem import batching, laws
from granjax.dem import walls as walls_mod
from granjax.dem.contacts import Contacts, PairGeometry, WallList
from granjax.dem.culling import (SOFT_MARGIN, fresh_node_list, fresh_wall_list, frames,
                                 listed_points, node_list_stale, rotate, wall_list_stale)
from granjax.dem.integrate import cross
from granjax.dem.lookup import (coefficient_table, phi_lookup_linear, phi_value_and_grad,
                                use_coefficient_table)
from granjax.dem.periodic import pair_shift
from granjax.shape.templates import NODE_BLOCK

#: Node buffers from this size up evaluate the node law's lookup once (`evaluate_once`):
#: the conditional adds to every compile, and the recomputation it saves grows with the
#: buffer (benchmarks/bench_narrow.py).
EVALUATE_ONCE_MIN_NODES = 2048


class NodeSums(NamedTuple):
    """Per-segment sums of the node law's columns (`node_law_sums`), [S, ...] each."""

    force: jnp.ndarray
    """[S, d] Σ f (the force on the query grain or on grain i)."""
    fabs: jnp.ndarray
    """[S] Σ |f|."""
    fabs_arm: jnp.ndarray
    """[S, d] Σ |f| arm: the |f|-weighted contact point relative to the arms' origin."""
    torque: jnp.ndarray
    """[S, 1] (2D) or [S, 3] Σ arm × f."""
    stiffness: jnp.ndarray
    """[S] Σ dt/dpen × weight over touching nodes, N/m."""
    energy: jnp.ndarray
    """[S] elastic energy Σ E(pen) × weight, J."""


def node_law_sums(pen, level, normal, arm0, weight, params, segment, sign=None) -> NodeSums:
    """The node law of every node (traction t = k_n pen^α × ``weight``, along ``normal``,
    acting at arm0 + ½ pen n), reduced per segment: ``segment(columns [C, K]) -> [S, K]``
    is one sorted segment sum, so XLA makes one pass over the nodes for every column.

    ``level``: Φ (or the wall's signed distance) of each node, for the smoothed contact
    indicator; ``normal``, ``arm0``: d columns [C] each; ``sign`` [C] or None: a factor on
    the force (the narrow phase's ±1 of the pair direction)."""
    d = len(normal)
    t, dtdp, e_dens = laws.traction(pen, params.k_n, params.hertz_exponent)
    on = (jax.nn.sigmoid(-level / params.smooth_eps) if params.smooth_eps > 0
          else (pen > 0).astype(pen.dtype))
    tw = t * weight
    sw = tw if sign is None else sign * tw
    f = [sw * normal[a] for a in range(d)]
    fabs = tw * laws.safe_sqrt(sum(c * c for c in normal))
    arm = [arm0[a] + 0.5 * pen * normal[a] for a in range(d)]
    if d == 2:
        axf = [arm[0] * f[1] - arm[1] * f[0]]
    else:
        axf = [arm[(a + 1) % 3] * f[(a + 2) % 3] - arm[(a + 2) % 3] * f[(a + 1) % 3]
               for a in range(3)]
    cols = segment(jnp.stack(f + [fabs] + [fabs * a for a in arm] + axf
                             + [dtdp * on * weight, e_dens * weight], 1))
    return NodeSums(force=cols[..., :d], fabs=cols[..., d], fabs_arm=cols[..., d + 1:2 * d + 1],
                    torque=cols[..., 2 * d + 1:-2], stiffness=cols[..., -2],
                    energy=cols[..., -1])


def deepest_nodes(pen, good, seg, num_segments: int):
    """The point laws' node of each segment: (δ [S], has [S], index [S] of the deepest
    penetrating listed node, the first one on ties; δ = 0 and has False where none)."""
    cap = pen.shape[0]
    dmax = jax.ops.segment_max(pen, seg, num_segments=num_segments, indices_are_sorted=True)
    dmax = jnp.maximum(dmax, 0.0)
    is_max = good & (pen > 0) & (pen >= dmax[seg])
    idx = jnp.arange(cap)
    first = jax.ops.segment_min(jnp.where(is_max, idx, cap), seg, num_segments=num_segments,
                                indices_are_sorted=True)
    has = first < cap
    return jnp.where(has, dmax, 0.0), has, jnp.minimum(first, cap - 1)


def evaluate_once(pred, fn, *args):
    """fn(*args), evaluated into buffers once: a conditional on ``pred`` (true at run time;
    the other branch gives zeros). XLA on the CPU removes `optimization_barrier` before
    fusion and fuses cheap elementwise producers into each of their consumers, recomputing
    them there; a conditional's branches are not fused into its users. It is
    `granjax.dem.batching.cond`, so it stays a conditional under `run_batch`'s `vmap`
    (a plain `lax.cond` with a batched ``pred`` would become a select)."""
    shapes = jax.eval_shape(fn, *args)
    return batching.cond(pred, fn, lambda *a: jax.tree.map(
        lambda sd: jnp.zeros(sd.shape, sd.dtype), shapes), *args)


def _node_list(state, contacts: Contacts, templates, params, margin, pshift, one_sided):
    """The node list to evaluate: ``contacts.nodes`` rebuilt inside a `lax.cond` when it is
    stale; culled now where there is none, or one of another size or rule."""
    cap = contacts.capacities.nodes
    ccap = contacts.capacities.cover
    bcap = contacts.capacities.blocks
    nl = contacts.nodes
    if nl is None or nl.slot.shape[0] != cap or nl.one_sided != one_sided:
        skin = 0.0 if nl is None else nl.skin
        lip = (0.0 if params.smooth else 1.0) if nl is None else nl.lip
        return fresh_node_list(state, contacts.pairs, templates, margin, pshift, skin, bcap,
                               ccap, cap, lip, one_sided)
    return batching.cond(
        node_list_stale(state, nl, templates),
        lambda old: fresh_node_list(state, contacts.pairs, templates, margin, pshift, old.skin,
                                    bcap, ccap, cap, old.lip, one_sided),
        lambda old: old, nl)


def narrow_phase(state, contacts: Contacts, templates, params, shift=None) -> PairGeometry:
    """Elastic normal contact of every candidate pair (node or point law; capabilities D1–D2).

    The nodes evaluated are those of ``contacts.nodes`` (a `NodeList` culled with an extra
    margin, its skin, and reused while no grain has moved far; rebuilt here when it is
    stale, `granjax.dem.culling.node_list_stale`; returned in ``nodes``). With
    ``contacts.nodes`` None the culling runs at every evaluation. Listed nodes beyond the
    contact margin add exact zeros, so the forces do not depend on the list's skin.
    ``law="master_slave"`` culls in only each pair's slave direction
    (`granjax.dem.culling.slave_direction`); a list culled for the other rule is culled
    afresh.

    ``shift`` [P, d]: the image shift of every pair (j acts from x_j + shift), given by a
    caller whose periodic cell is not the static ``params.period`` (e.g. a cell whose size
    is a degree of freedom, `granjax.design`); None: `pair_shift` of ``params.period``.
    """
    rot = frames(state)
    margin = SOFT_MARGIN * params.smooth_eps
    if shift is None:
        periodic = params.period is not None
        shift = pair_shift(state.x, contacts.pairs, params.period)  # zeros if not periodic
    else:
        periodic = True
    pshift = shift if periodic else None
    p = contacts.pairs.shape[0]
    d = state.dim
    cap = contacts.capacities.nodes
    one_sided = params.law == "master_slave"
    nl = _node_list(state, contacts, templates, params, margin, pshift, one_sided)
    slot, node, good = nl.slot, nl.node, nl.good
    pts = listed_points(state, contacts.pairs, templates, rot, slot, node, pshift)
    pair, direction, host, query = pts["pair"], pts["direction"], pts["host"], pts["query"]
    th_s, r_s, y_s = pts["th"], pts["r"], pts["y"]
    w_s = (templates.node_weight[0][node] if templates.n_templates == 1
           else templates.node_weight[pts["tq"], node])

    def query_centre(rows):  # x of the query grain of node rows (j at its image x_j + s)
        xq = state.x[query[rows]]
        if periodic:
            xq = xq + jnp.where((direction[rows] == 1)[:, None], shift[pair[rows]], 0.0)
        return xq

    def lookup(y):  # (Φ_host, host-frame ∇Φ_host as d columns [S]) at host-frame points y
        if not params.smooth:
            table = (coefficient_table(templates)
                     if use_coefficient_table(templates, cap) else None)
            return phi_lookup_linear(templates, th_s, y, table, columns=True)
        if templates.n_templates == 1:
            ph, gs = jax.vmap(lambda yy: phi_value_and_grad(templates, 0, yy, True))(y)
        else:
            ph, gs = jax.vmap(lambda t, yy: phi_value_and_grad(templates, t, yy, True)
                              )(th_s, y)
        return ph, tuple(gs[:, b] for b in range(d))

    def to_world(g, rows=slice(None)):  # host-frame columns at node rows → world [R, d]
        f_h = rot[host[rows]]
        return [sum(f_h[:, a, b] * g[b] for b in range(d)) for a in range(d)]

    # Materialise the host-frame points: otherwise XLA fuses the gathers and transforms
    # that make them into each of the 2^d corner gathers of the lookup (slower on the CPU).
    y_s = jax.lax.optimization_barrier(y_s)
    if params.law == "node":
        # The node law reads Φ and the normal in every column of its segment sum: fused
        # there, XLA on the CPU recomputes the interpolation in each column. Evaluated
        # once into buffers instead where the buffer is large enough to repay the
        # conditional's compile time.
        def world_lookup(y):
            ph, g = lookup(y)
            return ph, tuple(to_world(g))

        if cap >= EVALUATE_ONCE_MIN_NODES:
            # packed into one [d + 1, S] buffer: one fusion computes Φ and the d normal
            # columns together (as d + 1 arrays, XLA on the CPU gives each its own fusion,
            # every one redoing the interpolation)
            def packed_lookup(y):
                ph, g = world_lookup(y)
                return jnp.stack((ph,) + g)

            packed = evaluate_once(nl.count >= 0, packed_lookup, y_s)
            phi_s, n_c = packed[0], tuple(packed[1:])
        else:
            phi_s, n_c = world_lookup(y_s)
    else:  # the point law needs the normal at one node per pair only (`to_world` there)
        phi_s, g_c = jax.lax.optimization_barrier(lookup(y_s))
    pen = jnp.where(good, laws.penetration(phi_s, params.smooth_eps), 0.0)
    xi = state.x[contacts.pairs[:, 0].clip(0, state.n_grains - 1)]
    xj = state.x[contacts.pairs[:, 1].clip(0, state.n_grains - 1)]
    if periodic:
        xj = xj + shift  # the image of j nearest i
    if params.law == "node":
        # One segment sum of every per-node column, per pair direction. Arms about the
        # query grain's centre (a grain size: no cancellation in float32); with
        # r = x_j − x_i and per direction a = 0 (query i), 1 (query j):
        # τ_i = Σ_a A_a + r × F_1, τ_j = −Σ_a A_a + r × F_0, A_a = Σ arm × f_i, F_a = Σ f_i.
        sums = node_law_sums(
            pen, phi_s, n_c, [r_s[:, a] for a in range(d)], jnp.where(good, 0.5 * w_s, 0.0),
            params, lambda cols: jax.ops.segment_sum(cols, slot, num_segments=2 * p,
                                                     indices_are_sorted=True).reshape(p, 2, -1),
            sign=jnp.where(direction == 0, 1.0, -1.0))
        f_dir, fs_dir, b_dir = sums.force, sums.fabs, sums.fabs_arm
        a_sum = sums.torque.sum(1)
        a_sum = a_sum[:, 0] if d == 2 else a_sum
        r = xj - xi
        f_el = f_dir.sum(1)
        ti = a_sum + cross(r, f_dir[:, 1])
        tj = cross(r, f_dir[:, 0]) - a_sum
        fsum = fs_dir.sum(1)
        point = jnp.where((fsum > 0)[:, None], xi + (b_dir.sum(1) + fs_dir[:, 1:] * r)
                          / jnp.where(fsum > 0, fsum, 1.0)[:, None], 0.0)
        k_eff, energy = sums.stiffness.sum(1), sums.energy.sum(1)
        dmax = jax.ops.segment_max(pen, slot, num_segments=2 * p, indices_are_sorted=True)
        dmax = jnp.maximum(dmax, 0.0).reshape(p, 2)
        delta = dmax.mean(1)
    else:  # point laws: the single deepest node, bare spring k_n δ
        # (master_slave: the list holds the slave's nodes only, `NodeList.one_sided`)
        delta, has, fc = deepest_nodes(pen, good, pair, p)
        if one_sided:
            # YADE's normal: the slave's own outward ∇Φ at its deepest node p, to world; the
            # force on the slave is −k_n δ n̂ at C = x_node − δ/2 n̂ (on i: ∓ for slave i / j)
            tq = pts["tq"]
            p_fc = (templates.nodes[0][node[fc]] if tq is None
                    else templates.nodes[tq[fc], node[fc]])
            if params.smooth:
                gq = jax.vmap(lambda t, yy: phi_value_and_grad(templates, t, yy, True)[1])(
                    jnp.zeros_like(fc) if tq is None else tq[fc], p_fc)
            else:
                gq = jnp.stack(phi_lookup_linear(templates, None if tq is None else tq[fc],
                                                 p_fc, columns=True)[1], -1)
            nn = rotate(rot[query[fc]], gq)
        else:
            nn = jnp.stack(to_world([c[fc] for c in g_c], fc), -1)
        nlen = laws.safe_sqrt(jnp.sum(nn * nn, -1, keepdims=True))
        nhat = nn / jnp.where(nlen > 0, nlen, 1.0)
        sign = jnp.where(direction[fc] == 0, 1.0, -1.0)[:, None]  # (query i: +1)
        # the host's normal points into the query grain, the slave's own normal out of it
        if one_sided:
            sign = -sign
        f_el = jnp.where(has[:, None], sign * params.k_n * delta[:, None] * nhat, 0.0)
        point = jnp.where(has[:, None], query_centre(fc) + r_s[fc]
                          + (-0.5 if one_sided else 0.5) * delta[:, None] * nhat, 0.0)
        ti = cross(point - xi, f_el)
        tj = cross(point - xj, -f_el)
        k_eff = jnp.where(has, params.k_n, 0.0)
        energy = 0.5 * params.k_n * delta * delta
    return PairGeometry(f_el=f_el, k_eff=k_eff, delta=delta, point=point, torque_i=ti,
                        torque_j=tj, energy=energy, shift=shift, nodes=nl)


def wall_phase(state, templates, params, capacity: int, node_capacity: int | None = None,
               wall_list: WallList | None = None) -> PairGeometry:
    """Elastic normal contact of every grain with every wall, [N, W] (same laws).

    The nodes evaluated are those of a `WallList` (``wall_list``, rebuilt here inside a
    `lax.cond` when it is stale; None: culled afresh with no skin): the node blocks that
    can reach a wall compacted into ``capacity`` (grain, wall, block) triples, and their
    nodes within the skin of their wall into ``node_capacity`` slots. Results are reduced
    per (grain, wall) by sorted segment sums (zeros for pairs out of reach); ``nodes``
    holds the list used, whose ``n_triples`` / ``count`` are the needs of its build.
    """
    wl = params.walls
    n, d = state.x.shape
    nw = wl.n_walls
    margin = SOFT_MARGIN * params.smooth_eps
    if node_capacity is None:
        node_capacity = capacity * NODE_BLOCK[d]
    cap = max(int(node_capacity), 1)
    lst = wall_list
    if lst is None or lst.row.shape[0] != cap:
        skin = 0.0 if lst is None else lst.skin
        lst = fresh_wall_list(state, templates, wl, margin, skin, capacity, cap)
    else:
        lst = batching.cond(wall_list_stale(state, lst, templates, wl),
                           lambda old: fresh_wall_list(state, templates, wl, margin, old.skin,
                                                       capacity, cap),
                           lambda old: old, lst)
    row, node, good = lst.row, lst.node, lst.good
    rowc = jnp.minimum(row, n * nw - 1)
    gi = rowc // nw
    wi = rowc % nw
    tg = state.template[gi]
    p_s = templates.nodes[0][node] if templates.n_templates == 1 else templates.nodes[tg, node]
    weight = (templates.node_weight[0][node] if templates.n_templates == 1
              else templates.node_weight[tg, node])
    rw = rotate(frames(state)[gi], p_s)  # [C, d] about the grain's centre
    xw = state.x[gi] + rw
    wall_k = jax.tree_util.tree_map(lambda a: a[wi], wl)
    s, nrm = jax.vmap(walls_mod.signed_distance)(wall_k, xw)  # [C], [C, d]
    pen = jnp.where(good, laws.penetration(s, params.smooth_eps), 0.0)
    npair = n * nw
    xgw = jnp.repeat(state.x, nw, axis=0)  # the grain of each (grain, wall) row
    if params.law == "node":
        sums = node_law_sums(
            pen, s, [nrm[:, a] for a in range(d)], [rw[:, a] for a in range(d)],
            jnp.where(good, weight, 0.0), params,
            lambda cols: jax.ops.segment_sum(cols, row, num_segments=npair + 1,
                                             indices_are_sorted=True)[:npair])
        f_el, fsum = sums.force, sums.fabs
        point = jnp.where((fsum > 0)[:, None], xgw + sums.fabs_arm
                          / jnp.where(fsum > 0, fsum, 1.0)[:, None], 0.0)
        ti = sums.torque[:, 0] if d == 2 else sums.torque
        k_eff, energy = sums.stiffness, sums.energy
        delta = jax.ops.segment_max(pen, row, num_segments=npair + 1,
                                    indices_are_sorted=True)[:npair]
        delta = jnp.maximum(delta, 0.0)
    else:  # point law: the deepest node of the (grain, wall) pair (the first one on ties)
        delta, has, fc = (a[:npair] for a in deepest_nodes(pen, good, row, npair + 1))
        nk, xk = nrm[fc], xw[fc]
        f_el = jnp.where(has[:, None], params.k_n * delta[:, None] * nk, 0.0)
        point = jnp.where(has[:, None], xk + 0.5 * delta[:, None] * nk, 0.0)
        ti = cross(point - xgw, f_el)
        k_eff = jnp.where(has, params.k_n, 0.0)
        energy = 0.5 * params.k_n * delta * delta
    back = lambda v: v.reshape((n, nw) + v.shape[1:])
    ti = back(ti)
    return PairGeometry(f_el=back(f_el), k_eff=back(k_eff), delta=back(delta), point=back(point),
                        torque_i=ti, torque_j=jnp.zeros_like(ti), energy=back(energy),
                        nodes=lst)
