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
bounding radius or outside its cover spheres, + a softplus margin) are culled
first by cheap arithmetic, and the survivors are compacted (`_compact_rows`,
order preserved, into ``cover_capacity`` slots); of those, the nodes whose
partner level set is below the margin + L·skin (`lookup_lipschitz`) are
compacted into the ``node_capacity`` slots of a `NodeList`, which later steps
reuse until some grain has moved or turned a body point by half the skin (the
narrow phase rebuilds the list itself when it is stale). Each step interpolates
at the listed nodes only, reading one 2^d (or 4^d for the C¹ interpolant) block
of the template grids per node (one row of a `coefficient_table` when that is cheap).
A node with Φ_B < 0 penetrates by pen = −Φ_B and pushes A along ∇Φ_B (the
exact gradient of the interpolant, so the node law is conservative: force =
−∂E/∂x with E = ½ k_n pen² w). Node law: each direction contributes ½ of the
traction × weight sum; the pair force is computed once and applied +F to i and
−F to j, each node's force acting at its own contact point (the midpoint of
the penetration), so linear and angular momentum are conserved to round-off.
Reductions are ``segment_sum`` over the sorted survivor → pair keys.

Periodic boundaries (`granjax.dem.periodic`, ``Params.period``): the jax-md list
runs on positions wrapped into the periodic cell with a minimum-image metric on the
periodic axes, and every pair quantity uses the image of j nearest i, x_j + s_ij, with
the per-pair image shift s_ij computed once per evaluation (`pair_shift`) and carried
in `PairGeometry.shift`. Non-periodic axes are untouched (s = 0 exactly there).

Tangential history: ``ft`` [P, d] per pair slot (spring force on i) and
``wall_ft`` [N, W, d]; carried over by matching (i, j) keys (sorted keys +
``searchsorted``) when the list is rebuilt. Extension point for bonds (D9):
``bond`` is a free pytree slot (None here) meant for per-pair bond state laid
out like ``ft``; the same key matching can carry it over.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import numpy as np
import jax
import jax.numpy as jnp
from flax import struct

from granjax.dem import _jaxmd, laws
from granjax.dem import periodic as periodic_mod
from granjax.dem import walls as walls_mod
from granjax.dem.integrate import cross, rotation_matrix
from granjax.shape.templates import NODE_BLOCK

# Automatic buffer sizes (BroadPhase) for a run that starts as a gas and packs: pair slots
# ½ N c V_ball(2 r̄ + skin) / v̄, with c = DENSE_FILL. Calibrated on YADE's rest states
# (skin 0.2 r̄, N = 50…400): pairs in reach per grain 2.0–2.6 (spheres), 6.5–8.7 (2:1
# ellipsoids), which c = 0.6 covers with 25 % room at N = 400 (3.2, 12.5); in 2D a
# hexagonal disk packing has 2.9, c = 1.2 gives 2.9. BLOCKS_PER_PAIR: node blocks in reach
# per pair slot there (3D: 5.5–7.2 per pair, 1.25 pairs per slot; 2D hexagonal disks: 3.1).
DENSE_FILL = {2: 1.2, 3: 0.6}
BLOCKS_PER_PAIR = {2: 4, 3: 6}
# The automatic node-level buffers (where the pair buffer is automatic too) get room from
# the start for the packing a run may head for: every growth on the way recompiles the
# chunk (~12 s each, 4-5 of them when settling YADE's 100 ellipsoids). With P the pair
# slots of that packing (`_dense_pairs`), N grains and s = nodes per grain / GAS_REF_NODES:
# blocks GAS_BLOCKS·√s·P, cover GAS_COVER·s·P, listed nodes GAS_NODES·s·√(P·N) (the node
# list is evaluated every step; of the normalisers tried, between pairs in reach and
# grains, this one fits round and elongated shapes alike), wall triples
# GAS_WALLS·s^¾·N^((d-1)/d) (the grains on the packing's surface) and wall nodes
# GAS_WALL_NODES·s^¼ per wall triple slot. Calibrated on rest states at the default skin
# 0.2 r̄ (what they needed, in the same units): 3D, YADE's spheres and 2:1 ellipsoids,
# N = 50…400, 402 and 1602 nodes: blocks 3.8–6.5, cover 5.6–20.5, nodes 10.0–19.7, walls
# 27–35, wall nodes 0.33–0.73; 2D, granjax's own packings of 200 disks or 2:1 ellipses
# (100 nodes) and of the quickstart's four shapes (64 and 128 nodes): blocks 2.5–3.4,
# cover 11–15, nodes 16–19, walls 9.8–10.7, wall nodes 1.5–2.1. Flat-faced grains need
# more (3D, YADE's boxes: cover 47, nodes 51, wall nodes 3.8, rounded boxes 30, 25, 1.7;
# 2D, rounded squares: 18, 25, 3.8): their buffers grow on the way.
# The floors apply to a gas at the node level: fewer node blocks in reach than
# GAS_BLOCK_FILL × the block floor (the rest states above: 0.52–1.04; YADE's lattice
# starts: spheres 0.30, ellipsoids 0.0003; pluviation's gases: 0). A denser state sizes its
# buffers from what it needs now, as before.
GAS_BLOCK_FILL = 0.4
GAS_REF_NODES = {2: 100, 3: 402}
GAS_BLOCKS = {2: 4.0, 3: 8.0}
GAS_COVER = {2: 18.0, 3: 24.0}
GAS_NODES = {2: 21.0, 3: 20.0}
GAS_WALLS = {2: 12.0, 3: 40.0}
GAS_WALL_NODES = {2: 2.5, 3: 1.0}
NODE_SKIN_FRACTION = 0.25  # node-list margin / pair skin (see BroadPhase)
#: Node buffers from this size up evaluate the node law's lookup once (`_evaluate_once`):
#: the conditional adds ~1 s to each compile (2D, 4 disks: a step 4.4 → 5.1 s), the
#: recomputation it saves ~0.5 ms per step at 3k nodes (YADE spheres) and ~1.3 ms at 35k.
EVALUATE_ONCE_MIN_NODES = 2048
SOFT_MARGIN = 40.0  # softplus(−40) ≈ 4e-18: culling beyond Φ > 40 ε drops nothing that matters


@struct.dataclass
class NodeList:
    """The narrow phase's culled-in nodes, kept between steps (a node-level Verlet list).

    Built by the three culling stages of `build_node_list` with the extra margin ``skin``
    and reused while no grain has moved a body point by more than skin/2 since (centre
    displacement + 2 sin(θ/2) × bounding radius for a rotation θ; `node_list_stale`):
    a node that can touch its host now was then within the margin of the host's bounding
    sphere and cover (triangle inequality on both grains' motion), and its level-set
    value was below margin + L·skin (it has moved by less than skin in the host's frame
    and Φ is L-Lipschitz, `lookup_lipschitz`). The narrow phase
    rebuilds it itself (a `lax.cond`) when it is stale, when ``valid`` is False (the
    pair list was rebuilt) or when a grain's ``active`` flag changed.
    """

    slot: jnp.ndarray
    """[C] int32 pair direction 2p + a of each listed node (a = 0: query i), sorted."""
    node: jnp.ndarray
    """[C] int32 index of the node in its query grain's template."""
    good: jnp.ndarray
    """[C] bool: a listed node (False: padding)."""
    x_ref: jnp.ndarray
    """[N, d] positions at the build, m."""
    q_ref: jnp.ndarray
    """[N] angles (2D) or [N, 4] quaternions (3D) at the build."""
    active_ref: jnp.ndarray
    """[N] bool active flags at the build."""
    valid: jnp.ndarray
    """[] bool: built for the current pair list."""
    count: jnp.ndarray
    """[] int32 nodes listed at the build (> C: overflow, the list holds the first C)."""
    n_blocks: jnp.ndarray
    """[] int32 node blocks culled in at the build (> block_capacity: overflow)."""
    skin: jnp.ndarray
    """[] extra culling margin, m."""
    n_cover: Any = None
    """[] int32 nodes that passed the cover test at the build (> cover_capacity: overflow)."""
    lip: Any = None
    """[] Lipschitz bound of the lookup used by the level-set test (`lookup_lipschitz`);
    None or ≤ 0: no level-set test (every node that passes the cover test is listed)."""
    one_sided: bool = struct.field(pytree_node=False, default=False)
    """Static: culled for the one-sided ``law="master_slave"`` (only the slave direction of
    each pair, `slave_direction`). The narrow phase culls afresh where this differs from
    its law, so a list built for one rule never serves the other."""


