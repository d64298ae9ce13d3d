"""What every picture of `granjax.viz` shares: canvases, saving, colours, titles, sizes.

Object-oriented matplotlib on the Agg canvas only (no pyplot, no backend change).
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

__all__ = ["auto_figsize", "figure", "finish", "is_axes", "measure_title", "new_axes", "nice_levels",
           "palette", "save_figure", "set_title", "si_format"]

#: longest side of a picture's data area, inches (the rest of the canvas: labels, legend)
MAX_SIDE = 6.5
#: shortest side of the data area, inches (a very wide or tall box still gets readable ticks)
MIN_SIDE = 2.2


def is_axes(target) -> bool:
    return target is not None and hasattr(target, "add_collection")


def figure(figsize, **kw):
    """A new Figure on its own Agg canvas (no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, **kw)
    FigureCanvasAgg(fig)
    return fig


def new_axes(target, figsize=(6.0, 6.0), **subplot_kw):
    """(axes, path or None) for an Axes, a path or None."""
    if is_axes(target):
        return target, None
    ax = figure(figsize).add_subplot(**subplot_kw)
    return ax, (None if target is None else Path(target))


def save_figure(fig, path, *, dpi: int = 150, tight: bool = True) -> Path:
    """Save ``fig`` as PNG atomically; ``tight`` crops the canvas to what is drawn."""
    from granjax.io.results import atomic_write

    buf = io.BytesIO()
    kw = {"bbox_inches": "tight", "pad_inches": 0.08} if tight else {}
    fig.savefig(buf, format="png", dpi=dpi, **kw)
    return atomic_write(path, buf.getvalue())


def finish(ax, path, *, dpi: int = 150, tight: bool = True):
    """Save the figure of ``ax`` to ``path`` (if any); return ``ax``."""
    if path is not None:
        save_figure(ax.figure, path, dpi=dpi, tight=tight)
    return ax


def palette(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(max(n, 1))]


def _fmt(value, spec: str) -> str:
    if value is None:
        return ""
    v = float(value)
    return "n/a" if not math.isfinite(v) else format(v, spec)


def measure_title(title: str | None = None, *, phi=None, z=None, n_grains: int | None = None,
                  at_rest: bool | None = None, note: str | None = None) -> tuple[str, bool]:
    """(title text, warn): the caller's title, then "φ = …, Z = …" on a line of its own.

    ``note``: a line after the measures (e.g. the core region's φ and Z beside the RVE's).
    ``at_rest=False`` adds a last line saying the measures are of a packing not at rest
    (``warn`` True: draw it in a warning colour). A NaN φ or Z reads "n/a".
    """
    lines = [title] if title else []
    stats = []
    if phi is not None:
        stats.append(f"φ = {_fmt(phi, '.3f')}")
    if z is not None:
        stats.append(f"Z = {_fmt(z, '.2f')}")
    if n_grains is not None:
        stats.append(f"{int(n_grains)} grains")
    if stats:
        lines.append(", ".join(stats))
    if note:
        lines.append(note)
    warn = at_rest is False
    if warn:
        lines.append("NOT AT REST: measured on moving grains")
    return "\n".join(lines), warn


def set_title(ax, title=None, **kw):
    text, warn = measure_title(title, **kw)
    if text:
        ax.set_title(text, **({"color": "tab:red"} if warn else {}))


_PREFIXES = [(1e12, "T"), (1e9, "G"), (1e6, "M"), (1e3, "k"), (1.0, ""), (1e-3, "m"), (1e-6, "µ"), (1e-9, "n")]


def si_format(value: float, unit: str, digits: int = 3) -> str:
    """``si_format(2.5e5, "N") == "250 kN"``: the value with an SI prefix, ``digits`` significant."""
    v = float(value)
    if v == 0 or not math.isfinite(v):
        return f"{v:g} {unit}"
    for scale, prefix in _PREFIXES:
        if abs(v) >= scale * 0.9995:
            break
    return f"{v / scale:.{digits}g} {prefix}{unit}"


def nice_levels(vmax: float, n: int = 3) -> list[float]:
    """Up to ``n`` round values (1, 2, 5 × 10^k) at or below ``vmax``, largest first."""
    if not (vmax > 0 and math.isfinite(vmax)):
        return []
    e = math.floor(math.log10(vmax))
    cands = [m * 10.0 ** k for k in range(e - 3, e + 1) for m in (1, 2, 5)]
    cands = sorted({c for c in cands if c <= vmax * (1 + 1e-9)}, reverse=True)
    return cands[:n]


def auto_figsize(width: float, height: float, *, extra_w: float = 0.0, extra_h: float = 0.0,
                 max_side: float = MAX_SIDE, min_side: float = MIN_SIDE) -> tuple[float, float]:
    """A figure size whose data area has the aspect of a ``width`` × ``height`` region.

    The longer side of the data area is ``max_side`` inches (the shorter no less than
    ``min_side``); ``extra_w`` / ``extra_h`` inches are added for labels, titles, legends.
    """
    w, h = float(width), float(height)
    if not (w > 0 and h > 0):
        w = h = 1.0
    if h >= w:
        ah, aw = max_side, max(max_side * w / h, min_side)
    else:
        aw, ah = max_side, max(max_side * h / w, min_side)
    return (aw + 1.0 + extra_w, ah + 0.9 + extra_h)
