"""Shape families whose templates are differentiable functions of their parameters.

Each family maps parameters θ to a `GrainTemplates` through a polygon and
`granjax.latent.contour.polygon_template` (exact signed distance on a fixed grid, nodes
equally spaced in arc length, area and inertia of the polygon), so jammed-packing measures
can be differentiated with respect to θ (`granjax.design.implicit`). The grid (spacing and
size) and the node count are fixed per family instance: the template's array shapes must
not change with θ.

* `ellipse` — aspect ratio A = b/a at a fixed area;
* `rounded_polygon` — a regular polygon of fixed apothem with corners rounded by radius ρ;
* `spheroid` — (3D) aspect ratio c/a of a spheroid at a fixed volume;
* `latent` — a latent vector z of a trained VAE, decoded and contoured
  (`granjax.latent.LatentSpace.smooth_template`), checked to be physical;
* `stack_templates` — several templates in one `GrainTemplates` (equal array shapes).
"""

from __future__ import annotations

import math

import numpy as np
import jax
import jax.numpy as jnp

from granjax.latent.contour import polygon_template


def stack_templates(templates) -> "GrainTemplates":
    """Concatenate templates of equal array shapes along T (traceable, unlike
    `granjax.shape.stack`, which pads on the host)."""
    from granjax.shape.templates import GrainTemplates

    templates = list(templates)
    out = {}
    for name in ("phi", "origin", "spacing", "grid_shape", "nodes", "node_weight", "node_mask",
                 "volume", "mass", "inertia", "radius", "density", "reach"):
        parts = [getattr(t, name) for t in templates]
        if any(p is None for p in parts):
            out[name] = None
            continue
        shapes = {tuple(jnp.shape(p))[1:] for p in parts}
        if len(shapes) != 1:
            raise ValueError(f"stack_templates: {name} shapes differ: {sorted(shapes)}")
        out[name] = jnp.concatenate([jnp.asarray(p) for p in parts], 0)
    return GrainTemplates(**out)


def _grid_for(radius: float, spacing: float, margin: int = 4) -> int:
    """Grid points per axis so that a grain of bounding radius ``radius`` sits inside with
    ``margin`` cells to spare on each side."""
    return int(2 * math.ceil(radius / spacing) + 2 * margin + 1)


class ellipse:
    """Ellipses of aspect ratio A = b/a ∈ (0, 1] and area ``area``: θ = A (a scalar)."""

    def __init__(self, *, area: float = math.pi, n_nodes: int = 96, n_vertices: int = 256,
                 spacing: float | None = None, min_aspect: float = 0.3, density: float = 1.0):
        if not area > 0 or not 0 < min_aspect <= 1:
            raise ValueError(f"ellipse: need area > 0 and 0 < min_aspect <= 1, got {area}, {min_aspect}")
        self.area = float(area)
        r_eq = math.sqrt(area / math.pi)
        a_max = r_eq / math.sqrt(min_aspect)
        self.spacing = r_eq / 8 if spacing is None else float(spacing)
        self.grid = _grid_for(a_max, self.spacing)
        self.n_nodes, self.n_vertices, self.min_aspect, self.density = (
            n_nodes, n_vertices, min_aspect, density)

    def polygon(self, aspect):
        a = jnp.sqrt(self.area / (math.pi * aspect))
        b = aspect * a
        t = 2 * jnp.pi * jnp.arange(self.n_vertices) / self.n_vertices
        return jnp.stack([a * jnp.cos(t), b * jnp.sin(t)], 1)

    def __call__(self, aspect):
        aspect = jnp.asarray(aspect)
        if not isinstance(aspect, jax.core.Tracer):
            if not self.min_aspect <= float(aspect) <= 1.0:
                raise ValueError(f"ellipse aspect ratio {float(aspect)} outside "
                                 f"[{self.min_aspect}, 1] (the grid holds A >= min_aspect)")
        return polygon_template(self.polygon(aspect), spacing=self.spacing, n_nodes=self.n_nodes,
                                grid_size=self.grid, density=self.density)


