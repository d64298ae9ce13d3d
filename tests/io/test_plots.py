"""Plots draw what they are given and what a reader needs (capabilities X4): colours at grain
pixels, widths ∝ force with a force scale, map values, φ and Z in titles, units on axes, a
labelled RVE, canvases that fit the box."""

import re
import subprocess
import sys

import numpy as np
import pytest
from matplotlib.image import imread

from granjax.viz import (plot_force_chains, plot_latent_grid, plot_map, plot_packing, plot_packing_3d,
                         plot_phi_z_maps, plot_phi_z_vs_aspect_ratio, plot_quality_vs_d, plot_rca_grid,
                         plot_reconstructions, plot_rve_study, plot_success_rate, plot_templates)


def squares(centres, half=0.4):
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * half
    return np.asarray(centres, float)[:, None, :] + corners[None]


def canvas(ax):
    """RGB pixels of the axes' figure as drawn (rows from the top)."""
    fig = ax.figure
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3] / 255.0


def pixel(ax, img, xy):
    """RGB of the drawn canvas at data point xy."""
    x, y = ax.transData.transform(xy)
    h = img.shape[0]
    return img[int(round(h - y)), int(round(x)), :3]


def blank_fraction(png, pad=12):
    """Fraction of a saved picture (less its ``pad``-pixel border) outside the bounding box of
    its non-white pixels: the blank bands a canvas too large for its content leaves."""
    ink = (png[pad:-pad, pad:-pad, :3] < 0.98).any(-1)
    rows, cols = np.nonzero(ink.any(1))[0], np.nonzero(ink.any(0))[0]
    used = (rows.max() - rows.min() + 1) * (cols.max() - cols.min() + 1)
    return 1.0 - used / ink.size


def data_fraction(ax, png, dpi=150):
    """Fraction of a picture saved at ``dpi`` taken by the axes' data area (the box)."""
    e = ax.get_window_extent()
    return (e.width * e.height / ax.figure.dpi ** 2) / (png.shape[0] * png.shape[1] / dpi ** 2)


def test_packing_colours_each_grain_by_template(tmp_path):
    centres = np.array([[0, 0], [1, 0], [2, 0], [0, 1]], float)
    colors = [(1.0, 0.0, 0.0), (0.0, 0.0, 1.0)]
    path = tmp_path / "packing.png"
    ax = plot_packing(path, squares(centres), color_index=[0, 1, 0, 1], colors=colors,
                      box=[[-0.5, -0.5], [2.5, 1.5]])
    img = canvas(ax)
    for c, col in zip(centres, [0, 1, 0, 1]):
        np.testing.assert_allclose(pixel(ax, img, c), colors[col], atol=0.02)  # 8-bit quantisation
    np.testing.assert_allclose(pixel(ax, img, [1.0, 1.0]), [1, 1, 1], atol=0.02)  # empty cell: white
    assert len(ax.collections[0].get_paths()) == 4
    assert imread(path).shape[0] > 100


@pytest.mark.parametrize("width, height", [(10.0, 60.0), (60.0, 10.0), (60.0, 30.0), (108.0, 66.0)])
def test_a_tall_or_wide_box_fills_the_canvas(tmp_path, width, height):
    # The old fixed 6 × 6 in canvas gave the box 6–37 % of the picture (the quick start's
    # 60 m × 30 m box with its legend: 17 %, "⅔ of the canvas blank"); the canvas now takes
    # the box's aspect and is cropped to what is drawn: the box takes > 40 % of it (measured
    # 45–78 %; > 30 % beside a force scale as wide as the box), no blank band around it.
    xs = np.stack(np.meshgrid(np.arange(0.5, width, 1.0), np.arange(0.5, height / 2, 1.0)), -1).reshape(-1, 2)
    box = [[0, 0], [width, height]]
    for labels in (None, ["a"]):
        path = tmp_path / f"p{labels is None}.png"
        ax = plot_packing(path, squares(xs), box=box, labels=labels, phi=0.8, z=4.0)
        png = imread(path)
        assert data_fraction(ax, png) > 0.4
        assert blank_fraction(png) < 0.03
    path = tmp_path / "fc.png"
    ax = plot_force_chains(path, xs, np.array([[0, 1], [1, 2]]), np.array([1.0, 2.0]), box=box)
    assert data_fraction(ax, imread(path)) > 0.3 and blank_fraction(imread(path)) < 0.03


