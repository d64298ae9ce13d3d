"""Per-grain and average stress from contact forces (Love–Weber; capabilities D7).

For grain i with volume V_i (2D: area, per unit thickness) and contacts c
(grain–grain and grain–wall) at points x_c carrying forces f_c on i,

    σ_i = (1 / V_i) Σ_c (x_c − x_i) ⊗ f_c,

the mean stress inside a rigid grain in equilibrium (Love 1927; Weber 1966).
The average over a set S of grains in a region of volume V (e.g. the RVE, with
V = Σ V_i / φ) is σ̄ = (1 / V) Σ_{i∈S} V_i σ_i. Sign convention: tension
positive (mechanics), so a compressed packing has negative diagonal entries;
the pressure is p = −tr σ / d. Periodic axes: the branch vector of j is taken from
its image nearest i (x_c − x_j − s, with the pair's image shift ``forces.shift``). The tensor is returned unsymmetrised: its
antisymmetric part is the grain's unbalanced contact moment / V_i, which is
≈ 0 at rest (a check of equilibrium).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from granjax.dem.step import ContactForces


def grain_stress(state, forces: ContactForces, templates) -> jnp.ndarray:
    """[N, d, d] Love–Weber stress of every grain, Pa (2D: N/m per unit thickness); 0 if inactive."""
    n, d = state.x.shape
    pairs = forces.pairs
    valid = (pairs[:, 0] < n)[:, None, None]
    i = jnp.minimum(pairs[:, 0], n - 1)
    j = jnp.minimum(pairs[:, 1], n - 1)
    f = forces.force  # on i; −f on j, both at the contact point
    ti = jnp.where(valid, (forces.point - state.x[i])[:, :, None] * f[:, None, :], 0.0)
    arm_j = forces.point - state.x[j]
    if forces.shift is not None:  # periodic: j's image nearest i (exactly 0 elsewhere)
        arm_j = arm_j - forces.shift
    tj = jnp.where(valid, arm_j[:, :, None] * (-f)[:, None, :], 0.0)
    s = (jax.ops.segment_sum(ti, i, num_segments=n, indices_are_sorted=True)
         + jax.ops.segment_sum(tj, j, num_segments=n))
    if forces.wall_force.shape[1]:
        arm = forces.wall_point - state.x[:, None, :]
        s = s + jnp.sum(arm[..., :, None] * forces.wall_force[..., None, :], axis=1)
    vol = templates.volume[state.template]
    return jnp.where(state.active[:, None, None], s / vol[:, None, None], 0.0)


def average_stress(state, forces: ContactForces, templates, select=None, *, volume=None):
    """[d, d] volume-weighted average stress σ̄ = Σ_{i∈S} V_i σ_i / V over the selected grains.

    Args:
      select: [N] bool grains of the region (default: all active grains).
      volume: the region's volume V (default Σ_{i∈S} V_i, i.e. the stress averaged over
        the solid; divide by φ for the bulk stress, or pass the region's volume).
    """
    sig = grain_stress(state, forces, templates)
    vol = templates.volume[state.template]
    sel = state.active if select is None else jnp.asarray(select) & state.active
    w = jnp.where(sel, vol, 0.0)
    total = jnp.sum(w[:, None, None] * sig, axis=0)
    v = jnp.sum(w) if volume is None else volume
    return total / v
