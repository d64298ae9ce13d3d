"""A labelled 3D view of a 3D packing (capability X4).

Each grain is drawn as the shaded convex hull of its world-frame surface nodes
(``style="hull"``; a concave grain shows its hull) or as its nodes
(``style="nodes"``, for large packings), in a 3D axes with x, y, z in metres, the
box's edges, the RVE sphere as three dashed great circles, a legend of the shapes
and φ, Z in the title. Same conventions as `granjax.viz.plots`: ``target`` is a 3D
Axes, a path or None; no pyplot.
"""

from __future__ import annotations

import numpy as np

from granjax.viz.common import auto_figsize, finish, is_axes, new_axes, palette, set_title

__all__ = ["draw_grains_3d", "plot_packing_3d"]

#: direction the light comes from (world frame, z up) for the hull shading
LIGHT = np.array([-0.4, -0.6, 0.7]) / np.linalg.norm([-0.4, -0.6, 0.7])


def _grain_points(nodes, mask):
    x = np.asarray(nodes, dtype=np.float64)
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"nodes must be [N, M, 3] world-frame surface nodes, got {x.shape}")
    m = np.ones(x.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    if m.shape != x.shape[:2]:
        raise ValueError(f"mask must have shape {x.shape[:2]}, got {m.shape}")
    return [x[i][m[i]] for i in range(len(x))]


def draw_grains_3d(ax, nodes, mask, colors, *, style: str = "hull", node_size: float = 2.0,
                   edgecolor=None):
    """Draw grains ([N, M, 3] nodes, [N, M] mask, one colour per grain) into a 3D Axes."""
    return _draw_point_sets(ax, _grain_points(nodes, mask), colors, style=style, node_size=node_size,
                            edgecolor=edgecolor)


def _draw_point_sets(ax, pts, colors, *, style="hull", node_size=2.0, edgecolor=None, zorder=None):
    from matplotlib.colors import to_rgba
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    from scipy.spatial import ConvexHull, QhullError

    if style not in ("hull", "nodes"):
        raise ValueError(f"style must be 'hull' or 'nodes', got {style!r}")
    if style == "nodes":
        allp = np.concatenate(pts) if pts else np.zeros((0, 3))
        col = np.concatenate([np.tile(to_rgba(c), (len(p), 1)) for p, c in zip(pts, colors)]) if pts else None
        ax.scatter(allp[:, 0], allp[:, 1], allp[:, 2], s=node_size, c=col, depthshade=True, linewidths=0,
                   **({} if zorder is None else {"zorder": zorder}))
        return ax
    tris, faces = [], []
    for p, c in zip(pts, colors):
        if len(p) < 4:
            continue
        try:
            hull = ConvexHull(p)
        except QhullError:
            continue
        rgba = np.asarray(to_rgba(c))
        shade = 0.45 + 0.55 * np.clip(hull.equations[:, :3] @ LIGHT, 0.0, 1.0)
        tris.append(p[hull.simplices])
        faces.append(np.column_stack([rgba[None, :3] * shade[:, None], np.full(len(shade), rgba[3])]))
    if tris:
        ax.add_collection3d(Poly3DCollection(np.concatenate(tris), facecolors=np.concatenate(faces),
                                             edgecolors=edgecolor or "none", linewidths=0.1,
                                             **({} if zorder is None else {"zorder": zorder})))
    return ax


def _box_edges(b):
    corners = np.array([[b[i, 0], b[j, 1], b[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    edges = [(a, c) for a in range(8) for c in range(a + 1, 8) if bin(a ^ c).count("1") == 1]
    return [corners[[a, c]] for a, c in edges]


def _sphere_circles(centre, radius, n=120):
    t = np.linspace(0, 2 * np.pi, n)
    c, s, o = np.cos(t), np.sin(t), np.zeros_like(t)
    return [np.asarray(centre) + radius * np.stack(v, 1) for v in ((c, s, o), (c, o, s), (o, c, s))]


def plot_packing_3d(target, nodes, mask=None, *, color_index=None, colors=None, labels=None, box=None,
                    rve=None, title: str | None = None, phi: float | None = None, z: float | None = None,
                    at_rest: bool | None = None, style: str = "hull", elev: float = 22.0,
                    azim: float = -58.0, figsize=None, note: str | None = None):
    """A 3D packing: grains coloured per shape in a labelled 3D view.

    Args:
      target: a 3D Axes (``projection="3d"``), output path (.png) or None.
      nodes: [N, M, 3] world-frame surface nodes (`Packing.world_nodes`), m; mask: [N, M].
      color_index: [N] shape / template index of each grain; colors, labels: as in
        `granjax.viz.plot_packing` (labels: a legend).
      box: [[x0, y0, z0], [x1, y1, z1]] walls, drawn as the box's edges.
      rve: (centre [3], diameter): the RVE sphere, three dashed great circles, in the legend.
      title, phi, z, at_rest, note: as in `granjax.viz.plot_packing`.
      style: "hull" (shaded convex hull of each grain's nodes) or "nodes" (the nodes only).
      elev, azim: the view, degrees (z is up: gravity is along −z).
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    pts = _grain_points(nodes, mask)
    idx = np.zeros(len(pts), int) if color_index is None else np.asarray(color_index, int)
    if idx.shape != (len(pts),) or (len(idx) and idx.min() < 0):
        raise ValueError(f"color_index must be [N={len(pts)}] non-negative ints, got shape {idx.shape}")
    n_colors = int(idx.max()) + 1 if len(idx) else 1
    pal = palette(n_colors) if colors is None else list(colors)
    if len(pal) < n_colors:
        raise ValueError(f"colors has {len(pal)} entries, color_index needs {n_colors}")
    allp = np.concatenate(pts) if pts else np.zeros((1, 3))
    b = None if box is None else np.asarray(box, dtype=np.float64)
    if b is not None and b.shape != (2, 3):
        raise ValueError(f"box must be [[x0, y0, z0], [x1, y1, z1]], got shape {b.shape}")
    lo = allp.min(0) if b is None else np.minimum(allp.min(0), b[0])
    hi = allp.max(0) if b is None else np.maximum(allp.max(0), b[1])
    span = np.maximum(hi - lo, 1e-9)
    if figsize is None and not is_axes(target):
        figsize = auto_figsize(float(np.hypot(span[0], span[1])), float(span[2]), extra_w=2.0)
    ax, path = new_axes(target, figsize or (7.0, 6.0), projection="3d")
    if not hasattr(ax, "add_collection3d"):
        raise ValueError("plot_packing_3d needs a 3D Axes (add_subplot(projection='3d'))")
    # drawn in zorder, not by depth: the box's edges under the grains, the RVE sphere
    # over them (inside a packing it would be hidden)
    ax.computed_zorder = False
    _draw_point_sets(ax, pts, [pal[i] for i in idx], style=style, zorder=2)
    if b is not None:
        for e in _box_edges(b):
            ax.plot(*e.T, color="0.25", linewidth=0.9, zorder=1)
    handles = []
    if labels is not None:
        handles += [Patch(facecolor=pal[i], edgecolor="k", label=str(lab)) for i, lab in enumerate(labels)]
    if rve is not None:
        centre, diameter = rve
        from matplotlib import patheffects

        halo = [patheffects.withStroke(linewidth=3.5, foreground="white")]
        for circ in _sphere_circles(np.asarray(centre, float), diameter / 2):
            ax.plot(*circ.T, color="k", linestyle=(0, (5, 3)), linewidth=1.4, zorder=5, path_effects=halo)
        handles.append(Line2D([], [], color="k", linestyle=(0, (5, 3)), linewidth=1.2,
                              label=f"RVE sphere, D = {diameter:g} m\n(drawn over the grains)"))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(span / span.max()))
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m), up", labelpad=10)  # clear of the tick labels
    if handles:
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize="small")
    set_title(ax, title, phi=phi, z=z, at_rest=at_rest, note=note)
    return finish(ax, path)

