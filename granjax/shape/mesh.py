"""3D grains from closed triangle meshes and implicit functions → `GrainTemplates` (capabilities G1).

A mesh is ``(vertices [n, 3], faces [m, 3])`` with faces wound counter-clockwise
seen from outside (outward normals, positive signed volume; checked by
`granjax.shape.mesh_geometry.validate_mesh`). Everything `from_mesh` stores is
exact for that mesh:

* Φ at every grid point is the exact signed distance to the mesh
  (`granjax.shape.mesh_distance`).
* Volume, centroid and second-moment tensor from signed tetrahedra
  (`granjax.shape.mesh_geometry.mesh_moments`).
* Body frame: centroid at the origin, principal axes by eigen-decomposition of
  J = ∫ (x − c)(x − c)ᵀ dV, ordered by decreasing spread (body x is the
  longest axis), proper rotation. Principal moments of inertia are
  (trace J − λₖ) ρ, so ``inertia`` is ascending.
* Nodes: area-weighted mesh vertices whose weights sum to the mesh's surface
  area (`granjax.shape.mesh_geometry.surface_nodes`).

Defaults: ``spacing`` h = r_eq / 10 with r_eq = (3V / 4π)^(1/3) (as `sphere`),
reduced to r_in / 4 for thin grains; a grid with fewer than 4 cells across the
inscribed diameter is refused, and so is one of more than ``max_grid_points``
points (default 2^22, `granjax.shape.templates.check_grid_size`: the error names
the spacing range that fits, or calls the grain too thin for the bound). ``n_nodes`` = S / (3.1 h²), the node density
of `sphere`'s 402 nodes at h = r/10.

`template_3d` assembles a template from any exact shape description (the 3D
canonical shapes use it too); `from_implicit` meshes an implicit function by
marching cubes; `rotation_to_quaternion` and `quaternion_to_rotation` convert
the body frame's rotation.
"""

from __future__ import annotations

import numpy as np

from granjax.shape.mesh_distance import MeshDistance
from granjax.shape.mesh_geometry import (face_areas, mesh_moments, signed_volume, surface_nodes,
                                         validate_mesh)
from granjax.shape.outline import grid_axes
from granjax.shape.templates import DEFAULT_DENSITY, MAX_GRID_POINTS, check_grid_size, make_template

__all__ = ["default_n_nodes", "from_implicit", "from_mesh", "nudge_off_level", "principal_frame_3d",
           "quaternion_to_rotation", "rotation_to_quaternion", "template_3d"]


# ----------------------------------------------------------------------------- body frame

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


# ----------------------------------------------------------------------------- templates

def template_3d(sdf_world, volume, centroid, J, surface_world, nodes_world, node_weight, *,
                spacing=None, density=DEFAULT_DENSITY, radius=None, r_in=None,
                max_grid_points: int = MAX_GRID_POINTS):
    """Assemble a 3D template from an exact shape description (building block).

    Args:
      sdf_world: callable [N, 3] → [N], exact signed distance in the input frame.
      volume, centroid [3], J [3, 3]: exact volume and central second moments.
      surface_world: [k, 3] points on the surface (grid extent, bounding radius).
      nodes_world, node_weight: nodes [M, 3] and area weights [M].
      spacing: h (default r_eq/10, lowered to r_in/4 for thin grains).
      radius: exact bounding radius (default max |surface − centroid|).
      r_in: inscribed radius if known (else estimated as −min Φ on the grid).
      max_grid_points: bound on the grid's points (`check_grid_size`: a larger grid is a
        ValueError naming the spacing to use).
    Returns:
      (template, centroid [3], R [3, 3]) with world = centroid + R @ body.
    """
    R, lam = principal_frame_3d(J)
    c = np.asarray(centroid, dtype=np.float64)
    body_surface = (np.asarray(surface_world) - c) @ R
    lo, hi = body_surface.min(axis=0), body_surface.max(axis=0)
    r_eq = (3 * volume / (4 * np.pi)) ** (1 / 3)

    def sample(h, coarsest):
        origin, shape = check_grid_size(lo, hi, h, max_points=max_grid_points, coarsest=coarsest)
        pts = grid_axes(origin, h, shape).reshape(-1, 3)
        return origin, sdf_world(pts @ R.T + c).reshape(tuple(shape))

    if spacing is None:
        h = r_eq / 10 if r_in is None else min(r_eq / 10, r_in / 4)
        origin, phi = sample(h, None if r_in is None else r_in / 2)
        r_up = -phi.min() + 0.5 * np.sqrt(3) * h  # Φ is 1-Lipschitz: r_in ≤ −min Φ + h√3/2
        if r_in is None and r_up < 4 * h:  # thin: refine once (bounded by max_grid_points)
            coarse = (origin, phi, h)
            h = max(-phi.min(), 1e-3 * r_eq) / 4
            origin, phi = sample(h, lambda: _inscribed_radius_lower(sdf_world, *coarse, R, c) / 2)
    else:
        h = float(spacing)
        if not np.isfinite(h) or h <= 0:
            raise ValueError(f"spacing must be a finite number > 0, got {spacing}")
        if r_in is not None and h > r_in / 2:
            raise ValueError(
                f"grid too coarse for the grain: spacing {h:.4g} leaves fewer than 4 cells "
                f"across the inscribed diameter {2 * r_in:.4g}; use spacing <= {r_in / 2:.4g}")
        origin, phi = sample(h, None if r_in is None else r_in / 2)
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


