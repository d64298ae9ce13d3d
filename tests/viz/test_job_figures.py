"""What the jobs need of the figure functions (granjax.viz): a note line in packing titles (the
core region's measures), numbers read back from results.json (NaN as None), the seeds counted in
the φ(A) legend and unsettled rows named, φ/Z maps whose crop keeps every packed point."""

from __future__ import annotations

import numpy as np
import pytest

from granjax.viz import (plot_force_chains, plot_packing, plot_packing_3d, plot_phi_z_maps,
                         plot_phi_z_vs_aspect_ratio, plot_quality_vs_d)
from granjax.viz.common import measure_title

SQUARES = np.array([[[0, 0], [1, 0], [1, 1], [0, 1]], [[2, 0], [3, 0], [3, 1], [2, 1]]], float)


def test_the_note_follows_the_measures_and_precedes_the_warning():
    text, warn = measure_title("seed 0", phi=0.5, z=4.0, at_rest=False, note="core region: φ = 0.548")
    assert text.splitlines() == ["seed 0", "φ = 0.500, Z = 4.00", "core region: φ = 0.548",
                                 "NOT AT REST: measured on moving grains"] and warn
    assert measure_title("t", phi=0.5)[0] == "t\nφ = 0.500"  # no note: no line


def test_packing_pictures_draw_the_note():
    note = "core region (48 grains): φ = 0.548, Z = 4.60"
    ax = plot_packing(None, SQUARES, phi=0.8, z=3.0, note=note)
    assert ax.get_title().splitlines()[-1] == note
    ax = plot_force_chains(None, SQUARES.mean(1), np.array([[0, 1]]), np.array([2.0]), phi=0.8, note=note)
    assert ax.get_title().splitlines()[-1] == note
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)[None]
    ax = plot_packing_3d(None, cube, phi=0.5, z=4.0, at_rest=False, note=note)
    assert ax.get_title().splitlines()[-2:] == [note, "NOT AT REST: measured on moving grains"]


def _legend_texts(fig):
    return [t.get_text() for leg in fig.legends for t in leg.get_texts()]


def _figure_notes(fig):
    """The figure-level texts other than the suptitle."""
    return [t for t in fig.texts if t.get_text() != fig.get_suptitle()]


def test_phi_z_vs_aspect_ratio_counts_seeds_reads_none_and_names_unsettled_rows(tmp_path):
    table = [{"A": 1.0, "phi_mean": None, "phi_std": None, "Z_mean": 4.0, "Z_std": 0.1, "n_seeds": 3,
              "all_at_rest": True},
             {"A": 0.5, "phi_mean": None, "phi_std": None, "Z_mean": 4.5, "Z_std": 0.2, "n_seeds": 3,
              "all_at_rest": False}]
    fig = plot_phi_z_vs_aspect_ratio(tmp_path / "e.png", table, n_grains=12)
    assert "granjax (mean ± sample std over 3 seeds)" in _legend_texts(fig)
    phi_ax, z_ax = fig.axes
    # no finite φ: the panel says so, and still spans the A range, decreasing to the right
    assert "no finite packing fraction φ" in [t.get_text() for t in phi_ax.texts]
    lo, hi = phi_ax.get_xlim()
    assert lo > 1.0 > 0.5 > hi
    assert fig.get_suptitle() == "frictionless ellipses (§5.5, fig 5.8), 12 grains per packing"
    (warning,) = _figure_notes(fig)
    assert warning.get_text() == "NOT AT REST at A = 0.5: measured on moving grains"
    assert warning.get_color() == "tab:red"
    assert (tmp_path / "e.png").stat().st_size > 0
    one = [dict(t, n_seeds=1, all_at_rest=True, phi_mean=0.85, phi_std=0.0) for t in table]
    fig = plot_phi_z_vs_aspect_ratio(None, one)
    assert "granjax (one seed)" in _legend_texts(fig) and not _figure_notes(fig)


def test_phi_z_maps_keep_points_packed_without_a_phi():
    Rs, Cs, As = np.array([0.4, 0.7, 1.0]), np.array([0.8, 0.9]), np.array([0.5, 1.0])
    phi = np.full((3, 2, 2), np.nan)
    z = np.full((3, 2, 2), np.nan)
    z[0, 0, 0] = 2.0  # C = 0.8: packed, φ not measurable
    phi[1, 1, 0], z[1, 1, 0] = 0.8, 3.0
    z[2, 1, 1] = 3.3  # C = 0.9: a second packed point without φ
    fig = plot_phi_z_maps(None, (Rs, Cs, As), phi, z)
    titled = [a for a in fig.axes if a.get_title()]
    assert [a.get_title() for a in titled] == ["convexity C = 0.80", "convexity C = 0.90"] * 2
    phi_09, z_09 = titled[1], titled[3]
    for ax in (phi_09, z_09):  # the crop spans both packed points of C = 0.9
        assert ax.get_xlim() == pytest.approx((0.55, 1.15)) and ax.get_ylim() == pytest.approx((0.25, 1.25))
    assert sorted(t.get_text() for t in z_09.texts) == ["3", "3.3"]
    for ax in titled:  # every annotation inside its panel
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        assert all(x0 <= t.get_position()[0] <= x1 and y0 <= t.get_position()[1] <= y1 for t in ax.texts)


def test_quality_vs_d_leaves_out_unmeasured_errors():
    rows = [{"d": d, "iou_mean": 0.0, "iou_p10": 0.0, "rca_abs_error_R": None, "rca_abs_error_C": None,
             "rca_abs_error_A": None} for d in (2, 4, 8)]
    fig = plot_quality_vs_d(None, rows)
    iou, err = fig.axes
    assert err.get_legend() is None and "no (R, C, A) error measured" in err.texts[0].get_text()
    assert iou.get_xlim() == pytest.approx(err.get_xlim())
    rows[1]["rca_abs_error_R"] = 0.1
    fig = plot_quality_vs_d(None, rows)
    assert not fig.axes[1].texts and fig.axes[1].get_legend() is not None
