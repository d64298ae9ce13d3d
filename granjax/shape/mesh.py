"""3D grains from closed triangle meshes and implicit functions → `GrainTemplates` (capabilities G1).

A mesh is ``(vertices [n, 3], faces [m, 3])`` with faces wound counter-clockwise
seen from outside (outward normals, positive signed volume). Everything the
template stores is exact for that mesh:

* Φ at every grid point is the exact signed distance to the mesh: the nearest
  triangle by a vectorised point–triangle distance (numpy) over the faces that
  can be nearest — face clusters whose lower bound does not exceed the
  distance to the nearest vertex, so the result equals the full search — then
  re-measured with Ericson's closest-point routine and signed by the
  angle-weighted pseudo-normal of the nearest feature (face, edge or vertex;
  Bærentzen & Aanæs 2005), which is exact for closed, consistently oriented
  meshes.
* Volume, centroid and second-moment tensor from signed tetrahedra
  (origin, a, b, c): ∫ x xᵀ dV = V/20 (Σ vᵢvᵢᵀ + s sᵀ), s = a + b + c (Tonon 2004).
* Body frame: centroid at the origin, principal axes by eigen-decomposition of
  J = ∫ (x − c)(x − c)ᵀ dV, ordered by decreasing spread (body x is the
  longest axis), proper rotation. Principal moments of inertia are
  (trace J − λₖ) ρ, so ``inertia`` is ascending.
* Nodes: mesh vertices (refined by midpoint subdivision, or merged by
  vertex clustering, to ≈ ``n_nodes``), each weighted by the surface area it
  represents (a third of each incident face, summed over merged vertices):
  the weights sum to the mesh's surface area exactly.

Defaults: ``spacing`` h = r_eq / 10 with r_eq = (3V / 4π)^(1/3) (as `sphere`),
reduced to r_in / 4 for thin grains; a grid with fewer than 4 cells across the
inscribed diameter is refused. ``n_nodes`` = S / (3.1 h²), the node density
of `sphere`'s 402 nodes at h = r/10.
"""

from __future__ import annotations

import numpy as np

from granjax.shape.outline import grid_axes
from granjax.shape.templates import DEFAULT_DENSITY, grid_around, make_template



# ----------------------------------------------------------------------------- validation

def validate_mesh(vertices, faces, *, name: str = "mesh"):
    """Check a closed, consistently outward-oriented triangle mesh; return (V [n,3] f64, F [m,3] int).

    Unused vertices are dropped (faces re-indexed). Raises `ValueError` naming
    the problem: bad shapes, NaN/Inf, indices out of range, degenerate faces
    (repeated index or zero area), not watertight (an edge not shared by
    exactly two faces), inconsistent winding, inverted (negative volume) or
    zero volume.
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
    vol = signed_volume(V, F)
    if abs(vol) <= 1e-12 * scale**3:
        raise ValueError(f"{name} encloses zero volume")
    if vol < 0:
        raise ValueError(f"{name} is inverted: signed volume {vol:.4g} < 0 (faces are wound "
                         "clockwise seen from outside); reverse the winding, faces[:, ::-1]")
    return V, F


def face_areas(V, F):
    """[m] areas of the triangles F of vertices V."""
    return 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)


def signed_volume(V, F):
    """Signed volume Σ det(a, b, c)/6 of a closed mesh (positive for outward winding)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.sum(np.einsum("ij,ij->i", a, np.cross(b, c))) / 6.0)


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