def _inscribed_radius_lower(sdf_world, origin, phi, h, R, c):
    """A lower bound on the inscribed radius: the depth of the deepest point a local search finds.

    Pattern search (5 × 5 × 5 points, step halved when no point is deeper) from the deepest
    grid sample, down to a step of an eighth of the depth found: a point with Φ = −depth
    exists, so a spacing ≤ depth/2 keeps 4 cells across the inscribed diameter. 0 when no
    point inside is found (a grain thinner than the search can see).
    """
    idx = np.unravel_index(np.argmin(phi), phi.shape)
    best, depth = origin + h * np.asarray(idx), -float(phi.min())
    offs = np.stack(np.meshgrid(*[np.arange(-2, 3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    step = h / 2
    for _ in range(200):
        if step <= max(depth, 0.0) / 8 or step < 1e-9 * h:
            break
        vals = sdf_world((best + step * offs) @ R.T + c)
        k = int(np.argmin(vals))
        if -vals[k] > depth:
            best, depth = best + step * offs[k], -float(vals[k])
        else:
            step /= 2
    return max(depth, 0.0)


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
              density: float = DEFAULT_DENSITY, return_pose: bool = False,
              max_grid_points: int = MAX_GRID_POINTS, allow_disjoint: bool = False):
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
      max_grid_points: bound on the level-set grid (default 2^22 points, 32 MiB).
      allow_disjoint: accept several closed surfaces as one grain (an internal void, or
        pieces that move as one rigid body); by default a ValueError.
    Returns:
      `GrainTemplates` with exact Φ, volume, principal inertia, area-weighted
      nodes; with ``return_pose`` the tuple (template, centroid, quaternion).
    Raises:
      ValueError: not watertight, inconsistently wound, inverted, degenerate, several
        closed surfaces (unless ``allow_disjoint``), a grid too coarse for the grain, or
        one of more than ``max_grid_points`` points (the message names the spacing to use).
    """
    V, F = validate_mesh(vertices, faces, allow_disjoint=allow_disjoint)
    vol, c, J = mesh_moments(V, F)
    dist = MeshDistance(V, F)
    area = float(face_areas(V, F).sum())
    r_eq = (3 * vol / (4 * np.pi)) ** (1 / 3)
    h_nodes = r_eq / 10 if spacing is None else float(spacing)
    if spacing is not None and np.isfinite(h_nodes) and h_nodes > 0:
        # the grid's size first: the nodes' default count also grows as 1/h² (subdivision)
        body = (V - c) @ principal_frame_3d(J)[0]
        check_grid_size(body.min(axis=0), body.max(axis=0), h_nodes, max_points=max_grid_points)
    n = default_n_nodes(area, h_nodes) if n_nodes is None else int(n_nodes)
    nodes, w = surface_nodes(V, F, n)
    tmpl, c, R = template_3d(dist, vol, c, J, V, nodes, w, spacing=spacing, density=density,
                             max_grid_points=max_grid_points)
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
    origin, shape = check_grid_size(lo, hi, hm, margin_cells=1, what="marching-cubes grid")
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
    try:
        return from_mesh(verts, faces, spacing=spacing, n_nodes=n_nodes, density=density)
    except ValueError as err:  # e.g. two separate pieces inside bounds
        raise ValueError(f"implicit shape: {err}") from None


def nudge_off_level(values, level, h):
    """Samples within 1e-6 h of ``level`` moved to level + 1e-6 h (marching-cubes hygiene).

    A sample exactly on the iso-level makes marching cubes emit zero-area
    triangles (coincident vertices); moving it by 1e-6 h shifts the surface by at
    most that much and keeps the mesh a valid closed manifold.
    """
    v = np.asarray(values, dtype=np.float64)
    return np.where(np.abs(v - level) < 1e-6 * h, level + 1e-6 * h, v)


# ----------------------------------------------------------------------------- rotations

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
