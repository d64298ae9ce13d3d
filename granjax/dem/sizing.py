"""Buffer sizes of a contact list: the pure capacity rules (`granjax.dem.broad.BroadPhase`
applies them).

Every buffer growth recompiles the run's chunk, so buffers the caller does not size are
sized for the packing a run heads for:

* a gas (pairs in reach < ½ the dense estimate) gets the pair slots of a dense packing,
  ½ N c V_ball(2 r̄ + skin) / v̄ with c = ``DENSE_FILL`` (`dense_pairs`), and the block
  buffer ≥ ``BLOCKS_PER_PAIR`` × the pair slots;
* where the state is a gas at the node level too (fewer node blocks in reach than
  ``GAS_BLOCK_FILL`` × the block floor), the node-level buffers get floors for that
  packing (`gas_sizes`); a denser start is sized from what it needs now;
* on overflow a buffer gets 1.5 × the need; automatic ones more (`grow`).

Calibration of the constants (rest states at the default skin 0.2 r̄; what they needed, in
the units of each rule): pair slots — YADE's rest states (N = 50…400) have 2.0–2.6 pairs in
reach per grain (spheres) and 6.5–8.7 (2:1 ellipsoids), which c = 0.6 covers with 25 % room
at N = 400; a hexagonal disk packing has 2.9 (c = 1.2). Node blocks per pair slot: 3D
5.5–7.2 per pair at 1.25 pairs per slot, 2D hexagonal disks 3.1. With P the dense pair slots,
N grains and s = nodes per grain / ``GAS_REF_NODES``: blocks GAS_BLOCKS·√s·P, cover
GAS_COVER·s·P, listed nodes GAS_NODES·s·√(P·N), wall triples GAS_WALLS·s^¾·N^((d−1)/d) (the
grains on the packing's surface) and wall nodes GAS_WALL_NODES·s^¼ per wall triple slot;
3D (YADE's spheres and 2:1 ellipsoids, 402 and 1602 nodes) needed blocks 3.8–6.5, cover
5.6–20.5, nodes 10.0–19.7, walls 27–35, wall nodes 0.33–0.73; 2D (packings of 200 disks or
2:1 ellipses, 100 nodes, and the quickstart's four shapes) blocks 2.5–3.4, cover 11–15,
nodes 16–19, walls 9.8–10.7, wall nodes 1.5–2.1. Flat-faced grains need more (3D boxes:
cover 47, nodes 51, wall nodes 3.8; 2D rounded squares: 18, 25, 3.8): their buffers grow on
the way. The node-level floors apply below GAS_BLOCK_FILL: the rest states above fill
0.52–1.04 of the block floor, lattice starts 0.0003–0.30, pluviation's gases 0.
"""

from __future__ import annotations

import math

import numpy as np

DENSE_FILL = {2: 1.2, 3: 0.6}
BLOCKS_PER_PAIR = {2: 4, 3: 6}
GAS_BLOCK_FILL = 0.4
GAS_REF_NODES = {2: 100, 3: 402}
GAS_BLOCKS = {2: 4.0, 3: 8.0}
GAS_COVER = {2: 18.0, 3: 24.0}
GAS_NODES = {2: 21.0, 3: 20.0}
GAS_WALLS = {2: 12.0, 3: 40.0}
GAS_WALL_NODES = {2: 2.5, 3: 1.0}
#: Padding added to 1.5 × a need when a buffer grows.
GROWTH_PAD = {"nodes": 64, "cover": 64, "blocks": 16, "walls": 16, "wall_nodes": 64}
#: The buffers `grow` considers, in the order it reports them.
GROWABLE = ("blocks", "cover", "nodes", "walls", "wall_nodes")
OVERFLOW_MESSAGE = {
    "nodes": "narrow-phase node list overflow: {} nodes needed",
    "cover": "narrow-phase cover buffer overflow: {} nodes passed the cover test",
    "blocks": "narrow-phase block buffer overflow: {} node blocks needed",
    "walls": "wall-phase buffer overflow: {} (grain, wall, node block) triples within reach",
    "wall_nodes": "wall-phase node list overflow: {} nodes needed",
}


def dense_pairs(templates, state, skin: float) -> int:
    """Pair slots a dense packing of these grains needs: ½ N c V_ball(2 r̄ + skin) / v̄.

    Bounding spheres within reach per grain where grains fill the space around one at
    density c / v̄ (``DENSE_FILL``). A gas gets this many slots from the start, which spares
    the run the pair-list reallocations (each a recompile) as it packs.
    """
    act = np.asarray(state.active, bool)
    n = int(act.sum())
    if n < 2:
        return 1
    d = state.dim
    tid = np.asarray(state.template)[act]
    r = float(np.mean(np.asarray(templates.radius)[tid]))
    v = float(np.mean(np.asarray(templates.volume)[tid]))
    ball = math.pi * (2 * r + skin) ** 2 if d == 2 else 4.0 / 3.0 * math.pi * (2 * r + skin) ** 3
    return int(math.ceil(0.5 * n * DENSE_FILL[d] * ball / v))


def gas_sizes(templates, state, cap: int, one_sided: bool = False) -> dict:
    """Node-level buffer floors for the packing a run may head for (``GAS_*``; ``cap``: that
    packing's pair slots, `dense_pairs`). ``one_sided`` (``law="master_slave"``): one pair
    direction is culled in, so the block, cover and node floors are halved (the constants
    were calibrated on both directions of equal grains, which need the same)."""
    d = state.dim
    act = np.asarray(state.active, bool)
    n = max(int(act.sum()), 1)
    per_grain = np.asarray(templates.node_mask).sum(-1)[np.asarray(state.template)[act]]
    s = float(np.mean(per_grain)) / GAS_REF_NODES[d] if per_grain.size else 1.0
    f = 0.5 if one_sided else 1.0
    return {"blocks": int(math.ceil(f * GAS_BLOCKS[d] * math.sqrt(s) * cap)),
            "cover": int(math.ceil(f * GAS_COVER[d] * s * cap)),
            "nodes": int(math.ceil(f * GAS_NODES[d] * s * math.sqrt(cap * n))),
            "walls": int(math.ceil(GAS_WALLS[d] * s ** 0.75 * n ** ((d - 1) / d))),
            "wall_nodes_per_triple": GAS_WALL_NODES[d] * s ** 0.25}