def principal_frame_3d(J):
    """(R [3, 3], λ [3]): columns of R are principal axes of J by decreasing spread λ.

    World = centroid + R @ body; det R = +1. Within a degenerate eigenspace
    (relative gap < 1e-9) the axes are taken as close as possible to the world
    axes, so an axis-aligned spheroid or a cube keeps R = I (up to permutation).
    """
    J = np.asarray(J, dtype=np.float64)
    lam, vec = np.linalg.eigh(J)
    lam, vec = lam[::-1], vec[:, ::-1]
    tol = 1e-9 * abs(lam).sum()
    groups, start = [], 0
    for k in range(1, 4):
        if k == 3 or lam[k - 1] - lam[k] > tol:
            groups.append(range(start, k))
            start = k
    out = vec.copy()
    for g in groups:
        g = list(g)
        if len(g) == 1:
            v = vec[:, g[0]]
            out[:, g[0]] = v if v[np.argmax(np.abs(v))] > 0 else -v
            continue
        basis = vec[:, g]
        P = basis @ basis.T
        cand = P @ np.eye(3)  # projections of world axes onto the eigenspace
        order = np.argsort(-np.linalg.norm(cand, axis=0), kind="stable")
        chosen = []
        for i in order:
            v = cand[:, i].copy()
            for u in chosen:
                v -= (u @ v) * u
            if np.linalg.norm(v) > 1e-6:
                chosen.append(v / np.linalg.norm(v))
            if len(chosen) == len(g):
                break
        # keep the world-axis order inside the group so R is a permutation when possible
        chosen.sort(key=lambda u: int(np.argmax(np.abs(u))))
        for k, u in zip(g, chosen):
            out[:, k] = u if u[np.argmax(np.abs(u))] > 0 else -u
    if np.linalg.det(out) < 0:
        out[:, 2] = -out[:, 2]
    return out, lam


# ----------------------------------------------------------------------------- distance

def _closest_on_triangle(p, a, b, c):
    """Closest points q [N, 3] on triangles (a, b, c) [N, 3] to p [N, 3] and the feature code.

    Codes: 0, 1, 2 vertex a, b, c; 3 edge ab, 4 edge bc, 5 edge ca; 6 face
    (Ericson, Real-Time Collision Detection §5.1.5, vectorised).
    """
    ab, ac, ap = b - a, c - a, p - a
    dot = lambda u, v: np.einsum("ij,ij->i", u, v)
    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = p - b
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = p - c
    d5, d6 = dot(ab, cp), dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = d1 / (d1 - d3)
        t_ca = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        den = 1.0 / (va + vb + vc)
    conds = [
        (d1 <= 0) & (d2 <= 0),
        (d3 >= 0) & (d4 <= d3),
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),
        (d6 >= 0) & (d5 <= d6),
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),
        (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0),
    ]
    codes = np.select(conds, [0, 1, 3, 2, 5, 4], default=6)
    q = np.select(
        [codes[:, None] == k for k in range(6)],
        [a, b, c, a + t_ab[:, None] * ab, b + t_bc[:, None] * (c - b), a + t_ca[:, None] * ac],
        default=a + (vb * den)[:, None] * ab + (vc * den)[:, None] * ac,
    )
    return q, codes


def _cell_labels(idx):
    """Dense labels 0..K−1 [n] of integer cell coordinates idx [n, 3] (1D keys: fast unique)."""
    idx = idx - idx.min(axis=0)
    span = idx.max(axis=0) + 1
    key = (idx[:, 0] * span[1] + idx[:, 1]) * span[2] + idx[:, 2]
    return np.unique(key, return_inverse=True)[1].ravel()


