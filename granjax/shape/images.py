"""Grains ↔ images: the VAE's 64×64 grain pictures and labelled scans (capabilities G3, G5).

Image convention (`to_image`, `from_image`): ``image[i, j]``, row i from the
top, column j from the left; pixel (i, j) has its centre at
x = (j + ½ − W/2)·px, y = (H/2 − i − ½)·px, so the image centre is the origin
(the grain's centroid) and x (the grain's major principal axis) is horizontal.
Grain white (1) on black (0), float32.

Scan convention (`from_labels`): voxel index (i, j[, k]) has its centre at
x = (i, j[, k])·px, i.e. scan coordinates are array indices times the pixel
size (axis 0 is x). Positions and orientations map body to scan coordinates:
x_scan = position + R @ x_body, R = R(angle) in 2D, R(q) with q = (w, x, y, z)
in 3D.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import shapely
from scipy import ndimage

from granjax.shape.mesh import from_mesh
from granjax.shape.mesh_geometry import signed_volume
from granjax.shape.outline import as_polygon, from_outline, outline_of, polygon_moments, polygon_sdf
from granjax.shape.outline import principal_frame_2d
from granjax.shape.templates import DEFAULT_DENSITY, GrainTemplates


# ----------------------------------------------------------------------------- grain → image

def _body_outline(template_or_outline):
    if isinstance(template_or_outline, GrainTemplates):
        if template_or_outline.dim != 2 or template_or_outline.n_templates != 1:
            raise ValueError("to_image needs a single 2D template (T = 1)")
        return as_polygon(outline_of(template_or_outline))
    p = as_polygon(template_or_outline)
    _, c, J = polygon_moments(p)
    return (p - c) @ principal_frame_2d(J)


def to_image(template_or_outline, size: int = 64, pad: int = 2, *, pixel_size: float | None = None,
             antialias: bool = True, return_pixel_size: bool = False):
    """Render a 2D grain as a [size, size] float32 image, grain white on black (G5; §5.1).

    The grain is put in its body frame (centroid at the image centre, major
    principal axis horizontal) and scaled so its largest coordinate extent from
    the centroid, max(|x|, |y|) over the outline, spans (size − pad)/2 pixels:
    the grain fits the central (size − pad)² box with ``pad``/2 empty pixels on
    each side (§5.1: 62 px + 2 px padding; reading: the centroid, not the
    bounding box, is centred, so the extent is 62 px on the grain's widest side
    about its centroid).

    Args:
      template_or_outline: a 2D `GrainTemplates` (T = 1; its ordered nodes are the
        outline) or an [n, 2] closed outline in any frame.
      size, pad: image side and total padding in pixels.
      pixel_size: fixed pixel edge length instead of fitting (raises if the
        grain does not fit).
      antialias: pixel value = exact fraction of the pixel area inside the
        polygon (shapely intersections, so Σ pixels × px² = area for a grain
        inside the image); False: 1 where the pixel centre is inside.
      return_pixel_size: also return the pixel edge length.
    """
    if int(size) != size or size < 8:
        raise ValueError(f"size must be an integer >= 8, got {size}")
    if int(pad) != pad or not (0 <= pad < size - 4):
        raise ValueError(f"pad must be an integer in [0, size - 4), got {pad}")
    size, pad = int(size), int(pad)
    body = _body_outline(template_or_outline)
    half = np.max(np.abs(body))
    fit = 2 * half / (size - pad)
    if pixel_size is None:
        px = fit
    else:
        px = float(pixel_size)
        if not np.isfinite(px) or px <= 0:
            raise ValueError(f"pixel_size must be > 0, got {pixel_size}")
        if half > px * size / 2:
            raise ValueError(f"grain does not fit: half-extent {half:.4g} > {size / 2} pixels of "
                             f"{px:.4g}; use pixel_size >= {2 * half / size:.4g}")
    j, i = np.meshgrid(np.arange(size), np.arange(size))
    xc = (j + 0.5 - size / 2) * px
    yc = (size / 2 - i - 0.5) * px
    centres = np.stack([xc.ravel(), yc.ravel()], axis=1)
    sdf = polygon_sdf(body, centres)
    img = (sdf < 0).astype(np.float64)
    if antialias:
        edge = np.abs(sdf) < px * np.sqrt(0.5)  # pixels the boundary can cross
        poly = shapely.Polygon(body)
        c = centres[edge]
        boxes = shapely.box(c[:, 0] - px / 2, c[:, 1] - px / 2, c[:, 0] + px / 2, c[:, 1] + px / 2)
        img[edge] = shapely.area(shapely.intersection(boxes, poly)) / px**2
    img = img.reshape(size, size).astype(np.float32)
    return (img, px) if return_pixel_size else img


# ----------------------------------------------------------------------------- image → grain

def _single_component(mask, what):
    """Raise unless ``mask`` is one connected component (8/26-connectivity) without holes."""
    if not mask.any():
        raise ValueError(f"{what} has no foreground pixels")
    _, n = ndimage.label(mask, structure=np.ones((3,) * mask.ndim))
    if n != 1:
        raise ValueError(f"{what} has {n} separate components; expected exactly one grain")
    if mask.ndim == 2 and (ndimage.binary_fill_holes(mask) != mask).any():
        raise ValueError(f"{what} has a hole; a grain must be simply connected")


def _outline_from_mask_like(field, level, what):
    """The closed marching-squares contour [n, 2] (array-index coordinates) of field at level."""
    from skimage.measure import find_contours

    padded = np.pad(field, 1, constant_values=min(0.0, float(field.min())))
    contours = [c - 1.0 for c in find_contours(padded, level, fully_connected="high")]
    if not contours:
        raise ValueError(f"{what}: no contour at level {level}")
    areas = [abs(polygon_moments(c)[0]) if len(c) > 3 else 0.0 for c in contours]
    return contours[int(np.argmax(areas))]


def from_image(image, *, pixel_size: float = 1.0, threshold: float = 0.5,
               spacing: float | None = None, n_nodes: int | None = None,
               density: float = DEFAULT_DENSITY, keep_largest: bool = False,
               return_pose: bool = False, min_pixels: int = 9):
    """A 2D grain template from a grain image, by a sub-pixel contour (G5; §5.1).

    The boundary is the marching-squares contour (skimage `find_contours`) of
    the grey image at ``threshold``, which interpolates linearly between pixel
    centres (sub-pixel accurate for antialiased images); `from_outline` then
    gives the exact level set of that polygon.

    Args:
      image: [H, W] grey values in [0, 1] (the convention of `to_image`), grain bright
        (above ``threshold``); an 8-bit image must be divided by 255 first.
      pixel_size: pixel edge length (length unit; 0.045 m in the thesis's VAE packings).
      threshold: the grey level of the boundary, in (0, 1).
      keep_largest: keep only the largest component and fill its holes
        (for noisy decoder output) instead of raising.
      return_pose: also return (centroid [2], angle) in the image frame of the
        module doc (origin at the image centre, y up).
      min_pixels: fewest pixels above the threshold a grain may have (default 9, a 3 × 3
        block: fewer cannot be outlined to a shape).
    Raises:
      ValueError: values outside [0, 1], no foreground, several components or a hole
        (unless ``keep_largest``), fewer than ``min_pixels`` grain pixels, or a grid too
        coarse.
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or min(img.shape) < 2:
        raise ValueError(f"image must be a 2D array, got shape {img.shape}")
    if not np.all(np.isfinite(img)):
        raise ValueError("image contains NaN or Inf")
    lo, hi = float(img.min()), float(img.max())
    if lo < -1e-6 or hi > 1 + 1e-6:  # (float rounding of antialiased coverage allowed)
        hint = ("; an 8-bit image: divide it by 255" if hi <= 255 and np.all(img == np.round(img))
                else "")
        raise ValueError(f"image values must lie in [0, 1] (grain 1 on background 0, the "
                         f"convention of to_image), got range [{lo:.4g}, {hi:.4g}]{hint}")
    if not 0 < threshold < 1:
        raise ValueError(f"threshold must be in (0, 1), got {threshold}")
    if int(min_pixels) != min_pixels or min_pixels < 1:
        raise ValueError(f"min_pixels must be an integer >= 1, got {min_pixels}")
    px = float(pixel_size)
    if not np.isfinite(px) or px <= 0:
        raise ValueError(f"pixel_size must be > 0, got {pixel_size}")
    mask = img > threshold
    if keep_largest and mask.any():
        lab, n = ndimage.label(mask, structure=np.ones((3, 3)))
        keep = lab == (1 + np.argmax(ndimage.sum(mask, lab, range(1, n + 1))))
        filled = ndimage.binary_fill_holes(keep)
        low, high = min(float(img.min()), 0.0), max(float(img.max()), 1.0)
        img = np.where(filled & ~keep, high, np.where(filled, img, low))
        mask = img > threshold
    _single_component(mask, "image")
    if mask.sum() < min_pixels:
        raise ValueError(f"the image's grain has {int(mask.sum())} pixel(s) above the threshold, "
                         f"fewer than min_pixels={min_pixels}: too small to outline (render it "
                         "larger, or lower min_pixels knowingly)")
    rc = _outline_from_mask_like(img, threshold, "image")
    H, W = img.shape
    outline = np.stack([(rc[:, 1] + 0.5 - W / 2) * px, (H / 2 - rc[:, 0] - 0.5) * px], axis=1)
    return from_outline(outline, spacing=spacing, n_nodes=n_nodes, density=density,
                        return_pose=return_pose)


# ----------------------------------------------------------------------------- labelled scans

class ScanGrains(NamedTuple):
    """Grains of a labelled scan (G3): one template per label with its pose in the scan."""

    ids: np.ndarray
    """[K] label values, ascending."""
    templates: list
    """K `GrainTemplates` (T = 1 each), body frame; `stack` them for the engine."""
    position: np.ndarray
    """[K, d] centroids in scan coordinates (index × pixel_size), length."""
    orientation: np.ndarray
    """[K] 2D angles (rad) or [K, 4] 3D quaternions (w, x, y, z): body → scan rotation."""


def from_labels(labels, *, pixel_size: float = 1.0, ids=None, min_pixels: int | None = None,
                spacing: float | None = None, n_nodes: int | None = None,
                density: float = DEFAULT_DENSITY) -> ScanGrains:
    """Templates, positions and orientations of the grains of a labelled 2D/3D image (G3; §4.1).

    Each label ≠ 0 is one grain. 2D: the marching-squares contour of the label
    mask at ½ (the boundary between grain and non-grain pixel centres) →
    `from_outline`. 3D: marching cubes of the padded mask at ½ (skimage,
    Lewiner) → `from_mesh`. Both give the exact signed distance of that
    sub-voxel surface (instead of a distance transform of the voxels, which is
    only voxel-accurate). The surface lies within half a pixel of the true one.

    Args:
      labels: [H, W] or [H, W, D] integer array, 0 = background (pores, matrix).
      pixel_size: voxel edge length.
      ids: labels to extract (default: all nonzero labels present).
      min_pixels: smallest acceptable grain (default 3^d pixels).
    Raises:
      ValueError: non-integer labels, no grains, a requested label that is
        empty, a grain below ``min_pixels`` or in several pieces.
    """
    lab = np.asarray(labels)
    if lab.ndim not in (2, 3):
        raise ValueError(f"labels must be a 2D or 3D array, got {lab.ndim}-D")
    if not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels must be integers, got dtype {lab.dtype}")
    px = float(pixel_size)
    if not np.isfinite(px) or px <= 0:
        raise ValueError(f"pixel_size must be > 0, got {pixel_size}")
    d = lab.ndim
    min_pixels = 3**d if min_pixels is None else int(min_pixels)
    present = np.unique(lab)
    present = present[present != 0]
    if ids is None:
        if present.size == 0:
            raise ValueError("labels contain no grains (every pixel is 0)")
        ids = present
    ids = np.asarray(ids).ravel()
    templates, pos, ori = [], [], []
    if lab.min() < 0:
        raise ValueError(f"labels must be >= 0 (0 = background), got minimum {lab.min()}")
    slices = ndimage.find_objects(lab)
    for gid in ids:
        if gid == 0:
            raise ValueError("label 0 is background and cannot be a grain")
        if gid < 0 or gid > len(slices) or slices[gid - 1] is None:
            raise ValueError(f"label {gid} is empty (no pixels)")
        sl = tuple(slice(max(s.start - 1, 0), s.stop + 1) for s in slices[gid - 1])
        offset = np.array([s.start or 0 for s in sl], dtype=np.float64)
        mask = lab[sl] == gid
        count = int(mask.sum())
        if count < min_pixels:
            raise ValueError(f"label {gid} has {count} pixels, fewer than min_pixels={min_pixels}")
        _single_component(mask, f"label {gid}")
        if d == 2:
            rc = _outline_from_mask_like(mask.astype(np.float64), 0.5, f"label {gid}")
            t, c, angle = from_outline((rc + offset) * px, spacing=spacing, n_nodes=n_nodes,
                                       density=density, return_pose=True)
            ori.append(angle)
        else:
            from skimage.measure import marching_cubes

            vol = np.pad(mask.astype(np.float64), 1)
            verts, faces, _, _ = marching_cubes(vol, 0.5, spacing=(px, px, px))
            verts = verts + (offset - 1.0) * px
            if signed_volume(verts, faces) < 0:  # skimage's winding: make it outward
                faces = faces[:, ::-1]
            try:
                t, c, q = from_mesh(verts, faces, spacing=spacing, n_nodes=n_nodes, density=density,
                                    return_pose=True)
            except ValueError as err:  # e.g. voxels joined only at an edge or a corner, which
                # marching cubes leaves as separate surfaces, or an internal void
                raise ValueError(f"label {gid}: {err}") from None
            ori.append(q)
        templates.append(t)
        pos.append(c)
    return ScanGrains(ids=ids, templates=templates, position=np.asarray(pos),
                      orientation=np.asarray(ori))