def first_pairs(needed: int, n: int, d: int, dense: int) -> int:
    """Automatic pair slots at the first build: 1.25 × the pairs in reach + 2 (at least d·N),
    or the dense packing's ``dense`` where the state is a gas (fewer than half of them)."""
    cap = max(int(math.ceil(1.25 * int(needed))) + 2, d * n if n > 1 else 1)
    return dense if cap < 0.5 * dense else cap


def pairs_after_overflow(needed: int) -> int:
    """Pair slots after the pair list overflowed with ``needed`` pairs in reach."""
    return int(math.ceil(1.25 * int(needed))) + 8


def first_blocks(n_blocks: int, pairs: int, d: int, one_sided: bool, gas: dict) -> int:
    """Automatic block slots: 1.5 × the blocks in reach + 16, at least 32 and
    ``BLOCKS_PER_PAIR`` per pair slot (half for one-sided culling), and the gas floor."""
    return max(int(math.ceil(1.5 * n_blocks)) + 16, 32,
               BLOCKS_PER_PAIR[d] * pairs // (2 if one_sided else 1), gas.get("blocks", 0))


def per_block(count: int, n_blocks: int, block_capacity: int) -> float:
    """Nodes per block in reach, where enough blocks are in reach to measure it (≥ 10 % of
    the block buffer), else 0 (learned at the first overflow instead, `grow`)."""
    return count / n_blocks if n_blocks >= 0.1 * block_capacity else 0.0


def first_cover(count: int, n_blocks: int, block_capacity: int, gas: dict) -> int:
    """Automatic cover slots: 1.5 × the nodes that pass the cover test + 64 (at least 128),
    the measured nodes per block × the block buffer, and the gas floor."""
    return max(int(math.ceil(1.5 * count)) + 64, 128,
               int(math.ceil(per_block(count, n_blocks, block_capacity) * block_capacity)),
               gas.get("cover", 0))


def first_nodes(count: int, n_blocks: int, block_capacity: int, cover_capacity: int,
                gas: dict) -> int:
    """Automatic node-list slots: as `first_cover` for the listed nodes, at most the cover
    buffer (the list is cut from it)."""
    return min(max(int(math.ceil(1.5 * count)) + 64, 128,
                   int(math.ceil(per_block(count, n_blocks, block_capacity) * block_capacity)),
                   gas.get("nodes", 0)),
               int(cover_capacity))


def first_walls(count: int, slots: int, gas: dict) -> int:
    """Automatic wall-triple slots: 1.5 × the (grain, wall, block) triples within reach now
    or after a skin's motion + 16, at least min(slots, 64) and the gas floor (≤ slots), where
    ``slots`` is every (grain, wall, block) triple."""
    return max(int(math.ceil(1.5 * count)) + 16, min(slots, 64), min(gas.get("walls", 0), slots))


def first_wall_nodes(count: int, wall_capacity: int, most: int, gas: dict) -> int:
    """Automatic wall-list slots: 1.5 × the nodes within reach now + 64, at least 2 per
    triple slot (a settling run's wall contacts deepen and spread; YADE's dense 2:1
    ellipsoids list 1.2 nodes per triple within reach), a gas ``GAS_WALL_NODES`` per slot;
    at most ``most`` (every node of every triple)."""
    per_slot = gas.get("wall_nodes_per_triple", 2.0)
    return min(max(int(math.ceil(1.5 * int(count))) + 64, int(math.ceil(per_slot * wall_capacity))),
               most)


def grow(caps: dict, auto: dict, need: dict) -> tuple[dict, list]:
    """New sizes of the buffers of ``caps`` ({buffer: size}) that ``need`` ({buffer: need or
    None}) overflows: ({buffer: new size} of those that change, [(buffer, old, new,
    overflowed)] in `GROWABLE` order); nothing when nothing overflows.

    An overflowed buffer gets 1.5 × the need + `GROWTH_PAD`. Automatic buffers (``auto``)
    grow further, as every growth recompiles the chunk: the node and cover buffers to their
    nodes per block just measured × the block buffer, the wall buffers at least double, and
    an automatic buffer filled over ¾ grows along with any other (one recompile, not two).
    """
    over = [k for k in GROWABLE if need.get(k) is not None and need[k] > caps[k]]
    if not over:
        return {}, []
    full = [k for k in GROWABLE if k not in over and auto[k]
            and need.get(k) is not None and need[k] > 0.75 * caps[k]]
    new_caps, records = {}, []
    for k in over + full:
        old = caps[k]
        new = int(math.ceil(1.5 * need[k])) + GROWTH_PAD[k]
        if auto[k] and k in ("walls", "wall_nodes"):
            new = max(new, 2 * old)
        if auto[k] and k in ("nodes", "cover") and need.get("blocks"):
            blocks = max(new_caps.get("blocks", caps["blocks"]),
                         int(math.ceil(1.5 * need["blocks"])) + GROWTH_PAD["blocks"]
                         if "blocks" in over + full else 0)
            new = max(new, int(math.ceil(need[k] / need["blocks"] * blocks)))
        new_caps[k] = new
        records.append((k, old, new, k in over))
    return new_caps, records
