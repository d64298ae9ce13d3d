"""The contact list and what travels with it: `Contacts`, its buffer sizes (`Capacities`) and
needs (`Needs`), the narrow phase's and wall phase's node lists (`NodeList`, `WallList`), the
elastic part of an evaluation (`PairGeometry`), and the carry-over of tangential history.

A contact list is built by `granjax.dem.broad.BroadPhase` (pairs of bounding spheres within
reach, sorted by key i·N + j, fixed capacity) and consumed by `granjax.dem.narrow`. Every
buffer has a fixed size, recorded once in the static `Contacts.capacities`; every phase that
fills a buffer records how much it needed in `Contacts.needs`, so an overflow is never
silent: ``contacts.overflow`` is true and the driver reallocates and redoes the chunk.

Tangential history: ``ft`` [P, d] per pair slot (the spring force on i) and ``wall_ft``
[N, W, d]; carried over by matching (i, j) keys (`carry_history`) when the list is rebuilt.
``bond`` is a free pytree slot for per-pair bond state laid out like ``ft`` (None: no bonds).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

#: The buffers of a contact list, in the order `Capacities` and `Needs` list them.
BUFFERS = ("pairs", "nodes", "cover", "blocks", "walls", "wall_nodes")


@dataclasses.dataclass(frozen=True)
class Capacities:
    """Buffer sizes of a contact list; None: sized automatically (`granjax.dem.sizing`).

    On a built `Contacts` every size is set (``wall_nodes`` 0: there are no walls, or the
    wall list holds ``walls`` × the node block size). Hashable, so it is static metadata
    of a compiled program: a new set of sizes compiles a new program.
    """

    pairs: int | None = None
    """grain pairs of the pair list."""
    nodes: int | None = None
    """the narrow phase's node list: the nodes looked up at every step."""
    cover: int | None = None
    """nodes that passed the cover test (a node-list build only)."""
    blocks: int | None = None
    """node blocks culled in (the narrow phase's first culling stage)."""
    walls: int | None = None
    """(grain, wall, node block) triples within reach of a wall (wall-list builds)."""
    wall_nodes: int | None = None
    """the wall phase's node list."""

    def __post_init__(self):
        for name in BUFFERS:
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, bool) or int(v) != v:
                raise ValueError(f"Capacities.{name} = {v!r}: expected an integer >= 0 or None")
            if int(v) < 0:
                raise ValueError(f"Capacities.{name} = {v}: expected an integer >= 0 or None")
            object.__setattr__(self, name, int(v))

    def replace(self, **changes) -> "Capacities":
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        return {name: getattr(self, name) for name in BUFFERS}

    @property
    def automatic(self) -> dict:
        """{buffer: True where the size is left to the engine}."""
        return {name: getattr(self, name) is None for name in BUFFERS}


@struct.dataclass
class Needs:
    """What each buffer of a contact list needed ([] int32 each): at its build for the pairs,
    the largest seen since the build for the others. A need above its capacity is an
    overflow (`exceeds`)."""

    pairs: jnp.ndarray
    nodes: jnp.ndarray
    cover: jnp.ndarray
    blocks: jnp.ndarray
    walls: jnp.ndarray
    wall_nodes: jnp.ndarray

    @classmethod
    def zeros(cls) -> "Needs":
        z = jnp.zeros((), jnp.int32)
        return cls(**{name: z for name in BUFFERS})

    def raised(self, **seen) -> "Needs":
        """These needs, each raised to the value ``seen`` gives for it (a running maximum)."""
        return self.replace(**{k: jnp.maximum(getattr(self, k), v) for k, v in seen.items()})

    def exceeds(self, caps: Capacities):
        """[] bool: some need is above its capacity."""
        over = jnp.zeros((), bool)
        for name in BUFFERS:
            over = over | (getattr(self, name) > (getattr(caps, name) or 0))
        return over

    def to_host(self) -> dict:
        """{buffer: int} (a device → host transfer)."""
        return {name: int(getattr(self, name)) for name in BUFFERS}