class _MeshDistance:
    """Signed distance to a closed mesh (exact: nearest triangle + pseudo-normal sign)."""

    def __init__(self, V, F):
        self.V, self.F = V, F
        a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        n = np.cross(b - a, c - a)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        self.face_normal = n
        edges = [(a, b), (b, c), (c, a)]
        # per-edge data: direction e, e·e
        self.e = [q - p for p, q in edges]
        self.ee = [np.einsum("ij,ij->i", e, e) for e in self.e]
        # inward edge normals in the face plane: inside iff m·(x − p) >= 0 for all three edges
        self.m = [np.cross(n, e) for e in self.e]
        self.corner = [a, b, c]
        # structure-of-arrays copies for the flat pair kernel
        soa = lambda x: tuple(np.ascontiguousarray(x[:, d]) for d in range(3))
        self.soa_corner = [soa(x) for x in self.corner]
        self.soa_n = soa(n)
        self.soa_e = [soa(x) for x in self.e]
        self.soa_m = [soa(x) for x in self.m]
        # pseudo-normals: edges (sum of the two face normals), vertices (angle-weighted)
        directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        und = np.sort(directed, axis=1)
        key = und[:, 0] * V.shape[0] + und[:, 1]
        self.edge_key, inv = np.unique(key, return_inverse=True)
        self.edge_normal = np.zeros((self.edge_key.size, 3))
        np.add.at(self.edge_normal, inv, np.tile(n, (3, 1)))
        vn = np.zeros_like(V)
        for k in range(3):
            p0, p1, p2 = V[F[:, k]], V[F[:, (k + 1) % 3]], V[F[:, (k + 2) % 3]]
            u, w = p1 - p0, p2 - p0
            cosang = np.einsum("ij,ij->i", u, w) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
            np.add.at(vn, F[:, k], np.arccos(np.clip(cosang, -1, 1))[:, None] * n)
        self.vertex_normal = vn

    def _pair_d2(self, q, f):
        """[T] exact squared distance from points q [T, 3] to faces f [T] (flat pairs).

        Component-wise 1D arithmetic (structure of arrays): much faster in numpy
        than [T, 3] einsums, and differences only, so no cancellation.
        """
        qx, qy, qz = q[:, 0], q[:, 1], q[:, 2]
        nx, ny, nz = (c[f] for c in self.soa_n)
        inside = np.ones(len(f), dtype=bool)
        d2 = np.full(len(f), np.inf)
        for k in range(3):
            cx, cy, cz = (c[f] for c in self.soa_corner[k])
            ux, uy, uz = qx - cx, qy - cy, qz - cz
            if k == 0:
                dp = ux * nx + uy * ny + uz * nz
            mx, my, mz = (c[f] for c in self.soa_m[k])
            inside &= ux * mx + uy * my + uz * mz >= 0
            ex, ey, ez = (c[f] for c in self.soa_e[k])
            t = np.clip((ux * ex + uy * ey + uz * ez) / self.ee[k][f], 0.0, 1.0)
            wx, wy, wz = ux - t * ex, uy - t * ey, uz - t * ez
            d2 = np.minimum(d2, wx * wx + wy * wy + wz * wz)
        return np.where(inside, dp * dp, d2)

    def _make_clusters(self):
        """Face clusters (built once): KD-tree of vertices, face order, sizes, starts, centres, radii."""
        from scipy.spatial import cKDTree

        F, V = self.F, self.V
        cen = V[F].mean(axis=1)
        area = float(np.sum(face_areas(V, F)))
        # ~8 faces per cluster: the fastest of 4, 8 and 16 (benchmarks/bench_templates.py)
        fcell = np.sqrt(8 * area / F.shape[0])
        flab = _cell_labels(np.floor((cen - cen.min(0)) / fcell).astype(np.int64))
        order = np.argsort(flab, kind="stable")
        size = np.bincount(flab)
        gstart = np.concatenate([[0], np.cumsum(size)[:-1]])
        c_k = np.stack([np.bincount(flab, weights=cen[:, d]) for d in range(3)], 1) / size[:, None]
        corner_r = np.max(np.linalg.norm(V[F] - c_k[flab][:, None, :], axis=2), axis=1)
        r_k = np.zeros(size.size)
        np.maximum.at(r_k, flab, corner_r)
        return cKDTree(V), order, size, gstart, c_k, r_k

    def nearest_face(self, P):
        """[N] index of the nearest triangle to each point.

        Faces are grouped in small spatial clusters (centre c_k, radius r_k). For
        each point p, a cluster can hold the nearest face only if its lower bound
        |p − c_k| − r_k is at most U(p), the distance to the nearest mesh vertex
        (a point of the surface); only those (point, face) pairs are measured, as
        flat arrays. The result is the same as the full search (checked against
        brute force in the tests) at ~2 % of its pairs for a typical grain grid.
        """
        if not hasattr(self, "_clusters"):
            self._clusters = self._make_clusters()
        tree, order, size, gstart, c_k, r_k = self._clusters
        N = P.shape[0]
        upper = tree.query(P)[0]
        slack = 1e-12 * np.ptp(self.V, axis=0).max()  # round-off in the bound
        out = np.empty(N, dtype=np.int64)
        step = 512  # points per chunk: bounds the flat pair arrays to ~512 × M
        for s in range(0, N, step):
            p = P[s:s + step]
            # |p − c_k|² by components (no [n, 3] @ [3, K] matmul: BLAS threads thrash
            # on a loaded 2-core machine, and differences avoid cancellation)
            d2c = sum((p[:, d:d + 1] - c_k[None, :, d]) ** 2 for d in range(3))
            pi, ki = np.nonzero(np.sqrt(d2c) - r_k <= upper[s:s + step, None] + slack)
            cnt = size[ki]
            first_pair = np.cumsum(cnt) - cnt
            local = np.arange(cnt.sum()) - np.repeat(first_pair, cnt)
            fidx = order[np.repeat(gstart[ki], cnt) + local]
            pidx = np.repeat(pi, cnt)  # ascending: np.nonzero is row-major
            d2 = self._pair_d2(p[pidx], fidx)
            seg = np.flatnonzero(np.concatenate([[True], pidx[1:] != pidx[:-1]]))
            seg_min = np.repeat(np.minimum.reduceat(d2, seg), np.diff(np.append(seg, len(d2))))
            at_min = np.flatnonzero(d2 == seg_min)
            head = at_min[np.concatenate([[True], pidx[at_min][1:] != pidx[at_min][:-1]])]
            out[s + pidx[head]] = fidx[head]
        return out

    def __call__(self, P):
        """[N] exact signed distance of points P [N, 3] (negative inside)."""
        P = np.asarray(P, dtype=np.float64)
        f = self.nearest_face(P)
        F, V = self.F, self.V
        tri = F[f]
        q, code = _closest_on_triangle(P, V[tri[:, 0]], V[tri[:, 1]], V[tri[:, 2]])
        diff = P - q
        dist = np.linalg.norm(diff, axis=1)
        normal = self.face_normal[f].copy()
        is_v = code <= 2
        normal[is_v] = self.vertex_normal[tri[is_v, code[is_v]]]
        is_e = (code >= 3) & (code <= 5)
        i0 = tri[is_e, code[is_e] - 3]
        i1 = tri[is_e, (code[is_e] - 2) % 3]
        key = np.minimum(i0, i1) * V.shape[0] + np.maximum(i0, i1)
        normal[is_e] = self.edge_normal[np.searchsorted(self.edge_key, key)]
        sign = np.where(np.einsum("ij,ij->i", diff, normal) < 0, -1.0, 1.0)
        return sign * dist


