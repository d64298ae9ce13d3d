"""Dataset: random outlines, the fast G5 renderer against the exact one, splits."""

import numpy as np
import pytest

from granjax.latent.data import GrainImages, images_from_outlines, random_outlines, random_targets, split


def test_fast_renderer_matches_exact_coverage():
    outl = random_outlines(4, seed=11)
    fast = images_from_outlines(outl, supersample=4)
    exact = images_from_outlines(outl, exact=True)
    # 4×4 sub-samples: along a straight edge each of the 4 sub-sample rows of a pixel miscounts at
    # most one of its 4 samples, so |error| ≤ 4 × 1/16 = 1/4 per pixel (curvature adds little)
    assert np.max(np.abs(fast - exact)) <= 0.25
    # the edge-pixel errors mostly cancel: the total area differs by less than a mean boundary
    # offset of 0.03 px (1/8 of the per-pixel bound) times the perimeter in pixels
    perim_px = [np.sum(np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1)) for p in outl]
    scale = 62 / np.array([2 * np.abs(p - p.mean(0)).max() for p in outl])  # rough px per length unit
    assert np.all(np.abs(fast.sum((1, 2)) - exact.sum((1, 2))) <= 0.03 * np.array(perim_px) * scale)
    # G5: the grain's largest centroid-relative extent spans 31 px from the centre along one axis
    for im in exact:
        cols = np.nonzero(im.max(0) > 0)[0]
        rows = np.nonzero(im.max(1) > 0)[0]
        assert max(31 - cols[0], cols[-1] - 32, 31 - rows[0], rows[-1] - 32) == 30  # last pixel touched: 1 px pad


def test_random_outlines_are_star_shaped_and_varied():
    o = random_outlines(200, seed=3)
    assert o.shape == (200, 256, 2)
    r = np.linalg.norm(o, axis=2)
    theta = np.unwrap(np.arctan2(o[..., 1], o[..., 0]), axis=1)
    assert np.all(np.diff(theta, axis=1) > 0)  # angle increases monotonically: star-shaped, CCW
    width = o[..., 1].max(1) - o[..., 1].min(1)
    assert width.min() < 0.7 * width.max()  # elongated and round grains both occur
    assert r.min() > 0.2 * 0.25  # min radius 0.2 before the y-stretch by ≥ 0.25
    with pytest.raises(ValueError, match="aspect_range"):
        random_outlines(2, seed=0, aspect_range=(0.5, 0.2))


def test_split_is_a_disjoint_cover_and_targets_are_in_the_box():
    tr, te = split(50, 0.2, seed=1)
    assert len(te) == 10 and len(np.intersect1d(tr, te)) == 0
    np.testing.assert_array_equal(np.sort(np.concatenate([tr, te])), np.arange(50))
    t = random_targets(100, seed=0)
    assert t.shape == (100, 3) and np.all(t[:, 1] >= 0.7) and np.all((t >= 0.2) & (t <= 1.0))
    with pytest.raises(ValueError, match="holdout"):
        split(10, 1.5, seed=0)


def test_grain_images_save_load_round_trip(tmp_path):
    imgs = np.random.default_rng(0).random((3, 64, 64)).astype(np.float32)
    g = GrainImages(imgs, np.zeros((3, 5, 2)), np.array(["ga", "fourier", "ga"]), np.full((3, 3), 0.5))
    g2 = GrainImages.load(g.save(tmp_path / "g.npz"))
    assert np.array_equal(g2.images, imgs) and list(g2.source) == ["ga", "fourier", "ga"]


def test_dataset_from_a_saved_library_and_from_new_ga_clones(tmp_path):
    from granjax.cloning import ShapeLibrary, clone_library
    from granjax.latent.data import build_dataset

    # A saved library (e.g. an rca_sweep run's library.npz): only its
    # successful clones become images, with the GA's achieved (R, C, A).
    lib = clone_library([(0.6, 0.95, 0.6), (1.0, 0.7, 1.0), (0.5, 0.9, 0.5)], key=2,
                        ga_params=dict(max_generations=40))
    assert lib.success.tolist() == [True, False, True]
    path = lib.save(tmp_path / "lib.npz")
    ds = build_dataset(n_fourier=0, n_ga=0, seed=0, cache_dir=tmp_path / "c", library=path)
    assert len(ds) == 2 and set(ds.source) == {"ga"}
    np.testing.assert_array_equal(ds.rca, lib.achieved[lib.success])
    # Each image is that of its clone's outline (the renderer is checked
    # against exact coverage above), in library order.
    np.testing.assert_array_equal(ds.images, images_from_outlines(lib.outlines[lib.success]))
    assert len(build_dataset(n_fourier=0, n_ga=0, seed=0, cache_dir=tmp_path / "c", library=path,
                             max_library=1)) == 1
    bad = lib.select(~lib.success).save(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="no successful clone"):
        build_dataset(n_fourier=0, n_ga=0, seed=0, cache_dir=tmp_path / "c", library=bad)
    with pytest.raises(ValueError, match="source"):
        build_dataset(n_fourier=0, n_ga=0, seed=0, cache_dir=tmp_path / "c")
    # New GA clones (n_ga): the library is cached and resumable; the data set
    # holds the successful ones.
    kw = dict(n_fourier=2, n_ga=3, seed=0, cache_dir=tmp_path / "c2", ga_params={"max_generations": 30})
    ds2 = build_dataset(**kw)
    cached = ShapeLibrary.load(next((tmp_path / "c2").glob("ga_library_*.npz")))
    assert len(cached) == 3 and cached.success.any()
    assert len(ds2) == 2 + int(cached.success.sum())
    assert (ds2.source == "ga").sum() == cached.success.sum()
    assert len(build_dataset(**kw)) == len(ds2)  # a rerun reads the cache
