"""The enthalpy of a periodic cell under pressure and the layout of its degrees of freedom.

H(s, a, ℓ) = U(x = L s, orientations, L) + p L^d with L = L_ref e^ℓ (`granjax.design.jam`):
`Layout` places (s, a, ℓ) in one flat vector q, `enthalpy_terms` evaluates H and its parts with
the engine's node-law narrow phase, `rotvec_quat` / `orientation` turn rotation increments into
orientations.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from granjax.dem.integrate import quat_mul
from granjax.dem.narrow import narrow_phase


def rotvec_quat(a):
    """Unit quaternions (w, x, y, z) [..., 4] of rotation vectors a [..., 3] (exact, smooth at 0)."""
    th2 = jnp.sum(a * a, -1, keepdims=True)
    ok = th2 > 1e-24
    th = jnp.sqrt(jnp.where(ok, th2, 1.0))
    half = 0.5 * th
    # sin(θ/2)/θ, with its Taylor series at 0
    sinc = jnp.where(ok, jnp.sin(half) / th, 0.5 - th2 / 48.0)
    w = jnp.where(ok, jnp.cos(half), 1.0 - th2 / 8.0)
    return jnp.concatenate([w, sinc * a], -1)


@dataclass(frozen=True)
class Layout:
    """How the degrees of freedom sit in the flat vector q: [s (N·d), a (N·r), ℓ (1)], and
    their scales (FIRE runs on q·scale)."""

    n: int
    d: int

    @property
    def r(self) -> int:
        return 1 if self.d == 2 else 3

    @property
    def size(self) -> int:
        return self.n * self.d + self.n * self.r + 1

    def unpack(self, q):
        n, d, r = self.n, self.d, self.r
        s = q[:n * d].reshape(n, d)
        a = q[n * d:n * d + n * r]
        a = a if r == 1 else a.reshape(n, 3)
        return s, a, q[-1]

    def pack(self, s, a, ell):
        return jnp.concatenate([jnp.ravel(s), jnp.ravel(a), jnp.reshape(ell, (1,))])

    def free(self, rotations: bool, dtype):
        """[size] 1 for a free degree of freedom, 0 for a fixed one (orientations when
        ``rotations`` is False)."""
        n, d, r = self.n, self.d, self.r
        return jnp.concatenate([jnp.ones(n * d, dtype), jnp.full(n * r, 1.0 if rotations else 0.0,
                                                                 dtype), jnp.ones(1, dtype)])

    def scale(self, length, r_mean, dtype):
        """Lengths: s by the cell side, a by the mean radius, ℓ by the cell side × N^((d−1)/d),
        so that the forces on all three are of the order of a contact force."""
        n, d, r = self.n, self.d, self.r
        c = length * self.n ** ((d - 1) / d)
        return jnp.concatenate([jnp.full(n * d, length, dtype), jnp.full(n * r, r_mean, dtype),
                                jnp.full(1, c, dtype)])


def enthalpy_terms(q, aux, layout: Layout):
    """(H, U, L, PairGeometry, state) at the flat degrees of freedom q (unscaled).

    ``aux``: dict with the base state, the templates, params, contacts, image offsets, the
    reference cell side ``cell_ref``, the reference orientations ``ori_ref`` and ``pressure``.
    """
    s, a, ell = layout.unpack(q)
    L = aux["cell_ref"] * jnp.exp(ell)
    x = L * s
    if layout.d == 2:
        ori = aux["ori_ref"] + a
    else:
        ori = jax.vmap(quat_mul)(rotvec_quat(a), aux["ori_ref"])
    st = aux["state"].replace(x=x, orientation=ori)
    c = aux["contacts"]
    # the list is exact while `cell.moved` ≤ skin (the solver's own test): trusted here, so
    # the narrow phase never re-culls inside a gradient
    nl = c.nodes.replace(x_ref=jax.lax.stop_gradient(x), q_ref=jax.lax.stop_gradient(ori),
                         active_ref=st.active, valid=jnp.ones((), bool))
    g = narrow_phase(st, c.replace(nodes=nl), aux["templates"], aux["params"], shift=L * aux["image"])
    u = jnp.sum(g.energy)
    h = u + aux["pressure"] * L ** layout.d
    return h, u, L, g, st


def orientation(ori_ref, a, d: int):
    """Orientations at rotation increments a about the reference ones."""
    if d == 2:
        return ori_ref + a
    q = jax.vmap(quat_mul)(rotvec_quat(a), ori_ref)
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)
