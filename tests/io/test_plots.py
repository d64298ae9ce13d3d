"""Plots draw what they are given (capabilities X4): colours at grain pixels, widths ∝ force, map values."""

import subprocess
import sys

import numpy as np
import pytest
from matplotlib.image import imread

from granjax.viz import plot_force_chains, plot_map, plot_packing, plot_templates


def squares(centres, half=0.4):
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * half
    return np.asarray(centres, float)[:, None, :] + corners[None]


def pixel(ax, png, xy):
    """RGB of the saved PNG at data point xy (dpi of the save = figure dpi here)."""
    x, y = ax.transData.transform(xy)
    h = png.shape[0]
    return png[int(round(h - y)), int(round(x)), :3]


def test_packing_colours_each_grain_by_template(tmp_path):
    centres = np.array([[0, 0], [1, 0], [2, 0], [0, 1]], float)
    colors = [(1.0, 0.0, 0.0), (0.0, 0.0, 1.0)]
    path = tmp_path / "packing.png"
    ax = plot_packing(path, squares(centres), color_index=[0, 1, 0, 1], colors=colors,
                      box=[[-0.5, -0.5], [2.5, 1.5]])
    ax.figure.set_dpi(150)  # the dpi used for the saved PNG, so pixel lookups line up
    png = imread(path)
    for c, col in zip(centres, [0, 1, 0, 1]):
        np.testing.assert_allclose(pixel(ax, png, c), colors[col], atol=0.02)  # 8-bit PNG quantisation
    np.testing.assert_allclose(pixel(ax, png, [1.0, 1.0]), [1, 1, 1], atol=0.02)  # empty cell: white
    assert len(ax.collections[0].get_paths()) == 4


def test_masked_points_are_not_drawn():
    out = squares([[0, 0]])
    out = np.concatenate([out, np.full((1, 2, 2), 50.0)], 1)  # padded points far away
    mask = np.array([[True] * 4 + [False] * 2])
    ax = plot_packing(None, out, mask)
    verts = ax.collections[0].get_paths()[0].vertices
    assert verts.max() < 1.0


def test_force_chain_widths_proportional_to_force():
    c = np.array([[0, 0], [1, 0], [2, 0], [1, 1]], float)
    pairs = np.array([[0, 1], [1, 2], [1, 3], [2, -1]])
    f = np.array([2.0, 4.0, 1.0, 100.0])  # the wall contact (largest) is not drawn
    ax = plot_force_chains(None, c, pairs, f, max_width=3.0)
    lines = ax.collections[-1]
    np.testing.assert_allclose(lines.get_linewidths(), [1.5, 3.0, 0.75], rtol=1e-12)
    np.testing.assert_array_equal(lines.get_segments()[1], [[1, 0], [2, 0]])
    ax = plot_force_chains(None, c, pairs, f, min_fraction=0.4)
    assert len(ax.collections[-1].get_segments()) == 2
    with pytest.raises(ValueError, match="normal_force"):
        plot_force_chains(None, c, pairs, f[:2])


def test_force_chains_across_a_periodic_boundary_are_drawn_as_branch_vectors():
    # Cell of period 10 in x: grain 1 at x = 9.5 touches grain 0 at x = 0.5 through the
    # boundary (its image nearest 0 is at 9.5 − 10 = −0.5, so shift = (−10, 0)). The
    # chain must be the 1 m branch vector at both ends of the cell, never the 9 m line.
    c = np.array([[0.5, 1.0], [9.5, 1.0], [5.0, 1.0], [6.0, 1.0]])
    pairs = np.array([[0, 1], [2, 3]])
    shift = np.array([[-10.0, 0.0], [0.0, 0.0]])
    ax = plot_force_chains(None, c, pairs, np.array([1.0, 2.0]), shift=shift)
    segs = [np.asarray(s) for s in ax.collections[-1].get_segments()]
    np.testing.assert_allclose(segs[0], [[0.5, 1.0], [-0.5, 1.0]])  # 0 → image of 1
    np.testing.assert_allclose(segs[1], [[5.0, 1.0], [6.0, 1.0]])  # inside the cell: as before
    np.testing.assert_allclose(segs[2], [[10.5, 1.0], [9.5, 1.0]])  # image of 0 → 1
    assert all(np.linalg.norm(sg[1] - sg[0]) == pytest.approx(1.0) for sg in segs)
    np.testing.assert_allclose(ax.collections[-1].get_linewidths(), [1.5, 3.0, 1.5])
    with pytest.raises(ValueError, match="shift"):
        plot_force_chains(None, c, pairs, np.array([1.0, 2.0]), shift=shift[:1])


def test_map_shows_values_and_blanks_nan(tmp_path):
    v = np.array([[0.8, 0.85, np.nan], [0.82, 0.9, 0.87]])
    ax = plot_map(tmp_path / "map.png", v, x=[0.2, 0.3, 0.4], y=[0.7, 0.8], label="φ", annotate=True)
    arr = ax.collections[0].get_array()
    assert arr.mask.reshape(v.shape)[0, 2] and not arr.mask.reshape(v.shape)[1, 2]
    np.testing.assert_array_equal(np.asarray(arr).reshape(v.shape)[1], v[1])
    assert sorted(t.get_text() for t in ax.texts) == sorted(["0.8", "0.85", "0.82", "0.9", "0.87"])
    assert (tmp_path / "map.png").stat().st_size > 1000


def test_templates_panel_per_shape(tmp_path):
    from granjax.shape import disk, stack

    axes = plot_templates(tmp_path / "t.png", stack([disk(1.0), disk(0.5, n_nodes=40)]), names=["a", "b"])
    assert len(axes) == 2 and axes[1].get_title().startswith("b\narea 0.785")
    with pytest.raises(ValueError, match="names"):
        plot_templates(None, stack([disk(1.0)]), names=["a", "b"])


def test_no_pyplot_no_backend_change():
    code = ("import matplotlib, sys, numpy as np; b = matplotlib.rcParams._get_backend_or_none(); "
            "import granjax.viz as v; v.plot_packing(None, np.zeros((1, 3, 2)) + [[0, 0], [1, 0], [0, 1]]); "
            "assert 'matplotlib.pyplot' not in sys.modules; "
            "assert matplotlib.rcParams._get_backend_or_none() == b; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "ok", out.stderr
