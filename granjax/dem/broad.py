"""Broad phase: candidate grain pairs from jax-md's neighbour list, pruned and compacted into a
sorted, fixed-capacity `Contacts` list (capabilities D1).

jax-md's ``partition.neighbor_list`` (OrderedSparse, cell list, free space or the minimum
image on periodic axes) over the grain centroids with cutoff 2·max culling radius + skin
gives candidate pairs i < j; `prune_pairs` (`granjax.dem.pairlist`) keeps those whose
bounding spheres are closer than r_i + r_j + skin and sorts them by key i·N + j. A list
built from positions x_ref stays valid while no grain moved more than skin/2 (the step
sets ``stale``).

`BroadPhase` is the host-side owner of the jax-md list and of the buffer sizes
(`Capacities`, sized by the rules of `granjax.dem.sizing`); `device_rebuild`
(`granjax.dem.pairlist`, re-exported here with `prune_pairs`) is its rebuild as a pure
function for the run's compiled chunk. Overflow is never silent: the needs are
recorded in `Contacts.needs`, and the host reallocates (`BroadPhase.grow`, `build`).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math

import numpy as np
import jax
import jax.numpy as jnp

from granjax.dem import jaxmd_modules, sizing
from granjax.dem import periodic as periodic_mod
from granjax.dem import walls as walls_mod
from granjax.dem.contacts import Capacities, Contacts, Needs, carry_history
from granjax.dem.culling import (SOFT_MARGIN, count_culled, count_wall_candidates, cut,
                                 fresh_node_list, fresh_wall_list, unbuilt)
from granjax.dem.lookup import lookup_lipschitz
from granjax.dem.pairlist import device_rebuild, prune_pairs  # noqa: F401 (re-exported)
from granjax.shape.templates import NODE_BLOCK

log = logging.getLogger("granjax.dem")

NODE_SKIN_FRACTION = 0.25  # node-list margin / pair skin (see BroadPhase)
#: jax-md's capacity multiplier for the cell and neighbour lists (`neighbor_fns`,
#: `BroadPhase.sized_list`).
CELL_MULTIPLIER = 1.5


@functools.lru_cache(maxsize=64)
def neighbor_fns(box: tuple, cutoff: float, x64: bool, period: tuple | None = None):
    """jax-md neighbour-list functions for a cell box, cutoff and period, cached: equal boxes
    give the same function objects, so a compiled chunk that carries the list is reused across
    runs. The dict holds the cell-list functions of each cell capacity (see
    `BroadPhase.allocate`). The metric is free space, or the minimum image on the periodic
    axes of ``period`` (whose cell-box side is then the period itself)."""
    partition = jaxmd_modules.module("partition")

    displacement = periodic_mod.displacement_fn(period)
    fns = partition.neighbor_list(displacement, jnp.asarray(box), cutoff, dr_threshold=0.0,
                                  capacity_multiplier=CELL_MULTIPLIER,
                                  format=partition.OrderedSparse)
    return fns, jax.jit(fns.update), {}


class BroadPhase:
    """Host-side owner of the jax-md neighbour list and of a contact list's buffer sizes.

    ``build(state, params, old)`` returns fresh `Contacts` (history carried over from
    ``old``); it reallocates the jax-md list when it overflows, loudly. The cell-list box
    covers the grains (or ``domain`` = (lo, hi), e.g. the walls' box) plus a cutoff;
    grains leaving it trigger a reallocation (positions are wrapped by jax-md's cell hash,
    so nothing is missed in between).

    ``capacities``: the buffer sizes; those left None are sized at the first build for
    the packing a run heads for (`granjax.dem.sizing`) and grown more generously than
    user-given ones (`grow`), which are kept and grown to 1.5 × the need only on overflow.
    ``capacities`` (the attribute) holds the current sizes, ``reallocations`` every growth
    as (buffer, old, new).

    Periodic axes (``params.period``, taken at the first ``build``): the cell box is the
    periodic cell there (lower corner ``params.origin``, side L_a), jax-md gets the
    positions wrapped into it and measures distances by minimum image, so grains never
    leave the cell box along those axes. L_a ≥ 3 × cutoff is required (jax-md's periodic
    cell list needs ≥ 3 cells per axis; the minimum image needs L_a > 2 cutoff).
    """

    def __init__(self, templates, *, skin: float, capacities: Capacities | None = None,
                 domain=None, node_skin: float | None = None, verbose: bool = True,
                 cutoff_radius: float | None = None):
        if not skin > 0:
            raise ValueError(f"skin must be > 0, got {skin}")
        if node_skin is not None and not node_skin >= 0:
            raise ValueError(f"node_skin must be >= 0, got {node_skin}")
        capacities = Capacities() if capacities is None else capacities
        if not isinstance(capacities, Capacities):
            raise TypeError(f"capacities must be a granjax.dem.Capacities, got "
                            f"{type(capacities).__name__}")
        self.templates = templates
        self.skin = float(skin)
        # the node list's extra culling margin (`NodeList`): a quarter of the pair skin,
        # at most 5 % of the smallest bounding radius (a larger skin, chosen to keep a pair
        # list for long, would only fill the node list with nodes far from contact)
        r_min = float(np.min(np.asarray(templates.radius)))
        self.node_skin = (NODE_SKIN_FRACTION * min(self.skin, 0.2 * r_min) if node_skin is None
                          else float(node_skin))
        self.capacities = capacities
        self.auto = capacities.automatic
        self._lip = {}  # Lipschitz bound of the lookup per contact margin (`lookup_lipschitz`)
        self.verbose = verbose
        self.r_max = float(np.max(np.asarray(templates.culling_radius)))
        if cutoff_radius is not None:  # (a batch's members share one cutoff: `dem.batch`)
            self.r_max = max(self.r_max, float(cutoff_radius))
        self.cutoff = 2 * self.r_max + self.skin
        self._fns = None
        self._nbrs = None
        self._lo = None
        self._box = None
        self.domain = None if domain is None else (np.asarray(domain[0], float),
                                                   np.asarray(domain[1], float))
        self.reallocations = []
        self.gas = None  # `sizing.gas_sizes` where the first build found a gas (automatic buffers)
        self.period = None
        self.origin = None
        self._periodic_set = False
        self._prune = jax.jit(prune_pairs, static_argnames=("capacity", "period"))
        self._count_nodes = jax.jit(count_culled, static_argnames=("smooth_margin", "period",
                                                                   "one_sided"))
        self._count_walls = jax.jit(count_wall_candidates)
        self._node_list = jax.jit(fresh_node_list, static_argnames=(
            "block_capacity", "cover_capacity", "node_capacity", "one_sided"))
        self._wall_list = jax.jit(fresh_wall_list, static_argnames=("capacity", "node_capacity"))

    def _set(self, **sizes) -> None:
        self.capacities = self.capacities.replace(**sizes)

    def set_period(self, params, dim: int):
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

    def allocate(self, x):
        """A new cell box around positions ``x`` (and the domain) and a jax-md list sized for
        a dense packing in it."""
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
        self._fns, self._update, cell_fns = neighbor_fns(tuple(float(b) for b in box), self.cutoff,
                                                         bool(jax.config.jax_enable_x64),
                                                         self.period)
        self._cell_fns = cell_fns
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
        nbrs = self.sized_list(x, per_cell, dense, cell_fns)
        if nbrs is None or bool(nbrs.did_buffer_overflow):  # jax-md's own allocation
            nbrs = self._fns.allocate(self.cell_pos(x), extra_capacity=per_cell)
            # jax-md makes new (equivalent) cell-list functions at every allocation; reuse the
            # first ones of this box so equal-capacity lists are equal pytrees (no retrace).
            key = nbrs.cell_list_capacity
            nbrs = dataclasses.replace(nbrs,
                                       cell_list_fn=cell_fns.setdefault(key, nbrs.cell_list_fn))
            if nbrs.max_occupancy < dense:  # (extra_capacity pads cells and list alike)
                # (a shifted reference position forces the update to rebuild at the new size)
                nbrs = dataclasses.replace(nbrs, max_occupancy=int(math.ceil(dense)),
                                           reference_position=nbrs.reference_position + self.cutoff)
                nbrs = self._update(self.cell_pos(x), nbrs)
        self._nbrs = nbrs

    def sized_list(self, x, extra_capacity: int, dense: float, cell_fns: dict):
        """The jax-md list of positions ``x`` (numpy), sized as jax-md's `allocate` sizes it,
        at least ``dense`` pairs, without calling `allocate`.

        `allocate` runs op by op (it reads its buffer sizes from the data), so every new
        (N, cell box) compiled each of its ~60 primitives. Here the two sizes come from numpy
        on the host, computed as jax-md does: the cell capacity (the fullest cell of jax-md's
        hash × the multiplier, + the extra capacity) and the pair capacity (pairs within the
        cutoff, from a k-d tree with the minimum image on periodic axes, × the multiplier, +
        N × the extra capacity). The jitted update (compiled anyway) then fills a skeleton
        list whose reference positions force a rebuild. None where jax-md would use no cell
        list (a periodic side of exactly 3 cutoffs); the caller falls back to `allocate`
        then, and if the list reports an overflow (a position on a cell edge hashed
        otherwise)."""
        from scipy.spatial import cKDTree

        partition = jaxmd_modules.module("partition")

        cell_pos = self.cell_pos(x)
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
        return self._filled(cell_pos, cell_capacity, occ, cell_fns)

    def _filled(self, cell_pos, cell_capacity: int, occ: int, cell_fns: dict):
        """A jax-md list of the current cell box with the given cell and pair capacities,
        filled at ``cell_pos`` by the jitted update (a skeleton whose reference positions
        force a rebuild)."""
        partition = jaxmd_modules.module("partition")
        n = cell_pos.shape[0]
        if "cells" not in cell_fns:  # one cell-list function per box: equal pytrees
            cell_fns["cells"] = partition.cell_list(self._box, self.cutoff, CELL_MULTIPLIER)
        # (reference positions one cutoff away on every axis: < L/2 of any periodic side)
        skeleton = partition.NeighborList(
            idx=jnp.full((2, occ), n, jnp.int32), reference_position=cell_pos + self.cutoff,
            error=partition.PartitionError(jnp.zeros((), jnp.uint8)),
            cell_list_capacity=cell_capacity, max_occupancy=occ, format=partition.OrderedSparse,
            cell_size=self.cutoff, cell_list_fn=cell_fns["cells"], update_fn=self._fns.update)
        return self._update(cell_pos, skeleton)

    def list_signature(self) -> tuple:
        """What a compiled program sees of the jax-md list and cell box (its static sizes and
        functions, the box): lists of equal signatures stack into one batch (`dem.batch`)."""
        nb = self._nbrs
        return (nb.cell_list_capacity, nb.max_occupancy, nb.cell_size, nb.cell_list_fn,
                nb.update_fn, tuple(np.asarray(self._lo).tolist()),
                tuple(np.asarray(self._box).tolist()))

    def list_sizes(self) -> tuple[int, int]:
        """(cell capacity, pair capacity) of the jax-md list."""
        return int(self._nbrs.cell_list_capacity), int(self._nbrs.max_occupancy)

    def resize_list(self, x, cell_capacity: int, occupancy: int) -> None:
        """Rebuild the jax-md list at positions ``x`` with the given cell and pair capacities
        (a batch's common sizes); an overflow at those sizes is a RuntimeError."""
        nb = self._filled(self.cell_pos(x), int(cell_capacity), int(occupancy), self._cell_fns)
        if bool(nb.did_buffer_overflow):
            raise RuntimeError(f"the jax-md list overflowed at cell capacity {cell_capacity}, "
                               f"pair capacity {occupancy} (sizes taken from another member)")
        self._nbrs = nb

    def jax_md_allocate(self, x, extra_capacity: int):
        """jax-md's own `allocate` of the current cell box at positions ``x`` (what
        `sized_list` reproduces without running jax-md's op-by-op allocation)."""
        return self._fns.allocate(self.cell_pos(x), extra_capacity=extra_capacity)

    def cell_pos(self, x):
        """Positions for jax-md: x − lo, wrapped into [0, L) along the periodic axes."""
        return periodic_mod.to_cell(jnp.asarray(x), self._lo, self.period)

    def candidates(self, x):
        """jax-md's candidate pairs [2, C] at positions ``x`` (reallocating where needed)."""
        xs = np.asarray(x)
        if self._fns is None:
            self.allocate(xs)
            return self._nbrs.idx
        per = self._periodic_mask(xs.shape[1])  # periodic axes: never outside the cell box
        out = (xs < np.asarray(self._lo)) | (xs >= np.asarray(self._lo + self._box))
        if np.any(out & ~per):
            old = self._nbrs.idx.shape[1]
            self.allocate(xs)  # a new cell box (a compiled chunk that carries the list retraces)
            self.reallocations.append(("cell box", old, self._nbrs.idx.shape[1]))
            return self._nbrs.idx
        nbrs = self._update(self.cell_pos(x), self._nbrs)
        if bool(nbrs.did_buffer_overflow):
            old = self._nbrs.idx.shape[1]
            self.allocate(xs)
            self.reallocations.append(("neighbour list", old, self._nbrs.idx.shape[1]))
            if self.verbose:
                log.warning("jax-md neighbour list overflowed (capacity %d); reallocated with "
                            "capacity %d", old, self._nbrs.idx.shape[1])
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
        growth the host list programs. Buffers not sized yet are sized from lists built
        here, as without it.
        """
        n = state.n_grains
        one_sided = params.law == "master_slave"  # (one direction per pair culled in)
        if self.domain is None and params.walls.n_walls:
            self.domain = walls_mod.enclosed_domain(params.walls)
        self.set_period(params, state.dim)
        period = self.period
        radius = self.templates.culling_radius[state.template]
        cand = self.candidates(state.x)
        cap = self.capacities.pairs
        if cap is None:
            _, needed = self._prune(state.x, state.active, radius, cand, self.skin, capacity=1,
                                    period=period)
            dense = sizing.dense_pairs(self.templates, state, self.skin)
            cap = sizing.first_pairs(int(needed), n, state.dim, dense)
            # the floors of the automatic node-level buffers for that packing (a gas only)
            self.gas = sizing.gas_sizes(self.templates, state, dense, one_sided)
            self._set(pairs=cap)
        gas = {}
        pairs, needed = self._prune(state.x, state.active, radius, cand, self.skin, capacity=cap,
                                    period=period)
        if int(needed) > cap:
            new_cap = sizing.pairs_after_overflow(int(needed))
            log.warning("contact list overflow: %d pairs needed, capacity %d; reallocating with "
                        "capacity %d", int(needed), cap, new_cap)
            self.reallocations.append(("pairs", cap, new_cap))
            self._scale_auto(new_cap / cap)
            self._set(pairs=new_cap)
            cap = new_cap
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
        caps = self.capacities
        if caps.cover is None or caps.blocks is None:
            n_blk, cnt = (int(v) for v in self._count_nodes(
                state, pairs, self.templates, smooth_margin=margin + self.node_skin, period=period,
                one_sided=one_sided))
            if self.gas is not None and n_blk < sizing.GAS_BLOCK_FILL * self.gas["blocks"]:
                gas = self.gas  # a gas at the node level: room for its packing
            else:
                self.gas = None  # dense enough to size every buffer from what it needs now
            if caps.blocks is None:
                self._set(blocks=sizing.first_blocks(n_blk, cap, d, one_sided, gas))
            if self.capacities.cover is None:
                self._set(cover=sizing.first_cover(cnt, n_blk, self.capacities.blocks, gas))
        n_wall_slots = n * w * -(-self.templates.max_nodes // NODE_BLOCK[state.dim])
        if self.capacities.walls is None:
            # (grain, wall, node block) triples within reach now or after a skin's motion
            cnt = int(self._count_walls(state, self.templates, params.walls, margin + self.skin))
            self._set(walls=sizing.first_walls(cnt, n_wall_slots, gas))
        wcap = int(min(self.capacities.walls, max(n_wall_slots, 1)))
        wall_nodes = None
        if w and defer_lists and self.capacities.wall_nodes is not None:
            wall_nodes = unbuilt(fresh_wall_list, state, self.templates, params.walls, margin,
                                 skin=self.node_skin, capacity=wcap,
                                 node_capacity=int(self.capacities.wall_nodes))
        elif w:
            most = wcap * NODE_BLOCK[d]  # every node of every triple: cannot overflow
            wbuild = functools.partial(self._wall_list, state, self.templates, params.walls,
                                       margin, self.node_skin, capacity=wcap)
            wall_nodes = wbuild(node_capacity=most)  # cut to length below (as the node list)
            if self.capacities.wall_nodes is None:
                self._set(wall_nodes=sizing.first_wall_nodes(int(wall_nodes.count), wcap, most,
                                                             gas))
            k = int(self.capacities.wall_nodes)
            if k <= most:
                wall_nodes = wall_nodes.replace(row=cut(wall_nodes.row, k),
                                                node=cut(wall_nodes.node, k),
                                                good=cut(wall_nodes.good, k))
            else:
                wall_nodes = wbuild(node_capacity=k)
        shift = None if period is None else periodic_mod.pair_shift(state.x, pairs, period)
        caps = self.capacities
        kw = dict(block_capacity=int(caps.blocks), cover_capacity=int(caps.cover), lip=lip,
                  one_sided=one_sided)
        deferred = defer_lists and caps.nodes is not None
        nodes = (unbuilt(fresh_node_list, state, pairs, self.templates, margin, shift,
                         skin=self.node_skin, node_capacity=int(caps.nodes), **kw)
                 if deferred else None)
        build = functools.partial(self._node_list, state, pairs, self.templates, margin, shift,
                                  self.node_skin, **kw)
        # Built as long as the cover buffer (it cannot overflow) and cut to the node capacity:
        # its first slots are the list of any shorter length (compacted in order), and the
        # builder compiles once per cover capacity, not once per list length as well.
        if not deferred:
            nodes = build(node_capacity=int(caps.cover))
        if caps.nodes is None:
            self._set(nodes=sizing.first_nodes(int(nodes.count), int(nodes.n_blocks),
                                               int(caps.blocks), int(caps.cover), gas))
        k = int(self.capacities.nodes)
        if deferred:
            pass  # (unbuilt at its length)
        elif k <= int(caps.cover):
            nodes = nodes.replace(slot=cut(nodes.slot, k), node=cut(nodes.node, k),
                                  good=cut(nodes.good, k))
        else:  # a user-given list longer than the cover buffer
            nodes = build(node_capacity=k)
        zero = jnp.zeros((), jnp.int32)
        needs = Needs(pairs=needed.astype(jnp.int32), nodes=nodes.count, cover=nodes.n_cover,
                      blocks=nodes.n_blocks, walls=zero,
                      wall_nodes=zero if wall_nodes is None else wall_nodes.count)
        final = self.capacities.replace(walls=wcap, wall_nodes=int(self.capacities.wall_nodes or 0))
        return Contacts(pairs=pairs, ft=ft, wall_ft=wall_ft, x_ref=state.x,
                        skin=jnp.asarray(self.skin, state.x.dtype), stale=jnp.zeros((), bool),
                        needs=needs, bond=None if old is None else old.bond, nodes=nodes,
                        wall_nodes=wall_nodes, capacities=final)

    def device_carry(self):
        """(jax-md neighbour list, cell-box lower corner, upper corner): the chunk's rebuild state."""
        return self._nbrs, self._lo, self._lo + self._box

    def accept(self, nbrs) -> None:
        """Adopt the neighbour list a compiled chunk ended with (after ``device_rebuild``)."""
        self._nbrs = nbrs

    def _scale_auto(self, factor: float) -> None:
        """The pair list grew by ``factor``: grow the automatic narrow-phase buffers with it
        (the chunk recompiles for the new pair capacity anyway)."""
        for kind in ("nodes", "cover", "blocks"):
            size = getattr(self.capacities, kind)
            if self.auto[kind] and size is not None:
                self._set(**{kind: int(math.ceil(factor * size))})

    def grow(self, needs: dict) -> bool:
        """Grow the node / cover / block / wall buffers that ``needs`` ({buffer: need}, e.g.
        `Needs.to_host`; a missing or None need is not considered) overflow
        (`granjax.dem.sizing.grow`); True if any grew."""
        need = {k: (None if needs.get(k) is None else int(needs[k])) for k in sizing.GROWABLE}
        if self.capacities.wall_nodes is None:
            need["wall_nodes"] = None  # (no walls: no wall list)
        caps = {k: getattr(self.capacities, k) for k in sizing.GROWABLE}
        new, records = sizing.grow(caps, self.auto, need)
        for k, old, size, overflowed in records:
            if overflowed:
                log.warning("%s, capacity %d; reallocating with capacity %d",
                            sizing.OVERFLOW_MESSAGE[k].format(need[k]), old, size)
            self.reallocations.append((k, old, size))
        if new:
            self._set(**new)
        return bool(new)