@struct.dataclass
class NodeList:
    """The narrow phase's culled-in nodes, kept between steps (a node-level Verlet list).

    Built by the three culling stages of `granjax.dem.culling.build_node_list` with the
    extra margin ``skin`` and reused while no grain has moved a body point by more than
    skin/2 since (centre displacement + 2 sin(θ/2) × bounding radius for a rotation θ;
    `granjax.dem.culling.node_list_stale`): a node that can touch its host now was then
    within the margin of the host's bounding sphere and cover (triangle inequality on both
    grains' motion), and its level-set value was below margin + L·skin (it has moved by
    less than skin in the host's frame and Φ is L-Lipschitz,
    `granjax.dem.lookup.lookup_lipschitz`). The narrow phase rebuilds it itself (a
    `lax.cond`) when it is stale, when ``valid`` is False (the pair list was rebuilt) or
    when a grain's ``active`` flag changed.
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
    """[] int32 node blocks culled in at the build (> the block capacity: overflow)."""
    skin: jnp.ndarray
    """[] extra culling margin, m."""
    n_cover: Any = None
    """[] int32 nodes that passed the cover test at the build (> the cover capacity: overflow)."""
    lip: Any = None
    """[] Lipschitz bound of the lookup used by the level-set test (`lookup_lipschitz`);
    None or ≤ 0: no level-set test (every node that passes the cover test is listed)."""
    one_sided: bool = struct.field(pytree_node=False, default=False)
    """Static: culled for the one-sided ``law="master_slave"`` (only the slave direction of
    each pair, `granjax.dem.culling.slave_direction`). The narrow phase culls afresh where
    this differs from its law, so a list built for one rule never serves the other."""


@struct.dataclass
class WallList:
    """The wall phase's listed (grain, wall, node) triples, kept between steps (a node-level
    Verlet list for the walls, like `NodeList`).

    Built by `granjax.dem.culling.fresh_wall_list`: the (grain, wall, node block) triples
    within reach of a wall are compacted into the ``walls`` capacity, and the nodes of
    those blocks within margin + skin/2 of their wall into the list. Walls' signed
    distances are 1-Lipschitz and a node moves by less than skin/2 until the list goes
    stale (`granjax.dem.culling.wall_list_stale`: the node list's criterion, or a wall
    changed), so no node left out can touch its wall before then. The wall phase rebuilds
    it itself (a `lax.cond`).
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
    """[] int32 (grain, wall, block) triples within reach at the build (> the walls
    capacity: overflow)."""
    skin: jnp.ndarray
    """[] extra culling margin, m (a node may move skin/2)."""


@struct.dataclass
class Contacts:
    """Candidate pairs with tangential history, node lists and buffer bookkeeping (a pytree)."""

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
    stale: jnp.ndarray
    """[] bool: a grain moved more than skin/2 since the build."""
    needs: Needs
    """what each buffer needed (see `Needs`)."""
    bond: Any = None
    """extension slot for per-pair bond state (D9); None: no bonds."""
    nodes: Any = None
    """`NodeList` of the narrow phase (None: culled afresh at every evaluation)."""
    wall_nodes: Any = None
    """`WallList` of the wall phase (None: culled afresh at every evaluation)."""
    capacities: Capacities = struct.field(pytree_node=False, default=Capacities())
    """the buffer sizes (static; ``pairs`` equals ``pairs.shape[0]``)."""

    @property
    def capacity(self) -> int:
        """Pair slots of the list."""
        return int(self.pairs.shape[0])

    @property
    def overflow(self):
        """[] bool: some buffer needed more than its capacity."""
        return self.needs.exceeds(self.capacities)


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
    shift: Any = None      # [P, d] image shift s: j acts from x_j + s (grain–grain; None: walls)
    nodes: Any = None      # the `NodeList` / `WallList` used (rebuilt if it was stale)


def pair_keys(pairs, n):
    """[P] sort keys i·N + j of grain pairs (int64 where 64-bit types are on)."""
    dt = jnp.int64 if jax.config.jax_enable_x64 else jnp.int32
    return pairs[:, 0].astype(dt) * n + pairs[:, 1].astype(dt)


def carry_history(new_pairs, old_pairs, old_ft, n):
    """Tangential history for ``new_pairs`` taken from ``old_pairs`` by (i, j) key (0 if new)."""
    if old_pairs.shape[0] == 0:
        return jnp.zeros((new_pairs.shape[0], old_ft.shape[-1]), old_ft.dtype)
    ok_old = pair_keys(old_pairs, n)
    nk = pair_keys(new_pairs, n)
    pos = jnp.clip(jnp.searchsorted(ok_old, nk), 0, ok_old.shape[0] - 1)
    hit = (ok_old[pos] == nk) & (new_pairs[:, 0] < n)
    return jnp.where(hit[:, None], old_ft[pos], 0.0)
