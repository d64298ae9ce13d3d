"""Measures of a jammed packing (`granjax.design.jam`): φ, the contact graph and Z without
rattlers, the virial stress and pressure."""

from __future__ import annotations

import functools

import numpy as np
import jax
import jax.numpy as jnp

from granjax.design.jam import Jammed, Layout, enthalpy_terms, reference_aux, reference_q


@functools.lru_cache(maxsize=16)
def _terms_program(layout: Layout):
    """The enthalpy's terms, compiled once per layout (not per call)."""
    return jax.jit(lambda q, a: enthalpy_terms(q, a, layout))


@functools.lru_cache(maxsize=16)
def _stress_program(layout: Layout):
    """The virial stress, compiled once per layout."""
    return jax.jit(lambda q, a: virial_stress(q, a, layout))


def contact_graph(jammed: Jammed):
    """(touching pairs [K, 2], rattler mask [N]): a pair touches where the node law carries
    force; rattlers are the grains with fewer than d + 1 contacts, removed iteratively."""
    aux = reference_aux(jammed)
    layout = Layout(jammed.n_grains, jammed.dim)
    _, _, _, g, _ = _terms_program(layout)(reference_q(jammed), aux)
    touching = np.asarray(g.k_eff) > 0
    pairs = np.asarray(jammed.contacts.pairs)[touching]
    n, d = jammed.n_grains, jammed.dim
    rattler = np.zeros(n, bool)
    while True:
        keep = ~rattler[pairs[:, 0]] & ~rattler[pairs[:, 1]]
        z = np.bincount(pairs[keep].ravel(), minlength=n)
        new = ~rattler & (z < d + 1)
        if not new.any():
            break
        rattler |= new
    return pairs, rattler


def measures(jammed: Jammed) -> dict:
    """φ, Z and the stress of a jammed packing.

    * ``phi``: Σ grain areas (volumes) / L^d;
    * ``Z``: mean contacts per non-rattler grain (contacts between non-rattlers), ``Z_all``:
      per grain over all grains, ``n_rattlers``;
    * ``pressure``: the virial pressure (1/(d V)) Σ_c r_c · f_c, which equals the prescribed
      p at a converged state; ``stress`` [d, d]: (1/V) Σ_c r_c ⊗ f_c (compression positive);
    * ``converged``, ``steps``, ``residual``.
    """
    aux = reference_aux(jammed)
    layout = Layout(jammed.n_grains, jammed.dim)
    n, d = jammed.n_grains, jammed.dim
    L = float(jammed.cell)
    vol = float(np.sum(np.asarray(jammed.templates.volume)[np.asarray(jammed.state.template)]))
    stress = np.asarray(_stress_program(layout)(reference_q(jammed), aux))
    pairs, rattler = contact_graph(jammed)
    keep = ~rattler[pairs[:, 0]] & ~rattler[pairs[:, 1]]
    n_nr = int((~rattler).sum())
    return {"phi": vol / L ** d, "Z": (2.0 * int(keep.sum()) / n_nr) if n_nr else 0.0,
            "Z_all": 2.0 * pairs.shape[0] / n, "n_rattlers": int(rattler.sum()),
            "n_contacts": int(pairs.shape[0]), "pressure": float(np.trace(stress) / d),
            "stress": stress.tolist(), "cell": L, "converged": bool(jammed.converged),
            "steps": int(jammed.steps), "residual": dict(jammed.residual)}


def virial_stress(q, aux, layout: Layout):
    """[d, d] (1/V) Σ_c r_c ⊗ f_c at q, with r_c = x_j + L k − x_i and f_c the force on j
    (compression positive: a repulsive contact gives r · f > 0)."""
    _, _, L, g, st = enthalpy_terms(q, aux, layout)
    pairs = aux["contacts"].pairs
    n = st.n_grains
    i = jnp.minimum(pairs[:, 0], n - 1)
    j = jnp.minimum(pairs[:, 1], n - 1)
    valid = (pairs[:, 0] < n)[:, None, None]
    r = st.x[j] + L * aux["image"] - st.x[i]
    f_on_j = -g.f_el
    return jnp.sum(jnp.where(valid, r[:, :, None] * f_on_j[:, None, :], 0.0), 0) / L ** layout.d


__all__ = ["contact_graph", "measures", "virial_stress"]
