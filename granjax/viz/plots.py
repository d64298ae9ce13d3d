"""Pictures of packings, force chains, φ/Z maps, RVE studies and grain shapes (capability X4).

Every function takes ``target``: a matplotlib Axes to draw into, a file path
(a new figure is drawn with the Agg canvas and saved atomically as PNG, cropped to
what is drawn), or None (a new Agg figure is returned unsaved). Only the
object-oriented matplotlib API is used: pyplot is never imported and the global
backend is never changed, so importing or calling these has no side effects on a
notebook's own plotting. Each function returns the Axes it drew on.

What a reader of a figure needs is on it: units on every axis, φ and Z in the
title of a packing when the caller gives them (``phi=``, ``z=``; ``at_rest=False``
says in red that they were measured on moving grains), the RVE circle drawn over
the grains and labelled with its diameter, and the force scale of a force-chain
picture (line widths ↔ newtons) in its legend. A new figure's size follows the
aspect of the box, so a tall or wide packing fills the canvas.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from granjax.viz.common import (auto_figsize, figure, finish, is_axes, new_axes, nice_levels, palette, save_figure,
                                set_title, si_format)

__all__ = ["plot_force_chains", "plot_map", "plot_packing", "plot_rve_study", "plot_templates"]

#: the RVE circle: a dark dashed line on a white halo, visible over any grain colour
RVE_STYLE = {"edgecolor": "k", "linestyle": (0, (5, 3)), "linewidth": 1.6}


def _polygons(outlines, mask):
    outlines = np.asarray(outlines, dtype=np.float64)
    if outlines.ndim != 3 or outlines.shape[-1] != 2:
        raise ValueError(f"outlines must be [N, M, 2] world-frame outline points, got {outlines.shape}")
    m = np.ones(outlines.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    if m.shape != outlines.shape[:2]:
        raise ValueError(f"mask must have shape {outlines.shape[:2]}, got {m.shape}")
    return [outlines[i][m[i]] for i in range(len(outlines))]


def _as_box(box):
    b = np.asarray(box, dtype=np.float64)
    if b.shape != (2, 2):
        raise ValueError(f"box must be [[x0, y0], [x1, y1]], got shape {b.shape}")
    return b


def _draw_box(ax, box):
    from matplotlib.patches import Rectangle

    b = _as_box(box)
    ax.add_patch(Rectangle(b[0], *(b[1] - b[0]), fill=False, edgecolor="0.2", linewidth=1.5))


def _extent(polys, box, points=None):
    """[[x0, y0], [x1, y1]] of what is drawn."""
    parts = [p for p in polys if len(p)]
    if box is not None:
        parts.append(_as_box(box))
    if points is not None and len(points):
        parts.append(np.asarray(points, float))
    if not parts:
        return np.array([[0.0, 0.0], [1.0, 1.0]])
    allp = np.concatenate(parts)
    return np.stack([allp.min(0), allp.max(0)])


def _packing_axes(target, figsize, extent, legend: bool):
    if figsize is None and not is_axes(target):
        w, h = extent[1] - extent[0]
        figsize = auto_figsize(w, h, extra_w=2.0 if legend else 0.0)
    return new_axes(target, figsize or (6.0, 6.0))


def _draw_rve(ax, rve, unit="m"):
    """The RVE circle over the grains, labelled with its diameter; returns its legend handle."""
    from matplotlib import patheffects
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    centre, diameter = rve
    c = np.asarray(centre, float)
    halo = [patheffects.withStroke(linewidth=4.0, foreground="white")]
    ax.add_patch(Circle(c, diameter / 2, fill=False, zorder=4, path_effects=halo, **RVE_STYLE))
    label = f"RVE, D = {diameter:g} {unit}"
    ax.annotate(label, xy=(c[0], c[1] + diameter / 2), xytext=(0, 4), textcoords="offset points",
                ha="center", va="bottom", fontsize="small", zorder=5,
                bbox={"boxstyle": "round,pad=0.2", "facecolor": "white", "edgecolor": "none", "alpha": 0.85})
    return Line2D([], [], color="k", linestyle=RVE_STYLE["linestyle"], linewidth=RVE_STYLE["linewidth"],
                  label=label)


def _legend_outside(ax, handles, title=None):
    return ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
                     fontsize="small", title=title, title_fontsize="small", alignment="left")


def _frame(ax, extent):
    ax.set_aspect("equal")
    pad = 0.02 * float(np.max(extent[1] - extent[0]))
    ax.set_xlim(extent[0, 0] - pad, extent[1, 0] + pad)
    ax.set_ylim(extent[0, 1] - pad, extent[1, 1] + pad)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def plot_packing(target, outlines, mask=None, *, color_index=None, colors=None, labels=None,
                 box=None, rve=None, edgecolor="k", linewidth=0.3, title: str | None = None,
                 figsize=None, phi: float | None = None, z: float | None = None,
                 at_rest: bool | None = None, note: str | None = None):
    """Draw grains as filled outlines, coloured per shape / template.

    Args:
      target: Axes, output path (.png) or None.
      outlines: [N, M, 2] world-frame outline points (nodes ordered along the outline), m.
      mask: [N, M] real points.
      color_index: [N] int shape / template index of each grain (default all 0).
      colors: one colour per index (default tab10 / tab20).
      labels: names per index, drawn as a legend outside the box, on the right.
      box: [[x0, y0], [x1, y1]] walls drawn as a rectangle.
      rve: (center [2], diameter) drawn as a dashed circle over the grains and labelled
        "RVE, D = … m" (§5.2, fig 5.9a).
      title: first line of the title; ``phi``, ``z`` (the packing's measures) make its
        second, ``note`` (e.g. another region's measures) a line after them,
        ``at_rest=False`` a red last line saying the packing was not at rest.
      figsize: inches (default: from the aspect of the box, so the grains fill the canvas).
    """
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Patch

    polys = _polygons(outlines, mask)
    idx = np.zeros(len(polys), int) if color_index is None else np.asarray(color_index, int)
    if idx.shape != (len(polys),) or (len(idx) and idx.min() < 0):
        raise ValueError(f"color_index must be [N={len(polys)}] non-negative ints, got shape {idx.shape}")
    n_colors = int(idx.max()) + 1 if len(idx) else 1
    pal = palette(n_colors) if colors is None else list(colors)
    if len(pal) < n_colors:
        raise ValueError(f"colors has {len(pal)} entries, color_index needs {n_colors}")
    extent = _extent(polys, box)
    ax, path = _packing_axes(target, figsize, extent, legend=labels is not None or rve is not None)
    ax.add_collection(PolyCollection(polys, facecolors=[pal[i] for i in idx], edgecolors=edgecolor,
                                     linewidths=linewidth))
    if box is not None:
        _draw_box(ax, box)
    handles = []
    if labels is not None:
        handles += [Patch(facecolor=pal[i], edgecolor=edgecolor, label=str(lab)) for i, lab in enumerate(labels)]
    if rve is not None:
        handles.append(_draw_rve(ax, rve))
    if handles:
        _legend_outside(ax, handles)  # outside the axes: inside it would hide grains
    _frame(ax, extent)
    set_title(ax, title, phi=phi, z=z, at_rest=at_rest, note=note)
    return finish(ax, path)


def plot_force_chains(target, centroids, pairs, normal_force, *, pair_mask=None, max_width: float = 3.0,
                      min_fraction: float = 0.0, color="k", outlines=None, mask=None, box=None,
                      shift=None, title: str | None = None, figsize=None, phi: float | None = None,
                      z: float | None = None, at_rest: bool | None = None, scale: bool = True,
                      force_unit: str = "N", note: str | None = None):
    """Force chains: a line between the centroids of each contacting pair, width ∝ |F_n|.

    Args:
      centroids: [N, 2] m; pairs: [K, 2] grain indices (negative = wall, skipped).
      normal_force: [K] normal force magnitude per contact, ``force_unit`` (N).
      pair_mask: [K] valid rows. max_width: line width (points) of the largest force.
      min_fraction: hide contacts below this fraction of the largest force.
      outlines, mask: optional [N, M, 2] grain outlines drawn light grey underneath.
      shift: [K, 2] periodic image shift of each pair (`ContactForces.shift`: j acts from
        x_j + shift). A pair across a periodic boundary is drawn as its branch vector at both
        ends, x_i → x_j + s and x_i − s → x_j, instead of a line across the cell.
      scale: draw the force scale, lines of round forces (1, 2, 5 × 10^k N) at their
        widths, as a legend on the right, titled with the largest force.
      title, phi, z, at_rest, note, figsize: as in `plot_packing`.

    Figs 2.1 and 4.3 of the thesis show chains this way.
    """
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.lines import Line2D

    c = np.asarray(centroids, dtype=np.float64)
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    f = np.abs(np.asarray(normal_force, dtype=np.float64)).reshape(-1)
    if f.shape != (len(p),):
        raise ValueError(f"normal_force must be [K={len(p)}], got {np.shape(normal_force)}")
    if not 0 <= min_fraction < 1:
        raise ValueError(f"min_fraction must be in [0, 1), got {min_fraction}")
    s = np.zeros((len(p), c.shape[1])) if shift is None else np.asarray(shift, np.float64)
    if s.shape != (len(p), c.shape[1]):
        raise ValueError(f"shift must be [K={len(p)}, {c.shape[1]}], got {np.shape(shift)}")
    keep = (p >= 0).all(1)
    if pair_mask is not None:
        keep &= np.asarray(pair_mask, bool)
    p, f, s = p[keep], f[keep], s[keep]
    polys = _polygons(outlines, mask) if outlines is not None else []
    extent = _extent(polys, box, c)
    fmax = f.max() if len(f) else 0.0
    ax, path = _packing_axes(target, figsize, extent, legend=scale and fmax > 0)
    if polys:
        ax.add_collection(PolyCollection(polys, facecolors="0.88", edgecolors="0.6", linewidths=0.2))
    show = f > min_fraction * fmax if fmax > 0 else np.zeros(len(f), bool)
    widths = max_width * f[show] / fmax if fmax > 0 else np.zeros(0)
    ci, cj, sv = c[p[show, 0]], c[p[show, 1]], s[show]
    segs = np.stack([ci, cj + sv], 1) if show.any() else np.zeros((0, 2, 2))
    across = np.any(sv != 0, axis=1)  # the other end of a pair across a periodic boundary
    segs = np.concatenate([segs, np.stack([ci[across] - sv[across], cj[across]], 1)])
    widths = np.concatenate([widths, widths[across]])
    ax.add_collection(LineCollection(segs, linewidths=widths, colors=color, capstyle="round"))
    if box is not None:
        _draw_box(ax, box)
    if scale and fmax > 0:
        handles = [Line2D([], [], color=color, linewidth=max_width * v / fmax, solid_capstyle="round",
                          label=si_format(v, force_unit)) for v in nice_levels(fmax, 3)]
        hidden = f"\nhidden below {si_format(min_fraction * fmax, force_unit)}" if min_fraction > 0 else ""
        _legend_outside(ax, handles,
                        title=f"normal force $|F_n|$\n(line width ∝ $|F_n|$)\nlargest {si_format(fmax, force_unit)}{hidden}")
    _frame(ax, extent)
    set_title(ax, title, phi=phi, z=z, at_rest=at_rest, note=note)
    return finish(ax, path)


def plot_map(target, values, *, x=None, y=None, label: str = "φ", xlabel: str = "", ylabel: str = "",
             cmap: str = "viridis", annotate: bool = False, title: str | None = None, figsize=(6.0, 5.0),
             vmin: float | None = None, vmax: float | None = None, fmt: str = ".3g"):
    """A φ or Z map over a 2-parameter grid (figs 5.5, 5.7); NaN cells (unreachable) stay blank.

    Args:
      values: [ny, nx] grid values. x: [nx] and y: [ny] grid coordinates (default indices).
      label: the colour bar's label (the quantity, with its unit if it has one).
      xlabel, ylabel: the axes' quantities, with units (e.g. "roundness R (–)").
      annotate: write each value in its cell (``fmt``), white on dark cells, black on light.
      vmin, vmax: colour range (default: the finite values' range), e.g. shared by panels.
    """
    ax, path = new_axes(target, figsize)
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError(f"values must be a 2-D grid [ny, nx], got shape {v.shape}")
    xs = np.arange(v.shape[1], dtype=float) if x is None else np.asarray(x, float)
    ys = np.arange(v.shape[0], dtype=float) if y is None else np.asarray(y, float)
    if xs.shape != (v.shape[1],) or ys.shape != (v.shape[0],):
        raise ValueError(f"x must be [{v.shape[1]}] and y [{v.shape[0]}], got {xs.shape} and {ys.shape}")
    mesh = ax.pcolormesh(xs, ys, np.ma.masked_invalid(v), cmap=cmap, shading="nearest", vmin=vmin, vmax=vmax)
    ax.figure.colorbar(mesh, ax=ax, label=label)
    if annotate:
        for j in range(v.shape[0]):
            for i in range(v.shape[1]):
                if np.isfinite(v[j, i]):
                    r, g, b, _ = mesh.cmap(mesh.norm(v[j, i]))
                    dark = 0.299 * r + 0.587 * g + 0.114 * b < 0.5
                    ax.text(xs[i], ys[j], format(v[j, i], fmt), ha="center", va="center", fontsize="small",
                            color="white" if dark else "black", clip_on=True)  # none past the axes' limits
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    return finish(ax, path)


def _mathtext_z(title: str) -> str:
    """Draw Z̄_i / Z_i of a plain-text title as subscripts (mathtext), not literal underscores."""
    return title.replace("Z̄_i", r"$\bar{Z}_i$").replace("Z_i", r"$Z_i$")


def plot_rve_study(target, studies: Sequence[Any], *, labels: Sequence[str] | None = None,
                   rve_diameter: float | None = None, title: str | None = None, figsize=(6.0, 4.0)):
    """|Z̄_i − Z| against RVE diameter D for one or several `rve_study` results (fig 5.9b).

    Args:
      studies: `granjax.packing.measure.RVEStudy` results (``diameters``, ``deviation``).
      labels: one legend entry per study (default "run 0", "run 1", …).
      rve_diameter: the diameter the packing was measured with, m: a dashed vertical line.
      title: default "RVE size study (§5.5): |Z̄_i − Z| against D" (Z̄_i: Z of the grains in a
        circle of diameter D_i, averaged over D_{i−1}, D_i, D_{i+1}; Z: all grains off the walls).
    """
    ax, path = new_axes(target, figsize)
    if labels is not None and len(labels) != len(studies):
        raise ValueError(f"labels has {len(labels)} entries for {len(studies)} studies")
    for k, s in enumerate(studies):
        ax.plot(s.diameters, s.deviation, marker=".", label=labels[k] if labels is not None else f"run {k}")
    if rve_diameter is not None:
        ax.axvline(rve_diameter, color="0.3", linestyle="--", linewidth=1.2,
                   label=f"RVE used, D = {rve_diameter:g} m")
    ax.set_xlabel("RVE diameter D (m)")
    ax.set_ylabel(r"$|\bar{Z}_i - Z|$ (contacts per grain)")
    ax.set_ylim(bottom=0)
    if len(studies) > 1 or rve_diameter is not None:
        ax.legend(fontsize="small")
    ax.set_title(_mathtext_z(title) if title else
                 r"RVE size study (§5.5): $|\bar{Z}_i - Z|$ against D")
    return finish(ax, path)


def _template_panel_axes(fig, rows, cols, i, dim):
    return fig.add_subplot(rows, cols, i + 1, **({"projection": "3d"} if dim == 3 else {}))


def plot_templates(target, templates, *, names: Sequence[str] | None = None, columns: int = 4,
                   title: str | None = None, descriptors: Sequence[dict] | None = None):
    """Each template of a `GrainTemplates` batch in its own panel, in the body frame, m.

    2D: the outline (nodes in order) filled, nodes dotted; 3D: a shaded 3D view of the
    surface nodes' convex hull with the nodes, x, y, z axes labelled. Every panel has the
    same scale. The panel title gives the name, the area (m²) / volume (m³) and, where
    ``descriptors`` gives them (one dict per template, e.g. {"R": 0.8, "C": 0.95,
    "A": 0.6}), the shape descriptors.
    """
    if is_axes(target):
        raise ValueError("plot_templates draws its own grid of panels: pass a file path or None, not an Axes")
    nodes = np.asarray(templates.nodes)
    mask = np.asarray(templates.node_mask, bool)
    vol = np.asarray(templates.volume)
    t, _, d = nodes.shape
    if columns < 1:
        raise ValueError(f"columns must be >= 1, got {columns}")
    if names is not None and len(names) != t:
        raise ValueError(f"names has {len(names)} entries for {t} templates")
    if descriptors is not None and len(descriptors) != t:
        raise ValueError(f"descriptors has {len(descriptors)} entries for {t} templates")
    cols = min(columns, t)
    rows = -(-t // cols)
    side = 2.7 if d == 2 else 3.0
    title_lines = 2 + (descriptors is not None)
    panel_h = side + (0.12 * title_lines + 0.2 if d == 2 else 0.2 * title_lines + 0.4)  # room for the panel's title and x label
    fig = figure((side * cols, panel_h * rows + (0.5 if title else 0)))
    pal = palette(t)
    lim = 1.1 * float(np.max(np.abs(np.where(mask[..., None], nodes, 0.0))))  # same scale in every panel
    axes = []
    for i in range(t):
        ax = _template_panel_axes(fig, rows, cols, i, d)
        pts = nodes[i][mask[i]]
        if d == 2:
            ax.fill(pts[:, 0], pts[:, 1], facecolor=pal[i], edgecolor="k", linewidth=0.8)
            ax.plot(pts[:, 0], pts[:, 1], ".", color="k", markersize=1.5)
            what = f"area {vol[i]:.4g} m²"
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_aspect("equal")
            if i // cols == rows - 1 or i + cols >= t:
                ax.set_xlabel("x (m)", fontsize="small")
            if i % cols == 0:
                ax.set_ylabel("y (m)", fontsize="small")
        else:
            from granjax.viz.plots3d import draw_grains_3d

            draw_grains_3d(ax, pts[None], None, [pal[i]], style="hull", node_size=1.0)
            for setl in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
                setl(-lim, lim)
            ax.set_box_aspect((1, 1, 1))
            for lab in ("x", "y", "z"):
                getattr(ax, f"set_{lab}label")(f"{lab} (m)", fontsize="x-small", labelpad=-4)
            what = f"volume {vol[i]:.4g} m³"
        line = f"{names[i] if names else f'template {i}'}\n{what}"
        if descriptors is not None and descriptors[i]:
            line += "\n" + "  ".join(f"{k} {v:.2f}" for k, v in descriptors[i].items() if v is not None)
        ax.set_title(line, fontsize="small")
        ax.tick_params(labelsize="x-small", pad=0 if d == 3 else 2)
        axes.append(ax)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if target is not None:
        save_figure(fig, Path(target))
    return axes