@struct.dataclass
class WallList:
    """The wall phase's listed (grain, wall, node) triples, kept between steps (a node-level
    Verlet list for the walls, like `NodeList`).

    Built by `build_wall_list`: the (grain, wall, node block) triples within reach of a
    wall (`_wall_reach`) are compacted into ``wall_capacity`` slots, and the nodes of those
    blocks within margin + skin/2 of their wall into the list. Walls' signed distances are
    1-Lipschitz and a node moves by less than skin/2 until the list goes stale
    (`wall_list_stale`: the `node_list_stale` criterion, or a wall changed), so no node left
    out can touch its wall before then. The wall phase rebuilds it itself (a `lax.cond`).
    """

    row: jnp.ndarray
    """[C] int32 (grain, wall) row g·W + w of each listed node, sorted; padding N·W."""
    node: jnp.ndarray
    """[C] int32 index of the node in its grain's template."""
    good: jnp.ndarray
    """[C] bool: a listed node (False: padding)."""
    x_ref: jnp.ndarray
    """[N, d] positions at the build, m."""
    q_ref: jnp.ndarray
    """[N] angles (2D) or [N, 4] quaternions (3D) at the build."""
    active_ref: jnp.ndarray
    """[N] bool active flags at the build."""
    walls_ref: Any
    """the `Walls` at the build (a changed wall makes the list stale)."""
    valid: jnp.ndarray
    """[] bool: False forces a rebuild."""
    count: jnp.ndarray
    """[] int32 nodes listed at the build (> C: overflow)."""
    n_triples: jnp.ndarray
    """[] int32 (grain, wall, block) triples within reach at the build (> wall_capacity: overflow)."""
    skin: jnp.ndarray
    """[] extra culling margin, m (a node may move skin/2)."""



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
    """[] int32 largest number of listed nodes seen since the build (> node_capacity: overflow)."""
    stale: jnp.ndarray
    """[] bool: a grain moved more than skin/2 since the build."""
    n_walls_needed: jnp.ndarray
    """[] int32 largest number of (grain, wall, node block) triples within reach seen since
    the build (> wall_capacity: overflow)."""
    bond: Any = None
    """extension slot for per-pair bond state (D9); None: no bonds."""
    n_blocks_needed: Any = None
    """[] int32 largest number of culled-in node blocks seen since the build (>
    block_capacity: overflow); None counts as 0."""
    nodes: Any = None
    """`NodeList` of the narrow phase (None: culled afresh at every evaluation)."""
    n_cover_needed: Any = None
    """[] int32 largest number of nodes that passed the cover test at a node-list build
    since the pair-list build (> cover_capacity: overflow); None counts as 0."""
    wall_nodes: Any = None
    """`WallList` of the wall phase (None: culled afresh at every evaluation)."""
    n_wall_nodes_needed: Any = None
    """[] int32 largest number of listed wall nodes seen since the build (>
    wall_node_capacity: overflow); None counts as 0."""
    node_capacity: int = struct.field(pytree_node=False, default=1024)
    """size of the node list: the nodes the narrow phase looks up at every step."""
    cover_capacity: int = struct.field(pytree_node=False, default=1024)
    """size of the buffer of nodes that passed the cover test (a node-list build only)."""
    block_capacity: int = struct.field(pytree_node=False, default=256)
    """size of the compacted node-block buffer of the narrow phase (its first culling stage)."""
    wall_capacity: int = struct.field(pytree_node=False, default=64)
    """size of the compacted (grain, wall, node block) buffer of the wall phase (its builds)."""
    wall_node_capacity: int = struct.field(pytree_node=False, default=0)
    """size of the wall phase's node list (0: ``wall_capacity`` × the block size)."""

    @property
    def capacity(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def overflow(self):
        over = ((self.n_pairs_needed > self.capacity) | (self.n_nodes_needed > self.node_capacity)
                | (self.n_walls_needed > self.wall_capacity))
        if self.n_blocks_needed is not None:
            over = over | (self.n_blocks_needed > self.block_capacity)
        if self.n_cover_needed is not None:
            over = over | (self.n_cover_needed > self.cover_capacity)
        if self.n_wall_nodes_needed is not None:
            over = over | (self.n_wall_nodes_needed > self.wall_node_capacity)
        return over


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
    shift: Any = None      # [P, d] image shift s: j acts from x_j + s (grain–grain; None: walls)
    n_blocks: Any = None   # [] culled-in node blocks (grain–grain only)
    n_cover: Any = None    # [] nodes that passed the cover test at the list's build
    nodes: Any = None      # the `NodeList` used (rebuilt if it was stale; grain–grain only)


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


def coefficient_table(templates):
    """[T·G, 2^d]: for every grid point (flattened over the templates' common grid shape G)
    the coefficients of the multilinear interpolant on the cell it is the lower corner of,
    Φ(f) = Σ_S c_S Π_{k ∈ S} f_k with f ∈ [0, 1]^d the point's place in the cell, over the
    subsets S of the axes (column a is the subset with indicator ``np.ndindex(2, ..., 2)[a]``).
    c_S = Σ_{c ⊆ S} (−1)^{|S| − |c|} Φ_c is the Möbius inversion of the cell's corner values
    (2D: c_0 = Φ_00, c_y = Φ_01 − Φ_00, c_x = Φ_10 − Φ_00, c_xy = Φ_11 − Φ_10 − Φ_01 + Φ_00).
    The last plane per axis repeats its edge; a lookup never reads it, as its cell index is
    clipped to n − 2. A linear function of ``templates.phi``, so gradients with respect to
    the level-set values flow through it.

    Why coefficients, not the corner values: each output of a lookup is its own expression
    in XLA's CPU fusion (`phi_lookup_linear`), and ∂Φ/∂f_k reads only the 2^(d−1)
    coefficients whose S holds k, with fewer operations than differencing corners: on one
    core this form is 1.2–1.5× the corner table's rate (docs/benchmarks.md, session 22)."""
    phi = templates.phi
    d = phi.ndim - 1
    g = phi.shape[1:]
    padded = jnp.pad(phi, ((0, 0),) + ((0, 1),) * d, mode="edge")
    offs = list(np.ndindex(*(2,) * d))
    corner = {}
    for off in offs:
        sl = (slice(None),) + tuple(slice(o, o + g[k]) for k, o in enumerate(off))
        corner[off] = padded[sl].reshape(-1)
    # c_S by finite differences along the axes in S, one axis at a time (exact in the
    # corner values' arithmetic: each difference is one subtraction of two coefficients)
    coef = dict(corner)
    for k in range(d):
        coef = {o: (coef[o] - coef[o[:k] + (0,) + o[k + 1:]]) if o[k] else coef[o]
                for o in offs}
    return jnp.stack([coef[o] for o in offs], -1)


def use_coefficient_table(templates, n_points: int) -> bool:
    """Whether the narrow phase builds a `coefficient_table` for ``n_points`` lookups: when
    the table (T·G rows, rebuilt at each evaluation) is not much larger than the lookups it
    serves. One row gather per point is ~2.5× faster on the CPU than 2^d scalar gathers
    (3D, 35k points: 1.3 against 3.8 ms with a 19 × 19 × 35 grid, measured with corner
    rows)."""
    return int(np.prod(templates.phi.shape)) <= 4 * n_points


def _multilinear(coef, f, d, skip=None):
    """Σ_S coef[S] Π_{k ∈ S, k ≠ skip} f_k over the subsets S (indicator tuples) in ``coef``,
    nested axis by axis from the last (Horner in each axis)."""
    cur = dict(coef)
    for k in reversed(range(d)):
        if k == skip:
            continue
        nxt = {}
        for o, v in cur.items():
            key = o[:k] + (0,) + o[k + 1:]
            v = v * f[k] if o[k] else v
            nxt[key] = v if key not in nxt else nxt[key] + v
        cur = nxt
    (v,) = cur.values()
    return v


def phi_lookup_linear(templates, t, y, table=None, columns: bool = False):
    """(Φ [S], ∇Φ [S, d]) of the (bi/tri)linear interpolant at body-frame points y [S, d] of
    templates t [S] (int array, or None for template 0): the narrow phase's batched lookup.

    Same values and gradients as ``vmap(phi_value_and_grad)`` (tested), computed in
    structure-of-arrays form: the grid corners gathered from the flattened grids (one
    gather per corner), or with ``table`` = `coefficient_table` one row of 2^d multilinear
    coefficients per point; the interpolation and its analytic gradient are elementwise
    arithmetic on [S] vectors (XLA on the CPU vectorises those, not the reductions over
    tiny trailing axes that the per-point form lowers to). Outside the valid grid Φ
    continues as Φ(x_c) + |y − x_c|. ``columns``: ∇Φ as a tuple of d [S] columns instead
    of [S, d] (the narrow phase's form: no interleaved copy).
    """
    s_count, d = y.shape
    phi = templates.phi
    g = phi.shape[1:]
    flat = phi.reshape(-1)
    if t is None:
        org = [templates.origin[0, k] for k in range(d)]
        h = templates.spacing[0]
        n = [templates.grid_shape[0, k] for k in range(d)]
        base = jnp.zeros((s_count,), jnp.int32)
    else:
        org = [templates.origin[t, k] for k in range(d)]
        h = templates.spacing[t]
        n = [templates.grid_shape[t, k] for k in range(d)]
        base = t.astype(jnp.int32) * int(np.prod(g))
    u = [(y[:, k] - org[k]) / h for k in range(d)]
    uc = [jnp.clip(u[k], 0.0, (n[k] - 1).astype(u[k].dtype)) for k in range(d)]
    # the cell: uc ≥ 0, so truncation is floor (and cheaper on the CPU: one convert)
    i0 = [jnp.clip(uc[k].astype(jnp.int32), 0, n[k] - 2) for k in range(d)]
    f = [uc[k] - i0[k] for k in range(d)]
    stride = [int(np.prod(g[k + 1:])) for k in range(d)]
    idx = base + sum(i0[k] * stride[k] for k in range(d))
    offs = list(np.ndindex(*(2,) * d))
    if table is not None:  # one row of 2^d coefficients per point (idx is in range)
        rows = table.at[idx].get(mode="promise_in_bounds")
        coef = {o: rows[:, a] for a, o in enumerate(offs)}
        value = _multilinear(coef, f, d)
        gf = [_multilinear({o: c for o, c in coef.items() if o[k]}, f, d, skip=k)
              for k in range(d)]
    else:
        corner = {off: flat[idx + sum(o * stride[k] for k, o in enumerate(off))]
                  for off in offs}
        # interpolate axis by axis from the last; carry ∂/∂f of the axes already eliminated
        vals = {off: (corner[off], [None] * d) for off in corner}
        for k in reversed(range(d)):
            nxt = {}
            for off in {o[:k] for o in vals}:
                (a, ga), (b, gb) = vals[off + (0,)], vals[off + (1,)]
                grad = [None if ga[m] is None else ga[m] + f[k] * (gb[m] - ga[m])
                        for m in range(d)]
                grad[k] = b - a
                nxt[off] = (a + f[k] * (b - a), grad)
            vals = nxt
        value, gf = vals[()]
    # d/dy: 1/h per axis inside the grid, 0 along axes where y was clamped (as jnp.clip's
    # derivative); the outside continuation adds h|u − u_c| and its gradient
    e = [u[k] - uc[k] for k in range(d)]
    sq = sum(ek * ek for ek in e)
    ok = sq > 0
    dist = jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    inv = jnp.where(ok, 1.0 / jnp.where(ok, dist, 1.0), 0.0)
    grad = [jnp.where(e[k] == 0, gf[k] / h, 0.0) + e[k] * inv for k in range(d)]
    return value + h * dist, (tuple(grad) if columns else jnp.stack(grad, -1))


def lookup_lipschitz(templates, margin: float, skin: float) -> float:
    """A Lipschitz bound L of the (bi/tri)linear lookup `phi_lookup_linear` where it matters
    for the node list's level-set test Φ < margin + L·skin (`NodeList`), which is exact with it.

    A listed-out node (Φ ≥ cut = margin + L·skin at the build) that touches later
    (Φ < margin) has crossed the band margin ≤ Φ ≤ cut along its path, shorter than skin
    in the host's frame; in the band Φ drops by cut − margin = L·skin, so L only has to
    bound |∇Φ| in the cells whose corner values reach into the band (not at the medial
    axis deep inside, where a sphere's sampled distance has corner gradients up to √d).
    Inside a cell |∇Φ| is largest at a corner (each component is constant along its own
    axis and multilinear in the others, so |∇Φ|² is convex along every axis), where it is
    the vector of the cell's edge differences / h. The band depends on L, so L starts at
    √d and is lowered to the band's value (the smaller band's cells are a subset). Outside
    the grid Φ continues as Φ(x_c) + |y − x_c|, with gradient norm ≤ √(1 + L²): a node
    outside can reach Φ < margin only through the grid, so L suffices where the grid's
    boundary values are all ≥ cut, else √(1 + L²) is returned. Host-side numpy, once
    per broad phase (per contact margin)."""
    phi = np.asarray(templates.phi, np.float64)
    shapes = np.asarray(templates.grid_shape)
    spacing = np.asarray(templates.spacing, np.float64).reshape(-1)
    d = phi.ndim - 1
    cells, bounds = [], []
    for t in range(phi.shape[0]):
        n = [int(v) for v in shapes[t]]
        g = phi[(t,) + tuple(slice(0, v) for v in n)]
        h = float(spacing[t])
        diffs = [np.diff(g, axis=k) / h for k in range(d)]
        g2 = lo = hi = None
        for corner in np.ndindex(*(2,) * d):
            cell = tuple(slice(o, o + v - 1) for o, v in zip(corner, n))
            sq = sum(diffs[k][tuple(slice(None) if j == k else cell[j] for j in range(d))] ** 2
                     for k in range(d))
            val = g[cell]
            g2 = sq if g2 is None else np.maximum(g2, sq)
            lo = val if lo is None else np.minimum(lo, val)
            hi = val if hi is None else np.maximum(hi, val)
        cells.append((np.sqrt(g2).ravel(), lo.ravel(), hi.ravel()))
        bounds.append(min(float(np.min(np.take(g, i, axis=k))) for k in range(d) for i in (0, -1)))
    lip = math.sqrt(d)
    for _ in range(20):
        cut = margin + lip * skin
        band = max(float(np.max(gn[(lo <= cut) & (hi >= margin)], initial=0.0))
                   for gn, lo, hi in cells)
        if band <= lip:
            lip = max(band, 1e-3)
            break
        lip = band
    cut = margin + lip * skin
    if min(bounds) < cut:
        lip = math.sqrt(1.0 + lip * lip)
    return lip * (1.0 + 1e-6)  # (1e-6: round-off of the float32 lookup's arithmetic)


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
def _prune_pairs(x, active, radius, cand, skin, capacity: int, period=None):
    """Candidate (i, j) [2, C] from jax-md → sorted pair list [capacity, 2] and the count needed.

    With periodic axes the bounding-sphere test uses the minimum-image distance.
    """
    n = x.shape[0]
    i, j = cand[0], cand[1]
    ok = (i < n) & (j < n)
    ic, jc = jnp.minimum(i, n - 1), jnp.minimum(j, n - 1)
    lo, hi = jnp.minimum(ic, jc), jnp.maximum(ic, jc)
    dx = periodic_mod.min_image(x[hi] - x[lo], period)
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


def pair_shift(x, pairs, period):
    """[P, d] image shift s of every listed pair: x_j + s is the image of j nearest x_i.

    Exactly 0 on non-periodic axes (and everywhere for period None); padding rows give 0.
    The one place where the image of a pair is chosen: `narrow_phase` stores it in
    `PairGeometry.shift`, and the step, the contact forces and the stresses use that.
    """
    n = x.shape[0]
    if period is None:
        return jnp.zeros((pairs.shape[0], x.shape[1]), x.dtype)
    xi = x[jnp.minimum(pairs[:, 0], n - 1)]
    xj = x[jnp.minimum(pairs[:, 1], n - 1)]
    return periodic_mod.image_shift(xj - xi, period)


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


#: jax-md's capacity multiplier for the cell and neighbour lists (`_neighbor_fns`,
#: `BroadPhase._sized_list`).
CELL_MULTIPLIER = 1.5


@functools.lru_cache(maxsize=64)
def _neighbor_fns(box: tuple, cutoff: float, x64: bool, period: tuple | None = None):
    """jax-md neighbour-list functions for a cell box, cutoff and period, cached: equal boxes
    give the same function objects, so a compiled chunk that carries the list is reused across
    runs. The dict holds the cell-list functions of each cell capacity (see
    `BroadPhase._allocate`). The metric is free space, or the minimum image on the periodic
    axes of ``period`` (whose cell-box side is then the period itself)."""
    partition = _jaxmd.module("partition")

    displacement = periodic_mod.displacement_fn(period)
    fns = partition.neighbor_list(displacement, jnp.asarray(box), cutoff, dr_threshold=0.0,
                                  capacity_multiplier=CELL_MULTIPLIER,
                                  format=partition.OrderedSparse)
    return fns, jax.jit(fns.update), {}


class BroadPhase:
    """Host-side owner of the jax-md neighbour list (free space, cell list, OrderedSparse).

    ``build(state, old)`` returns fresh `Contacts` (history carried over from
    ``old``); it reallocates the jax-md list when it overflows, loudly. The
    cell-list box covers the grains (or ``domain`` = (lo, hi), e.g. the walls'
    box) plus a cutoff; grains leaving it trigger a reallocation (positions are
    wrapped by jax-md's cell hash, so nothing is missed in between).

    ``device_rebuild`` is the same rebuild as a pure function of arrays, used
    inside the driver's compiled chunk (no host round trip per rebuild); it
    leaves the list unchanged and reports failure when anything would need a
    reallocation (a full jax-md or pair buffer, a grain outside the cell box),
    which the host then does with ``build``.

    Periodic axes (``params.period``, taken at the first ``build``): the cell box is
    the periodic cell there (lower corner ``params.origin``, side L_a), jax-md gets
    the positions wrapped into it and measures distances by minimum image, so grains
    never leave the cell box along those axes. L_a ≥ 3 × cutoff is required (jax-md's
    periodic cell list needs ≥ 3 cells per axis; the minimum image needs L_a > 2 cutoff).
    """

    def __init__(self, templates, *, skin: float, capacity: int | None = None,
                 node_capacity: int | None = None, wall_capacity: int | None = None,
                 block_capacity: int | None = None, domain=None, verbose: bool = True,
                 node_skin: float | None = None, cover_capacity: int | None = None,
                 wall_node_capacity: int | None = None):
        if not skin > 0:
            raise ValueError(f"skin must be > 0, got {skin}")
        if node_skin is not None and not node_skin >= 0:
            raise ValueError(f"node_skin must be >= 0, got {node_skin}")
        self.templates = templates
        self.skin = float(skin)
        # the node list's extra culling margin (`NodeList`): a quarter of the pair skin,
        # at most 5 % of the smallest bounding radius (a larger skin, chosen to keep a pair
        # list for long, would only fill the node list with nodes far from contact)
        r_min = float(np.min(np.asarray(templates.radius)))
        self.node_skin = (NODE_SKIN_FRACTION * min(self.skin, 0.2 * r_min) if node_skin is None
                          else float(node_skin))
        self.capacity = capacity
        self.node_capacity = node_capacity
        self.cover_capacity = cover_capacity
        self.block_capacity = block_capacity
        self.wall_capacity = wall_capacity
        self.wall_node_capacity = wall_node_capacity
        # Buffers the user did not size are sized here for the dense state a run heads for
        # (see `build` and `grow`); user-given sizes are kept and grown only on overflow.
        self.auto = {"pairs": capacity is None, "nodes": node_capacity is None,
                     "cover": cover_capacity is None, "blocks": block_capacity is None,
                     "walls": wall_capacity is None, "wall_nodes": wall_node_capacity is None}
        self._lip = {}  # Lipschitz bound of the lookup per contact margin (`lookup_lipschitz`)
        self.verbose = verbose
        self.r_max = float(np.max(np.asarray(templates.culling_radius)))
        self.cutoff = 2 * self.r_max + self.skin
        self._fns = None
        self._nbrs = None
        self._lo = None
        self._box = None
        self.domain = None if domain is None else (np.asarray(domain[0], float),
                                                   np.asarray(domain[1], float))
        self.reallocations = []
        self._gas = None  # `_gas_sizes` where the first build found a gas (automatic buffers)
        self.period = None
        self.origin = None
        self._periodic_set = False
        self._prune = jax.jit(_prune_pairs, static_argnames=("capacity", "period"))
        self._count_nodes = jax.jit(count_culled, static_argnames=("smooth_margin", "period",
                                                                   "one_sided"))
        self._count_walls = jax.jit(count_wall_candidates)
        self._node_list = jax.jit(fresh_node_list, static_argnames=(
            "block_capacity", "cover_capacity", "node_capacity", "one_sided"))
        self._wall_list = jax.jit(fresh_wall_list, static_argnames=("capacity", "node_capacity"))

    def _set_period(self, params, dim: int):
        """Adopt ``params.period`` / ``origin`` (validated against the cutoff); a change reallocates."""
        period, origin = params.period, params.origin
        if self._periodic_set and (period, origin) == (self.period, self.origin):
            return
        if period is not None:
            if len(period) != dim:
                raise ValueError(f"params.period has {len(period)} entries but the grains are "
                                 f"{dim}-D")
            for a, length in enumerate(period):
                if length > 0 and not length >= 3.0 * self.cutoff:
                    raise ValueError(
                        f"period along axis {a} is {length:.6g} m but must be >= 3 × the broad-"
                        f"phase cutoff (2 r_max + skin = 2 × {self.r_max:.6g} + {self.skin:.6g} "
                        f"= {self.cutoff:.6g} m), i.e. >= {3.0 * self.cutoff:.6g} m: jax-md's "
                        "periodic cell list needs 3 cells per axis and the minimum image needs "
                        "L > 2 cutoffs (use a larger period, a smaller skin or smaller grains)")
            periodic_mod.check_walls(params.walls, period)
        if self._periodic_set and self._fns is not None:
            self._fns = None  # a new cell box and metric
            self.reallocations.append(("period", self.period, period))
        self.period, self.origin = period, origin
        self._periodic_set = True

    def _periodic_mask(self, d: int):
        return (periodic_mod.periodic_axes(self.period) if self.period is not None
                else np.zeros(d, bool))

    def _allocate(self, x):
        lo = x.min(0) - self.cutoff
        hi = x.max(0) + self.cutoff
        if self.domain is not None:  # a known container: allocate once for all of it
            lo = np.fmin(lo, self.domain[0] - self.cutoff)  # fmin: NaN = no bound on that axis
            hi = np.fmax(hi, self.domain[1] + self.cutoff)
        box = hi - lo
        # Non-periodic axes: the box covers the grains plus a cutoff (≥ 3.5 cutoffs, ≥ 3 cells).
        # jax-md's cell hash wraps there too, but the metric is free space on those axes, so a
        # wrapped-around candidate is dropped by its true distance: no false neighbour.
        box = np.maximum(box, 3.5 * self.cutoff)
        per = self._periodic_mask(x.shape[1])
        if per.any():  # periodic axes: the cell box is the periodic cell
            lo = np.where(per, np.asarray(self.origin), lo)
            box = np.where(per, np.asarray(self.period), box)
        self._lo, self._box = jnp.asarray(lo), jnp.asarray(box)
        self._fns, self._update, cell_fns = _neighbor_fns(tuple(float(b) for b in box), self.cutoff,
                                                          bool(jax.config.jax_enable_x64),
                                                          self.period)
        # Room for a dense packing from the start (a gas has few neighbours; growing the
        # list later costs a retrace of the compiled chunk that carries it): cells of side
        # `cutoff` hold up to φ·cutoff^d / V_min grains; the list holds ~½ N φ (cutoff/r̄)^d
        # pairs (×1.5 for both).
        d = x.shape[1]
        radius = np.asarray(self.templates.radius)
        phi_max = 0.9 if d == 2 else 0.74
        v_min = float(np.min(np.asarray(self.templates.volume)))
        per_cell = int(math.ceil(1.5 * phi_max * self.cutoff ** d / v_min))
        dense = 0.5 * x.shape[0] * 1.5 * phi_max * (self.cutoff / float(np.mean(radius))) ** d
        nbrs = self._sized_list(x, per_cell, dense, cell_fns)
        if nbrs is None or bool(nbrs.did_buffer_overflow):  # jax-md's own allocation
            nbrs = self._fns.allocate(self._cell_pos(x), extra_capacity=per_cell)
            # jax-md makes new (equivalent) cell-list functions at every allocation; reuse the
            # first ones of this box so equal-capacity lists are equal pytrees (no retrace).
            key = nbrs.cell_list_capacity
            nbrs = dataclasses.replace(nbrs,
                                       cell_list_fn=cell_fns.setdefault(key, nbrs.cell_list_fn))
            if nbrs.max_occupancy < dense:  # (extra_capacity pads cells and list alike)
                # (a shifted reference position forces the update to rebuild at the new size)
                nbrs = dataclasses.replace(nbrs, max_occupancy=int(math.ceil(dense)),
                                           reference_position=nbrs.reference_position + self.cutoff)
                nbrs = self._update(self._cell_pos(x), nbrs)
        self._nbrs = nbrs

    def _sized_list(self, x, extra_capacity: int, dense: float, cell_fns: dict):
        """The jax-md list of positions ``x`` (numpy), sized as jax-md's `allocate` sizes it,
        at least ``dense`` pairs, without calling `allocate`.

        `allocate` runs op by op (it reads its buffer sizes from the data), so every new
        (N, cell box) compiled each of its ~60 primitives: ~2.5–3 s of a run's first build on
        this CPU. Here the two sizes come from numpy on the host, computed as jax-md does:
        the cell capacity (the fullest cell of jax-md's hash × the multiplier, + the extra
        capacity) and the pair capacity (pairs within the cutoff, from a k-d tree with the
        minimum image on periodic axes, × the multiplier, + N × the extra capacity). The
        jitted update (compiled anyway) then fills a skeleton list whose reference positions
        force a rebuild. None where jax-md would use no cell list (a periodic side of
        exactly 3 cutoffs); the caller falls back to `allocate` then, and if the list
        reports an overflow (a position on a cell edge hashed otherwise)."""
        from scipy.spatial import cKDTree

        partition = _jaxmd.module("partition")

        cell_pos = self._cell_pos(x)
        pos = np.asarray(cell_pos, dtype=np.float64)
        n, d = pos.shape
        box = np.asarray(self._box, np.float64)
        if not np.all(self.cutoff < box / 3.0):
            return None
        cells_per_side = np.floor(box / self.cutoff)
        cell = np.mod((pos / (box / cells_per_side)).astype(np.int64),
                      cells_per_side.astype(np.int64))
        filling = np.unique(cell, axis=0, return_counts=True)[1].max()
        cell_capacity = int(filling * CELL_MULTIPLIER) + int(extra_capacity)
        # pairs i < j within the cutoff; a free axis gets a period no pair can wrap across
        span = np.where(self._periodic_mask(d), box, pos.max(0) + 4.0 * self.cutoff + 1.0)
        wrapped = np.mod(pos, span)
        wrapped = np.where(wrapped >= span, 0.0, wrapped)
        occupancy = len(cKDTree(wrapped, boxsize=span).query_pairs(self.cutoff,
                                                                   output_type="ndarray"))
        occ = min(int(occupancy * CELL_MULTIPLIER + n * extra_capacity), n * (n - 1) // 2)
        occ = max(occ, int(math.ceil(dense)), 1)
        if "cells" not in cell_fns:  # one cell-list function per box: equal pytrees
            cell_fns["cells"] = partition.cell_list(self._box, self.cutoff, CELL_MULTIPLIER)
        # (reference positions one cutoff away on every axis: < L/2 of any periodic side)
        skeleton = partition.NeighborList(
            idx=jnp.full((2, occ), n, jnp.int32), reference_position=cell_pos + self.cutoff,
            error=partition.PartitionError(jnp.zeros((), jnp.uint8)),
            cell_list_capacity=cell_capacity, max_occupancy=occ, format=partition.OrderedSparse,
            cell_size=self.cutoff, cell_list_fn=cell_fns["cells"], update_fn=self._fns.update)
        return self._update(cell_pos, skeleton)

    def _cell_pos(self, x):
        """Positions for jax-md: x − lo, wrapped into [0, L) along the periodic axes."""
        return periodic_mod.to_cell(jnp.asarray(x), self._lo, self.period)

    def candidates(self, x):
        xs = np.asarray(x)
        if self._fns is None:
            self._allocate(xs)
            return self._nbrs.idx
        per = self._periodic_mask(xs.shape[1])  # periodic axes: never outside the cell box
        out = (xs < np.asarray(self._lo)) | (xs >= np.asarray(self._lo + self._box))
        if np.any(out & ~per):
            old = self._nbrs.idx.shape[1]
            self._allocate(xs)  # a new cell box (a compiled chunk that carries the list retraces)
            self.reallocations.append(("cell box", old, self._nbrs.idx.shape[1]))
            return self._nbrs.idx
        nbrs = self._update(self._cell_pos(x), self._nbrs)
        if bool(nbrs.did_buffer_overflow):
            old = self._nbrs.idx.shape[1]
            self._allocate(xs)
            self.reallocations.append(("neighbour list", old, self._nbrs.idx.shape[1]))
            if self.verbose:
                print(f"[granjax.dem] jax-md neighbour list overflowed (capacity {old}); "
                      f"reallocated with capacity {self._nbrs.idx.shape[1]}")
            return self._nbrs.idx
        self._nbrs = nbrs
        return nbrs.idx

    def build(self, state, params, old: Contacts | None = None, *,
              defer_lists: bool = False) -> Contacts:
        """Fresh `Contacts` at ``state`` (tangential history carried over from ``old``).

        ``defer_lists``: where a buffer is already sized (by the user, an earlier build or
        a growth), its node list (`NodeList`, `WallList`) is not built here but left
        unbuilt (``valid`` False, the needs 0), and the first step's narrow / wall phase
        builds it in its own program (their `lax.cond` on a stale list). The lists and
        needs are then those a build here would give, and no host program compiles for
        them: `run` uses it for every build after the first, which spares each buffer
        growth the host list programs (~4 s for the node list, ~3 s for the wall list
        on this CPU). Buffers not sized yet are sized from lists built here, as without it.
        """
        n = state.n_grains
        one_sided = params.law == "master_slave"  # (one direction per pair culled in)
        if self.domain is None and params.walls.n_walls:
            self.domain = wall_domain(params.walls)
        self._set_period(params, state.dim)
        period = self.period
        radius = self.templates.culling_radius[state.template]
        cand = self.candidates(state.x)
        cap = self.capacity
        if cap is None:
            _, needed = self._prune(state.x, state.active, radius, cand, self.skin, capacity=1,
                                    period=period)
            cap = max(int(math.ceil(1.25 * int(needed))) + 2, state.dim * n if n > 1 else 1)
            dense = self._dense_pairs(state)
            if cap < 0.5 * dense:  # a gas now: room for the packing it may become
                cap = dense
            # the floors of the automatic node-level buffers for that packing (a gas only)
            self._gas = self._gas_sizes(state, dense, one_sided)
            self.capacity = cap
        gas = {}
        pairs, needed = self._prune(state.x, state.active, radius, cand, self.skin, capacity=cap,
                                    period=period)
        if int(needed) > cap:
            new_cap = int(math.ceil(1.25 * int(needed))) + 8
            print(f"[granjax.dem] contact list overflow: {int(needed)} pairs needed, capacity "
                  f"{cap}; reallocating with capacity {new_cap}")
            self.reallocations.append(("pairs", cap, new_cap))
            self._scale_auto(new_cap / cap)
            self.capacity = cap = new_cap
            pairs, needed = self._prune(state.x, state.active, radius, cand, self.skin,
                                        capacity=cap, period=period)
        d = state.dim
        w = params.walls.n_walls
        if old is not None and old.pairs.shape[0] > 0:
            ft = carry_history(pairs, old.pairs, old.ft, n)
            wall_ft = old.wall_ft
        else:
            ft = jnp.zeros((cap, d), state.x.dtype)
            wall_ft = jnp.zeros((n, w, d), state.x.dtype)
        margin = SOFT_MARGIN * params.smooth_eps
        if params.smooth:  # the level-set test bounds the linear lookup only
            lip = 0.0
        else:
            key = float(margin)
            if key not in self._lip:
                self._lip[key] = lookup_lipschitz(self.templates, key, self.node_skin)
            lip = self._lip[key]
        if self.cover_capacity is None or self.block_capacity is None:
            n_blk, cnt = (int(v) for v in self._count_nodes(
                state, pairs, self.templates, smooth_margin=margin + self.node_skin, period=period,
                one_sided=one_sided))
            if self._gas is not None and n_blk < GAS_BLOCK_FILL * self._gas["blocks"]:
                gas = self._gas  # a gas at the node level: room for its packing
            else:
                self._gas = None  # dense enough to size every buffer from what it needs now
            if self.block_capacity is None:
                self.block_capacity = max(int(math.ceil(1.5 * n_blk)) + 16, 32,
                                          BLOCKS_PER_PAIR[d] * cap // (2 if one_sided else 1),
                                          gas.get("blocks", 0))
            if self.cover_capacity is None:
                # nodes per block in reach are a property of the shapes: measured now where
                # enough blocks are in reach, else learned at the first overflow (`grow`)
                per_block = cnt / n_blk if n_blk >= 0.1 * self.block_capacity else 0.0
                self.cover_capacity = max(int(math.ceil(1.5 * cnt)) + 64, 128,
                                          int(math.ceil(per_block * self.block_capacity)),
                                          gas.get("cover", 0))
        n_wall_slots = n * w * -(-self.templates.max_nodes // NODE_BLOCK[state.dim])
        if self.wall_capacity is None:
            # (grain, wall, node block) triples within reach now or after a skin's motion,
            # with room to grow
            cnt = int(self._count_walls(state, self.templates, params.walls, margin + self.skin))
            self.wall_capacity = max(int(math.ceil(1.5 * cnt)) + 16, min(n_wall_slots, 64),
                                     min(gas.get("walls", 0), n_wall_slots))
        wcap = int(min(self.wall_capacity, max(n_wall_slots, 1)))
        wall_nodes, n_wall_nodes = None, None
        if w and defer_lists and self.wall_node_capacity is not None:
            wall_nodes = _unbuilt(fresh_wall_list, state, self.templates, params.walls, margin,
                                  skin=self.node_skin, capacity=wcap,
                                  node_capacity=int(self.wall_node_capacity))
            n_wall_nodes = wall_nodes.count
        elif w:
            most = wcap * NODE_BLOCK[d]  # every node of every triple: cannot overflow
            wbuild = functools.partial(self._wall_list, state, self.templates, params.walls,
                                       margin, self.node_skin, capacity=wcap)
            wall_nodes = wbuild(node_capacity=most)  # cut to length below (as the node list)
            if self.wall_node_capacity is None:
                # room for 1.5 × the nodes within reach now, and at least 2 per triple slot
                # (a settling run's wall contacts deepen and spread; measured on YADE's dense
                # 2:1 ellipsoids: 1.2 listed nodes per triple within reach); a gas, whose
                # triple slots are sized for its packing already: GAS_WALL_NODES per slot
                per_slot = gas.get("wall_nodes_per_triple", 2.0)
                k = min(max(int(math.ceil(1.5 * int(wall_nodes.count))) + 64,
                            int(math.ceil(per_slot * wcap))), most)
                self.wall_node_capacity = k
            k = int(self.wall_node_capacity)
            if k <= most:
                wall_nodes = wall_nodes.replace(row=_cut(wall_nodes.row, k),
                                                node=_cut(wall_nodes.node, k),
                                                good=_cut(wall_nodes.good, k))
            else:
                wall_nodes = wbuild(node_capacity=k)
            n_wall_nodes = wall_nodes.count
        shift = None if period is None else pair_shift(state.x, pairs, period)
        kw = dict(block_capacity=int(self.block_capacity),
                  cover_capacity=int(self.cover_capacity), lip=lip, one_sided=one_sided)
        deferred = defer_lists and self.node_capacity is not None
        nodes = (_unbuilt(fresh_node_list, state, pairs, self.templates, margin, shift,
                          skin=self.node_skin, node_capacity=int(self.node_capacity), **kw)
                 if deferred else None)
        build = functools.partial(self._node_list, state, pairs, self.templates, margin, shift,
                                  self.node_skin, **kw)
        # Built as long as the cover buffer (it cannot overflow) and cut to node_capacity:
        # its first slots are the list of any shorter length (compacted in order), and the
        # builder compiles once per cover capacity, not once per list length as well.
        if not deferred:
            nodes = build(node_capacity=int(self.cover_capacity))
        if self.node_capacity is None:
            cnt = int(nodes.count)
            listed_per_block = (cnt / int(nodes.n_blocks)
                                if int(nodes.n_blocks) >= 0.1 * self.block_capacity else 0.0)
            self.node_capacity = min(max(int(math.ceil(1.5 * cnt)) + 64, 128,
                                         int(math.ceil(listed_per_block * self.block_capacity)),
                                         gas.get("nodes", 0)),
                                     int(self.cover_capacity))
        k = int(self.node_capacity)
        if deferred:
            pass  # (unbuilt at its length)
        elif k <= int(self.cover_capacity):
            nodes = nodes.replace(slot=_cut(nodes.slot, k), node=_cut(nodes.node, k),
                                  good=_cut(nodes.good, k))
        else:  # a user-given list longer than the cover buffer
            nodes = build(node_capacity=k)
        return Contacts(pairs=pairs, ft=ft, wall_ft=wall_ft, x_ref=state.x,
                        skin=jnp.asarray(self.skin, state.x.dtype),
                        n_pairs_needed=needed.astype(jnp.int32),
                        n_nodes_needed=nodes.count, stale=jnp.zeros((), bool),
                        n_walls_needed=jnp.zeros((), jnp.int32),
                        bond=None if old is None else old.bond,
                        n_blocks_needed=nodes.n_blocks, nodes=nodes,
                        n_cover_needed=nodes.n_cover, wall_nodes=wall_nodes,
                        n_wall_nodes_needed=(jnp.zeros((), jnp.int32) if n_wall_nodes is None
                                             else n_wall_nodes),
                        wall_node_capacity=int(self.wall_node_capacity or 0),
                        node_capacity=int(self.node_capacity),
                        cover_capacity=int(self.cover_capacity),
                        block_capacity=int(self.block_capacity),
                        wall_capacity=wcap)

    def device_carry(self):
        """(jax-md neighbour list, cell-box lower corner, upper corner): the chunk's rebuild state."""
        return self._nbrs, self._lo, self._lo + self._box

    def accept(self, nbrs) -> None:
        """Adopt the neighbour list a compiled chunk ended with (after ``device_rebuild``)."""
        self._nbrs = nbrs

    def _dense_pairs(self, state) -> int:
        """Pair slots a dense packing of these grains needs: ½ N c V_ball(2 r̄ + skin) / v̄.

        Bounding spheres within reach per grain where grains fill the space around one
        at density c / v̄ (``DENSE_FILL``, calibrated on packings at rest: see the
        constant). A gas gets this many slots from the start, which spares the run the
        pair-list reallocations (each a recompile) as it packs.
        """
        act = np.asarray(state.active, bool)
        n = int(act.sum())
        if n < 2:
            return 1
        d = state.dim
        tid = np.asarray(state.template)[act]
        r = float(np.mean(np.asarray(self.templates.radius)[tid]))
        v = float(np.mean(np.asarray(self.templates.volume)[tid]))
        ball = math.pi * (2 * r + self.skin) ** 2 if d == 2 else \
            4.0 / 3.0 * math.pi * (2 * r + self.skin) ** 3
        return int(math.ceil(0.5 * n * DENSE_FILL[d] * ball / v))

    def _gas_sizes(self, state, cap: int, one_sided: bool = False) -> dict:
        """Node-level buffer sizes for the packing a run may head for (``GAS_*``; ``cap``: that
        packing's pair slots, `_dense_pairs`): floors of the automatic buffers at the first
        build. ``one_sided`` (``law="master_slave"``): one pair direction is culled in, so
        the block, cover and node floors are halved (the ``GAS_*`` were calibrated on both
        directions of equal grains, which need the same)."""
        d = state.dim
        act = np.asarray(state.active, bool)
        n = max(int(act.sum()), 1)
        per_grain = np.asarray(self.templates.node_mask).sum(-1)[np.asarray(state.template)[act]]
        s = float(np.mean(per_grain)) / GAS_REF_NODES[d] if per_grain.size else 1.0
        f = 0.5 if one_sided else 1.0
        return {"blocks": int(math.ceil(f * GAS_BLOCKS[d] * math.sqrt(s) * cap)),
                "cover": int(math.ceil(f * GAS_COVER[d] * s * cap)),
                "nodes": int(math.ceil(f * GAS_NODES[d] * s * math.sqrt(cap * n))),
                "walls": int(math.ceil(GAS_WALLS[d] * s ** 0.75 * n ** ((d - 1) / d))),
                "wall_nodes_per_triple": GAS_WALL_NODES[d] * s ** 0.25}

    def _scale_auto(self, factor: float) -> None:
        """The pair list grew by ``factor``: grow the automatic narrow-phase buffers with it
        (the chunk recompiles for the new pair capacity anyway)."""
        for kind, attr in (("nodes", "node_capacity"), ("cover", "cover_capacity"),
                           ("blocks", "block_capacity")):
            if self.auto[kind] and getattr(self, attr) is not None:
                setattr(self, attr, int(math.ceil(factor * getattr(self, attr))))

    def grow(self, n_nodes: int, n_blocks: int | None, n_walls: int,
             n_cover: int | None = None, n_wall_nodes: int | None = None) -> bool:
        """Grow the node / cover / block / wall buffers that the needs of a chunk overflow;
        True if any.

        An overflowed buffer gets 1.5 × the need. Automatic buffers (not sized by the
        user) grow further, as every growth recompiles the chunk: the node and cover
        buffers to their nodes per block just measured × the block buffer, the wall buffer
        at least doubles, and an automatic buffer filled over ¾ grows along with any other
        (one recompile instead of two).
        """
        opt = lambda v: None if v is None else int(v)
        need = {"nodes": int(n_nodes), "cover": opt(n_cover), "blocks": opt(n_blocks),
                "walls": int(n_walls), "wall_nodes": opt(n_wall_nodes)}
        if self.wall_node_capacity is None:
            need["wall_nodes"] = None  # (no walls: no wall list)
        attr = {"nodes": "node_capacity", "cover": "cover_capacity", "blocks": "block_capacity",
                "walls": "wall_capacity", "wall_nodes": "wall_node_capacity"}
        what = {"nodes": "narrow-phase node list overflow: {} nodes needed",
                "cover": "narrow-phase cover buffer overflow: {} nodes passed the cover test",
                "blocks": "narrow-phase block buffer overflow: {} node blocks needed",
                "walls": "wall-phase buffer overflow: {} (grain, wall, node block) triples "
                         "within reach",
                "wall_nodes": "wall-phase node list overflow: {} nodes needed"}
        pad = {"nodes": 64, "cover": 64, "blocks": 16, "walls": 16, "wall_nodes": 64}
        kinds = ("blocks", "cover", "nodes", "walls", "wall_nodes")
        over = [k for k in kinds if need[k] is not None and need[k] > getattr(self, attr[k])]
        if not over:
            return False
        full = [k for k in kinds if k not in over and self.auto[k]
                and need[k] is not None and need[k] > 0.75 * getattr(self, attr[k])]
        for k in over + full:
            old = getattr(self, attr[k])
            new = int(math.ceil(1.5 * need[k])) + pad[k]
            if self.auto[k] and k in ("walls", "wall_nodes"):
                new = max(new, 2 * old)
            if self.auto[k] and k in ("nodes", "cover") and need["blocks"]:
                blocks = max(self.block_capacity,
                             int(math.ceil(1.5 * need["blocks"])) + pad["blocks"]
                             if "blocks" in over + full else 0)
                new = max(new, int(math.ceil(need[k] / need["blocks"] * blocks)))
            if k in over:
                print(f"[granjax.dem] {what[k].format(need[k])}, capacity {old}; "
                      f"reallocating with capacity {new}")
            self.reallocations.append((k, old, new))
            setattr(self, attr[k], new)
        return True


#: `_unbuilt`'s list shapes by abstract signature: tracing the builder for them took ~0.27 s
#: per list, twice at every `dem.run` call (2:1 ellipsoids, N = 100), for the same shapes.
_UNBUILT_SHAPES: dict = {}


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


def _unbuilt(fresh, *args, **kw):
    """The list ``fresh(*args, **kw)`` would build (`fresh_node_list`, `fresh_wall_list`;
    ``skin`` and, for the node list, ``lip`` given by keyword), unbuilt: its leaves' shapes
    and dtypes (`jax.eval_shape`: traced, not compiled, once per abstract signature) filled
    with zeros, so ``valid`` is False and the needs 0, with the skin and the Lipschitz
    bound that the in-program rebuild reads. Its pytree type equals a built list's, so a
    program compiled for one serves the other."""
    key = _abstract_key(fresh, args, kw)
    shapes = _UNBUILT_SHAPES.get(key)
    if shapes is None:
        shapes = jax.eval_shape(functools.partial(fresh, **kw), *args)
        if len(_UNBUILT_SHAPES) >= 64:  # bounded: a long study sees many buffer sizes
            _UNBUILT_SHAPES.clear()
        _UNBUILT_SHAPES[key] = shapes
    out = jax.tree_util.tree_map(lambda sd: jnp.asarray(np.zeros(sd.shape, sd.dtype)), shapes)
    out = out.replace(skin=jnp.asarray(np.asarray(kw["skin"], shapes.skin.dtype)))
    if "lip" in kw:
        lip = 0.0 if kw["lip"] is None else kw["lip"]
        out = out.replace(lip=jnp.asarray(np.asarray(lip, shapes.lip.dtype)))
    return out


def _cut(a, k: int):
    """The first k entries of a device array, cut on the host: an eager slice would compile
    one small program per shape, and each compiled program holds ~1,000 memory maps on the
    CPU (a long test session reached the kernel's limit)."""
    return jnp.asarray(np.asarray(a)[:k])


def wall_domain(walls):
    """(lo, hi) [d] of the region the walls enclose along each axis (NaN where unbounded).

    Axis-aligned planes bound their axis; a circle (2D) or an axis-aligned cylinder or
    frustum (3D) with grains inside bounds the axes across it. Used as the cell box of
    the neighbour list, so grains that spread inside their container never force a
    reallocation.
    """
    kind, point = np.asarray(walls.kind), np.asarray(walls.point)
    axis, inside = np.asarray(walls.axis), np.asarray(walls.inside)
    rad = np.maximum(np.asarray(walls.radius), np.asarray(walls.radius_top))
    d = point.shape[1]
    lo, hi = np.full(d, -np.inf), np.full(d, np.inf)
    for w in range(kind.shape[0]):
        k = int(np.argmax(np.abs(axis[w])))
        aligned = abs(abs(axis[w, k]) - 1.0) < 1e-12
        if kind[w] == walls_mod.PLANE and aligned:
            if axis[w, k] > 0:
                lo[k] = max(lo[k], point[w, k])
            else:
                hi[k] = min(hi[k], point[w, k])
        elif kind[w] != walls_mod.PLANE and inside[w] > 0 and (d == 2 or aligned):
            across = [a for a in range(d) if d == 2 or a != k]
            for a in across:
                lo[a] = max(lo[a], point[w, a] - rad[w])
                hi[a] = min(hi[a], point[w, a] + rad[w])
    ok = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
    return np.where(ok, lo, np.nan), np.where(ok, hi, np.nan)


def device_rebuild(state, contacts: Contacts, nbrs, lo, hi, radius, period=None):
    """The contact-list rebuild of `BroadPhase.build` inside a compiled chunk (pure, jittable).

    Returns (contacts, nbrs, ok). On ``ok`` the list is rebuilt at ``state.x``
    with the tangential history carried over by (i, j) key; otherwise (the
    jax-md buffer or the pair capacity would overflow, or an active grain left
    the cell box) both are returned unchanged and the host must rebuild.
    ``n_nodes_needed`` / ``n_walls_needed`` keep their maxima since the last
    host build (a conservative overflow check). ``period`` (static, =
    ``params.period``): along periodic axes the positions are wrapped into the
    cell box for jax-md, so a grain never leaves it there.
    """
    x = state.x
    n = x.shape[0]
    box_ok = (x >= lo) & (x < hi)
    if period is not None:
        box_ok = box_ok | jnp.asarray(periodic_mod.periodic_axes(period))
    inside = jnp.all(jnp.where(state.active[:, None], box_ok, True))
    nb = nbrs.update(periodic_mod.to_cell(x, lo, period))
    cap = contacts.capacity
    pairs, needed = _prune_pairs(x, state.active, radius, nb.idx, contacts.skin, capacity=cap,
                                 period=period)
    ok = inside & (jnp.asarray(nb.did_buffer_overflow) == 0) & (needed <= cap)
    ft = carry_history(pairs, contacts.pairs, contacts.ft, n)
    new = contacts.replace(pairs=pairs, ft=ft, x_ref=x, n_pairs_needed=needed.astype(jnp.int32),
                           stale=jnp.zeros((), bool))
    if contacts.nodes is not None:  # the node list indexes the old pairs: the next step rebuilds it
        new = new.replace(nodes=contacts.nodes.replace(valid=jnp.zeros((), bool)))
    pick = lambda a, b: jax.tree_util.tree_map(lambda u, v: jnp.where(ok, u, v), a, b)
    return pick(new, contacts), pick(nb, nbrs), ok


# ------------------------------------------------------------------------------ narrow phase
def _sq_dist(a, b):
    """|a − b|² over the last (coordinate) axis, summed component by component: an elementwise
    loop for XLA on the CPU, where a reduction over a trailing axis of 2 or 3 is not vectorised."""
    out = 0.0
    for k in range(a.shape[-1]):
        diff = a[..., k] - b[..., k]
        out = out + diff * diff
    return out


def _rotate(r, v, transpose: bool = False):
    """R v (or Rᵀ v) for stacked R [..., d, d] and v [..., d], component by component."""
    d = v.shape[-1]
    el = (lambda a, b: r[..., b, a]) if transpose else (lambda a, b: r[..., a, b])
    return jnp.stack([sum(el(a, b) * v[..., b] for b in range(d)) for a in range(d)], -1)


def _node_blocks(templates):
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


def _pair_frames(state, pairs, templates, frames, margin, shift=None):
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
    fq = jax.lax.stop_gradient(frames[q])
    dvec = jnp.einsum("pkba,pkb->pka", fq, rel)  # [P, 2, d]
    reach = jax.lax.stop_gradient(templates.culling_radius[th]) + margin
    cover = None
    if templates.cover_center is not None:
        fh = jax.lax.stop_gradient(frames[hgr])
        cc = templates.cover_center[th]  # [P, 2, S, d] host body frame
        a = jnp.einsum("pkba,pkbc->pkac", fq, fh)  # R_qᵀ R_h
        cq = dvec[:, :, None, :] + jnp.einsum("pkac,pksc->pksa", a, cc)
        cover = (cq, templates.cover_radius[th] + margin)
    return q, hgr, th, tq, valid, dvec, reach, cover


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


def _cull_blocks(state, pairs, templates, frames, margin, shift=None, one_sided: bool = False):
    """Block mask [P, 2, K]: the bounding sphere of a block of the query's nodes reaches the
    host (its bounding sphere and its cover), and the per-pair data for the node test.
    ``one_sided``: the slave direction only (`slave_direction`)."""
    q, hgr, th, tq, valid, dvec, reach, cover = _pair_frames(state, pairs, templates, frames,
                                                            margin, shift)
    _, _, centre, rho = _node_blocks(templates)
    cen, r = centre[tq], rho[tq]  # [P, 2, K, d], [P, 2, K]
    lim = reach[..., None] + r  # [P, 2, K]
    mask = _sq_dist(cen, dvec[:, :, None, :]) < lim * lim
    if cover is not None:
        cq, cr = cover
        rr = cr[:, :, None, :] + r[..., None]  # [P, 2, K, S]
        d2 = _sq_dist(cen[:, :, :, None, :], cq[:, :, None, :, :])
        mask = mask & jnp.any((d2 < rr * rr) & (rr > 0), -1)
    mask = mask & (r >= 0) & valid[:, None, None]
    if one_sided:
        side = jnp.arange(2, dtype=jnp.int32)[None, :] == slave_direction(state, pairs,
                                                                          templates)[:, None]
        mask = mask & side[:, :, None]
    return mask, (q, hgr, th, tq, dvec, reach, cover)


def _node_test(p, nmask, dvec, reach, cover):
    """Node mask for query-frame nodes p [R, B, d] of rows with dvec [R, d], reach [R] and
    cover ([R, S, d], [R, S]) (or None): inside the host's bounding sphere and its cover."""
    ok = _sq_dist(p, dvec[:, None, :]) < (reach * reach)[:, None]
    if cover is not None:
        cq, cr = cover
        d2 = _sq_dist(p[:, :, None, :], cq[:, None, :, :])  # [R, B, S]
        ok = ok & jnp.any(d2 < (cr * cr)[:, None, :], -1)
    return ok & nmask


def count_culled(state, pairs, templates, smooth_margin: float = 0.0, period=None,
                 one_sided: bool = False):
    """(blocks, nodes) that survive the narrow phase's culling (sizes its two buffers)."""
    shift = None if period is None else pair_shift(state.x, pairs, period)
    bmask, (q, hgr, th, tq, dvec, reach, cover) = _cull_blocks(
        state, pairs, templates, _frames(state), smooth_margin, shift, one_sided)
    nb, mb, _, _ = _node_blocks(templates)
    p, _, k = bmask.shape
    b = nb.shape[2]
    rows = lambda a: jnp.repeat(a.reshape((p * 2,) + a.shape[2:]), k, axis=0)
    cov = None if cover is None else (rows(cover[0]), rows(cover[1]))
    pts = nb[tq].reshape(p * 2 * k, b, -1)
    nm = _node_test(pts, mb[tq].reshape(p * 2 * k, b), rows(dvec), rows(reach), cov)
    nm = nm & bmask.reshape(-1)[:, None]
    return jnp.sum(bmask).astype(jnp.int32), jnp.sum(nm).astype(jnp.int32)


def _compact_rows(flags, size: int):
    """Row-major positions of the True entries of ``flags`` [R, B] in ``size`` slots:
    (row [size], column [size], good [size]) — the order of ``jnp.nonzero`` on the flattened
    flags, found in two levels: a slot's row from the rows' running counts (its rows'
    starts scattered, then a running max), its column from the row's own running count.
    Only R entries are scattered instead of R·B (measured on the CPU: 0.53 against 0.74 ms
    for 47.6k block flags into 6.7k slots, 1.0 against 1.5 ms for 107k node flags into
    25k slots)."""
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


def _listed_points(state, pairs, templates, frames, slot, node, shift=None):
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
    r_s = _rotate(frames[query], p_s)  # the node about its grain's centre, world frame
    y_s = _rotate(frames[host], xq + r_s - x_h, transpose=True)
    return dict(pair=pair, direction=direction, host=host, query=query, tq=tq_s, th=th_s,
                r=r_s, y=y_s)


def build_node_list(state, pairs, templates, margin, shift, block_capacity: int,
                    cover_capacity: int, node_capacity: int, phi_cut=None,
                    one_sided: bool = False):
    """The narrow phase's culling: (slot, node, good, n_blocks, n_cover, count) of the nodes
    that may touch their host within ``margin`` (see `narrow_phase`); ``shift`` [P, d] or
    None. ``phi_cut``: also drop the nodes whose host Φ (linear lookup) is ≥ phi_cut.
    ``one_sided``: only the slave direction of each pair (`slave_direction`)."""
    frames = _frames(state)
    bmask, (q, hgr, th, tq, dvec, reach, cover) = _cull_blocks(state, pairs, templates, frames,
                                                              margin, shift, one_sided)
    nb, mb, _, _ = _node_blocks(templates)
    p, _, kb = bmask.shape
    bsz = nb.shape[2]
    m = templates.max_nodes
    d = state.dim
    # stage 1: compact the blocks that can reach their host
    n_blocks = jnp.sum(bmask).astype(jnp.int32)
    brow, bk, bgood = _compact_rows(bmask.reshape(p * 2, kb), block_capacity)
    tq_b = tq.reshape(-1)[brow]
    cov_b = None if cover is None else (cover[0].reshape((p * 2,) + cover[0].shape[2:])[brow],
                                        cover[1].reshape(p * 2, -1)[brow])
    nmask = _node_test(nb[tq_b, bk], mb[tq_b, bk] & bgood[:, None], dvec.reshape(-1, d)[brow],
                       reach.reshape(-1)[brow], cov_b)  # [bcap, B]
    # stage 2: compact the nodes inside the host's bounding sphere and cover
    n_cover = jnp.sum(nmask).astype(jnp.int32)
    bslot, col, good = _compact_rows(nmask, cover_capacity)
    slot = brow[bslot]  # index into [P * 2]
    node = jnp.minimum(bk[bslot] * bsz + col, m - 1)
    if phi_cut is None:
        keep = good
    else:  # stage 3: the host's level set at the node (one lookup per node, at the build)
        pts = _listed_points(jax.lax.stop_gradient(state), pairs, templates,
                             jax.lax.stop_gradient(frames), slot, node,
                             None if shift is None else jax.lax.stop_gradient(shift))
        table = (coefficient_table(templates)
                 if use_coefficient_table(templates, cover_capacity) else None)
        phi_s, _ = phi_lookup_linear(templates, pts["th"], pts["y"], table)
        keep = good & (jax.lax.stop_gradient(phi_s) < phi_cut)
    # stage 3 (or the identity): compact the nodes kept into the list
    count = jnp.sum(keep).astype(jnp.int32)
    row, _, good = _compact_rows(keep[:, None], node_capacity)
    return slot[row], node[row], good, n_blocks, n_cover, count


def _rotation_chord(q, q_ref):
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
    moved = (jnp.sqrt(_sq_dist(x, nodes.x_ref))
             + _rotation_chord(q, nodes.q_ref) * r)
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
    slot, node, good, n_blocks, n_cover, count = build_node_list(
        state, pairs, templates, margin + skin, shift, block_capacity, cover_capacity,
        node_capacity, phi_cut=cut, one_sided=one_sided)
    return NodeList(slot=slot, node=node, good=good, x_ref=jax.lax.stop_gradient(state.x),
                    q_ref=jax.lax.stop_gradient(state.orientation), active_ref=state.active,
                    valid=jnp.ones((), bool), count=count, n_blocks=n_blocks, skin=skin,
                    n_cover=n_cover, lip=lip, one_sided=one_sided)


def _evaluate_once(pred, fn, *args):
    """fn(*args), evaluated into buffers once: a `lax.cond` on ``pred`` (true at run time;
    the other branch gives zeros). XLA on the CPU removes `optimization_barrier` before
    fusion and fuses cheap elementwise producers into each of their consumers, recomputing
    them there; a conditional's branches are not fused into its users. Under `vmap` with a
    batched ``pred`` the conditional becomes a select and this guarantee is lost (the
    values are the same)."""
    shapes = jax.eval_shape(fn, *args)
    return jax.lax.cond(pred, fn, lambda *a: jax.tree.map(
        lambda sd: jnp.zeros(sd.shape, sd.dtype), shapes), *args)


def narrow_phase(state, contacts: Contacts, templates, params) -> PairGeometry:
    """Elastic normal contact of every candidate pair (node or point law; SPEC D1–D2).

    Periodic axes: j is taken at its image nearest i, x_j + s (s = `pair_shift`, returned
    in ``shift``): both directions' transforms, the contact points (near x_i) and the
    torque arms of j use it.

    Culling in three stages (`build_node_list`): blocks of B consecutive nodes
    (`_node_blocks`) whose bounding sphere cannot reach the host are dropped and the rest
    compacted into ``block_capacity`` slots; their nodes are tested one by one (inside the
    host's bounding sphere and, with a `solid_cover`, one of its cover spheres) and
    compacted into ``cover_capacity`` slots; a linear lookup of the host's level set at
    those keeps the nodes below margin + L·skin in ``node_capacity`` slots. A node that
    passes the node test is in a block that passes the block test (triangle inequality),
    so the survivors — and their order — are exactly those of a node-by-node test.

    The survivors are kept in ``contacts.nodes`` (a `NodeList` culled with an extra
    margin, its skin) and reused while no grain has moved far; the culling runs only
    when the list is stale (`node_list_stale`), and the list used is returned in
    ``nodes``. With ``contacts.nodes`` None the culling runs at every evaluation.
    Listed nodes beyond the contact margin add exact zeros, so the forces do not
    depend on the list's skin. ``law="master_slave"`` culls in only each pair's slave
    direction (`slave_direction`); a list culled for the other rule is culled afresh.
    """
    frames = _frames(state)
    margin = SOFT_MARGIN * params.smooth_eps
    periodic = params.period is not None
    shift = pair_shift(state.x, contacts.pairs, params.period)  # zeros if not periodic
    pshift = shift if periodic else None
    p = contacts.pairs.shape[0]
    d = state.dim
    cap = contacts.node_capacity
    ccap = contacts.cover_capacity
    one_sided = params.law == "master_slave"
    nl = contacts.nodes
    if nl is None or nl.slot.shape[0] != cap or nl.one_sided != one_sided:
        # no list, one of another size or one culled for the other rule: cull now
        skin = 0.0 if nl is None else nl.skin
        lip = (0.0 if params.smooth else 1.0) if nl is None else nl.lip
        nl = fresh_node_list(state, contacts.pairs, templates, margin, pshift, skin,
                             contacts.block_capacity, ccap, cap, lip, one_sided)
    else:
        nl = jax.lax.cond(
            node_list_stale(state, nl, templates),
            lambda old: fresh_node_list(state, contacts.pairs, templates, margin, pshift,
                                        old.skin, contacts.block_capacity, ccap, cap, old.lip,
                                        one_sided),
            lambda old: old, nl)
    slot, node, good = nl.slot, nl.node, nl.good
    n_blocks, count = nl.n_blocks, nl.count
    pts = _listed_points(state, contacts.pairs, templates, frames, slot, node, pshift)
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
        f_h = frames[host[rows]]
        return [sum(f_h[:, a, b] * g[b] for b in range(d)) for a in range(d)]

    # Materialise the host-frame points: otherwise XLA fuses the gathers and transforms
    # that make them into each of the 2^d corner gathers of the lookup (measured slower
    # on the CPU without it, although the barrier itself is gone from the compiled code).
    y_s = jax.lax.optimization_barrier(y_s)
    if params.law == "node":
        # The node law reads Φ and the normal in every column of its segment sum: fused
        # there, XLA on the CPU recomputed the interpolation in each column. Evaluated
        # once into buffers instead where the buffer is large enough to repay the
        # conditional's compile time (docs/benchmarks.md, session 8).
        def world_lookup(y):
            ph, g = lookup(y)
            return ph, tuple(to_world(g))

        if cap >= EVALUATE_ONCE_MIN_NODES:
            # packed into one [d + 1, S] buffer: one fusion computes Φ and the d normal
            # columns together (returned as d + 1 arrays, XLA on the CPU gave each its own
            # fusion, every one redoing the interpolation: 16 fusions in the branch, now 8)
            def packed_lookup(y):
                ph, g = world_lookup(y)
                return jnp.stack((ph,) + g)

            packed = _evaluate_once(count >= 0, packed_lookup, y_s)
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
        t, dtdp, e_dens = laws.traction(pen, params.k_n, params.hertz_exponent)
        active_w = jnp.where(good, 0.5 * w_s, 0.0)
        on = (jax.nn.sigmoid(-phi_s / params.smooth_eps) if params.smooth_eps > 0
              else (pen > 0).astype(pen.dtype))
        tw = t * active_w
        sgn = jnp.where(direction == 0, 1.0, -1.0)
        f_i = [sgn * tw * n_c[a] for a in range(d)]  # force on grain i, per column
        fabs = tw * laws.safe_sqrt(sum(c * c for c in n_c))
        arm = [r_s[:, a] + 0.5 * pen * n_c[a] for a in range(d)]  # c_s − x_query
        if d == 2:
            cxf = [arm[0] * f_i[1] - arm[1] * f_i[0]]
        else:
            cxf = [arm[(a + 1) % 3] * f_i[(a + 2) % 3] - arm[(a + 2) % 3] * f_i[(a + 1) % 3]
                   for a in range(3)]
        # One segment sum of every per-node column, per pair direction (seven separate
        # sums over the pairs cost 8 of the 15.7 ms of the node-law ellipsoid narrow phase
        # on the CPU). Arms about the query grain's centre (a grain size: no cancellation
        # in float32); with r = x_j − x_i and per direction a = 0 (query i), 1 (query j):
        # τ_i = Σ_a A_a + r × F_1, τ_j = −Σ_a A_a + r × F_0, A_a = Σ arm × f_i, F_a = Σ f_i.
        cols = jax.ops.segment_sum(
            jnp.stack(f_i + [fabs] + [fabs * a for a in arm] + cxf
                      + [dtdp * on * active_w, e_dens * active_w], 1),
            slot, num_segments=2 * p, indices_are_sorted=True).reshape(p, 2, -1)
        f_dir, fs_dir, b_dir = cols[..., :d], cols[..., d], cols[..., d + 1:2 * d + 1]
        a_sum = cols[..., 2 * d + 1:-2].sum(1)
        a_sum = a_sum[:, 0] if d == 2 else a_sum
        r = xj - xi
        f_el = f_dir.sum(1)
        ti = a_sum + cross(r, f_dir[:, 1])
        tj = cross(r, f_dir[:, 0]) - a_sum
        fsum = fs_dir.sum(1)
        point = jnp.where((fsum > 0)[:, None], xi + (b_dir.sum(1) + fs_dir[:, 1:] * r)
                          / jnp.where(fsum > 0, fsum, 1.0)[:, None], 0.0)
        k_eff, energy = cols[..., -2].sum(1), cols[..., -1].sum(1)
        dmax = jax.ops.segment_max(pen, slot, num_segments=2 * p, indices_are_sorted=True)
        dmax = jnp.maximum(dmax, 0.0).reshape(p, 2)
        delta = dmax.mean(1)
    else:  # point laws: the single deepest node, bare spring k_n δ
        # (master_slave: the list holds the slave's nodes only, `NodeList.one_sided`)
        dmax = jax.ops.segment_max(pen, pair, num_segments=p, indices_are_sorted=True)
        dmax = jnp.maximum(dmax, 0.0)
        is_max = good & (pen > 0) & (pen >= dmax[pair])
        idx = jnp.arange(cap)
        first = jax.ops.segment_min(jnp.where(is_max, idx, cap), pair, num_segments=p,
                                    indices_are_sorted=True)
        has = first < cap
        fc = jnp.minimum(first, cap - 1)
        delta = jnp.where(has, dmax, 0.0)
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
            nn = _rotate(frames[query[fc]], gq)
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
                        torque_j=tj, energy=energy, n_nodes=count, shift=shift,
                        n_blocks=n_blocks, nodes=nl, n_cover=nl.n_cover)


def _wall_reach(state, templates, walls, margin):
    """[N, W, K] bool: block k of grain i can reach wall w (its bounding sphere's centre is
    closer than its radius + margin to the wall surface, or behind it).

    Every wall's signed distance is 1-Lipschitz (planes, cylinders, and frustums, whose
    distance is measured along the generator's normal), so a node within ρ_k of the block
    centre c_k has s ≥ s(c_k) − ρ_k: blocks that fail the test hold no node within the
    margin of the wall.
    """
    _, _, centre, rho = _node_blocks(templates)
    frames = jax.lax.stop_gradient(_frames(state))
    x = jax.lax.stop_gradient(state.x)
    cen = x[:, None, :] + _rotate(frames[:, None], centre[state.template])  # [N, K, d]
    s, _ = jax.vmap(lambda wall: jax.vmap(jax.vmap(lambda p: walls_mod.signed_distance(wall, p)))(
        cen))(walls)  # [W, N, K]
    r = rho[state.template]  # [N, K]
    ok = (s < (r + margin)[None]) & (r >= 0)[None] & state.active[None, :, None]
    return jnp.transpose(ok, (1, 0, 2))


def count_wall_candidates(state, templates, walls, margin):
    """Number of (grain, wall, node block) triples within reach (sizes the wall-phase buffer)."""
    if walls.n_walls == 0:
        return jnp.zeros((), jnp.int32)
    return jnp.sum(_wall_reach(state, templates, walls, margin)).astype(jnp.int32)


def build_wall_list(state, templates, walls, margin, skin, capacity: int, node_capacity: int):
    """(row, node, good, n_triples, count) of the wall phase's node list (see `WallList`)."""
    n, d = state.x.shape
    nw = walls.n_walls
    within = _wall_reach(state, templates, walls, margin + 0.5 * skin)  # [N, W, K]
    kb = within.shape[2]
    n_triples = jnp.sum(within).astype(jnp.int32)
    cap = max(min(int(capacity), n * nw * kb), 1)
    trow, bk, tgood = _compact_rows(within.reshape(n * nw, kb), cap)  # trow = g·W + w
    nb, mb, _, _ = _node_blocks(templates)
    gi = trow // nw
    tg = state.template[gi]
    frames = jax.lax.stop_gradient(_frames(state))
    x = jax.lax.stop_gradient(state.x)
    xw = x[gi][:, None, :] + _rotate(frames[gi][:, None], nb[tg, bk])  # [cap, B, d]
    wall_k = jax.tree_util.tree_map(lambda a: a[trow % nw], walls)
    s, _ = jax.vmap(lambda wall, pts: jax.vmap(lambda p: walls_mod.signed_distance(wall, p))(pts)
                    )(wall_k, xw)  # [cap, B]
    keep = mb[tg, bk] & tgood[:, None] & (jax.lax.stop_gradient(s) < margin + 0.5 * skin)
    count = jnp.sum(keep).astype(jnp.int32)
    slot, col, good = _compact_rows(keep, node_capacity)
    bsz = nb.shape[2]
    node = jnp.minimum(bk[slot] * bsz + col, templates.max_nodes - 1)
    row = jnp.where(good, trow[slot], n * nw)
    return row, node, good, n_triples, count


def fresh_wall_list(state, templates, walls, margin, skin, capacity: int,
                    node_capacity: int) -> WallList:
    """A `WallList` built at ``state`` with culling margin ``margin`` + ``skin``/2."""
    skin = jnp.asarray(skin, state.x.dtype)
    row, node, good, n_triples, count = build_wall_list(state, templates, walls, margin, skin,
                                                        capacity, node_capacity)
    return WallList(row=row, node=node, good=good, x_ref=jax.lax.stop_gradient(state.x),
                    q_ref=jax.lax.stop_gradient(state.orientation), active_ref=state.active,
                    walls_ref=walls, valid=jnp.ones((), bool), count=count,
                    n_triples=n_triples, skin=skin)


def wall_list_stale(state, wl: WallList, templates, walls):
    """[] bool: ``wl`` cannot be trusted at ``state`` with ``walls`` (see `WallList`)."""
    changed = jnp.zeros((), bool)
    for a, b in zip(jax.tree_util.tree_leaves(walls), jax.tree_util.tree_leaves(wl.walls_ref)):
        changed = changed | jnp.any(a != b)
    return node_list_stale(state, wl, templates) | changed



def wall_phase(state, templates, params, capacity: int, node_capacity: int | None = None,
               wall_list: WallList | None = None) -> PairGeometry:
    """Elastic normal contact of every grain with every wall, [N, W] (same traction law).

    The nodes evaluated are those of a `WallList` (``wall_list``, rebuilt here inside a
    `lax.cond` when it is stale; None: culled afresh with no skin): the node blocks that
    can reach a wall (`_wall_reach`) compacted into ``capacity`` (grain, wall, block)
    triples, and their nodes within the skin of their wall into ``node_capacity`` slots.
    Results are reduced per (grain, wall) by sorted segment sums (zeros for pairs out of
    reach). ``n_nodes`` / ``n_blocks`` hold the triples / nodes needed at the build (>
    capacity: overflow, handled by the driver), ``nodes`` the list used.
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
        lst = jax.lax.cond(wall_list_stale(state, lst, templates, wl),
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
    frames = _frames(state)
    rw = _rotate(frames[gi], p_s)  # [C, d] about the grain's centre
    xw = state.x[gi] + rw
    wall_k = jax.tree_util.tree_map(lambda a: a[wi], wl)
    s, nrm = jax.vmap(walls_mod.signed_distance)(wall_k, xw)  # [C], [C, d]
    pen = jnp.where(good, laws.penetration(s, params.smooth_eps), 0.0)
    npair = n * nw
    seg = lambda v: jax.ops.segment_sum(v, row, num_segments=npair + 1,
                                        indices_are_sorted=True)[:npair]
    if params.law == "node":
        t, dtdp, e_dens = laws.traction(pen, params.k_n, params.hertz_exponent)
        wgt = jnp.where(good, weight, 0.0)
        on = (jax.nn.sigmoid(-s / params.smooth_eps) if params.smooth_eps > 0
              else (pen > 0).astype(pen.dtype))
        tw = t * wgt
        f = [tw * nrm[:, a] for a in range(d)]
        arm = [rw[:, a] + 0.5 * pen * nrm[:, a] for a in range(d)]  # contact point − centre
        fabs = tw * laws.safe_sqrt(sum(nrm[:, a] * nrm[:, a] for a in range(d)))
        if d == 2:
            tq = [arm[0] * f[1] - arm[1] * f[0]]
        else:
            tq = [arm[(a + 1) % 3] * f[(a + 2) % 3] - arm[(a + 2) % 3] * f[(a + 1) % 3]
                  for a in range(3)]
        # one segment sum of every per-node column (one pass over the sorted list)
        cols = seg(jnp.stack(f + [fabs] + [fabs * a for a in arm] + tq
                             + [dtdp * on * wgt, e_dens * wgt], 1))
        f_el, fsum = cols[:, :d], cols[:, d]
        xgw = jnp.repeat(state.x, nw, axis=0)  # the grain of each (grain, wall) row
        point = jnp.where((fsum > 0)[:, None], xgw + cols[:, d + 1:2 * d + 1]
                          / jnp.where(fsum > 0, fsum, 1.0)[:, None], 0.0)
        ti = cols[:, 2 * d + 1:-2]
        ti = ti[:, 0] if d == 2 else ti
        k_eff, energy = cols[:, -2], cols[:, -1]
        delta = jax.ops.segment_max(pen, row, num_segments=npair + 1,
                                    indices_are_sorted=True)[:npair]
        delta = jnp.maximum(delta, 0.0)
    else:  # point law: the deepest node of the (grain, wall) pair (the first one on ties)
        dmax = jax.ops.segment_max(pen, row, num_segments=npair + 1, indices_are_sorted=True)
        idx = jnp.arange(cap)
        first = jax.ops.segment_min(jnp.where(good & (pen >= dmax[row]), idx, cap), row,
                                    num_segments=npair + 1, indices_are_sorted=True)[:npair]
        # (a listed pair that does not touch gets zeros, whatever the list's skin)
        has = (first < cap) & (dmax[:npair] > 0)
        fc = jnp.minimum(first, cap - 1)
        delta = jnp.where(has, dmax[:npair], 0.0)
        nk, xk = nrm[fc], xw[fc]
        f_el = jnp.where(has[:, None], params.k_n * delta[:, None] * nk, 0.0)
        point = jnp.where(has[:, None], xk + 0.5 * delta[:, None] * nk, 0.0)
        ti = cross(point - jnp.repeat(state.x, nw, axis=0), f_el)
        k_eff = jnp.where(delta > 0, params.k_n, 0.0)
        energy = 0.5 * params.k_n * delta * delta
    back = lambda v: v.reshape((n, nw) + v.shape[1:])
    ti = back(ti)
    return PairGeometry(f_el=back(f_el), k_eff=back(k_eff), delta=back(delta), point=back(point),
                        torque_i=ti, torque_j=jnp.zeros_like(ti), energy=back(energy),
                        n_nodes=lst.n_triples, n_blocks=lst.count, nodes=lst)