class rounded_polygon:
    """Regular polygons of ``n_sides`` with apothem ``size`` and corners rounded by radius
    ρ ∈ (0, size): θ = ρ. The outline is the core polygon (apothem size − ρ) dilated by ρ:
    straight sides and circular arcs of ``n_arc`` vertices per corner."""

    def __init__(self, n_sides: int = 4, *, size: float = 1.0, n_nodes: int = 96, n_arc: int = 16,
                 spacing: float | None = None, density: float = 1.0):
        if n_sides < 3 or not size > 0 or n_arc < 2:
            raise ValueError(f"rounded_polygon: need n_sides >= 3, size > 0, n_arc >= 2; got "
                             f"{n_sides}, {size}, {n_arc}")
        self.n_sides, self.size, self.n_arc, self.n_nodes, self.density = (
            n_sides, float(size), n_arc, n_nodes, density)
        circum = size / math.cos(math.pi / n_sides)
        self.spacing = size / 8 if spacing is None else float(spacing)
        self.grid = _grid_for(circum, self.spacing)

    def polygon(self, rho):
        n = self.n_sides
        core = (self.size - rho) / math.cos(math.pi / n)  # circumradius of the core polygon
        pts = []
        for k in range(n):
            c = 2 * math.pi * k / n  # corner direction
            corner = core * jnp.array([math.cos(c), math.sin(c)])
            # the arc spans the exterior angle 2π/n, centred on the corner's direction
            angles = c + (np.arange(self.n_arc) / (self.n_arc - 1) - 0.5) * (2 * math.pi / n)
            arc = jnp.stack([jnp.cos(angles), jnp.sin(angles)], 1)
            pts.append(corner[None, :] + rho * arc)
        return jnp.concatenate(pts, 0)

    def __call__(self, rho):
        rho = jnp.asarray(rho)
        if not isinstance(rho, jax.core.Tracer) and not 0 < float(rho) < self.size:
            raise ValueError(f"rounded_polygon corner radius {float(rho)} outside (0, {self.size})")
        return polygon_template(self.polygon(rho), spacing=self.spacing, n_nodes=self.n_nodes,
                                grid_size=self.grid, density=self.density)