def test_titles_carry_phi_z_and_a_not_at_rest_warning():
    out = squares([[0, 0]])
    ax = plot_packing(None, out, title="seed 3", phi=0.8364, z=3.7612)
    assert ax.get_title().splitlines() == ["seed 3", "φ = 0.836, Z = 3.76"]
    ax = plot_force_chains(None, np.zeros((2, 2)) + [[0, 0], [1, 0]], [[0, 1]], [1.0], phi=float("nan"), z=4.0,
                           at_rest=False)
    t = ax.get_title()
    assert "φ = n/a" in t and "Z = 4.00" in t and "NOT AT REST" in t
    assert ax.title.get_color() == "tab:red"
    assert plot_packing(None, out).get_title() == ""  # nothing given, nothing invented


def test_every_axis_has_a_unit():
    out = squares([[0, 0], [1, 0]])
    for ax in (plot_packing(None, out), plot_force_chains(None, [[0, 0], [1, 0]], [[0, 1]], [1.0])):
        assert ax.get_xlabel() == "x (m)" and ax.get_ylabel() == "y (m)"
    study = type("S", (), {"diameters": np.arange(1.0, 6.0), "deviation": np.linspace(0.3, 0.01, 5)})
    ax = plot_rve_study(None, [study])
    assert "(m)" in ax.get_xlabel() and "contacts per grain" in ax.get_ylabel()
    ax = plot_packing_3d(None, np.random.default_rng(0).normal(size=(2, 20, 3)))
    assert [ax.get_xlabel(), ax.get_ylabel(), ax.get_zlabel()[:5]] == ["x (m)", "y (m)", "z (m)"]
    axes = (np.array([0.2, 0.4]), np.array([0.9]), np.array([0.4, 0.7]))
    fig = plot_phi_z_maps(None, axes, np.full((2, 1, 2), 0.8), np.full((2, 1, 2), 4.0))
    labels = [a.get_xlabel() for a in fig.axes if a.get_xlabel()] + [a.get_ylabel() for a in fig.axes
                                                                     if a.get_ylabel()]
    assert labels and all(re.search(r"\((m|–)\)$", lab) for lab in labels), labels


def test_rve_circle_is_drawn_over_the_grains_and_labelled():
    from matplotlib.patches import Circle

    ax = plot_packing(None, squares([[0, 0], [1, 0], [0, 1]]), labels=["square"], rve=((0.5, 0.5), 2.0))
    (circle,) = [p for p in ax.patches if isinstance(p, Circle)]
    assert circle.radius == pytest.approx(1.0) and circle.get_zorder() > ax.collections[0].get_zorder()
    assert circle.get_edgecolor()[:3] == (0.0, 0.0, 0.0) and circle.get_path_effects()  # dark on a white halo
    assert [t.get_text() for t in ax.texts] == ["RVE, D = 2 m"]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["square", "RVE, D = 2 m"]


def test_force_chains_have_a_force_scale():
    c = np.array([[0, 0], [1, 0], [2, 0]], float)
    f = np.array([509e3, 120e3])
    ax = plot_force_chains(None, c, [[0, 1], [1, 2]], f, max_width=3.0)
    leg = ax.get_legend()
    assert "509 kN" in leg.get_title().get_text()
    values = {"500 kN": 500e3, "200 kN": 200e3, "100 kN": 100e3}
    assert [t.get_text() for t in leg.get_texts()] == list(values)
    for line, v in zip(leg.get_lines(), values.values()):  # each sample drawn at the width of its force
        assert line.get_linewidth() == pytest.approx(3.0 * v / f.max())
    assert plot_force_chains(None, c, [[0, 1]], [1.0], scale=False).get_legend() is None


