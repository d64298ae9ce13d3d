"""`GrainTemplates`: the T distinct grain shapes of a simulation, stacked and padded.

A template holds everything the engine needs about one shape in its body frame
(centroid at the origin, principal axes along the coordinate axes; capability G1):
the signed-distance grid Φ, the surface nodes with quadrature weights, and the
exact mass properties. Grains of a simulation index templates, so memory scales
with the number of shapes, not of grains.

Constructors in `granjax.shape` return a single template (T = 1); `stack`
concatenates several into one padded batch. The culling bounds `make_template` computes
(`solid_extent`, `solid_cover`, `block_order`) live in `granjax.shape.bounds` and are
importable from here too.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import jax.numpy as jnp
from flax import struct

from granjax.shape.bounds import MAX_COVER_SPHERES, block_order, solid_cover, solid_extent  # noqa: F401

DEFAULT_DENSITY = 2650.0  # kg/m³ (quartz; Table 5.1 and §4.1)


@struct.dataclass
class GrainTemplates:
    """A batch of T grain shapes, padded to common sizes (a pytree).

    Shapes use G for the padded grid axes and M for the padded node count;
    d = 2 or 3 is read from ``nodes.shape[-1]``. Lengths in the unit of the
    constructor's input (SI: m), masses in kg when ``density`` is in kg/m^d.
    """

    phi: jnp.ndarray
    """[T, *G] signed distance Φ on the grid (negative inside), length."""
    origin: jnp.ndarray
    """[T, d] body-frame position of grid point 0, length."""
    spacing: jnp.ndarray
    """[T] grid spacing h, length."""
    grid_shape: jnp.ndarray
    """[T, d] int32 number of valid grid points per axis (rest is padding)."""
    nodes: jnp.ndarray
    """[T, M, d] surface nodes in the body frame, length (ordered along the outline in 2D; in
    3D `make_template` orders them in compact blocks of NODE_BLOCK[3], see `block_order`)."""
    node_weight: jnp.ndarray
    """[T, M] quadrature weight of each node: boundary length (2D) or area (3D); 0 on padding."""
    node_mask: jnp.ndarray
    """[T, M] bool, True for real nodes."""
    volume: jnp.ndarray
    """[T] area (2D, length²) or volume (3D, length³), exact from the outline / mesh."""
    mass: jnp.ndarray
    """[T] mass = density × volume."""
    inertia: jnp.ndarray
    """[T] polar moment of inertia about the centroid (2D) or [T, 3] principal moments (3D)."""
    radius: jnp.ndarray
    """[T] bounding radius: max distance of the grain surface from the centroid, length."""
    density: jnp.ndarray
    """[T] density, mass / length^d."""
    cover_center: jnp.ndarray | None = None
    """[T, S, d] centres of S body-frame spheres whose union covers the solid (Φ < 0), or None.
    Used by the narrow phase to cull nodes of a partner that cannot touch (`solid_cover`);
    None: the bounding sphere alone."""
    cover_radius: jnp.ndarray | None = None
    """[T, S] radii of the cover spheres (padding repeats a template's first sphere)."""
    reach: jnp.ndarray | None = None
    """[T] culling radius: an upper bound of |x| over the nodes and the *interpolated* solid
    Φ < 0 (`solid_extent`), length; ≥ ``radius``, which the interpolated solid can pass
    between nodes. The narrow phase culls with it. None: ``radius`` (no bound computed,
    e.g. a template built under a JAX transformation)."""

    @property
    def culling_radius(self) -> jnp.ndarray:
        """[T] the radius the broad and narrow phases cull with: ``reach``, else ``radius``."""
        return self.radius if self.reach is None else self.reach

    @property
    def dim(self) -> int:
        return int(self.nodes.shape[-1])

    @property
    def n_templates(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def max_nodes(self) -> int:
        return int(self.nodes.shape[1])

    def n_nodes(self) -> np.ndarray:
        """[T] number of real nodes per template."""
        return np.asarray(self.node_mask).sum(axis=1)

    def __getitem__(self, t) -> "GrainTemplates":
        """Templates ``t`` (int, slice or index array) as a smaller batch."""
        if isinstance(t, (int, np.integer)):
            t = slice(int(t), int(t) + 1)
        return GrainTemplates(**{f: (None if getattr(self, f) is None else getattr(self, f)[t])
                                 for f in _FIELDS + _COVER})


_FIELDS = (
    "phi", "origin", "spacing", "grid_shape", "nodes", "node_weight", "node_mask",
    "volume", "mass", "inertia", "radius", "density",
)
_COVER = ("cover_center", "cover_radius", "reach")

#: Nodes per block of the narrow phase's two-stage culling (`granjax.dem.culling`): consecutive
#: runs of this many nodes are tested as one bounding sphere first. 2D nodes are ordered along
#: the outline (consecutive nodes are neighbours); `make_template` orders 3D nodes by recursive
#: bisection so that each block is a compact patch of the surface.
NODE_BLOCK = {2: 8, 3: 16}


#: Largest level-set grid a constructor builds, in points per template: 2^22 ≈ 4.2 million
#: (161³; 32 MiB of float64 Φ). The engine stacks templates padded to the largest grid, and
#: the exact mesh distance and `solid_cover` cost time per point (a 10⁶-point grid already
#: takes minutes to build). `check_grid_size` enforces it; the constructors take
#: ``max_grid_points`` to raise it knowingly.
MAX_GRID_POINTS = 2**22


def _grid_points(lo, hi, spacing, margin_cells):
    return int(np.prod(grid_around(lo, hi, spacing, margin_cells)[1].astype(np.float64)))


def check_grid_size(lo, hi, spacing: float, *, max_points: int = MAX_GRID_POINTS,
                    coarsest=None, margin_cells: int = 3, what: str = "grain"):
    """`grid_around(lo, hi, spacing)`, or a ValueError naming the spacing to use if too large.

    The grid may hold at most ``max_points`` points. The error gives the grid's size and
    memory, and the finest spacing whose grid fits; ``coarsest`` (e.g. r_in / 2, the
    coarsest grid with 4 cells across the inscribed diameter; a float, or a callable
    evaluated only when the grid is too large) is quoted as the other end of the usable
    range, or, if even it does not fit, the grain is called too thin for the bound.
    Returns (origin [d], shape [d]).
    """
    origin, shape = grid_around(lo, hi, spacing, margin_cells)
    n = int(np.prod(shape.astype(np.float64)))
    if n <= max_points:
        return origin, shape
    if callable(coarsest):
        coarsest = coarsest()
    fit = _finest_fitting_spacing(lo, hi, spacing, max_points, margin_cells)
    dims = " × ".join(str(int(k)) for k in shape)
    msg = (f"the level-set grid of this {what} at spacing {spacing:.4g} would have {dims} = {n:,} "
           f"points ({8 * n / 2**30:.3g} GiB of float64), over the bound of {max_points:,} "
           "(max_grid_points)")
    if coarsest is not None and fit > coarsest:
        n_c = _grid_points(lo, hi, coarsest, margin_cells)
        raise ValueError(
            msg + f"; even spacing {coarsest:.4g}, the coarsest with 4 cells across the inscribed "
            f"diameter, needs {n_c:,} points: the {what} is too thin for a grid this size "
            "(thicken it, or pass a larger max_grid_points knowingly)")
    rng = f" (and <= {coarsest:.4g}, 4 cells across the inscribed diameter)" if coarsest else ""
    raise ValueError(msg + f"; use spacing >= {fit:.4g}{rng}: "
                           f"{_grid_points(lo, hi, fit, margin_cells):,} points")


def _finest_fitting_spacing(lo, hi, spacing, max_points, margin_cells):
    """The finest spacing (≥ ``spacing``, rounded up to 4 significant digits) whose grid fits."""
    a, b = float(spacing), float(np.max(np.asarray(hi, float) - np.asarray(lo, float))) + spacing
    while _grid_points(lo, hi, b, margin_cells) > max_points:  # (a bound too fine to fit)
        b *= 2
    for _ in range(200):  # bisection in log spacing: the point count falls as spacing grows
        mid = np.sqrt(a * b)
        a, b = (mid, b) if _grid_points(lo, hi, mid, margin_cells) > max_points else (a, mid)
        if b / a < 1 + 1e-6:
            break
    e = np.floor(np.log10(b)) - 3
    h = np.ceil(b / 10**e) * 10**e  # printed with 4 significant digits, and still fits
    while _grid_points(lo, hi, h, margin_cells) > max_points:
        h += 10**e
    return float(h)


def grid_around(lo, hi, spacing: float, margin_cells: int = 3):
    """Origin [d] and shape [d] of a grid with spacing h covering [lo, hi] plus a margin.

    The margin (in cells) keeps Φ > 0 along the whole grid boundary so that the
    outside continuation of `levelset.value` stays positive.
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if spacing <= 0:
        raise ValueError(f"grid spacing must be > 0, got {spacing}")
    origin = lo - margin_cells * spacing
    shape = np.ceil((hi + margin_cells * spacing - origin) / spacing).astype(int) + 1
    return origin, shape


def make_template(
    phi,
    origin,
    spacing: float,
    nodes,
    node_weight,
    volume: float,
    inertia_per_density,
    *,
    density: float = DEFAULT_DENSITY,
    radius: float | None = None,
    reach: float | None = None,
) -> GrainTemplates:
    """Assemble one template (T = 1) from body-frame data (low-level constructor).

    Args:
      phi: [*G] Φ samples; origin: [d]; spacing: h.
      nodes: [M, d] surface nodes; node_weight: [M] quadrature weights.
      volume: area (2D) / volume (3D).
      inertia_per_density: 2D polar moment / ρ (scalar) or 3D principal moments / ρ [3].
      density: ρ; radius: bounding radius (default: max node distance).
      reach: the culling radius, a bound of |x| over the interpolated solid (default:
        `solid_extent`, ≥ radius); give it only where it is proven (`disk`, `sphere`).
    """
    phi = np.asarray(phi, dtype=np.float64)
    nodes = np.asarray(nodes, dtype=np.float64)
    d = nodes.shape[-1]
    if d not in (2, 3) or phi.ndim != d:
        raise ValueError(f"template dimension mismatch: nodes are {d}-D, grid is {phi.ndim}-D")
    if not np.all(np.isfinite(phi)) or not np.all(np.isfinite(nodes)):
        raise ValueError("template has NaN or Inf in its level set or nodes")
    # mass properties: a negative or zero mass, volume or moment would only fail later
    # (a ZeroDivisionError or NaN in the engine), far from its cause
    for name, val in (("density", density), ("volume", volume), ("spacing", spacing)):
        if not (np.ndim(val) == 0 and np.isfinite(val) and val > 0):
            raise ValueError(f"template {name} must be a finite number > 0, got {val!r}"
                             + (" (mass = density × volume)" if name != "spacing" else ""))
    if radius is None:
        radius = float(np.max(np.linalg.norm(nodes, axis=1)))
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"template bounding radius must be a finite number > 0, got {radius!r}")
    inertia = np.asarray(inertia_per_density, dtype=np.float64) * density
    if d == 3 and inertia.shape != (3,):
        raise ValueError(f"3D inertia must be 3 principal moments, got shape {inertia.shape}")
    if not (np.all(np.isfinite(inertia)) and np.all(inertia > 0)):
        raise ValueError(f"template moments of inertia must be finite and > 0, got {inertia.tolist()}")
    node_weight = np.asarray(node_weight, dtype=np.float64)
    if node_weight.shape != nodes.shape[:1] or not np.all(np.isfinite(node_weight)) \
            or np.any(node_weight < 0):
        raise ValueError(f"node_weight must be [{nodes.shape[0]}] finite values >= 0, got shape "
                         f"{node_weight.shape}")
    if d == 3:  # compact blocks of nodes for the narrow phase's culling (order is free in 3D)
        perm = block_order(nodes, NODE_BLOCK[3])
        nodes, node_weight = nodes[perm], node_weight[perm]
    if reach is None:
        reach = solid_extent(phi, origin, spacing,
                             lower=max(float(radius), float(np.max(np.linalg.norm(nodes, axis=1)))))
    cover_c, cover_r = solid_cover(phi, origin, spacing, reach)
    return GrainTemplates(
        phi=jnp.asarray(phi)[None],
        origin=jnp.asarray(np.asarray(origin, dtype=np.float64))[None],
        spacing=jnp.asarray([spacing]),
        grid_shape=jnp.asarray(np.asarray(phi.shape, dtype=np.int32))[None],
        nodes=jnp.asarray(nodes)[None],
        node_weight=jnp.asarray(node_weight)[None],
        node_mask=jnp.ones((1, nodes.shape[0]), dtype=bool),
        volume=jnp.asarray([volume]),
        mass=jnp.asarray([density * volume]),
        inertia=jnp.asarray(inertia)[None],
        radius=jnp.asarray([radius]),
        density=jnp.asarray([density]),
        cover_center=jnp.asarray(cover_c)[None],
        cover_radius=jnp.asarray(cover_r)[None],
        reach=jnp.asarray([reach]),
    )


def stack(templates: Sequence[GrainTemplates]) -> GrainTemplates:
    """Concatenate templates into one padded batch.

    Grids are padded (with the largest Φ of each grid, never read thanks to
    ``grid_shape``) to the largest shape per axis; node arrays are padded with
    zero-weight, masked nodes at the origin.
    """
    templates = list(templates)
    if not templates:
        raise ValueError("stack() needs at least one template")
    dims = {t.dim for t in templates}
    if len(dims) != 1:
        raise ValueError(f"cannot stack templates of mixed dimension: {sorted(dims)}")
    d = dims.pop()
    g = np.max([np.asarray(t.phi.shape[1:]) for t in templates], axis=0)
    m = max(t.max_nodes for t in templates)
    out = {f: [] for f in _FIELDS}
    for t in templates:
        phi = np.asarray(t.phi)
        pad = [(0, 0)] + [(0, int(g[k] - phi.shape[1 + k])) for k in range(d)]
        out["phi"].append(np.pad(phi, pad, constant_values=float(phi.max())))
        dm = m - t.max_nodes
        out["nodes"].append(np.pad(np.asarray(t.nodes), [(0, 0), (0, dm), (0, 0)]))
        out["node_weight"].append(np.pad(np.asarray(t.node_weight), [(0, 0), (0, dm)]))
        out["node_mask"].append(np.pad(np.asarray(t.node_mask), [(0, 0), (0, dm)]))
        for f in ("origin", "spacing", "grid_shape", "volume", "mass", "inertia", "radius", "density"):
            out[f].append(np.asarray(getattr(t, f)))
    cover = {}
    if any(t.cover_center is not None for t in templates):
        # templates without a cover get their bounding sphere; pad S by repeating sphere 0
        cc = [np.asarray(t.cover_center) if t.cover_center is not None
              else np.zeros((1, 1, d)) for t in templates]
        cr = [np.asarray(t.cover_radius) if t.cover_radius is not None
              else np.asarray(t.culling_radius)[:, None] for t in templates]
        s_max = max(c.shape[1] for c in cc)
        cover["cover_center"] = jnp.asarray(np.concatenate(
            [np.concatenate([c] + [c[:, :1]] * (s_max - c.shape[1]), 1) for c in cc], 0))
        cover["cover_radius"] = jnp.asarray(np.concatenate(
            [np.concatenate([r] + [r[:, :1]] * (s_max - r.shape[1]), 1) for r in cr], 0))
    if any(t.reach is not None for t in templates):
        cover["reach"] = jnp.asarray(np.concatenate([np.asarray(t.culling_radius) for t in templates]))
    return GrainTemplates(**{f: jnp.asarray(np.concatenate(v, axis=0)) for f, v in out.items()},
                          **cover)


def disk(radius: float, *, n_nodes: int = 100, spacing: float | None = None,
         density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """A disk of radius r: exact Φ = |x| − r, n equally spaced nodes of weight 2πr/n.

    Mass ρπr², polar inertia m r²/2 (closed forms). ``spacing`` defaults to r/10.
    """
    if radius <= 0:
        raise ValueError(f"disk radius must be > 0, got {radius}")
    h = radius / 10 if spacing is None else spacing
    origin, shape = check_grid_size([-radius] * 2, [radius] * 2, h, what="disk")
    pts = np.stack(np.meshgrid(*[origin[k] + h * np.arange(shape[k]) for k in range(2)],
                               indexing="ij"), axis=-1)
    phi = np.linalg.norm(pts, axis=-1) - radius
    a = 2 * np.pi * np.arange(n_nodes) / n_nodes
    nodes = radius * np.stack([np.cos(a), np.sin(a)], axis=1)
    area = np.pi * radius**2
    return make_template(phi, origin, h, nodes, np.full(n_nodes, 2 * np.pi * radius / n_nodes),
                         area, area * radius**2 / 2, density=density, radius=radius,
                         reach=radius)  # exact Φ is convex: its interpolant is ≥ Φ (Jensen)


def fibonacci_sphere(n: int) -> np.ndarray:
    """[n, 3] nearly uniform unit vectors on the sphere (golden-spiral lattice)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    a = np.pi * (1 + 5**0.5) * i
    return np.stack([r * np.cos(a), r * np.sin(a), z], axis=1)


def sphere(radius: float, *, n_nodes: int = 402, spacing: float | None = None,
           density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """A sphere of radius r: exact Φ = |x| − r, Fibonacci nodes of weight 4πr²/n.

    Mass ρ(4/3)πr³, principal inertia (2/5) m r² (closed forms). ``spacing``
    defaults to r/10 (the resolution of YADE's settle-box grains, docs/benchmarks_yade.md).
    """
    if radius <= 0:
        raise ValueError(f"sphere radius must be > 0, got {radius}")
    h = radius / 10 if spacing is None else spacing
    origin, shape = check_grid_size([-radius] * 3, [radius] * 3, h, what="sphere")
    pts = np.stack(np.meshgrid(*[origin[k] + h * np.arange(shape[k]) for k in range(3)],
                               indexing="ij"), axis=-1)
    phi = np.linalg.norm(pts, axis=-1) - radius
    nodes = radius * fibonacci_sphere(n_nodes)
    vol = 4 / 3 * np.pi * radius**3
    return make_template(phi, origin, h, nodes, np.full(n_nodes, 4 * np.pi * radius**2 / n_nodes),
                         vol, np.full(3, 0.4 * vol * radius**2), density=density, radius=radius,
                         reach=radius)  # exact Φ is convex: its interpolant is ≥ Φ (Jensen)
