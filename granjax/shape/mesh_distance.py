"""Exact signed distance to a closed, outward-wound triangle mesh (capabilities G1).

`MeshDistance` finds the nearest triangle of each point by a vectorised
point–triangle distance (numpy) over the faces that can be nearest — face
clusters whose lower bound does not exceed the distance to the nearest
vertex, so the result equals the full search — then re-measures it with
Ericson's closest-point routine (`closest_on_triangle`) and signs it by the
angle-weighted pseudo-normal of the nearest feature (face, edge or vertex;
Bærentzen & Aanæs 2005), which is exact for closed, consistently oriented
meshes. `mesh_sdf` validates the mesh first.
"""

from __future__ import annotations

import numpy as np

from granjax.shape.mesh_geometry import cell_labels, face_areas, validate_mesh

__all__ = ["MeshDistance", "closest_on_triangle", "mesh_sdf"]


def closest_on_triangle(p, a, b, c):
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


class MeshDistance:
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
        flab = cell_labels(np.floor((cen - cen.min(0)) / fcell).astype(np.int64))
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
        q, code = closest_on_triangle(P, V[tri[:, 0]], V[tri[:, 1]], V[tri[:, 2]])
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
    return MeshDistance(V, F)(points)
