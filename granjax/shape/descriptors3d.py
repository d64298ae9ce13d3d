"""3D morphological descriptors of closed triangle meshes (capabilities M4–M7; §3.1).

A mesh is ``(vertices [n, 3], faces [m, 3])``: a closed, consistently oriented
(outward normals, counterclockwise seen from outside) triangle surface. Host
code in numpy/scipy, one grain per call: these run once per grain when a
library is built, not inside a simulation step.

* `volume`, `surface_area` — divergence theorem, exact for the mesh.
* `sphericity` Ψ = π^(1/3) (6V)^(2/3) / A (eq. 3.1).
* `principal_extents` R1 ≥ R2 ≥ R3 — half-lengths of the vertex cloud along
  the principal axes of the solid's second-moment tensor (Fig. 3.4, eq. 3.3).
* `principal_curvatures` — per-vertex k_min ≤ k_max from a weighted
  least-squares height-field (quadric) fit over a neighbourhood whose radius
  is the measuring length scale (§3.1, "reference points"), and
  `curvature_statistics` — area-weighted mean and standard deviation of
  k·R̄ (eqs 3.5, 3.6; weights w_i = sum of the areas of the faces at vertex i).
* `roundness_3d` = 1 / (R̄ · C_max), C_max the weighted mean k_max at the
  D/10 length scale (eq. 3.4).
* `convexity_3d` = V / V_hull (outlook §6.2), `elongation_flatness`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.spatial import ConvexHull, cKDTree

__all__ = [
    "CurvatureStatistics", "convexity_3d", "curvature_statistics", "elongation_flatness",
    "principal_curvatures", "principal_extents", "roundness_3d", "sphericity",
    "surface_area", "vertex_weights", "volume",
]


# ----------------------------------------------------------------------------- validation


def _check_mesh(vertices, faces):
    """Validate a closed outward triangle mesh; return float64 vertices, int faces."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
        raise ValueError(f"vertices must have shape [n >= 4, 3], got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 4:
        raise ValueError(f"faces must have shape [m >= 4, 3], got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer vertex indices, got dtype {f.dtype}")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError(f"faces index vertices in [0, {v.shape[0] - 1}], got range "
                         f"[{f.min()}, {f.max()}]")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices contain NaN or Inf")
    # Watertight and consistently oriented: every directed edge exactly once,
    # and its reverse exactly once.
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = v.shape[0]
    code = directed[:, 0].astype(np.int64) * n + directed[:, 1]
    rev = directed[:, 1].astype(np.int64) * n + directed[:, 0]
    uniq, counts = np.unique(code, return_counts=True)
    if np.any(counts > 1):
        raise ValueError("mesh is not consistently oriented (a directed edge appears twice)")
    if not np.all(np.isin(rev, uniq)):
        raise ValueError("mesh is not watertight (an edge has only one face)")
    vol = _signed_volume(v, f)
    if not vol > 0:
        raise ValueError(f"mesh is inverted or degenerate (signed volume {vol:.3g} <= 0); "
                         "faces must be counterclockwise seen from outside")
    return v, f.astype(np.int64)


def _signed_volume(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


# ----------------------------------------------------------------------------- integrals


def volume(vertices, faces) -> float:
    """Enclosed volume of a closed outward mesh (divergence theorem), length³."""
    v, f = _check_mesh(vertices, faces)
    return _signed_volume(v, f)


def _face_vectors(v, f):
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # 2 × area × normal


def surface_area(vertices, faces) -> float:
    """Total area of the mesh's triangles, length²."""
    v, f = _check_mesh(vertices, faces)
    return float(0.5 * np.linalg.norm(_face_vectors(v, f), axis=1).sum())


def sphericity(vertices, faces) -> float:
    """Sphericity Ψ = π^(1/3) (6V)^(2/3) / A of a closed mesh (Wadell 1935; eq. 3.1).

    Dimensionless in (0, 1], 1 for a sphere. On a mesh inscribed in a smooth
    surface both V and A converge at second order in the edge length.
    """
    v, f = _check_mesh(vertices, faces)
    vol = _signed_volume(v, f)
    area = 0.5 * np.linalg.norm(_face_vectors(v, f), axis=1).sum()
    return float(np.pi ** (1 / 3) * (6 * vol) ** (2 / 3) / area)


def _solid_moments(v, f):
    """Volume, centroid [3] and centred second moments ∫(x−c)(x−c)ᵀ dV [3, 3]."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vt = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0  # signed tetra volumes (apex at 0)
    vol = vt.sum()
    centroid = (vt[:, None] * (a + b + c)).sum(0) / (4.0 * vol)
    s = a + b + c
    outer = (np.einsum("ti,tj->tij", a, a) + np.einsum("ti,tj->tij", b, b)
             + np.einsum("ti,tj->tij", c, c) + np.einsum("ti,tj->tij", s, s))
    second = (vt[:, None, None] * outer).sum(0) / 20.0
    return vol, centroid, second - vol * np.outer(centroid, centroid)


def principal_extents(vertices, faces):
    """Half-extents R1 ≥ R2 ≥ R3 of a grain along its principal axes (Fig. 3.4).

    Returns (R [3], axes [3, 3]) with ``axes[k]`` the unit principal axis of
    R[k]. Axes: eigenvectors of the solid's second-moment tensor (exact from
    the mesh, so independent of how vertices are distributed). R_k: half of
    the vertex cloud's extent (max − min of the projections) along axis k —
    the "distance of the surface to the centroid along each principal axis"
    of §3.1 made symmetric; for an ellipsoid with vertices at its poles it is
    exactly (a, b, c) sorted.
    """
    v, f = _check_mesh(vertices, faces)
    _, _, second = _solid_moments(v, f)
    _, vecs = np.linalg.eigh(second)
    axes = vecs.T
    proj = v @ axes.T
    R = 0.5 * (proj.max(0) - proj.min(0))
    order = np.argsort(-R)
    return R[order], axes[order]


def elongation_flatness(vertices, faces):
    """Elongation R2/R1 and flatness R3/R2 from the principal extents (Zingg ratios).

    Returns (elongation, flatness), each in (0, 1]; both 1 for a sphere; an
    ellipsoid a ≥ b ≥ c gives (b/a, c/b). Capability M7.
    """
    R, _ = principal_extents(vertices, faces)
    return float(R[1] / R[0]), float(R[2] / R[1])


def convexity_3d(vertices, faces) -> float:
    """3D convexity V / V_hull (outlook §6.2), 1 for convex grains. Hull by scipy (Qhull)."""
    v, f = _check_mesh(vertices, faces)
    return float(_signed_volume(v, f) / ConvexHull(v).volume)


# ----------------------------------------------------------------------------- curvature


def vertex_weights(vertices, faces) -> np.ndarray:
    """Vertex weights w_i = sum of the areas of the faces containing vertex i (§3.1).

    Returns [n], length². (They sum to 3 × the surface area.)
    """
    v, f = _check_mesh(vertices, faces)
    return _vertex_weights(v, f)


def _vertex_weights(v, f):
    area = 0.5 * np.linalg.norm(_face_vectors(v, f), axis=1)
    w = np.zeros(v.shape[0])
    np.add.at(w, f.ravel(), np.repeat(area, 3))
    return w


def _vertex_normals(v, f):
    fv = _face_vectors(v, f)
    nrm = np.zeros_like(v)
    for k in range(3):
        np.add.at(nrm, f[:, k], fv)
    return nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def _adjacency(n, f):
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    a = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n)).tocsr()
    a.data[:] = 1.0
    return a


def _neighbour_pairs(v, f, normals, scale):
    """Directed pairs (i, j), j a reference point of i: 2-ring, or ball of radius scale."""
    n = v.shape[0]
    adj = _adjacency(n, f)
    if scale is None:
        reach = (adj + adj @ adj).tocoo()
        i, j = reach.row, reach.col
    else:
        pairs = cKDTree(v).query_pairs(r=scale, output_type="ndarray")
        ring = adj.tocoo()
        # the 1-ring pairs the ball misses (query_pairs: distance <= r, each pair once)
        far = np.linalg.norm(v[ring.row] - v[ring.col], axis=1) > scale
        i = np.concatenate([pairs[:, 0], pairs[:, 1], ring.row[far]])
        j = np.concatenate([pairs[:, 1], pairs[:, 0], ring.col[far]])
    keep = (i != j) & (np.einsum("ij,ij->i", normals[i], normals[j]) > 0)
    return i[keep], j[keep]


def principal_curvatures(vertices, faces, *, scale: float | None = None):
    """Principal curvatures k_min ≤ k_max at every vertex of a closed mesh (§3.1).

    ``vertices`` [n, 3] (length), ``faces`` [m, 3]. Returns (k_min [n],
    k_max [n]) in 1/length, positive where the surface is convex (1/r for
    a sphere of radius r).

    At each vertex i, with the unit normal n_i (area-weighted face normals)
    and d_j = p_j − p_i for each reference point j, the sphere tangent to
    the surface at p_i through p_j satisfies −2 d_j·n_i = κ_ij |d_j|²: κ_ij
    is the normal curvature in the tangent direction θ_ij of p_j, averaged
    over the chord (after Chen & Schmitt 1992). Euler's formula
    κ(θ) = A cos²θ + 2B cosθ sinθ + C sin²θ is fitted in that form,

        −2 d_j·n_i ≈ |d_j|² κ(θ_j) + 2 t·d_j,

    by least squares on the *heights* (residuals in length, weighted by the
    vertex weights w_j), with a tangent vector t that absorbs the error of
    the estimated normal (a tilt t of n_i changes d_j·n_i by −t·d_j exactly).
    k_min, k_max are the eigenvalues of [[A, B], [B, C]]. The model is exact
    on a sphere for any placement of the vertices on it and any normal
    error. Fitting heights rather than κ_ij = −2 d_j·n_i / |d_j|² itself is
    what makes it robust on marching-cubes meshes: their vertices sit off the
    surface by ε = O(h²κ) and come in near-coincident pairs (|d| ≪ edge), for
    which the error 2ε/|d|² of κ_ij is unbounded; as a height the same error
    is ε, and a near point carries little weight (leverage |d|²).

    On a smooth surface κ_ij is the normal curvature averaged over the chord,
    so a larger scale smooths features smaller than it — the thesis's
    "curvature at a length scale". The length scale (§3.1: the distance
    between the point of interest and its reference points) is ``scale``:
    the reference points are the vertices within Euclidean distance
    ``scale`` on the same side (n_i·n_j > 0), always including the 1-ring (so
    a scale below the edge length means the 1-ring; a vertex with fewer than
    5 reference points is a ValueError). ``scale=None`` uses the 2-ring, i.e.
    a scale of about twice the mesh's edge length: the mesh coarseness sets
    the scale, as in the thesis's multi-resolution meshes. Accuracy on the
    test meshes is stated in tests/shape/test_descriptors_3d.py and
    docs/descriptors.md.
    """
    v, f = _check_mesh(vertices, faces)
    if scale is not None and not scale > 0:
        raise ValueError(f"scale must be > 0 (a length) or None, got {scale}")
    return _principal_curvatures(v, f, scale)


def _principal_curvatures(v, f, scale):
    n = v.shape[0]
    normals = _vertex_normals(v, f)
    weights = _vertex_weights(v, f)
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = helper - np.einsum("ij,ij->i", helper, normals)[:, None] * normals
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(normals, e1)

    i, j = _neighbour_pairs(v, f, normals, scale)
    counts = np.bincount(i, minlength=n)
    if counts.min() < 5:
        worst = int(np.argmin(counts))
        raise ValueError(
            f"scale = {scale} is too small for this mesh: vertex {worst} has "
            f"{counts.min()} reference points, the fit needs >= 5 "
            f"(mean edge length {_mean_edge(v, f):.4g}; use scale >= ~2 edge lengths or None)")
    d = v[j] - v[i]
    u = np.einsum("ij,ij->i", d, e1[i])
    w_ = np.einsum("ij,ij->i", d, e2[i])
    h = np.einsum("ij,ij->i", d, normals[i])
    dd = np.einsum("ij,ij->i", d, d)
    rho2 = np.maximum(u * u + w_ * w_, 1e-300)
    # Columns made dimensionless by each vertex's rms reference distance L_i, so that
    # the conditioning test below means the same at every size.
    length = np.sqrt(np.bincount(i, weights=dd, minlength=n) / counts)
    L = length[i]
    q = dd / (L * L * rho2)
    phi = np.stack([q * u * u, 2 * q * u * w_, q * w_ * w_, 2 * u / L, 2 * w_ / L], axis=1)
    y = -2.0 * h / L
    wt = weights[j]
    gram = np.empty((n, 5, 5))
    for a in range(5):
        for b in range(a, 5):
            gram[:, a, b] = gram[:, b, a] = np.bincount(i, weights=wt * phi[:, a] * phi[:, b],
                                                        minlength=n)
    rhs = np.stack([np.bincount(i, weights=wt * y * phi[:, a], minlength=n) for a in range(5)], 1)
    cond = np.linalg.cond(gram)
    if not np.all(cond < 1e8):
        raise ValueError(
            f"reference points of vertex {int(np.argmax(cond))} do not span enough "
            "directions for a curvature fit; increase scale")
    coef = np.linalg.solve(gram, rhs[..., None])[..., 0]
    A, B, C = coef[:, 0] / length, coef[:, 1] / length, coef[:, 2] / length
    disc = np.sqrt(0.25 * (A - C) ** 2 + B * B)
    k_max = 0.5 * (A + C) + disc
    k_min = 0.5 * (A + C) - disc
    return k_min, k_max


def _mean_edge(v, f):
    return float(np.linalg.norm(v[f] - v[np.roll(f, -1, axis=1)], axis=-1).mean())


class CurvatureStatistics(NamedTuple):
    """Area-weighted statistics of the normalised principal curvatures k·R̄ (eqs 3.5, 3.6)."""

    mean_min: float
    """μ of k_min·R̄ (1 for a sphere)."""
    std_min: float
    """σ of k_min·R̄."""
    mean_max: float
    """μ of k_max·R̄."""
    std_max: float
    """σ of k_max·R̄."""
    R_bar: float
    """R̄ = (R1 + R2 + R3) / 3, length (eq. 3.3)."""
    scale: float
    """the length scale used (for scale=None: the mean 2-ring radius), length."""


def _weighted_stats(x, w):
    mean = np.sum(w * x) / np.sum(w)
    return float(mean), float(np.sqrt(np.sum(w * (x - mean) ** 2) / np.sum(w)))


def curvature_statistics(vertices, faces, *, scale: float | None = None) -> CurvatureStatistics:
    """Weighted mean and std of k_min·R̄ and k_max·R̄ over the vertices (§3.1, eqs 3.3–3.6).

    Weights w_i = sum of the areas of vertex i's faces; R̄ from
    `principal_extents`; ``scale`` as in `principal_curvatures`.
    """
    v, f = _check_mesh(vertices, faces)
    if scale is not None and not scale > 0:
        raise ValueError(f"scale must be > 0 (a length) or None, got {scale}")
    R, _ = principal_extents(v, f)
    r_bar = float(R.mean())
    k_min, k_max = _principal_curvatures(v, f, scale)
    w = _vertex_weights(v, f)
    if scale is None:
        edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean()
        used = 2.0 * edge
    else:
        used = float(scale)
    m_min, s_min = _weighted_stats(k_min * r_bar, w)
    m_max, s_max = _weighted_stats(k_max * r_bar, w)
    return CurvatureStatistics(m_min, s_min, m_max, s_max, r_bar, used)


def roundness_3d(vertices, faces, *, scale: float | None = None) -> float:
    """3D roundness 1 / (R̄ · C_max), C_max the weighted mean k_max at the D/10 scale (eq. 3.4).

    D = 2 R̄ (the diameter of the sphere of radius R̄, eq. 3.3), so the
    default length scale is R̄ / 5; pass ``scale`` to override. 1 for a
    sphere; for an ellipsoid it is the inverse of the mean of k_max·R̄.

    The mesh must resolve the scale: its mean edge length must be at most
    scale / 2 (about two rings of reference points inside the scale), else
    a ValueError names the face count to remesh to (e.g. with
    `granjax.shape.to_mesh`). Marching-cubes meshes of the project's
    templates are accepted; their accuracy is in docs/descriptors.md.
    """
    v, f = _check_mesh(vertices, faces)
    R, _ = principal_extents(v, f)
    r_bar = float(R.mean())
    s = r_bar / 5.0 if scale is None else scale
    if not s > 0:
        raise ValueError(f"scale must be > 0 (a length) or None, got {scale}")
    edge = _mean_edge(v, f)
    if edge > s / 2:
        need = int(np.ceil(1.1 * f.shape[0] * (2 * edge / s) ** 2 / 100) * 100)  # 10 % margin
        raise ValueError(
            f"mesh too coarse for roundness_3d: mean edge length {edge:.4g} > scale/2 = {s / 2:.4g} "
            f"(scale {s:.4g}{' = R̄/5' if scale is None else ''}); the curvature fit needs about two "
            f"edge lengths inside the scale. Remesh to about {need} faces or more, e.g. "
            f"granjax.shape.to_mesh(template, n_faces={need})")
    _, k_max = _principal_curvatures(v, f, s)
    w = _vertex_weights(v, f)
    c_max = np.sum(w * k_max) / np.sum(w)
    return float(1.0 / (r_bar * c_max))