def test_rve_study_title_renders_subscripts_and_marks_the_rve():
    study = type("S", (), {"diameters": np.arange(1.0, 6.0), "deviation": np.linspace(0.3, 0.01, 5)})
    ax = plot_rve_study(None, [study, study], title="RVE size study (§5.5): |Z̄_i − Z| vs D",
                        labels=["seed 0", "seed 1"], rve_diameter=3.0)
    assert "_i" not in re.sub(r"\$[^$]*\$", "", ax.get_title())  # subscripts only inside mathtext
    assert r"$\bar{Z}_i$" in ax.get_title()
    assert "_i" not in re.sub(r"\$[^$]*\$", "", plot_rve_study(None, [study]).get_title())
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert texts == ["seed 0", "seed 1", "RVE used, D = 3 m"]
    assert ax.lines[-1].get_xdata()[0] == 3.0


def test_3d_packing_view(tmp_path):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from granjax.shape import icosphere

    verts, _ = icosphere(2)
    nodes = np.stack([np.asarray(verts) + [0, 0, 1], 0.8 * np.asarray(verts) + [2.2, 0, 1]])
    path = tmp_path / "p3d.png"
    ax = plot_packing_3d(path, nodes, color_index=[0, 1], labels=["sphere", "small sphere"],
                         box=[[-1, -1, 0], [3.5, 1.5, 3]], rve=((1, 0, 1), 2.0), phi=0.6, z=5.0, title="3D")
    assert ax.name == "3d"
    (hulls,) = [c for c in ax.collections if isinstance(c, Poly3DCollection)]
    assert len(hulls.get_paths()) == 2 * 320  # the 320 faces of each icosphere's hull
    assert ax.get_title().splitlines() == ["3D", "φ = 0.600, Z = 5.00"]
    assert [t.get_text() for t in ax.get_legend().get_texts()][:2] == ["sphere", "small sphere"]
    assert "RVE sphere, D = 2 m" in ax.get_legend().get_texts()[2].get_text()
    assert blank_fraction(imread(path)) < 0.06  # a 3D axes keeps some margin round its cube
    with pytest.raises(ValueError, match="nodes"):
        plot_packing_3d(None, np.zeros((2, 5, 2)))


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
    # values readable on every cell: white on the darkest, black on the lightest (viridis)
    colour = {t.get_text(): t.get_color() for t in ax.texts}
    assert colour["0.8"] == "white" and colour["0.9"] == "black"