def mesh_sdf(vertices, faces, points):
    """Exact signed distance [N] from points [N, 3] to a closed outward-wound mesh (negative inside)."""
    V, F = validate_mesh(vertices, faces)
    return _MeshDistance(V, F)(points)


# ----------------------------------------------------------------------------- nodes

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
        return _cell_labels(np.floor((V - lo) / cell).astype(np.int64))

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


# ----------------------------------------------------------------------------- templates

def template_3d(sdf_world, volume, centroid, J, surface_world, nodes_world, node_weight, *,
                spacing=None, density=DEFAULT_DENSITY, radius=None, r_in=None):
    """Assemble a 3D template from an exact shape description (building block).

    Args:
      sdf_world: callable [N, 3] → [N], exact signed distance in the input frame.
      volume, centroid [3], J [3, 3]: exact volume and central second moments.
      surface_world: [k, 3] points on the surface (grid extent, bounding radius).
      nodes_world, node_weight: nodes [M, 3] and area weights [M].
      spacing: h (default r_eq/10, lowered to r_in/4 for thin grains).
      radius: exact bounding radius (default max |surface − centroid|).
      r_in: inscribed radius if known (else estimated as −min Φ on the grid).
    Returns:
      (template, centroid [3], R [3, 3]) with world = centroid + R @ body.
    """
    R, lam = principal_frame_3d(J)
    c = np.asarray(centroid, dtype=np.float64)
    body_surface = (np.asarray(surface_world) - c) @ R
    lo, hi = body_surface.min(axis=0), body_surface.max(axis=0)
    r_eq = (3 * volume / (4 * np.pi)) ** (1 / 3)

    def sample(h):
        origin, shape = grid_around(lo, hi, h)
        pts = grid_axes(origin, h, shape).reshape(-1, 3)
        return origin, sdf_world(pts @ R.T + c).reshape(tuple(shape))

    if spacing is None:
        h = r_eq / 10 if r_in is None else min(r_eq / 10, r_in / 4)
        origin, phi = sample(h)
        if r_in is None and -phi.min() + 0.5 * np.sqrt(3) * h < 4 * h:  # thin: refine once
            h = max(-phi.min(), 1e-3 * r_eq) / 4
            origin, phi = sample(h)
    else:
        h = float(spacing)
        if not np.isfinite(h) or h <= 0:
            raise ValueError(f"spacing must be a finite number > 0, got {spacing}")
        if r_in is not None and h > r_in / 2:
            raise ValueError(
                f"grid too coarse for the grain: spacing {h:.4g} leaves fewer than 4 cells "
                f"across the inscribed diameter {2 * r_in:.4g}; use spacing <= {r_in / 2:.4g}")
        origin, phi = sample(h)
    if r_in is not None:
        r_in_max = r_in
    elif h <= -phi.min() / 2:  # a grid sample already proves r_in >= 2h: no refinement needed
        r_in_max = -phi.min()
    else:
        r_in_max = _inscribed_radius_bound(sdf_world, phi, origin, h, R, c)
    if h > r_in_max / 2:
        raise ValueError(
            f"grid too coarse for the grain: spacing {h:.4g} leaves fewer than 4 cells across "
            f"the inscribed diameter (at most {2 * r_in_max:.4g}); use spacing <= {r_in_max / 2:.4g}")
    nodes = (np.asarray(nodes_world) - c) @ R
    if radius is None:
        radius = float(np.max(np.linalg.norm(body_surface, axis=1)))
    inertia = np.trace(J) - lam
    tmpl = make_template(phi, origin, h, nodes, node_weight, volume, inertia,
                         density=density, radius=radius)
    return tmpl, c, R


