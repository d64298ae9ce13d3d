"""Training data for the VAE: grain images from a shape library or from random smooth outlines (§5.1; V2, G5).

The thesis trains on 10,000 GA clones spread uniformly over (R, C, A). GA
clones cost seconds each on a CPU, so a dataset here is a mix of two sources,
always recorded in ``GrainImages.source``:

* ``"ga"``: successful GA clones (`granjax.cloning`), either from a saved
  `ShapeLibrary` file (``library``: e.g. the ``library.npz`` of an (R, C, A)
  sweep run, the ``rca_sweep`` job) or made here for ``n_ga`` targets
  drawn uniformly from the thesis box R ∈ [0.2, 1], C ∈ [0.7, 1],
  A ∈ [0.2, 1] (`granjax.cloning.clone_library`: lockstep GAs, resumable);
* ``"fourier"``: random smooth star-shaped outlines (`random_outlines`): a
  radius r(θ) = 1 + Σ_k a_k cos(kθ + φ_k) with decaying random Fourier
  amplitudes, stretched to a random aspect ratio, so that they cover round,
  elongated, angular-ish and concave grains.

Images follow G5 (`granjax.shape.to_image`): 64×64, antialiased, grain
white on black, centroid centred, major principal axis horizontal, 62 px
extent + 2 px padding. Augmentation is off by default (the images are
already aligned); the only augmentation offered (`flip_augment`) mirrors
about the principal axes, which keeps that alignment.

Capability ids (G5, V2, C2) are the rows of docs/capabilities.md; §, eq and table numbers are
the thesis's.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Iterator

import numpy as np

__all__ = ["GrainImages", "RCA_BOX", "batches", "build_dataset", "from_outlines", "flip_augment", "from_library",
           "images_from_outlines", "random_outlines", "random_targets", "split"]

RCA_BOX = ((0.2, 1.0), (0.7, 1.0), (0.2, 1.0))
"""Thesis sweep ranges of (R, C, A) (§5.1; capability C2)."""


@dataclasses.dataclass
class GrainImages:
    """A set of grain images with where they came from."""

    images: np.ndarray
    """[K, 64, 64] float32 in [0, 1], grain white (G5)."""
    outlines: np.ndarray
    """[K, n, 2] float64 source outlines (own length unit, any frame)."""
    source: np.ndarray
    """[K] str: 'ga' or 'fourier' (or a user label)."""
    rca: np.ndarray
    """[K, 3] (R, C, A) measured on the source outline (NaN where not measured)."""

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def select(self, idx) -> "GrainImages":
        return GrainImages(self.images[idx], self.outlines[idx], self.source[idx], self.rca[idx])

    def save(self, path) -> Path:
        """Write to ``path`` (.npz) atomically."""
        from granjax.io.results import atomic_write

        arrays = {k: getattr(self, k) for k in ("images", "outlines", "rca")}
        arrays["source"] = self.source.astype(str)
        return atomic_write(Path(path), lambda f: np.savez_compressed(f, **arrays))

    @classmethod
    def load(cls, path) -> "GrainImages":
        with np.load(Path(path), allow_pickle=False) as z:
            return cls(z["images"], z["outlines"], z["source"], z["rca"])

    @classmethod
    def concatenate(cls, parts) -> "GrainImages":
        parts = [p for p in parts if len(p)]
        if not parts:
            raise ValueError("GrainImages.concatenate: nothing to concatenate")
        n = max(p.outlines.shape[1] for p in parts)
        outl = [p.outlines if p.outlines.shape[1] == n else _resample_batch(p.outlines, n) for p in parts]
        return cls(np.concatenate([p.images for p in parts]), np.concatenate(outl),
                   np.concatenate([p.source for p in parts]), np.concatenate([p.rca for p in parts]))


def _resample_batch(outlines: np.ndarray, n: int) -> np.ndarray:
    from granjax.shape.outline import resample_closed

    return np.stack([resample_closed(o, n)[0] for o in outlines])


def random_targets(n: int, *, seed: int, box=RCA_BOX) -> np.ndarray:
    """[n, 3] (R, C, A) targets uniform in ``box`` (the §5.1 sweep's ranges by default)."""
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n}")
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(box, dtype=np.float64).T
    return lo + (hi - lo) * rng.random((int(n), 3))


