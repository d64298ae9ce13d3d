"""Canonical 3D grain shapes (capabilities G6): `ellipsoid`, `rounded_box`, `superquadric`.

Each returns a `GrainTemplates` (T = 1) in its body frame (centroid at the
origin, major principal axis along x); `sphere` is in
`granjax.shape.templates`. Where the shape allows it the geometry is exact:

* Φ: exact signed distance — the ellipsoid by Eberly's bisection
  (`granjax.shape.exact.ellipsoid_sdf`), the rounded box as the signed
  distance of the sharp core box minus the rounding radius. The superquadric
  has no closed-form distance: Φ is the exact distance to a fine mesh of the
  true surface.
* Mass properties in closed form: ellipsoid, superquadric (Dirichlet
  integrals), rounded box (decomposition into box, slabs, quarter-cylinders
  and ball octants).
* Nodes lie on the surface with area weights summing to the exact surface
  area (the superquadric's: to its mesh's area).
"""

from __future__ import annotations

import numpy as np
from scipy.special import ellipeinc, ellipkinc, gammaln

from granjax.shape.exact import check_exponent, ellipsoid_sdf, positive
from granjax.shape.mesh import default_n_nodes, template_3d
from granjax.shape.mesh_distance import MeshDistance
from granjax.shape.mesh_geometry import face_areas, icosphere, surface_nodes, validate_mesh
from granjax.shape.templates import DEFAULT_DENSITY, GrainTemplates, fibonacci_sphere

__all__ = ["ellipsoid", "ellipsoid_area", "rounded_box", "superquadric"]


# ============================================================================ ellipsoid

def ellipsoid_area(a, b, c):
    """Exact surface area of an ellipsoid (Legendre's form with incomplete elliptic integrals)."""
    a, b, c = sorted((a, b, c), reverse=True)
    if a - c <= 1e-14 * a:
        return 4 * np.pi * a * a
    phi = np.arccos(c / a)
    m = (a * a * (b * b - c * c)) / (b * b * (a * a - c * c))
    s = np.sin(phi)
    return 2 * np.pi * c * c + 2 * np.pi * a * b / s * (ellipeinc(phi, m) * s * s
                                                        + ellipkinc(phi, m) * np.cos(phi) ** 2)