def _inscribed_radius_bound(sdf_world, phi, origin, h, R, c):
    """Upper bound on the inscribed radius: −min Φ refined on two finer local grids.

    Φ is 1-Lipschitz, so the deepest point is within (√3/2)·step of a sample of
    each local grid (step h/2, then h/4, around the current deepest sample) and
    the true inscribed radius is at most −min + (√3/2)·h/4.
    """
    idx = np.unravel_index(np.argmin(phi), phi.shape)
    best, depth = origin + h * np.asarray(idx), -phi.min()
    offs = np.stack(np.meshgrid(*[np.arange(-2, 3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    for step in (h / 2, h / 4):
        pts = best + step * offs
        vals = sdf_world(pts @ R.T + c)
        k = int(np.argmin(vals))
        if -vals[k] > depth:
            best, depth = pts[k], -vals[k]
    return depth + 0.5 * np.sqrt(3) * h / 4


def default_n_nodes(area, h):
    """Default 3D node count S / (3.1 h²): `sphere`'s 402 nodes at h = r/10."""
    return max(12, int(round(area / (3.1 * h * h))))


def from_mesh(vertices, faces, *, spacing: float | None = None, n_nodes: int | None = None,
              density: float = DEFAULT_DENSITY, return_pose: bool = False):
    """A 3D grain template (T = 1) from a closed triangle mesh (G1; §3.1, §4.1).

    Args:
      vertices: [n, 3] positions (length unit of the grain, SI: m).
      faces: [m, 3] vertex indices, counter-clockwise seen from outside.
      spacing: grid spacing h (default r_eq/10, see module doc).
      n_nodes: target node count (default S/(3.1 h²)); the result is within a
        few percent of it (vertex clustering) or the mesh's own vertex count.
      density: ρ, mass per length³.
      return_pose: also return (centroid [3], quaternion [4] (w, x, y, z)) of the
        body frame in the input frame: world = centroid + R(q) @ body.
    Returns:
      `GrainTemplates` with exact Φ, volume, principal inertia, area-weighted
      nodes; with ``return_pose`` the tuple (template, centroid, quaternion).
    Raises:
      ValueError: not watertight, inconsistently wound, inverted, degenerate,
        or a grid too coarse for the grain.
    """
    V, F = validate_mesh(vertices, faces)
    vol, c, J = mesh_moments(V, F)
    dist = _MeshDistance(V, F)
    area = float(face_areas(V, F).sum())
    r_eq = (3 * vol / (4 * np.pi)) ** (1 / 3)
    h_nodes = r_eq / 10 if spacing is None else float(spacing)
    n = default_n_nodes(area, h_nodes) if n_nodes is None else int(n_nodes)
    nodes, w = surface_nodes(V, F, n)
    tmpl, c, R = template_3d(dist, vol, c, J, V, nodes, w, spacing=spacing, density=density)
    if return_pose:
        return tmpl, c, rotation_to_quaternion(R)
    return tmpl


def from_implicit(sdf_fn, bounds, *, resolution: int = 64, spacing: float | None = None,
                  n_nodes: int | None = None, density: float = DEFAULT_DENSITY):
    """A 3D template from an implicit function (negative inside) via marching cubes + `from_mesh`.

    Args:
      sdf_fn: callable [N, 3] → [N] (numpy), negative inside, zero on the surface;
        need not be a distance.
      bounds: ([3] lo, [3] hi) box that strictly contains the grain.
      resolution: marching-cubes cells along the longest side of ``bounds``; the
        mesh (and so Φ, volume, inertia) approximates the implicit surface to
        O((extent / resolution)²).
    """
    from skimage.measure import marching_cubes

    lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
        raise ValueError(f"bounds must be ([3] lo, [3] hi) with hi > lo, got {lo}, {hi}")
    if resolution < 8:
        raise ValueError(f"resolution must be >= 8, got {resolution}")
    hm = np.max(hi - lo) / resolution
    origin, shape = grid_around(lo, hi, hm, margin_cells=1)
    pts = grid_axes(origin, hm, shape).reshape(-1, 3)
    val = np.asarray(sdf_fn(pts), dtype=np.float64).reshape(tuple(shape))
    border = np.concatenate([val[[0, -1]].ravel(), val[:, [0, -1]].ravel(), val[..., [0, -1]].ravel()])
    if np.any(border <= 0):
        raise ValueError("the implicit shape reaches the bounds; enlarge bounds")
    if val.min() >= 0:
        raise ValueError("the implicit function is nowhere negative inside bounds (empty shape)")
    verts, faces, _, _ = marching_cubes(nudge_off_level(val, 0.0, hm), 0.0, spacing=(hm, hm, hm))
    verts = verts + origin
    if signed_volume(verts, faces) < 0:  # skimage's winding convention: make it outward
        faces = faces[:, ::-1]
    return from_mesh(verts, faces, spacing=spacing, n_nodes=n_nodes, density=density)


def nudge_off_level(values, level, h):
    """Samples within 1e-6 h of ``level`` moved to level + 1e-6 h (marching-cubes hygiene).

    A sample exactly on the iso-level makes marching cubes emit zero-area
    triangles (coincident vertices); moving it by 1e-6 h shifts the surface by at
    most that much and keeps the mesh a valid closed manifold.
    """
    v = np.asarray(values, dtype=np.float64)
    return np.where(np.abs(v - level) < 1e-6 * h, level + 1e-6 * h, v)


def rotation_to_quaternion(R) -> np.ndarray:
    """Unit quaternion (w, x, y, z) [4] of a proper rotation matrix R [3, 3] (w ≥ 0)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    cands = np.array([1 + tr, 1 + R[0, 0] - R[1, 1] - R[2, 2],
                      1 - R[0, 0] + R[1, 1] - R[2, 2], 1 - R[0, 0] - R[1, 1] + R[2, 2]])
    k = int(np.argmax(cands))
    s = 2 * np.sqrt(cands[k])
    if k == 0:
        q = [s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif k == 1:
        q = [(R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s]
    else:
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4]
    q = np.asarray(q)
    return q if q[0] >= 0 else -q


def quaternion_to_rotation(q) -> np.ndarray:
    """Rotation matrix [3, 3] of a quaternion (w, x, y, z) (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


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