class spheroid:
    """Spheroids (3D) of aspect ratio A = c/a (c along the body z axis, a = b across it) at
    the volume of a sphere of radius ``r_eq``: θ = A, prolate for A > 1, oblate for A < 1.

    Φ is the signed distance to the meridian: for a body of revolution the distance of x to
    the surface is the 2D distance of (ρ, z), ρ = |(x, y)|, to the meridian ellipse (semi-axes
    a, c), here its inscribed ``n_vertices``-gon (`latent.contour`'s polygon distance; the
    chords lie within a (1 − cos(π/n)) of the ellipse). Nodes: a Fibonacci lattice on the
    unit sphere mapped onto the spheroid, weighted by the mapped area element a²c |u/(a, a, c)|
    (4π/n). Volume 4/3 π a²c, principal moments m(a² + c²)/5, m(a² + c²)/5, 2 m a²/5."""

    def __init__(self, *, r_eq: float = 0.5, n_nodes: int = 200, n_vertices: int = 192,
                 spacing: float | None = None, min_aspect: float = 0.5, max_aspect: float = 2.0,
                 density: float = 1.0):
        if not r_eq > 0 or not 0 < min_aspect <= 1 <= max_aspect or n_nodes < 8:
            raise ValueError(f"spheroid: need r_eq > 0, 0 < min_aspect <= 1 <= max_aspect, "
                             f"n_nodes >= 8; got {r_eq}, {min_aspect}, {max_aspect}, {n_nodes}")
        self.r_eq, self.min_aspect, self.max_aspect = float(r_eq), float(min_aspect), float(max_aspect)
        r_max = max(r_eq * max_aspect ** (2 / 3), r_eq / math.sqrt(min_aspect))
        self.spacing = r_eq / 6 if spacing is None else float(spacing)
        self.grid = _grid_for(r_max, self.spacing)
        self.n_nodes, self.n_vertices, self.density = n_nodes, n_vertices, density
        from granjax.shape.templates import fibonacci_sphere

        self.unit = fibonacci_sphere(n_nodes)

    def axes(self, aspect):
        a = self.r_eq * aspect ** (-1.0 / 3.0)
        return a, aspect * a

    def __call__(self, aspect):
        from granjax.latent.contour import _signed_distance
        from granjax.shape.templates import GrainTemplates

        aspect = jnp.asarray(aspect)
        if not isinstance(aspect, jax.core.Tracer):
            if not self.min_aspect <= float(aspect) <= self.max_aspect:
                raise ValueError(f"spheroid aspect ratio {float(aspect)} outside "
                                 f"[{self.min_aspect}, {self.max_aspect}] (the grid holds that range)")
        a, c = self.axes(aspect)
        dtype = jnp.result_type(aspect, jnp.float32)
        t = 2 * jnp.pi * jnp.arange(self.n_vertices) / self.n_vertices
        meridian = jnp.stack([a * jnp.cos(t), c * jnp.sin(t)], 1)
        h = jnp.asarray(self.spacing, dtype)
        g = self.grid
        ax = (jnp.arange(g) - (g - 1) / 2) * h
        gx, gy, gz = jnp.meshgrid(ax, ax, ax, indexing="ij")
        rho = jnp.sqrt(gx ** 2 + gy ** 2)  # grid constants: no gradient flows through ρ
        phi = _signed_distance(meridian, jnp.stack([rho.ravel(), gz.ravel()], 1)).reshape(g, g, g)
        semi = jnp.stack([a, a, c])
        u = jnp.asarray(self.unit, dtype)
        nodes = u * semi
        w = a * a * c * jnp.linalg.norm(u / semi, axis=1) * (4 * jnp.pi / self.n_nodes)
        vol = 4.0 / 3.0 * jnp.pi * a * a * c
        mass = self.density * vol
        inertia = mass / 5.0 * jnp.stack([a * a + c * c, a * a + c * c, 2 * a * a])
        radius = jnp.maximum(a, c)
        # culling radius: as in `polygon_template`, Φ 1-Lipschitz ⇒ the trilinear interpolant
        # is < 0 only within h √3 / 2 of the surface
        reach = radius + h * np.sqrt(3.0) / 2
        one = lambda x: jnp.asarray(x)[None]
        return GrainTemplates(
            phi=phi[None], origin=one(jnp.stack([ax[0]] * 3)), spacing=one(h),
            grid_shape=jnp.array([[g, g, g]], dtype=jnp.int32), nodes=nodes[None],
            node_weight=w[None], node_mask=jnp.ones((1, self.n_nodes), bool), volume=one(vol),
            mass=one(mass), inertia=inertia[None], radius=one(radius),
            density=one(jnp.asarray(self.density, dtype)), reach=one(reach))


class latent:
    """Grains decoded from a latent vector z of a trained VAE (`granjax.latent.LatentSpace`):
    θ = z (PCA-rotated latent coordinates). The contour topology is taken at ``z0`` and kept,
    so the template is differentiable in z near z0; a concrete z is checked to be physical
    (`granjax.latent.check_physical`) and its topology to equal z0's."""

    def __init__(self, space, z0, *, pixel_size: float = 0.045, n_nodes: int = 96,
                 grid_size: int = 72, density: float = 1.0):
        from granjax.latent.contour import contour_topology

        self.space = space
        self.kw = dict(pixel_size=pixel_size, n_nodes=n_nodes, grid_size=grid_size,
                       density=density)
        img = np.asarray(space.decode(jnp.asarray(z0)))
        self._check(img, z0)
        self.topology = contour_topology(img)

    @staticmethod
    def _check(img, z):
        from granjax.latent.space import check_physical

        ph = check_physical(img)
        if not ph.physical:
            raise ValueError(f"latent point z = {np.asarray(z).tolist()} decodes to a non-physical "
                             f"grain ({ph.n_components} components, {ph.n_holes} holes, bottleneck "
                             f"{ph.bottleneck}); stay inside the physical region of the latent space")

    def __call__(self, z):
        z = jnp.asarray(z)
        img = self.space.decode(z)
        if not isinstance(img, jax.core.Tracer):  # (the decoder's weights may be traced too)
            self._check(np.asarray(img), z)
        from granjax.latent.contour import smooth_template

        return smooth_template(img, topology=self.topology, **self.kw)


__all__ = ["ellipse", "latent", "rounded_polygon", "spheroid", "stack_templates"]
