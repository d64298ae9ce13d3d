"""Contact lists in a periodic cell whose size is a degree of freedom, built on the device.

The engine's broad phase (`granjax.dem.broad`) works in a cell fixed at compile time
(``Params.period`` is static). A jammed packing under a prescribed pressure changes its cell
side L as it relaxes, so here every listed pair carries an integer image offset k (x_j + L k
is the image of j nearest x_i at the build) and the narrow phase is given the shift L k
(`granjax.dem.narrow.narrow_phase(..., shift=)`), a smooth function of L.

`cell_contacts` is a pure function (it runs inside the minimiser's compiled loop): the
candidates are all pairs i < j (N(N − 1)/2 of them; fine to a few thousand grains), kept
where the bounding spheres (culling radii) are closer than r_i + r_j + skin under the
minimum image, sorted by i·N + j into a fixed number of slots; the node list is
`granjax.dem.culling.fresh_node_list` with the same shifts. Overflow is never silent:
``contacts.needs`` records what every buffer needed and ``contacts.overflow`` is set.

A list built at (s₀, q₀, L₀) with skin Δ stays exact while every pair's relative position
and orientation have changed by less than the skin: |Δr_ij| ≤ L|Δs_i| + L|Δs_j| +
|ΔL| |s_j − s_i + k| and |s_j − s_i + k| ≤ (2 r_max + Δ)/L for a listed pair, so `moved`
(2 max_i(L|Δs_i| + chord_i r_i) + |ΔL| (2 r_max + Δ)/L) ≤ Δ is the test.
"""

from __future__ import annotations

import math

import numpy as np
import jax
import jax.numpy as jnp

from granjax.dem import sizing
from granjax.dem.contacts import Capacities, Contacts, Needs
from granjax.dem.culling import SOFT_MARGIN, count_culled, fresh_node_list, rotation_chord


def all_pairs(n: int):
    """(i [C], j [C]) int32 of every pair i < j of n grains."""
    i, j = np.triu_indices(n, 1)
    return jnp.asarray(i, jnp.int32), jnp.asarray(j, jnp.int32)


def cell_pairs(x, L, active, radius, skin, cand, capacity: int):
    """(pairs [capacity, 2] sorted by i·N + j (padding (N, N)), image offsets [capacity, d],
    pairs needed) of the candidates ``cand`` = (i, j) within reach under the minimum image."""
    n = x.shape[0]
    i, j = cand
    ds = (x[j] - x[i]) / L
    k = -jnp.round(ds)
    dv = L * (ds + k)
    reach = radius[i] + radius[j] + skin
    ok = (jnp.sum(dv * dv, -1) < reach * reach) & active[i] & active[j]
    big = jnp.asarray(n, jnp.int64 if jax.config.jax_enable_x64 else jnp.int32)
    key = jnp.where(ok, i.astype(big.dtype) * big + j, big * big)
    order = jnp.argsort(key)
    c = order.shape[0]
    order = order[:capacity] if c >= capacity else jnp.concatenate(
        [order, jnp.zeros((capacity - c,), order.dtype)])  # (fewer candidates than slots)
    valid = jnp.arange(capacity) < jnp.sum(ok)  # the within-reach keys sort first
    pairs = jnp.where(valid[:, None], jnp.stack([i[order], j[order]], 1), n).astype(jnp.int32)
    image = jnp.where(valid[:, None], k[order], 0.0)
    return pairs, image, jnp.sum(ok).astype(jnp.int32)