def test_study_figures(tmp_path):
    Rs, Cs, As = np.array([0.2, 0.4, 0.6]), np.array([0.8, 0.9]), np.array([0.4, 0.7])
    phi = np.full((3, 2, 2), np.nan)
    phi[1:, 1, :] = [[0.80, 0.82], [0.78, 0.84]]
    fig = plot_phi_z_maps(tmp_path / "maps.png", (Rs, Cs, As), phi, phi * 5)
    assert len([a for a in fig.axes if a.get_title()]) == 2  # the packed convexity only, φ and Z
    assert fig.axes[0].get_xlim() == pytest.approx((0.3, 0.7))  # cropped to the packed R
    assert "packing fraction φ" in fig.axes[1].get_ylabel()  # the colour bar
    ex = np.full((3, 2, 2), -1)
    ex[0, 0, 0] = 0
    outl = np.stack([np.cos(np.linspace(0, 6.2, 30)), np.sin(np.linspace(0, 6.2, 30))], 1)[None]
    fig = plot_rca_grid(tmp_path / "grid.png", (Rs, Cs, As), outl, ex, title="t")
    assert fig.axes[0].get_title() == "convexity C = 0.80" and len(fig.axes[0].patches) >= 6
    fig = plot_success_rate(tmp_path / "s.png", (Rs, Cs, As), np.ones((3, 2, 2)), realisations=10)
    assert "10 realisations" in fig.axes[1].get_ylabel()
    table = [{"A": a, "phi_mean": 0.9, "phi_std": 0.01, "Z_mean": 5.0, "Z_std": 0.1, "n_seeds": 2}
             for a in (1.0, 0.5)]
    fig = plot_phi_z_vs_aspect_ratio(tmp_path / "e.png", table)
    assert fig.axes[0].get_xlim()[0] > fig.axes[0].get_xlim()[1]  # A decreasing to the right, as fig 5.8
    imgs = np.zeros((3, 3, 8, 8))
    fig = plot_latent_grid(tmp_path / "l.png", imgs, np.array([-1.0, 0.0, 1.0]))
    sup = fig.get_supxlabel()
    assert r"$z_{L,3}$" in sup and "z_L," not in re.sub(r"\$[^$]*\$", "", sup)  # a subscript, not "z_L,3"
    fig = plot_reconstructions(tmp_path / "r.png", imgs[0], imgs[1], iou=[0.9, 0.8, 0.7])
    assert [fig.axes[k].get_xlabel() for k in (1, 3, 5)] == ["IoU 0.90", "IoU 0.80", "IoU 0.70"]
    rows = [{"d": d, "iou_mean": 0.8, "iou_p10": 0.7, "rca_abs_error_R": 0.1} for d in (2, 8, 20)]
    fig = plot_quality_vs_d(tmp_path / "q.png", rows)
    assert list(fig.axes[0].get_xticks()) == [2, 8, 20]
    for name in ("maps", "grid", "s", "e", "l", "r", "q"):
        assert blank_fraction(imread(tmp_path / f"{name}.png")) < 0.05, name


def test_templates_panel_per_shape(tmp_path):
    from granjax.shape import disk, stack

    axes = plot_templates(tmp_path / "t.png", stack([disk(1.0), disk(0.5, n_nodes=40)]), names=["a", "b"],
                          descriptors=[{"R": 1.0, "C": 1.0, "A": 1.0}, {"R": 0.995, "C": 1.0, "A": 1.0}])
    assert len(axes) == 2 and axes[1].get_title() == "b\narea 0.7854 m²\nR 0.99  C 1.00  A 1.00"
    assert axes[0].get_xlabel() == "x (m)" and axes[0].get_ylabel() == "y (m)"
    with pytest.raises(ValueError, match="names"):
        plot_templates(None, stack([disk(1.0)]), names=["a", "b"])


def test_3d_templates_in_labelled_3d_panels():
    from granjax.shape import sphere, stack

    (ax,) = plot_templates(None, stack([sphere(1.0, n_nodes=60)]), names=["ball"])
    assert ax.name == "3d" and ax.get_title().startswith("ball\nvolume 4.")
    assert ax.get_title().splitlines()[1].endswith("m³")
    assert [ax.get_xlabel(), ax.get_ylabel(), ax.get_zlabel()] == ["x (m)", "y (m)", "z (m)"]


def test_no_pyplot_no_backend_change():
    code = ("import matplotlib, sys, numpy as np; b = matplotlib.rcParams._get_backend_or_none(); "
            "import granjax.viz as v; v.plot_packing(None, np.zeros((1, 3, 2)) + [[0, 0], [1, 0], [0, 1]]); "
            "v.plot_packing_3d(None, np.random.default_rng(0).normal(size=(1, 9, 3))); "
            "v.plot_latent_grid(None, np.zeros((2, 2, 4, 4)), np.array([0.0, 1.0])); "
            "assert 'matplotlib.pyplot' not in sys.modules; "
            "assert matplotlib.rcParams._get_backend_or_none() == b; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "ok", out.stderr
