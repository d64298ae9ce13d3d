"""Pictures of packings, force chains, φ/Z maps and grain shapes (capability X4).

Every function takes ``target``: a matplotlib Axes to draw into, a file path
(a new figure is drawn with the Agg canvas and saved atomically as PNG), or
None (a new Agg figure is returned unsaved). Only the object-oriented
matplotlib API is used: pyplot is never imported and the global backend is
never changed, so importing or calling these has no side effects on a
notebook's own plotting. Each function returns the Axes it drew on.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["plot_force_chains", "plot_map", "plot_packing", "plot_rve_study", "plot_templates"]


def _target(target, figsize=(6.0, 6.0)):
    """(axes, path or None) for an Axes, a path or None."""
    if target is not None and hasattr(target, "add_collection"):
        return target, None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    return ax, (None if target is None else Path(target))


def _finish(ax, path, dpi=150):
    if path is not None:
        from granjax.io.results import atomic_write

        buf = io.BytesIO()
        ax.figure.savefig(buf, format="png", dpi=dpi)
        atomic_write(path, buf.getvalue())
    return ax


def _palette(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(max(n, 1))]


def _polygons(outlines, mask):
    outlines = np.asarray(outlines, dtype=np.float64)
    if outlines.ndim != 3 or outlines.shape[-1] != 2:
        raise ValueError(f"outlines must be [N, M, 2] world-frame outline points, got {outlines.shape}")
    m = np.ones(outlines.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    if m.shape != outlines.shape[:2]:
        raise ValueError(f"mask must have shape {outlines.shape[:2]}, got {m.shape}")
    return [outlines[i][m[i]] for i in range(len(outlines))]


def _draw_box(ax, box):
    from matplotlib.patches import Rectangle

    b = np.asarray(box, dtype=np.float64)
    if b.shape != (2, 2):
        raise ValueError(f"box must be [[x0, y0], [x1, y1]], got shape {b.shape}")
    ax.add_patch(Rectangle(b[0], *(b[1] - b[0]), fill=False, edgecolor="0.2", linewidth=1.5))


def plot_packing(target, outlines, mask=None, *, color_index=None, colors=None, labels=None,
                 box=None, rve=None, edgecolor="k", linewidth=0.3, title: str | None = None,
                 figsize=(6.0, 6.0)):
    """Draw grains as filled outlines, coloured per shape / template.

    Args:
      target: Axes, output path (.png) or None.
      outlines: [N, M, 2] world-frame outline points (nodes ordered along the outline), m.
      mask: [N, M] real points.
      color_index: [N] int shape / template index of each grain (default all 0).
      colors: one colour per index (default tab10 / tab20).
      labels: names per index, drawn as a legend.
      box: [[x0, y0], [x1, y1]] walls drawn as a rectangle.
      rve: (center [2], diameter) drawn as a dashed circle (§5.2, fig 5.9a).
    """
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Circle, Patch

    ax, path = _target(target, figsize)
    polys = _polygons(outlines, mask)
    idx = np.zeros(len(polys), int) if color_index is None else np.asarray(color_index, int)
    if idx.shape != (len(polys),) or (len(idx) and idx.min() < 0):
        raise ValueError(f"color_index must be [N={len(polys)}] non-negative ints, got shape {idx.shape}")
    n_colors = int(idx.max()) + 1 if len(idx) else 1
    palette = _palette(n_colors) if colors is None else list(colors)
    if len(palette) < n_colors:
        raise ValueError(f"colors has {len(palette)} entries, color_index needs {n_colors}")
    ax.add_collection(PolyCollection(polys, facecolors=[palette[i] for i in idx], edgecolors=edgecolor,
                                     linewidths=linewidth))
    if box is not None:
        _draw_box(ax, box)
    if rve is not None:
        centre, diameter = rve
        ax.add_patch(Circle(np.asarray(centre, float), diameter / 2, fill=False, edgecolor="tab:blue",
                            linestyle="--", linewidth=1.5))
    if labels is not None:
        # outside the axes, on the right (inside it would hide grains)
        ax.figure.subplots_adjust(right=0.7)
        ax.legend(handles=[Patch(facecolor=palette[i], edgecolor=edgecolor, label=str(lab))
                           for i, lab in enumerate(labels)], loc="upper left",
                  bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize="small")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title)
    return _finish(ax, path)


def plot_force_chains(target, centroids, pairs, normal_force, *, pair_mask=None, max_width: float = 3.0,
                      min_fraction: float = 0.0, color="k", outlines=None, mask=None, box=None,
                      shift=None, title: str | None = None, figsize=(6.0, 6.0)):
    """Force chains: a line between the centroids of each contacting pair, width ∝ |F_n|.

    Args:
      centroids: [N, 2] m; pairs: [K, 2] grain indices (negative = wall, skipped).
      normal_force: [K] normal force magnitude per contact, N.
      pair_mask: [K] valid rows. max_width: line width (points) of the largest force.
      min_fraction: hide contacts below this fraction of the largest force.
      outlines, mask: optional [N, M, 2] grain outlines drawn light grey underneath.
      shift: [K, 2] periodic image shift of each pair (`ContactForces.shift`: j acts from
        x_j + shift). A pair across a periodic boundary is drawn as its branch vector at both
        ends, x_i → x_j + s and x_i − s → x_j, instead of a line across the cell.

    Figs 2.1 and 4.3 of the thesis show chains this way.
    """
    from matplotlib.collections import LineCollection, PolyCollection

    ax, path = _target(target, figsize)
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
    if outlines is not None:
        ax.add_collection(PolyCollection(_polygons(outlines, mask), facecolors="0.88", edgecolors="0.6",
                                         linewidths=0.2))
    fmax = f.max() if len(f) else 0.0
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
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.update_datalim(c)
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title)
    return _finish(ax, path)


def plot_map(target, values, *, x=None, y=None, label: str = "φ", xlabel: str = "", ylabel: str = "",
             cmap: str = "viridis", annotate: bool = False, title: str | None = None, figsize=(6.0, 5.0),
             vmin: float | None = None, vmax: float | None = None):
    """A φ or Z map over a 2-parameter grid (figs 5.5, 5.7); NaN cells (unreachable) stay blank.

    Args:
      values: [ny, nx] grid values. x: [nx] and y: [ny] grid coordinates (default indices).
      annotate: write each value in its cell.
      vmin, vmax: colour range (default: the finite values' range), e.g. shared by panels.
    """
    ax, path = _target(target, figsize)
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
                    ax.text(xs[i], ys[j], f"{v[j, i]:.3g}", ha="center", va="center", fontsize="x-small")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    return _finish(ax, path)


def plot_rve_study(target, studies: Sequence[Any], *, title: str | None = None, figsize=(6.0, 4.0)):
    """|Z̄_i − Z| against RVE diameter D for one or several `rve_study` results (fig 5.9b)."""
    ax, path = _target(target, figsize)
    for k, s in enumerate(studies):
        ax.plot(s.diameters, s.deviation, label=f"run {k}")
    ax.set_xlabel("D (m)")
    ax.set_ylabel(r"$|\overline{Z_i} - Z|$")
    if len(studies) > 1:
        ax.legend(fontsize="small")
    if title:
        ax.set_title(title)
    return _finish(ax, path)


def plot_templates(target, templates, *, names: Sequence[str] | None = None, columns: int = 4,
                   title: str | None = None):
    """Each template of a `GrainTemplates` batch in its own panel, in the body frame.

    2D: the outline (nodes in order) filled; 3D: the nodes projected on the x–y
    plane, coloured by z. The panel title gives the name and the area / volume.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if target is not None and hasattr(target, "add_collection"):
        raise ValueError("plot_templates draws its own grid of panels: pass a file path or None, not an Axes")
    nodes = np.asarray(templates.nodes)
    mask = np.asarray(templates.node_mask, bool)
    vol = np.asarray(templates.volume)
    t, _, d = nodes.shape
    if columns < 1:
        raise ValueError(f"columns must be >= 1, got {columns}")
    if names is not None and len(names) != t:
        raise ValueError(f"names has {len(names)} entries for {t} templates")
    cols = min(columns, t)
    rows = -(-t // cols)
    fig = Figure(figsize=(2.6 * cols, 2.6 * rows + (0.4 if title else 0)))
    FigureCanvasAgg(fig)
    palette = _palette(t)
    lim = 1.1 * float(np.max(np.abs(np.where(mask[..., None], nodes, 0.0))))  # same scale in every panel
    axes = []
    for i in range(t):
        ax = fig.add_subplot(rows, cols, i + 1)
        pts = nodes[i][mask[i]]
        if d == 2:
            ax.fill(pts[:, 0], pts[:, 1], facecolor=palette[i], edgecolor="k", linewidth=0.8)
            ax.plot(pts[:, 0], pts[:, 1], ".", color="k", markersize=1.5)
            what = f"area {vol[i]:.4g}"
        else:
            ax.scatter(pts[:, 0], pts[:, 1], c=pts[:, 2], s=3, cmap="viridis")
            what = f"volume {vol[i]:.4g}"
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_title(f"{names[i] if names else f'template {i}'}\n{what}", fontsize="small")
        ax.tick_params(labelsize="x-small")
        axes.append(ax)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if target is not None:
        _finish(axes[0], Path(target))
    return axes
