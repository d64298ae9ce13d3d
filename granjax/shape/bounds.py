"""The body-frame bounds a template carries for the engine's culling (`granjax.dem.culling`).

`make_template` computes them once per shape, on the host (numpy):

* `solid_extent`: the culling radius (``GrainTemplates.reach``), an upper bound of |x| over
  the *interpolated* solid Φ < 0, by branch and bound on the multilinear interpolant;
* `solid_cover`: a few body-frame spheres whose union covers the solid
  (``GrainTemplates.cover_center`` / ``cover_radius``);
* `block_order`: 3D nodes in spatially compact blocks (`granjax.shape.templates.NODE_BLOCK`
  nodes each), the narrow phase's first culling stage.

`granjax.shape.templates` re-exports these names.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MAX_COVER_SPHERES", "block_order", "solid_cover", "solid_extent"]


#: Most spheres `solid_cover` puts in a template's cover.
MAX_COVER_SPHERES = 8


def block_order(nodes, block: int) -> np.ndarray:
    """Permutation of ``nodes`` [M, d] into spatially compact blocks of ``block`` nodes.

    Recursive bisection: a set is sorted along its widest axis and split so that the first
    part holds a multiple of ``block`` nodes (about half); sets of ≤ ``block`` nodes are
    leaves. Every block but the last of each branch is full.
    """
    nodes = np.asarray(nodes, dtype=np.float64)

    def split(idx):
        if idx.size <= block:
            return [idx]
        p = nodes[idx]
        axis = int(np.argmax(p.max(0) - p.min(0)))
        idx = idx[np.argsort(p[:, axis], kind="stable")]
        left = block * int(np.ceil(idx.size / block / 2))
        return split(idx[:left]) + split(idx[left:])

    return np.concatenate(split(np.arange(nodes.shape[0])))


def solid_extent(phi, origin, spacing: float, *, lower: float = 0.0, tol: float = 0.01,
                 max_boxes: int = 400_000) -> float:
    """An upper bound of |x| over the interpolated solid {Φ(x) < 0} (body frame, length).

    The narrow phase culls a guest node farther than the host's bounding radius, so that
    radius must reach the farthest point of the *interpolated* solid, which lies between the
    surface nodes and can reach past the farthest node (the tip of an ellipsoid that no node
    sits on). Branch and bound on the multilinear interpolant, box by box inside the grid
    cells. In a box (local coordinates τ ∈ [0, 1]^d) Φ is multilinear again; written about
    the box centre it is Φ_c + g·(τ − ½) + R(τ), where R collects the products of two or
    more centred factors, |R| ≤ E := Σ_{|S|≥2} |β_S| 2^-|S| (β_S its coefficients). So the
    box's solid lies in the polytope box ∩ {Φ_c + g·(τ − ½) ≤ E}, and no farther than the
    polytope's farthest vertex (|x| is convex): a box corner inside the half-space or a
    point where the plane cuts a box edge. A box with an empty polytope holds no solid. A
    box corner with Φ < 0 is a solid point (a lower bound). Boxes whose bound exceeds the
    lower bound by more than ``tol`` × h are halved (E shrinks as the box's size squared)
    until none does, or until ``max_boxes`` (then their bounds are kept: still an upper
    bound, only looser).

    Args:
      phi: [*G] Φ samples; origin: [d]; spacing: h.
      lower: a known lower bound of the answer (e.g. the farthest node); the result is
        max(lower, extent) to within + tol × h.
      tol: slack of the bound in grid cells.
    Returns:
      the bound. If Φ < 0 on the grid boundary (the solid leaves the grid), the outside
      continuation Φ = Φ_boundary + distance is bounded instead (loosely).
    """
    phi = np.asarray(phi, dtype=np.float64)
    d = phi.ndim
    h = float(spacing)
    origin = np.asarray(origin, dtype=np.float64)
    offs = np.array(list(np.ndindex(*(2,) * d)), dtype=np.float64)  # [C, d] corner offsets
    sign = 2.0 * offs - 1.0
    # centred multilinear coefficients: β_S = 2^(|S|−d) Σ_k v_k Π_{i∈S} (2 k_i − 1)
    subsets = [np.array(sub, dtype=bool) for sub in np.ndindex(*(2,) * d)]
    nonlin = np.array([np.prod(np.where(m, sign, 1.0), 1) * 2.0 ** -d
                       for m in subsets if m.sum() >= 2])  # [S≥2, C]: β_S 2^-|S| per corner value
    grad_w = np.array([sign[:, i] * 2.0 ** (1 - d) for i in range(d)])  # [d, C]: g_i
    # box edges: corner pairs that differ along one axis
    edges = np.array([(a, b) for a in range(len(offs)) for b in range(len(offs))
                      if a < b and np.abs(offs[a] - offs[b]).sum() == 1])
    # the 2^d corner values of every cell, [cells, C], and each cell's lower corner index
    cv = np.stack([phi[tuple(slice(int(o), phi.shape[k] - 1 + int(o)) for k, o in enumerate(off))]
                   .reshape(-1) for off in offs], 1)
    idx = np.stack(np.meshgrid(*[np.arange(n - 1) for n in phi.shape], indexing="ij"), -1)
    idx = idx.reshape(-1, d).astype(np.float64)
    best = float(lower)
    boundary = np.concatenate([np.take(phi, [0, -1], axis=k).reshape(-1) for k in range(d)])
    if boundary.min() < 0:  # solid leaves the grid: Φ outside = Φ_boundary + distance
        far = np.max(np.linalg.norm(origin + h * offs * (np.asarray(phi.shape) - 1), axis=1))
        return max(best, far - float(boundary.min()))
    # cells without a corner Φ < 0 hold no solid; cells whose farthest corner is within
    # lower + tol·h cannot raise the bound
    far = np.linalg.norm(origin + h * (idx[:, None, :] + offs[None]), axis=-1).max(1)
    keep = (cv.min(1) < 0) & (far > best + tol * h)
    cv, idx = cv[keep], idx[keep]
    u = np.zeros_like(idx)  # each box: its cell, its lower corner u in [0, 1]^d, size s
    s = 1.0
    while cv.shape[0]:
        lc = u[:, None, :] + s * offs[None]  # [B, C, d] box corners in cell coordinates
        w = np.prod(np.where(offs[None, None, :, :] > 0, lc[:, :, None, :],
                             1.0 - lc[:, :, None, :]), -1)  # [B, C(box), C(cell)]
        val = np.einsum("bkc,bc->bk", w, cv)  # Φ at the box corners
        pos = origin + h * (idx[:, None, :] + lc)  # [B, C, d]
        neg = val < 0
        if np.any(neg):
            best = max(best, float(np.linalg.norm(pos, axis=-1)[neg].max()))
        e = np.abs(val @ nonlin.T).sum(1)  # [B]
        # the linear lower bound Φ_c + g·(τ − ½) − E at the box corners, [B, C]
        lin = val.mean(1)[:, None] + (val @ grad_w.T) @ (0.5 * sign).T - e[:, None]
        inside = lin <= 0
        r_corner = np.where(inside, np.linalg.norm(pos, axis=-1), -np.inf).max(1)
        la, lb = lin[:, edges[:, 0]], lin[:, edges[:, 1]]
        cut = (la <= 0) != (lb <= 0)
        f = np.where(cut, la / np.where(cut, la - lb, 1.0), 0.0)[..., None]
        pe = pos[:, edges[:, 0]] + f * (pos[:, edges[:, 1]] - pos[:, edges[:, 0]])
        r_edge = np.where(cut, np.linalg.norm(pe, axis=-1), -np.inf).max(1)
        upper = np.maximum(r_corner, r_edge)
        live = upper > best + tol * h
        if not np.any(live):
            break
        if live.sum() * 2 ** d > max_boxes or s < 1e-6:
            return max(best + tol * h, float(upper[live].max()))
        cv, idx, u = cv[live], idx[live], u[live]
        s = s / 2
        u = (u[:, None, :] + s * offs[None]).reshape(-1, d)
        cv = np.repeat(cv, 2 ** d, axis=0)
        idx = np.repeat(idx, 2 ** d, axis=0)
    return best + tol * h


def solid_cover(phi, origin, spacing: float, radius: float,
                max_spheres: int = MAX_COVER_SPHERES):
    """(centres [S, d], radii [S]) of body-frame spheres whose union covers the solid Φ < 0.

    Exact for the interpolated level set: a point with Φ < 0 lies in a grid cell with a
    corner Φ < 0 (multilinear interpolation is a convex combination of the corners), and
    every such cell lies inside the sphere its centre is assigned to (radius = farthest
    assigned cell centre + half the cell diagonal). Centres by k-means on those cells
    (farthest-point start, deterministic); the S kept (1 … ``max_spheres``) minimises the
    covered volume inside the bounding sphere × (1 + 0.1 S) — a proxy for the narrow
    phase's cost (nodes that survive the culling vs. tests per node). S = 1 returns the
    bounding sphere itself (centroid, ``radius``; pass the culling radius, `solid_extent`):
    no gain over it for round grains.
    """
    phi = np.asarray(phi, dtype=np.float64)
    d = phi.ndim
    h = float(spacing)
    corner = phi[(slice(0, -1),) * d]
    for off in np.ndindex(*(2,) * d):
        corner = np.minimum(corner, phi[tuple(slice(o, phi.shape[k] - 1 + o) for k, o in enumerate(off))])
    grid = np.stack(np.meshgrid(*[np.asarray(origin)[k] + h * (np.arange(phi.shape[k] - 1) + 0.5)
                                  for k in range(d)], indexing="ij"), -1).reshape(-1, d)
    solid = grid[corner.reshape(-1) < 0]
    best = (np.zeros((1, d)), np.array([float(radius)]))
    if solid.shape[0] < 2 or max_spheres < 2:
        return best
    half_diag = 0.5 * h * np.sqrt(d)
    # volume samples: a lattice of spacing h over the bounding sphere (which may leave the grid)
    ax = h * (np.arange(-np.ceil(radius / h), np.ceil(radius / h) + 1))
    sample = np.stack(np.meshgrid(*[ax] * d, indexing="ij"), -1).reshape(-1, d)
    sample = sample[np.sum(sample * sample, -1) < radius * radius]
    best_score = float(sample.shape[0])
    for s in range(2, max_spheres + 1):
        centres = [solid[np.argmax(np.sum(solid * solid, -1))]]
        dist = np.sum((solid - centres[0]) ** 2, -1)
        for _ in range(s - 1):
            centres.append(solid[np.argmax(dist)])
            dist = np.minimum(dist, np.sum((solid - centres[-1]) ** 2, -1))
        c = np.array(centres)
        for _ in range(20):
            lab = np.argmin(np.sum((solid[:, None] - c[None]) ** 2, -1), 1)
            c = np.array([solid[lab == j].mean(0) if np.any(lab == j) else c[j] for j in range(s)])
        dist = np.sqrt(np.sum((solid[:, None] - c[None]) ** 2, -1))  # [cells, s]
        lab = np.argmin(dist, 1)
        for _ in range(10):  # shrink: each cell goes to the sphere it is deepest inside
            r = np.array([dist[lab == j, j].max() if np.any(lab == j) else 0.0 for j in range(s)])
            lab = np.argmin(dist - r[None], 1)
        r = np.array([dist[lab == j, j].max() if np.any(lab == j) else 0.0
                      for j in range(s)]) + half_diag
        keep = np.array([np.any(lab == j) for j in range(s)])
        c, r = c[keep], r[keep]
        covered = np.any(np.sum((sample[:, None] - c[None]) ** 2, -1) < r[None] ** 2, 1)
        score = float(covered.sum()) * (1 + 0.1 * c.shape[0])
        if score < best_score:
            best, best_score = (c, r), score
    return best