def ellipsoid(a: float, b: float, c: float, *, n_nodes: int | None = None,
              spacing: float | None = None, density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """An ellipsoid with semi-axes a, b, c: exact Φ (Eberly), closed-form mass properties.

    Volume (4/3)πabc, principal moments m(b²+c²)/5, m(a²+c²)/5, m(a²+b²)/5 for
    the axes sorted so body x is the longest. Nodes: a Fibonacci lattice on the
    unit sphere mapped onto the ellipsoid, weighted by the mapped area element
    abc |(u/a, v/b, w/c)| (4π/n) and scaled so they sum to the exact surface
    area (Legendre's elliptic-integral formula). Default spacing r_eq/10
    (lowered to c/4 for flat ellipsoids); default node count as `from_mesh`.
    """
    ax = np.sort([positive("a", a), positive("b", b), positive("c", c)])[::-1]
    A, B, C = ax
    vol = 4 / 3 * np.pi * A * B * C
    J = vol / 5 * np.diag(ax**2)
    S = ellipsoid_area(A, B, C)
    r_eq = (A * B * C) ** (1 / 3)
    h = min(r_eq / 10, C / 4) if spacing is None else float(spacing)
    n = default_n_nodes(S, h) if n_nodes is None else int(n_nodes)
    if n < 4:
        raise ValueError(f"n_nodes must be >= 4, got {n}")
    u = fibonacci_sphere(n)
    nodes = u * ax
    w = np.prod(ax) * np.linalg.norm(u / ax, axis=1)
    w *= S / w.sum()
    extremes = np.vstack([np.diag(ax), -np.diag(ax)])
    return template_3d(lambda x: ellipsoid_sdf(A, B, C, x), vol, np.zeros(3), J,
                       np.vstack([nodes, extremes]), nodes, w,
                       spacing=h, density=density, radius=A, r_in=C)[0]


# ============================================================================ rounded box

def _box_moments(half, rho):
    """Exact volume and diagonal second moments ∫ x_k² dV of a box of half-extents ``half``
    (outer) with edges and corners rounded to radius rho (core box dilated by a ball)."""
    E = np.asarray(half, dtype=np.float64) - rho
    # moments (∫1, ∫u, ∫u²) of the positive orthant of a k-ball of radius rho, per axis in it
    orth = {0: (1.0, 0.0, 0.0), 1: (rho, rho**2 / 2, rho**3 / 3),
            2: (np.pi * rho**2 / 4, rho**3 / 3, np.pi * rho**4 / 16),
            3: (np.pi * rho**3 / 6, np.pi * rho**4 / 16, np.pi * rho**5 / 30)}
    vol, m2 = 0.0, np.zeros(3)
    for mask in range(8):  # which coordinates lie beyond the core (first octant)
        out = [(mask >> k) & 1 for k in range(3)]
        k = sum(out)
        V0, M1, M2 = orth[k]
        inner = [E[i] for i in range(3) if not out[i]]
        vol += V0 * np.prod(inner)
        for i in range(3):
            others = np.prod([E[j] for j in range(3) if j != i and not out[j]])
            if out[i]:
                m2[i] += others * (E[i] ** 2 * V0 + 2 * E[i] * M1 + M2)
            else:
                m2[i] += others * V0 * E[i] ** 3 / 3
    return 8 * vol, 8 * m2


def _box_surface_nodes(half, rho, n_target):
    """Nodes on a rounded box surface with area weights (sum = exact area), ≈ n_target of them."""
    E = np.asarray(half, dtype=np.float64) - rho
    # faces + edge quarter-cylinders (π ρ E_i each, 4 per axis) + corner ball octants
    area = (8 * (E[0] * E[1] + E[1] * E[2] + E[0] * E[2]) + 4 * np.pi * rho * E.sum()
            + 4 * np.pi * rho**2)
    cell = np.sqrt(area / n_target)
    pts, wts = [], []
    for i in range(3):  # faces normal to axis i
        j, k = [a for a in range(3) if a != i]
        nj, nk = max(1, int(np.ceil(2 * E[j] / cell))), max(1, int(np.ceil(2 * E[k] / cell)))
        uj = -E[j] + (np.arange(nj) + 0.5) * 2 * E[j] / nj
        uk = -E[k] + (np.arange(nk) + 0.5) * 2 * E[k] / nk
        gj, gk = np.meshgrid(uj, uk, indexing="ij")
        for s in (-1, 1):
            p = np.zeros((gj.size, 3))
            p[:, i], p[:, j], p[:, k] = s * (E[i] + rho), gj.ravel(), gk.ravel()
            pts.append(p)
            wts.append(np.full(gj.size, 4 * E[j] * E[k] / gj.size))
    if rho > 0:
        for i in range(3):  # quarter-cylinders along axis i
            j, k = [a for a in range(3) if a != i]
            ni = max(1, int(np.ceil(2 * E[i] / cell)))
            nt = max(1, int(np.ceil(0.5 * np.pi * rho / cell)))
            ui = -E[i] + (np.arange(ni) + 0.5) * 2 * E[i] / ni
            th = (np.arange(nt) + 0.5) * 0.5 * np.pi / nt
            gi, gt = np.meshgrid(ui, th, indexing="ij")
            for sj in (-1, 1):
                for sk in (-1, 1):
                    p = np.zeros((gi.size, 3))
                    p[:, i] = gi.ravel()
                    p[:, j] = sj * (E[j] + rho * np.cos(gt.ravel()))
                    p[:, k] = sk * (E[k] + rho * np.sin(gt.ravel()))
                    pts.append(p)
                    wts.append(np.full(gi.size, np.pi * rho * E[i] / gi.size))
        nb = max(8, int(np.ceil(4 * np.pi * rho**2 / cell**2)))
        u = fibonacci_sphere(8 * max(1, nb // 8))
        for signs in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3):
            sel = np.all(u * signs > 0, axis=1)
            pts.append(signs * E + rho * u[sel])
            wts.append(np.full(sel.sum(), 0.5 * np.pi * rho**2 / sel.sum()))
    return np.concatenate(pts), np.concatenate(wts), area


def rounded_box(half_extents, corner_radius: float = 0.0, *, n_nodes: int | None = None,
                spacing: float | None = None, density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """A box of ``half_extents`` [3] (outer) with edges and corners rounded to ``corner_radius``.

    Φ = (exact box signed distance of the core, half-extents − ρ) − ρ, exact.
    Volume and principal inertia in closed form (core box, face slabs, edge
    quarter-cylinders, corner ball octants). Nodes on a cell-centred grid on
    each face, strip and corner piece, weights = piece area / count (sum = exact
    area). ρ = 0 is the sharp box.
    """
    half = np.asarray(half_extents, dtype=np.float64)
    if half.shape != (3,) or not np.all(np.isfinite(half)) or np.any(half <= 0):
        raise ValueError(f"half_extents must be 3 positive numbers, got {half_extents}")
    rho = float(corner_radius)
    if not (0 <= rho < half.min()):
        raise ValueError(f"corner_radius must be in [0, min half-extent={half.min()}), got {corner_radius}")
    half = np.sort(half)[::-1]
    vol, m2 = _box_moments(half, rho)
    E = half - rho

    def sdf(x):
        q = np.abs(x) - E
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0) - rho

    r_eq = (3 * vol / (4 * np.pi)) ** (1 / 3)
    h = min(r_eq / 10, half[2] / 4) if spacing is None else float(spacing)
    area_guess = 8 * (half[0] * half[1] + half[1] * half[2] + half[0] * half[2])
    n = default_n_nodes(area_guess, h) if n_nodes is None else int(n_nodes)
    if n < 8:
        raise ValueError(f"n_nodes must be >= 8, got {n}")
    nodes, w, _ = _box_surface_nodes(half, rho, n)
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3) * half
    return template_3d(sdf, vol, np.zeros(3), np.diag(m2), np.vstack([corners, nodes]), nodes, w,
                       spacing=h, density=density, radius=float(np.linalg.norm(E) + rho),
                       r_in=half[2])[0]


# ============================================================================ superquadric

def _dirichlet3(p, alpha):
    """∫ x^α over the positive octant of the unit superquadric Σ|x_i|^p ≤ 1 (Dirichlet)."""
    return np.exp(gammaln((alpha + 1) / p) + 2 * gammaln(1 / p) - gammaln((alpha + 3) / p + 1)) / p**3


def superquadric(a: float, b: float, c: float, exponent: float = 4.0, *, level: int = 5,
                 n_nodes: int | None = None, spacing: float | None = None,
                 density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """A superquadric |x/a|^p + |y/b|^p + |z/c|^p ≤ 1 (p ≥ 1; p = 2 ellipsoid, p → ∞ box).

    Volume 8abc Γ(1+1/p)³/Γ(1+3/p) and principal moments from Dirichlet's
    integral (closed forms, stored). Φ is the exact signed distance to a mesh of
    the surface: an icosphere of ``level`` subdivisions (20·4^level faces,
    radially projected), so Φ carries the mesh's O(edge²·curvature) error.
    """
    ax = np.array([positive("a", a), positive("b", b), positive("c", c)])
    p = check_exponent(exponent)
    ax = np.sort(ax)[::-1]
    V, F = icosphere(int(level))
    r = np.sum(np.abs(V / ax) ** p, axis=1) ** (-1 / p)
    V = V * r[:, None]
    V, F = validate_mesh(V, F)
    vol = 8 * np.prod(ax) * _dirichlet3(p, 0)
    m2 = 8 * np.prod(ax) * ax**2 * _dirichlet3(p, 2)
    area = float(face_areas(V, F).sum())
    r_eq = (3 * vol / (4 * np.pi)) ** (1 / 3)
    h = min(r_eq / 10, ax[2] / 4) if spacing is None else float(spacing)
    n = default_n_nodes(area, h) if n_nodes is None else int(n_nodes)
    nodes, w = surface_nodes(V, F, n)
    return template_3d(MeshDistance(V, F), vol, np.zeros(3), np.diag(m2), V, nodes, w,
                       spacing=h, density=density, r_in=ax[2])[0]