def random_outlines(n: int, *, seed: int, n_points: int = 256, max_mode: int = 8,
                    amplitude: float = 0.6, decay: float = 1.2,
                    aspect_range: tuple[float, float] = (0.25, 1.0)) -> np.ndarray:
    """[n, n_points, 2] random smooth star-shaped outlines (the 'fourier' source of the dataset).

    r(θ) = 1 + Σ_{k=2}^{max_mode} a_k cos(kθ + φ_k), a_k = u·amplitude·g_k / k^decay
    with g_k ~ N(0, 1), φ_k ~ U(0, 2π) and a per-outline strength u = √U(0, 1)
    (so near-round grains occur as well as lumpy ones); then x is scaled by 1
    and y by an aspect ratio drawn from ``aspect_range``. Outlines whose radius
    drops below 0.2 are redrawn (keeps them star-shaped without pinches).
    Counter-clockwise, about the origin, length unit ~1.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n}")
    if not (0 < aspect_range[0] <= aspect_range[1] <= 1):
        raise ValueError(f"aspect_range must satisfy 0 < lo <= hi <= 1, got {aspect_range}")
    if max_mode < 2 or n_points < 16:
        raise ValueError(f"need max_mode >= 2 and n_points >= 16, got {max_mode}, {n_points}")
    rng = np.random.default_rng(seed)
    theta = 2 * np.pi * np.arange(n_points) / n_points
    k = np.arange(2, max_mode + 1)
    out = np.empty((int(n), n_points, 2))
    i = 0
    while i < n:
        a = np.sqrt(rng.random()) * amplitude * rng.standard_normal(k.size) / k**decay
        ph = rng.random(k.size) * 2 * np.pi
        r = 1.0 + np.sum(a[:, None] * np.cos(k[:, None] * theta[None] + ph[:, None]), axis=0)
        if r.min() < 0.2:
            continue
        aspect = rng.uniform(*aspect_range)
        out[i] = np.stack([r * np.cos(theta), aspect * r * np.sin(theta)], axis=1)
        i += 1
    return out


def images_from_outlines(outlines, *, size: int = 64, pad: int = 2, exact: bool = False,
                         supersample: int = 4) -> np.ndarray:
    """[K, size, size] float32 G5 images of [K, n, 2] outlines.

    ``exact=True`` renders with `granjax.shape.to_image` (exact pixel
    coverage by polygon clipping, slow per image). The default is
    the same frame and scale as `to_image` (centroid at the image centre,
    major principal axis horizontal, largest centroid-relative coordinate at
    (size − pad)/2 pixels) with the coverage of each pixel estimated from
    ``supersample``² sub-pixel centres (matplotlib's point-in-polygon, much
    faster): edge pixels differ from the exact coverage by at most about
    1/supersample (tests compare both).
    """
    from matplotlib.path import Path as MplPath

    from granjax.shape import to_image
    from granjax.shape.outline import as_polygon, polygon_moments, principal_frame_2d

    outlines = np.asarray(outlines, dtype=np.float64)
    if outlines.ndim != 3 or outlines.shape[-1] != 2:
        raise ValueError(f"outlines must be [K, n, 2], got shape {outlines.shape}")
    if int(supersample) != supersample or supersample < 1:
        raise ValueError(f"supersample must be a positive integer, got {supersample}")
    if exact:
        return np.stack([to_image(o, size=size, pad=pad) for o in outlines]).astype(np.float32)
    if int(size) != size or size < 8 or int(pad) != pad or not 0 <= pad < size - 4:
        raise ValueError(f"need an integer size >= 8 and pad in [0, size - 4), got {size}, {pad}")
    s = int(supersample)
    sub = (np.arange(size * s) + 0.5) / s - size / 2  # sub-pixel centres, pixel units, x to the right
    sx, sy = np.meshgrid(sub, -sub)  # row i from the top: y decreases
    pts = np.stack([sx.ravel(), sy.ravel()], axis=1)
    out = np.empty((len(outlines), size, size), dtype=np.float32)
    for k, o in enumerate(outlines):
        p = as_polygon(o)
        _, c, J = polygon_moments(p)
        body = (p - c) @ principal_frame_2d(J)
        body = body / (2 * np.max(np.abs(body)) / (size - pad))
        inside = MplPath(body).contains_points(pts).reshape(size, s, size, s)
        out[k] = inside.mean(axis=(1, 3))
    return out


def _measure_rca(outlines: np.ndarray) -> np.ndarray:
    from granjax.shape.descriptors2d import descriptors_2d

    R, C, A = descriptors_2d(outlines)
    return np.stack([np.asarray(R), np.asarray(C), np.asarray(A)], axis=1)


def from_outlines(outlines, source: str, *, measure: bool = True, rca=None) -> GrainImages:
    """A `GrainImages` set from [K, n, 2] outlines (images per G5; (R, C, A) measured unless given)."""
    outlines = np.asarray(outlines, dtype=np.float64)
    images = images_from_outlines(outlines)
    if rca is None:
        rca = _measure_rca(outlines) if measure else np.full((len(outlines), 3), np.nan)
    return GrainImages(images, outlines, np.full(len(outlines), source), np.asarray(rca, dtype=np.float64))


def split(n: int, holdout: float, *, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random (train, held-out) index arrays of ``range(n)``; ``holdout`` is the held-out fraction in (0, 1)."""
    if not 0 < holdout < 1:
        raise ValueError(f"holdout must be in (0, 1), got {holdout}")
    perm = np.random.default_rng(seed).permutation(int(n))
    k = max(1, int(round(holdout * n)))
    if k >= n:
        raise ValueError(f"holdout {holdout} leaves no training images out of {n}")
    return np.sort(perm[k:]), np.sort(perm[:k])


