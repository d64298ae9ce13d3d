"""The multi-panel figures of the studies (capability X4): cloning grids, φ/Z maps, latent grids.

Each function draws one figure the jobs write (`granjax.jobs`): the (R, C, A)
cloning grid and success rates (fig 5.3), the φ and Z maps over (R, A) per
convexity (fig 5.5), φ and Z against aspect ratio (fig 5.8), the VAE's decoded
latent grid (fig 5.1c), its reconstructions and quality against latent size.
``target`` is an output path (PNG, saved atomically and cropped to what is
drawn) or None; each returns its Figure. No pyplot.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from granjax.viz.common import figure, save_figure
from granjax.viz.plots import plot_map

__all__ = ["AXIS_LABELS", "plot_latent_grid", "plot_phi_z_maps", "plot_phi_z_vs_aspect_ratio",
           "plot_quality_vs_d", "plot_rca_grid", "plot_reconstructions", "plot_success_rate"]

#: axis labels of the shape descriptors (dimensionless ratios)
AXIS_LABELS = {"R": "roundness R (–)", "C": "convexity C (–)", "A": "aspect ratio A (–)"}


def _save(fig, target):
    if target is not None:
        save_figure(fig, target)
    return fig


def plot_rca_grid(target, axes, outlines, example, *, columns: int = 0, title: str | None = None):
    """Fig 5.3 layout: one panel per convexity C; A rows, R columns; one grain per point.

    Args:
      axes: (Rs, Cs, As) grid values. outlines: [L, M, 2] grain outlines (any scale).
      example: [nR, nC, nA] index into ``outlines`` of the grain shown at each point
        (−1: none; the cell stays empty). columns: panels per row (0: all in one row).
    """
    Rs, Cs, As = axes
    nc = len(Cs)
    cols = nc if columns in (0, None) else min(columns, nc)
    rows = -(-nc // cols)
    cell = 0.55
    fig = figure((cols * (len(Rs) * cell + 0.9), rows * (len(As) * cell + 1.3)))
    from matplotlib.patches import Rectangle

    for p in range(rows * cols):
        ax = fig.add_subplot(rows, cols, p + 1)
        if p >= nc:
            ax.axis("off")
            continue
        ax.set_title(f"convexity C = {Cs[p]:.2f}", fontsize="medium")
        ax.set_xlim(-0.5, len(Rs) - 0.5)
        ax.set_ylim(-0.5, len(As) - 0.5)
        ax.set_aspect("equal")
        ax.set_xticks(range(len(Rs)), [f"{r:.1f}" for r in Rs], fontsize="x-small")
        ax.set_yticks(range(len(As)), [f"{a:.1f}" for a in As], fontsize="x-small")
        ax.set_xlabel(AXIS_LABELS["R"], fontsize="small")
        if p % cols == 0:
            ax.set_ylabel(AXIS_LABELS["A"], fontsize="small")
        for i in range(len(Rs)):
            for k in range(len(As)):
                ax.add_patch(Rectangle((i - 0.5, k - 0.5), 1, 1, fill=False, lw=0.4, color="0.6"))
                e = int(example[i, p, k])
                if e < 0:
                    continue
                o = np.asarray(outlines[e], float)
                o = o - o.mean(axis=0)
                o = o / (2.2 * np.max(np.linalg.norm(o, axis=1)))
                ax.fill(i + o[:, 0], k + o[:, 1], color="0.25", lw=0)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, target)


def plot_success_rate(target, axes, rate, *, realisations: int | None = None):
    """Success rate of the cloning GA per (R, C, A) point: one map per C (A rows, R columns).

    ``realisations``: realisations per point, named in the colour bar's label.
    """
    Rs, Cs, As = axes
    fig = figure((4.2 * len(Cs), 3.6))
    label = ("success rate (–)" if realisations is None else
             f"success rate over {realisations} realisation{'s' if realisations != 1 else ''} (–)")
    for j in range(len(Cs)):
        ax = fig.add_subplot(1, len(Cs), j + 1)
        plot_map(ax, np.asarray(rate)[:, j, :].T, x=Rs, y=As, label=label, xlabel=AXIS_LABELS["R"],
                 ylabel=AXIS_LABELS["A"] if j == 0 else "", annotate=True, title=f"convexity C = {Cs[j]:.2f}",
                 vmin=0.0, vmax=1.0, fmt=".2g")
    fig.tight_layout()
    return _save(fig, target)


def _finite_extent(vals):
    """Index ranges (rows, cols) holding finite values of a [nR, nA] slice, or None."""
    fin = np.isfinite(vals)
    if not fin.any():
        return None
    ii, kk = np.nonzero(fin)
    return (ii.min(), ii.max()), (kk.min(), kk.max())


def plot_phi_z_maps(target, axes, phi, z, *, crop: bool = True):
    """Fig 5.5a layout: φ (top row) and Z (bottom row) over (R, A), one column per convexity.

    Columns: the convexities that hold packed points (all of them when none does); one
    colour range per row, shared by its panels, so the columns compare. ``crop``: each
    panel shows the (R, A) range of the packed points only. A packed point is one with a
    finite φ or Z (a point packed without a measurable φ keeps its Z, its φ cell blank).
    """
    Rs, Cs, As = (np.asarray(a, float) for a in axes)
    phi, z = np.asarray(phi, float), np.asarray(z, float)
    packed = np.where(np.isfinite(phi) | np.isfinite(z), 0.0, np.nan)
    cols = [j for j in range(len(Cs)) if np.isfinite(packed[:, j, :]).any()] or list(range(len(Cs)))
    fig = figure((4.4 * len(cols) + 0.6, 7.0))
    step = (np.min(np.diff(Rs)) if len(Rs) > 1 else 0.1, np.min(np.diff(As)) if len(As) > 1 else 0.1)
    for row, (vals, label) in enumerate(((phi, "packing fraction φ (–)"), (z, "coordination number Z (–)"))):
        fin = vals[np.isfinite(vals)]
        lo, hi = (float(fin.min()), float(fin.max())) if fin.size else (None, None)
        for c, j in enumerate(cols):
            ax = fig.add_subplot(2, len(cols), row * len(cols) + c + 1)
            plot_map(ax, vals[:, j, :].T, x=Rs, y=As, label=label, xlabel=AXIS_LABELS["R"],
                     ylabel=AXIS_LABELS["A"] if c == 0 else "", annotate=True,
                     title=f"convexity C = {Cs[j]:.2f}", vmin=lo, vmax=hi)
            ext = _finite_extent(packed[:, j, :]) if crop else None
            if ext is not None:
                (i0, i1), (k0, k1) = ext
                ax.set_xlim(Rs[i0] - step[0] / 2, Rs[i1] + step[0] / 2)
                ax.set_ylim(As[k0] - step[1] / 2, As[k1] + step[1] / 2)
    fig.tight_layout()
    return _save(fig, target)


def _floats(values) -> np.ndarray:
    """Floats, None (a NaN read back from results.json) as NaN."""
    return np.array([np.nan if v is None else v for v in values], float)


def plot_phi_z_vs_aspect_ratio(target, table, *, reference_phi: float | None = 0.88,
                               reference_label: str = "thesis: ≈ 0.88 for A ≥ 0.5", n_grains: int | None = None):
    """φ and Z of frictionless ellipses against aspect ratio A (fig 5.8), mean ± sample std over seeds.

    ``table``: rows with A, phi_mean, phi_std, Z_mean, Z_std (None reads NaN) and optionally n_seeds and
    all_at_rest (the ``ellipse_validation`` job's); the legend names the number of seeds when
    the rows give it, and rows with ``all_at_rest`` false are named in red under the title
    (their measures are of moving grains). A panel whose values are all NaN says so.
    """
    A = np.array([t["A"] for t in table], float)
    fig = figure((7.2, 3.4))
    pad = 0.05 * max(float(np.ptp(A)) if len(A) else 0.0, 0.2)
    n_seeds = max((t.get("n_seeds", 0) for t in table), default=0)
    spread = ("one seed" if n_seeds == 1 else f"mean ± sample std over {n_seeds} seeds" if n_seeds > 1
              else "mean ± sample std over seeds")
    for k, (name, label) in enumerate((("phi", "packing fraction φ (–)"), ("Z", "coordination number Z (–)"))):
        ax = fig.add_subplot(1, 2, k + 1)
        mean, std = (_floats(t.get(f"{name}_{q}") for t in table) for q in ("mean", "std"))
        ax.errorbar(A, mean, yerr=std, marker="o", capsize=3, label=f"granjax ({spread})")
        if name == "phi" and reference_phi is not None:
            ax.axhline(reference_phi, color="grey", ls="--", lw=1, label=reference_label)
        if len(A):  # the A range even where every value is NaN (nothing sets the limits then)
            ax.set_xlim(A.max() + pad, A.min() - pad)  # A decreasing to the right, as fig 5.8
        if not np.isfinite(mean).any():
            ax.text(0.5, 0.25, f"no finite {label.split(' (')[0]}", transform=ax.transAxes, ha="center",
                    va="center", color="0.4")
        ax.set_xlabel("aspect ratio A = b/a (–)")
        ax.set_ylabel(label)
        if k == 0:  # one legend under both panels: the Z panel's markers mean the same
            handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize="small", frameon=False)
    title = "frictionless ellipses (§5.5, fig 5.8)" + (f", {n_grains} grains per packing" if n_grains else "")
    moving = [t["A"] for t in table if t.get("all_at_rest") is False]
    fig.suptitle(title, fontsize="medium")
    if moving:
        fig.text(0.5, 0.925, "NOT AT REST at A = " + ", ".join(f"{a:g}" for a in moving)
                 + ": measured on moving grains", ha="center", va="top", color="tab:red", fontsize="small")
    fig.tight_layout(rect=(0, 0.07, 1, 0.93 if moving else 1))
    return _save(fig, target)


def plot_latent_grid(target, images, values, *, axes=(2, 3), title: str = ""):
    """A fig-5.1c picture: decoded grains [n, n, H, W] on the grid of latent axes ``axes``.

    ``values``: [n] the latent coordinate of each row / column (PCA-rotated z_L, in units
    of the training set's spread). Axis i is labelled z_L,i+1 (1-based, as eq 5.6).
    """
    images = np.asarray(images)
    n = images.shape[0]
    fig = figure((0.9 * n + 1.2, 0.9 * n + 1.2))
    for i in range(n):
        for j in range(n):
            ax = fig.add_subplot(n, n, (n - 1 - j) * n + i + 1)  # axes[0] → right, axes[1] → up
            ax.imshow(images[i, j] > 0.5, cmap="gray_r", interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_xlabel(f"{values[i]:.1f}", fontsize=7)
            if i == 0:
                ax.set_ylabel(f"{values[j]:.1f}", fontsize=7)
    fig.supxlabel(rf"latent coordinate $z_{{L,{axes[0] + 1}}}$ (PCA axis, in training-set std)", fontsize="medium")
    fig.supylabel(rf"latent coordinate $z_{{L,{axes[1] + 1}}}$ (PCA axis, in training-set std)", fontsize="medium")
    if title:
        fig.suptitle(title)
    fig.subplots_adjust(wspace=0.08, hspace=0.08)
    return _save(fig, target)


def plot_reconstructions(target, originals, recons, *, iou: Sequence[float] | None = None):
    """Held-out grain images (top row) and their reconstructions decode(μ) (bottom row).

    ``iou``: the IoU of each reconstruction, written under it.
    """
    k = len(originals)
    fig = figure((1.2 * k + 0.6, 2.8))
    for i in range(k):
        for r, (img, name) in enumerate(((originals[i], "input"), (recons[i], "decode(μ)"))):
            ax = fig.add_subplot(2, k, r * k + i + 1)
            ax.imshow(img, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_ylabel(name, fontsize=8)
            if r == 1 and iou is not None:
                ax.set_xlabel(f"IoU {float(iou[i]):.2f}", fontsize=7)
    fig.suptitle("held-out grains (64 × 64 px) and their reconstructions", fontsize="medium")
    fig.tight_layout(h_pad=0.8)
    return _save(fig, target)


def plot_quality_vs_d(target, rows):
    """Held-out IoU and (R, C, A) error against latent size d (``vae_latent_dim`` rows).

    A None error (no reconstruction of that size had a measurable outline) is left out; a
    panel with nothing to draw says so. Both panels span the same d range.
    """
    d = [r["d"] for r in rows]
    fig = figure((7.4, 3.2))
    ax = fig.add_subplot(1, 2, 1)
    ax.plot(d, _floats(r["iou_mean"] for r in rows), "o-", label="mean")
    ax.plot(d, _floats(r["iou_p10"] for r in rows), "s--", label="10th percentile")
    ax.set_ylabel("held-out IoU (–)")
    ax2 = fig.add_subplot(1, 2, 2)
    drawn = False
    for n in "RCA":
        if f"rca_abs_error_{n}" in rows[0]:
            err = _floats(r.get(f"rca_abs_error_{n}") for r in rows)
            ax2.plot(d, err, "o-", label=AXIS_LABELS[n].split(" (")[0])
            drawn |= bool(np.isfinite(err).any())
    if not drawn:
        ax2.text(0.5, 0.5, "no (R, C, A) error measured:\nno reconstruction had an outline", ha="center",
                 va="center", transform=ax2.transAxes, color="0.4", fontsize="small")
    ax2.set_ylabel("mean |error| of the descriptor (–)")
    lo, hi = min(d) / 2 ** 0.25, max(d) * 2 ** 0.25
    for a in (ax, ax2):
        a.set_xscale("log", base=2)
        a.set_xlim(lo, hi)
        a.set_xticks(d, [str(v) for v in d])
        a.minorticks_off()
        a.set_xlabel("latent size d")
        if a.get_legend_handles_labels()[0] and (a is ax or drawn):
            a.legend(fontsize="small", loc="best")
    fig.tight_layout()
    return _save(fig, target)
