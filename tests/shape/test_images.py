"""Grain ↔ image (capabilities G5) and labelled scans → templates (capabilities G3)."""

import numpy as np
import pytest

from granjax.shape import (aspect_ratio, convexity, ellipse, ellipse_outline, from_image,
                           from_labels, outline_of, polygon_moments, rounded_polygon,
                           three_disk_clump, to_image)
from granjax.shape.mesh import quaternion_to_rotation


def _rot(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def test_image_convention_extent_centroid_axis_and_exact_coverage():
    outline = ellipse_outline(2.0, 1.0, 300) @ _rot(0.8).T + [7.0, -3.0]
    img, px = to_image(outline, return_pixel_size=True)
    assert img.shape == (64, 64) and img.dtype == np.float32
    assert img.min() >= 0 and img.max() == 1
    cols = np.flatnonzero(img.sum(axis=0) > 0)
    rows = np.flatnonzero(img.sum(axis=1) > 0)
    # major axis horizontal, spanning the 62 central columns (1 empty column each side)
    assert (cols[0], cols[-1]) == (1, 62)
    assert rows.size < cols.size / 1.8  # 2:1 grain lying flat
    # exact coverage: Σ pixel × px² = area of the polygon (float32 pixels: 1e-6 relative)
    area = polygon_moments(outline)[0]
    assert img.sum(dtype=np.float64) * px**2 == pytest.approx(area, rel=1e-6)
    # image moments: centroid at the centre, no cross moment (principal axes on the pixel axes)
    j, i = np.meshgrid(np.arange(64) + 0.5 - 32, 32 - np.arange(64) - 0.5)
    m = img.astype(np.float64)
    cx, cy = (m * j).sum() / m.sum(), (m * i).sum() / m.sum()
    assert abs(cx) < 1e-3 and abs(cy) < 1e-3  # symmetric shape: pixel-centre moments ≈ exact
    assert abs((m * j * i).sum()) < 1e-3 * (m * j * j).sum()
    binary = to_image(outline, antialias=False)
    assert set(np.unique(binary)) == {0.0, 1.0}


@pytest.mark.parametrize("make", [lambda: ellipse(2.0, 1.0), lambda: rounded_polygon(4, 1.0, 0.3),
                                  lambda: three_disk_clump(1.0)])
def test_round_trip_template_image_template_keeps_area(make):
    t = make()
    img, px = to_image(t, return_pixel_size=True)
    g = from_image(img, pixel_size=px)
    perimeter = float(t.node_weight.sum())
    # the 0.5 contour of an exactly antialiased image lies well within a pixel of the edge:
    # measured |ΔA| ≤ 0.021 P·px (ellipses of aspect 1–3, rounded square, clump); bound 0.05
    assert abs(float(g.volume[0]) - float(t.volume[0])) < 0.05 * perimeter * px
    # the body frames agree: same principal-axis orientation (major axis on x)
    assert float(g.radius[0]) == pytest.approx(float(t.radius[0]), abs=px)
    # shape descriptors survive (measured |ΔC| ≤ 1.1e-3, |ΔA| ≤ 5.6e-4 at 62 px; bounds ×2).
    # Roundness does not (0.50 → 0.26 for the ellipse): the pixel-scale wiggles of the contour
    # create false corners at the descriptor's default smoothing — see the report.
    a_t, a_g = outline_of(t), outline_of(g)
    assert abs(float(convexity(a_g)) - float(convexity(a_t))) < 2.2e-3
    assert abs(float(aspect_ratio(a_g)) - float(aspect_ratio(a_t))) < 1.2e-3


def test_from_image_bad_input():
    with pytest.raises(ValueError, match="no foreground"):
        from_image(np.zeros((32, 32)))
    two = np.zeros((32, 32))
    two[4:10, 4:10] = 1
    two[20:28, 20:28] = 1
    with pytest.raises(ValueError, match="2 separate components"):
        from_image(two)
    ring = np.zeros((32, 32))
    ring[5:25, 5:25] = 1
    ring[12:18, 12:18] = 0
    with pytest.raises(ValueError, match="hole"):
        from_image(ring)
    g = from_image(two, keep_largest=True)  # keeps the 8 × 8 square
    assert float(g.volume[0]) == pytest.approx(64 - 0.5, rel=1e-12)  # contour cuts 4 corners by 1/8


def test_from_image_refuses_values_outside_0_1_and_tiny_grains():
    # issue 33 item 8: a 0–255 image was read at threshold 0.5 of 255 (9 % more area)
    img = to_image(ellipse_outline(2.0, 1.0, 256), 64)
    ref = float(from_image(img).volume[0])
    with pytest.raises(ValueError, match=r"\[0, 1\].*got range \[0, 255\].*divide it by 255"):
        from_image(np.round(255 * img))
    assert float(from_image(np.round(255 * img) / 255).volume[0]) == pytest.approx(ref, rel=0.01)
    with pytest.raises(ValueError, match=r"\[0, 1\].*got range \[-0\.5"):
        from_image(img - 0.5)
    with pytest.raises(ValueError, match="threshold"):
        from_image(img, threshold=1.0)
    one = np.zeros((16, 16))
    one[8, 8] = 1.0  # a 1-pixel grain
    with pytest.raises(ValueError, match="1 pixel\\(s\\) above the threshold, fewer than min_pixels=9"):
        from_image(one)
    block = np.zeros((16, 16))
    block[6:9, 6:9] = 1.0  # 3 × 3: the smallest accepted by default
    assert float(from_image(block).volume[0]) == pytest.approx(9 - 0.5, rel=1e-12)


def _draw_2d():
    I, J = np.mgrid[:160, :140].astype(float)
    lab = np.zeros((160, 140), dtype=np.int32)
    lab[(I - 30) ** 2 + (J - 30) ** 2 < 18**2] = 1  # disk r = 18 centred on a pixel
    u, v = (I - 100.5), (J - 40.5)  # ellipse centred between pixels, axes 24 × 10, rotated 30°
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    lab[((c * u + s * v) / 24) ** 2 + ((-s * u + c * v) / 10) ** 2 < 1] = 2
    lab[20:50, 80:130] = 7  # rectangle 30 × 50
    return lab


def test_labels_2d_areas_centroids_orientations():
    px = 0.25
    res = from_labels(_draw_2d(), pixel_size=px)
    assert list(res.ids) == [1, 2, 7]
    exact = {1: (np.pi * 18**2, 2 * np.pi * 18, [30, 30]),
             2: (np.pi * 240, 2 * np.pi * np.sqrt((24**2 + 10**2) / 2), [100.5, 40.5]),
             7: (30 * 50, 160, [34.5, 104.5])}
    for k, gid in enumerate(res.ids):
        area, perim, cen = exact[gid]
        # the contour lies within px/2 of the true edge (each vertex is halfway between an
        # inside and an outside pixel centre), so |ΔA| ≤ P·px/2 (in pixel units: P/2)
        assert abs(float(res.templates[k].volume[0]) / px**2 - area) < perim / 2
        # symmetric shapes drawn about a pixel (or half-pixel) centre: centroid exact
        np.testing.assert_allclose(res.position[k] / px, cen, atol=1e-9)
    assert res.orientation[2] == pytest.approx(np.pi / 2, abs=1e-12)  # rectangle long along axis 1
    # ellipse major axis at 30° from axis 0; digitisation error ~ 1 px / semi-axis
    assert np.cos(2 * (res.orientation[1] - np.pi / 6)) > np.cos(2 * 1 / 24)
    assert res.orientation[0] == 0.0  # digitised disk: square-symmetric, isotropic moments


def test_labels_3d_volumes_centroids_orientation():
    I, J, K = np.mgrid[:36, :40, :30].astype(float)
    lab = np.zeros((36, 40, 30), dtype=np.int16)
    lab[(I - 11) ** 2 + (J - 12) ** 2 + (K - 13) ** 2 < 8**2] = 3
    lab[22:32, 14:36, 8:22] = 5  # box 10 × 22 × 14 voxels
    px = 0.1
    res = from_labels(lab, pixel_size=px)
    assert list(res.ids) == [3, 5]
    ball, box = res.templates
    # surface within px/2 of the true one: |ΔV| ≤ S·px/2
    assert abs(float(ball.volume[0]) - 4 / 3 * np.pi * (8 * px) ** 3) < 4 * np.pi * (8 * px) ** 2 * px / 2
    s_box = 2 * (10 * 22 + 10 * 14 + 22 * 14) * px**2
    assert abs(float(box.volume[0]) - 10 * 22 * 14 * px**3) < s_box * px / 2
    np.testing.assert_allclose(res.position[0] / px, [11, 12, 13], atol=1e-9)  # symmetric
    np.testing.assert_allclose(res.position[1] / px, [26.5, 24.5, 14.5], atol=1e-9)
    R = quaternion_to_rotation(res.orientation[1])
    # body x = longest scan axis (1), body y = axis 2 (14), body z = axis 0 (10)
    np.testing.assert_allclose(np.abs(R), np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]]), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_labels_bad_input():
    with pytest.raises(ValueError, match="no grains"):
        from_labels(np.zeros((10, 10), dtype=int))
    lab = np.zeros((20, 20), dtype=int)
    lab[2:8, 2:8] = 1
    with pytest.raises(ValueError, match="label 4 is empty"):
        from_labels(lab, ids=[1, 4])
    lab[15, 15:17] = 2
    with pytest.raises(ValueError, match="label 2 has 2 pixels"):
        from_labels(lab)
    lab[15, 15:17] = 0
    lab[12:15, 12:15] = 1  # second piece of label 1
    with pytest.raises(ValueError, match="label 1 has 2 separate components"):
        from_labels(lab)
    with pytest.raises(ValueError, match="integers"):
        from_labels(lab.astype(float))