def cell_contacts(state, L, templates, params, cand, caps: Capacities, skin: float):
    """(`Contacts`, image offsets [P, d]) at ``state`` in the cell of side ``L`` (pure,
    jittable; ``caps`` static). Every node that passes the cover test is listed (no
    level-set stage: the jamming solver uses the C¹ interpolant, whose Lipschitz bound is
    not tabulated)."""
    n, d = state.x.shape
    radius = templates.culling_radius[state.template]
    pairs, image, needed = cell_pairs(state.x, L, state.active, radius, skin, cand, caps.pairs)
    shift = L * image
    margin = SOFT_MARGIN * params.smooth_eps
    nl = fresh_node_list(state, pairs, templates, margin, shift, skin, caps.blocks, caps.cover,
                         caps.nodes, 0.0)
    zero = jnp.zeros((), jnp.int32)
    needs = Needs(pairs=needed, nodes=nl.count, cover=nl.n_cover, blocks=nl.n_blocks, walls=zero,
                  wall_nodes=zero)
    dtype = state.x.dtype
    contacts = Contacts(pairs=pairs, ft=jnp.zeros((caps.pairs, d), dtype),
                        wall_ft=jnp.zeros((n, 0, d), dtype), x_ref=state.x,
                        skin=jnp.asarray(skin, dtype), stale=jnp.zeros((), bool), needs=needs,
                        nodes=nl, capacities=caps)
    return contacts, image


def first_capacities(state, L, templates, params, cand, skin: float) -> Capacities:
    """Buffer sizes for the dense packing a dilute start heads for (`granjax.dem.sizing`'s
    rules), from the pairs and culled nodes at ``state``."""
    n, d = state.x.shape
    radius = templates.culling_radius[state.template]
    c = len(cand[0])
    pairs, image, needed = jax.jit(cell_pairs, static_argnames="capacity")(
        state.x, L, state.active, radius, skin, cand, capacity=c)
    # a jammed packing has ~1.2 × the pairs in reach of the engine's settled packings that
    # `sizing` is calibrated on, and nodes in reach grow with it: 1.5 × its rules (every
    # growth recompiles the minimiser)
    cap = int(math.ceil(1.5 * sizing.first_pairs(int(needed), n, d,
                                                 sizing.dense_pairs(templates, state, skin))))
    if d == 3:  # jammed spheroids have ~4.6 pairs per grain in reach (c/a = 1.2, skin 0.2 r̄)
        cap = max(cap, 6 * n)
    margin = SOFT_MARGIN * params.smooth_eps
    n_blk, n_cov = (int(v) for v in jax.jit(count_culled, static_argnames=("smooth_margin",))(
        state, pairs, templates, smooth_margin=margin + skin, shift=L * image))
    gas = sizing.gas_sizes(templates, state, cap)  # floors for the packing the start heads for
    blocks = sizing.first_blocks(n_blk, cap, d, False, gas)
    cover = int(math.ceil(1.5 * sizing.first_cover(n_cov, n_blk, blocks, gas)))
    return Capacities(pairs=cap, nodes=cover, cover=cover, blocks=blocks, walls=0, wall_nodes=0)


def grown(caps: Capacities, needs: dict) -> Capacities:
    """``caps`` with every overflowed buffer at 2 × its need + a pad (a compressing packing
    keeps needing more; every growth recompiles the minimiser), the node list as long as the
    cover buffer."""
    pad = {"pairs": 16, "blocks": 16, "cover": 64}
    new = {}
    for k in ("pairs", "blocks", "cover"):
        if needs[k] > getattr(caps, k):
            new[k] = int(math.ceil(2.0 * needs[k])) + pad[k]
    if "cover" in new:
        new["nodes"] = new["cover"]
    return caps.replace(**new)


def moved(x, q, L, x0, q0, L0, radius, r_max: float, skin: float):
    """The bound on how far any listed pair's relative geometry has moved since the build at
    (x0, q0, L0) (see the module docstring); the list is exact while it is ≤ skin."""
    s, s0 = x / L, x0 / L0
    ds = L * jnp.sqrt(jnp.sum((s - s0) ** 2, -1))
    turn = rotation_chord(q, q0) * radius
    return 2.0 * jnp.max(ds + turn) + jnp.abs(L - L0) * (2 * r_max + skin) / L


__all__ = ["all_pairs", "cell_contacts", "cell_pairs", "first_capacities", "grown", "moved"]
