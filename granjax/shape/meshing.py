"""Surface meshes from level sets at a chosen coarseness (capabilities G4; §3.1 "Data acquisition").

`to_mesh` runs marching cubes (skimage, Lewiner) on a template's Φ. To hit a
chosen number of surface elements — the thesis measures curvatures on meshes of
30–60 elements (large length scale) and 100–150 (small) — Φ is resampled with
the template's own interpolant (`levelset.value`) on a coarser or finer grid
whose spacing h' is searched (secant steps on faces ∝ S/h'²) until the face
count is as close as possible to the target.

Accuracy: marching-cubes vertices are zeros of Φ interpolated linearly along
grid edges, so for a smooth grain they lie within O(h'² κ) of the surface
represented by Φ (a sphere of radius r: |x| − r = O(h'²/r)); with few elements
the mesh is a coarse polyhedron inscribed in the grain (volume and area below
the grain's). In 2D the "mesh" is the closed polyline of the Φ = level contour,
resampled uniformly in arc length to ``n_faces`` segments.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from granjax.shape.levelset import value
from granjax.shape.mesh import nudge_off_level
from granjax.shape.mesh_geometry import signed_volume
from granjax.shape.outline import grid_axes, resample_closed
from granjax.shape.templates import GrainTemplates, check_grid_size


def _template_grid(templates: GrainTemplates, t: int):
    n = np.asarray(templates.grid_shape[t])
    phi = np.asarray(templates.phi[t])[tuple(slice(0, k) for k in n)]
    return phi, np.asarray(templates.origin[t]), float(templates.spacing[t])


def _marching_cubes(phi, origin, h, level):
    from skimage.measure import marching_cubes

    if not (phi.min() < level < phi.max()):
        raise ValueError(f"level {level} is outside the range of Φ [{phi.min():.4g}, {phi.max():.4g}]")
    verts, faces, _, _ = marching_cubes(nudge_off_level(phi, level, h), level, spacing=(h,) * 3)
    verts = verts + origin
    if signed_volume(verts, faces) < 0:  # outward winding (positive volume)
        faces = faces[:, ::-1]
    return verts, np.ascontiguousarray(faces)


_CHUNK = 8192  # points per interpolation call: fixed shapes, so one compilation per grid


def _values(phi, origin, h, pts, smooth):
    return jax.vmap(lambda x: value(phi, origin, h, x, smooth=smooth))(pts)


_values_jit = jax.jit(_values, static_argnames="smooth")


def _resample(phi, origin, h, new_h, smooth):
    """Φ sampled with the template's interpolant on a grid of spacing new_h (one cell margin)."""
    d = phi.ndim
    hi = origin + h * (np.asarray(phi.shape) - 1)
    new_origin, shape = check_grid_size(origin, hi, new_h, margin_cells=1,
                                        what="resampled grid (n_faces too large?)")
    pts = grid_axes(new_origin, new_h, shape).reshape(-1, d)
    n = pts.shape[0]
    pts = np.concatenate([pts, np.zeros(((-n) % _CHUNK, d))])
    jphi, jo = jnp.asarray(phi), jnp.asarray(origin)
    out = [np.asarray(_values_jit(jphi, jo, h, jnp.asarray(pts[s:s + _CHUNK]), smooth))
           for s in range(0, pts.shape[0], _CHUNK)]
    return np.concatenate(out)[:n].reshape(tuple(shape)), new_origin


def to_mesh(templates: GrainTemplates, n_faces: int | None = None, level: float = 0.0, *,
            t: int = 0, smooth: bool = False, max_iter: int = 12):
    """Surface mesh (vertices, faces) of template ``t``'s level set Φ = level, in its body frame.

    Args:
      templates: a `GrainTemplates` batch; ``t`` picks one.
      n_faces: target number of triangles (3D) or segments (2D); None: marching
        cubes on the template's own grid.
      level: iso-value (0 = the grain surface; > 0 an offset surface).
      smooth: resample with the C¹ interpolant instead of (tri)linear.
      max_iter: spacing-search steps for ``n_faces``.
    Returns:
      3D: (vertices [n, 3], faces [m, 3]) wound outward; 2D: (vertices [n, 2],
      edges [n, 2]) of the closed CCW polyline.
    """
    phi, origin, h = _template_grid(templates, t)
    if n_faces is not None and (int(n_faces) != n_faces or n_faces < 4):
        raise ValueError(f"n_faces must be an integer >= 4, got {n_faces}")
    if phi.ndim == 2:
        return _to_polyline(phi, origin, h, level, n_faces)
    if n_faces is None:
        return _marching_cubes(phi, origin, h, level)
    area = float(np.sum(np.asarray(templates.node_weight[t])))  # node weights sum to S
    target = int(n_faces)
    new_h = np.sqrt(2.0 * area / target)  # marching cubes gives ≈ 2 S / h'² triangles
    best = None
    tried = set()
    for _ in range(max_iter):
        key = round(float(new_h), 12)
        if key in tried:
            break
        tried.add(key)
        grid, o = _resample(phi, origin, h, new_h, smooth)
        if not (grid.min() < level < grid.max()):
            new_h *= 0.7
            continue
        verts, faces = _marching_cubes(grid, o, new_h, level)
        err = abs(len(faces) - target)
        if best is None or err < best[0]:
            best = (err, verts, faces)
        if err == 0:
            break
        new_h *= np.sqrt(len(faces) / target)
    if best is None:
        raise ValueError(f"could not mesh template {t} at level {level} with ~{target} faces")
    return best[1], best[2]


def _to_polyline(phi, origin, h, level, n_segments):
    from skimage.measure import find_contours

    if not (phi.min() < level < phi.max()):
        raise ValueError(f"level {level} is outside the range of Φ [{phi.min():.4g}, {phi.max():.4g}]")
    contours = find_contours(phi, level)
    closed = [c for c in contours if np.allclose(c[0], c[-1])]
    if not closed:
        raise ValueError("no closed contour of Φ at this level inside the grid")
    c = max(closed, key=len)[:-1] * h + origin
    x, y = c[:, 0], c[:, 1]
    if 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) < 0:
        c = c[::-1]
    if n_segments is not None:
        c = resample_closed(c, int(n_segments))[0]
    n = len(c)
    return c, np.stack([np.arange(n), (np.arange(n) + 1) % n], axis=1)
