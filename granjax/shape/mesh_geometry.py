"""Closed triangle meshes: validation, areas, volume and moments, subdivision, surface nodes, icosphere.

A mesh is ``(vertices [n, 3], faces [m, 3])`` with faces wound counter-clockwise
seen from outside (outward normals, positive signed volume); `validate_mesh`
checks that it is closed and consistently oriented.

* Volume, centroid and second-moment tensor from signed tetrahedra
  (origin, a, b, c): ∫ x xᵀ dV = V/20 (Σ vᵢvᵢᵀ + s sᵀ), s = a + b + c (Tonon 2004).
* Nodes: mesh vertices (refined by midpoint subdivision, or merged by
  vertex clustering, to ≈ ``n_nodes``), each weighted by the surface area it
  represents (a third of each incident face, summed over merged vertices):
  the weights sum to the mesh's surface area exactly.
"""

from __future__ import annotations

import numpy as np

__all__ = ["cell_labels", "face_areas", "icosphere", "mesh_moments", "signed_volume", "subdivide",
           "surface_components", "surface_nodes", "validate_mesh", "vertex_areas"]


# ----------------------------------------------------------------------------- validation

def validate_mesh(vertices, faces, *, name: str = "mesh", allow_disjoint: bool = False):
    """Check a closed, consistently outward-oriented triangle mesh; return (V [n,3] f64, F [m,3] int).

    Unused vertices are dropped (faces re-indexed). Raises `ValueError` naming
    the problem: bad shapes, NaN/Inf, indices out of range, degenerate faces
    (repeated index or zero area), not watertight (an edge not shared by
    exactly two faces), inconsistent winding, several closed surfaces (unless
    ``allow_disjoint``: one grain is one surface; two pieces would move as one
    rigid body), inverted (negative volume) or zero volume.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"{name} vertices must be [n, 3], got shape {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] < 4:
        raise ValueError(f"{name} faces must be [m >= 4, 3], got shape {F.shape}")
    if not np.issubdtype(F.dtype, np.integer):
        raise ValueError(f"{name} faces must be integer vertex indices, got dtype {F.dtype}")
    if not np.all(np.isfinite(V)):
        raise ValueError(f"{name} vertices contain NaN or Inf")
    if F.min() < 0 or F.max() >= V.shape[0]:
        raise ValueError(f"{name} face indices must be in [0, {V.shape[0] - 1}], "
                         f"got range [{F.min()}, {F.max()}]")
    used, F = np.unique(F, return_inverse=True)
    F = F.reshape(-1, 3).astype(np.int64)
    V = V[used]
    rep = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    if rep.any():
        raise ValueError(f"{name} has {rep.sum()} degenerate faces (a repeated vertex index), "
                         f"e.g. face {np.flatnonzero(rep)[0]}")
    scale = np.ptp(V, axis=0).max()
    area = face_areas(V, F)
    if np.any(area <= 1e-14 * scale**2):
        bad = np.flatnonzero(area <= 1e-14 * scale**2)
        raise ValueError(f"{name} has {bad.size} degenerate (zero-area) faces, e.g. face {bad[0]}")
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    und = np.sort(directed, axis=1)
    _, count = np.unique(und, axis=0, return_counts=True)
    if np.any(count != 2):
        k = int(np.sum(count != 2))
        raise ValueError(f"{name} is not watertight: {k} edges are not shared by exactly two "
                         f"faces (counts found: {sorted(set(count.tolist()) - {2})})")
    _, dcount = np.unique(directed, axis=0, return_counts=True)
    if np.any(dcount != 1):
        raise ValueError(f"{name} has inconsistently wound faces: {int(np.sum(dcount != 1))} "
                         "directed edges are used twice (neighbouring faces disagree on orientation)")
    if not allow_disjoint:
        comp = surface_components(F)
        k = int(comp.max()) + 1
        if k > 1:
            sizes = np.bincount(comp)
            raise ValueError(
                f"{name} has {k} separate closed surfaces (faces per surface: "
                f"{', '.join(str(int(x)) for x in sizes[:8])}{', …' if k > 8 else ''}); a grain is "
                "one closed surface: split the mesh (granjax.shape.mesh_geometry.surface_components "
                "labels each face) and make one grain of each, or pass allow_disjoint=True for a "
                "grain with an internal void or pieces that move as one rigid body")
    vol = signed_volume(V, F)
    if abs(vol) <= 1e-12 * scale**3:
        raise ValueError(f"{name} encloses zero volume")
    if vol < 0:
        raise ValueError(f"{name} is inverted: signed volume {vol:.4g} < 0 (faces are wound "
                         "clockwise seen from outside); reverse the winding, faces[:, ::-1]")
    return V, F


def surface_components(faces) -> np.ndarray:
    """[m] label 0..K−1 of the connected surface (faces joined by shared edges) of each face."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(faces)
    m = F.shape[0]
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    face = np.tile(np.arange(m), 3)
    _, edge_id = np.unique(edges, axis=0, return_inverse=True)
    edge_id = edge_id.ravel()
    # face ↔ edge incidence; faces sharing an edge are connected through it
    inc = coo_matrix((np.ones(3 * m), (face, edge_id)), shape=(m, int(edge_id.max()) + 1)).tocsr()
    _, labels = connected_components(inc @ inc.T, directed=False)
    return labels


def face_areas(V, F):
    """[m] areas of the triangles F of vertices V."""
    return 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)