def flip_augment(images: np.ndarray, *, seed: int) -> np.ndarray:
    """Random mirror images about the horizontal and/or vertical axis (keeps the G5 alignment)."""
    rng = np.random.default_rng(seed)
    out = np.array(images, copy=True)
    h = rng.random(len(out)) < 0.5
    v = rng.random(len(out)) < 0.5
    out[h] = out[h][:, :, ::-1]
    out[v] = out[v][:, ::-1, :]
    return out


def batches(n: int, batch_size: int, *, seed: int, drop_last: bool = True) -> Iterator[np.ndarray]:
    """Index batches of a random permutation of ``range(n)`` (one epoch)."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    perm = np.random.default_rng(seed).permutation(int(n))
    stop = (n // batch_size) * batch_size if drop_last else n
    if stop == 0:
        raise ValueError(f"batch_size {batch_size} is larger than the dataset ({n} images)")
    for s in range(0, stop, batch_size):
        yield perm[s:s + batch_size]


def from_library(path, *, max_grains: int = 0) -> GrainImages:
    """Images of the successful clones of a saved `ShapeLibrary` (``source`` "ga").

    (R, C, A) are the GA's achieved values. ``max_grains`` > 0 keeps the
    first that many successful clones (library order). Raises if the file
    is not a shape library or holds no successful clone.
    """
    from granjax.cloning import ShapeLibrary

    lib = ShapeLibrary.load(path)
    ok = lib.select(lib.success)
    if len(ok) == 0:
        raise ValueError(f"{path}: the shape library holds no successful clone ({len(lib)} clones)")
    if max_grains:
        ok = ok.select(np.arange(min(max_grains, len(ok))))
    return from_outlines(ok.outlines, "ga", rca=ok.achieved)


def build_dataset(*, n_fourier: int, n_ga: int, seed: int, cache_dir="runs/.cache/latent",
                  ga_params: dict | None = None, chunk: int = 32, progress=None,
                  library: str | Path = "", max_library: int = 0) -> GrainImages:
    """The training set: ``n_fourier`` random smooth outlines + GA clones.

    GA clones come from the saved shape library ``library`` (its successful
    clones, at most ``max_library`` of them if > 0) and/or from ``n_ga`` new
    GA targets uniform in `RCA_BOX` (seed ``seed``, settings ``ga_params``,
    default: thesis settings with ``max_generations`` 80; only the
    successful clones are kept). Generated sets are cached under
    ``cache_dir`` (the GA library is resumable, image sets are reused when
    their parameters match), so a rerun costs nothing.
    """
    if n_fourier < 0 or n_ga < 0 or n_fourier + n_ga == 0 and not library:
        raise ValueError(f"need n_fourier >= 0, n_ga >= 0 and at least one source of grains, got "
                         f"n_fourier={n_fourier}, n_ga={n_ga}, library={str(library)!r}")
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    ga_params = dict({"max_generations": 80} if ga_params is None else ga_params)
    parts = []
    if library:
        parts.append(from_library(library, max_grains=max_library))
        if progress is not None:
            progress(len(parts[-1]), len(parts[-1]), f"{len(parts[-1])} GA clones imaged from {library}")
    if n_fourier:
        f = cache / f"fourier_{n_fourier}_s{seed}.npz"
        # random_outlines draws outline after outline, so a larger cached set's prefix is this set
        larger = sorted((int(g.stem.split("_")[1]), g) for g in cache.glob(f"fourier_*_s{seed}.npz")
                        if g.stem.split("_")[1].isdigit() and int(g.stem.split("_")[1]) >= n_fourier)
        if larger:
            parts.append(GrainImages.load(larger[0][1]).select(slice(0, n_fourier)))
        else:
            part = from_outlines(random_outlines(n_fourier, seed=seed), "fourier")
            part.save(f)
            parts.append(part)
        if progress is not None:
            progress(n_fourier, n_fourier, "fourier outlines imaged")
    if n_ga:
        tag = "_".join(f"{k}{v}" for k, v in sorted(ga_params.items()))
        lib_path = cache / f"ga_library_{n_ga}_s{seed}_{tag}.npz"
        img_path = cache / f"ga_images_{n_ga}_s{seed}_{tag}.npz"
        if img_path.exists():
            parts.append(GrainImages.load(img_path))
        else:
            from granjax.cloning import clone_library

            def report(done, total, res, _ok=[0]):
                _ok[0] += bool(res.success)
                progress(done, total, f"{_ok[0]} successful clones (this session)")

            lib = clone_library([tuple(t) for t in random_targets(n_ga, seed=seed)], key=seed,
                                path=lib_path, ga_params=ga_params, batch_size=chunk,
                                progress=report if progress is not None else None)
            ok = lib.select(lib.success)
            if len(ok):
                part = from_outlines(ok.outlines, "ga", rca=ok.achieved)
                part.save(img_path)
                parts.append(part)
    return GrainImages.concatenate(parts)