def signed_volume(V, F):
    """Signed volume Σ det(a, b, c)/6 of a closed mesh (positive for outward winding)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.sum(np.einsum("ij,ij->i", a, np.cross(b, c))) / 6.0)


# ----------------------------------------------------------------------------- moments

def mesh_moments(vertices, faces):
    """Exact volume, centroid [3] and central second-moment tensor J [3, 3] of a closed mesh.

    J = ∫ (x − c)(x − c)ᵀ dV (length⁵); the inertia tensor per unit density is
    trace(J)·I − J. Signed tetrahedra from a point near the mesh (round-off):
    ∫ x xᵀ dV = V/20 (Σ vᵢvᵢᵀ + s sᵀ) per tetrahedron (0, a, b, c), s = a + b + c.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces)
    shift = V.mean(axis=0)
    a, b, c = V[F[:, 0]] - shift, V[F[:, 1]] - shift, V[F[:, 2]] - shift
    vt = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    vol = vt.sum()
    s = a + b + c
    cen = (vt[:, None] * s).sum(axis=0) / (4 * vol)
    S = (np.einsum("t,ti,tj->ij", vt, a, a) + np.einsum("t,ti,tj->ij", vt, b, b)
         + np.einsum("t,ti,tj->ij", vt, c, c) + np.einsum("t,ti,tj->ij", vt, s, s)) / 20.0
    J = S - vol * np.outer(cen, cen)
    return float(vol), cen + shift, J


# ----------------------------------------------------------------------------- nodes

def cell_labels(idx):
    """Dense labels 0..K−1 [n] of integer cell coordinates idx [n, 3] (1D keys: fast unique)."""
    idx = idx - idx.min(axis=0)
    span = idx.max(axis=0) + 1
    key = (idx[:, 0] * span[1] + idx[:, 1]) * span[2] + idx[:, 2]
    return np.unique(key, return_inverse=True)[1].ravel()


def subdivide(vertices, faces):
    """One midpoint (1 → 4) subdivision of a triangle mesh; keeps the surface and its winding."""
    V, F = np.asarray(vertices, dtype=np.float64), np.asarray(faces)
    nv = V.shape[0]
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = np.sort(e, axis=1)
    uniq, inv = np.unique(key[:, 0] * nv + key[:, 1], return_inverse=True)
    mid = nv + inv.reshape(3, -1).T  # [m, 3] midpoints of edges ab, bc, ca
    i, j = uniq // nv, uniq % nv
    V2 = np.vstack([V, 0.5 * (V[i] + V[j])])
    a, b, c = F[:, 0], F[:, 1], F[:, 2]
    ab, bc, ca = mid[:, 0], mid[:, 1], mid[:, 2]
    F2 = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                         np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)])
    return V2, F2


def vertex_areas(V, F):
    """[n] barycentric vertex areas: a third of each incident face (sum = surface area)."""
    w = np.zeros(V.shape[0])
    a = face_areas(V, F) / 3.0
    for k in range(3):
        np.add.at(w, F[:, k], a)
    return w


def surface_nodes(vertices, faces, n_nodes: int):
    """≈ n_nodes surface nodes [M, 3] on the mesh with area weights [M] summing to its area.

    Refines by midpoint subdivision until there are at least n_nodes vertices,
    then (if more than 10 % too many) merges vertices by clustering on a cubic
    cell grid whose cell size is bisected to get closest to n_nodes; each
    cluster is represented by its vertex nearest the cluster's area-weighted
    mean (so nodes stay on the surface) and carries the cluster's total area.
    """
    if n_nodes < 4:
        raise ValueError(f"n_nodes must be >= 4, got {n_nodes}")
    V, F = np.asarray(vertices, dtype=np.float64), np.asarray(faces)
    while V.shape[0] < n_nodes:
        V, F = subdivide(V, F)
    w = vertex_areas(V, F)
    if V.shape[0] <= 1.1 * n_nodes:
        return V, w
    lo = V.min(axis=0)
    ext = np.ptp(V, axis=0).max()

    def cluster(cell):
        return cell_labels(np.floor((V - lo) / cell).astype(np.int64))

    a, b = np.log(ext / V.shape[0]), np.log(ext)  # cell sizes: ~all vertices .. 1 cluster
    best = None
    for _ in range(40):
        mid = 0.5 * (a + b)
        lab = cluster(np.exp(mid))
        k = lab.max() + 1
        if best is None or abs(k - n_nodes) < abs(best[1] - n_nodes):
            best = (lab, k)
        if k == n_nodes:
            break
        a, b = (mid, b) if k > n_nodes else (a, mid)
    lab, k = best
    wsum = np.bincount(lab, weights=w, minlength=k)
    mean = np.stack([np.bincount(lab, weights=w * V[:, d], minlength=k) for d in range(3)], 1)
    mean /= wsum[:, None]
    d2 = np.sum((V - mean[lab]) ** 2, axis=1)
    order = np.lexsort((d2, lab))
    first = order[np.r_[True, lab[order][1:] != lab[order][:-1]]]
    return V[first], wsum


# ----------------------------------------------------------------------------- icosphere

def icosphere(level: int = 3):
    """Unit icosphere (vertices [n, 3], faces [20·4^level, 3]), outward winding."""
    t = (1 + 5**0.5) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
                 dtype=np.float64)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]])
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    for _ in range(level):
        V, F = subdivide(V, F)
        V /= np.linalg.norm(V, axis=1, keepdims=True)
    return V, F
