"""The latent shape space: PCA-rotated, scaled latent vectors z_L, subspaces, grids, decoding to grains (§5.1; V3–V4).

z_L = diag(1/s) · W · (z − m): m the mean and W (rows = principal axes, by
decreasing variance) the PCA of the encoder means μ of the training grains,
s the standard deviations along those axes, so the training set has zero
mean and unit variance per z_L axis (the thesis "scaled and rotated"; its
±4 box is ±4 standard deviations). z_L,1 is the axis of largest variance
(index 0 here). Subspace S of eq 5.6 = {(0, −4, z_L3, z_L4, 0, …, 0)}: axes
(2, 3) free, axis 1 fixed at −4 (zero-based indices).

Physicality (`check_physical`): the thresholded decoded image is one
connected component (8-connectivity, specks below ``min_speck_px`` pixels
ignored), has no hole, and has no bottleneck: opening the grain with a disk
of diameter ``min_neck_px`` pixels does not split it into two or more parts
each holding at least ``min_part_fraction`` of its area (a neck narrower
than about ``min_neck_px`` pixels; the GA's bottleneck rule of eq 5.4 is on
control points and has no image analogue, so this is a reading).

Capability ids (V3, V4, G5) are the rows of docs/capabilities.md; §, eq and table numbers are
the thesis's.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from granjax.latent.vae import VAE, decode, encode

__all__ = ["LatentSpace", "Physicality", "SUBSPACE_S", "check_physical", "physicality_report"]

SUBSPACE_S = {"axes": (2, 3), "fixed": {1: -4.0}}
"""Eq 5.6: z_L,3 and z_L,4 free (zero-based axes 2, 3), z_L,2 = −4, the rest 0."""


class Physicality(NamedTuple):
    physical: bool
    n_components: int
    n_holes: int
    bottleneck: bool


def _disk(diameter: float) -> np.ndarray:
    r = diameter / 2
    k = int(np.ceil(r - 0.5))
    y, x = np.mgrid[-k:k + 1, -k:k + 1]
    return x**2 + y**2 <= r**2


def check_physical(image, *, threshold: float = 0.5, min_neck_px: float = 4.0, min_speck_px: int = 3,
                   min_part_fraction: float = 0.05) -> Physicality:
    """Is a decoded grain image a physical grain (one component, no holes, no bottleneck)? (§5.1; V3)."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"image must be [H, W], got shape {img.shape}")
    if min_neck_px < 0 or min_speck_px < 0 or not 0 < min_part_fraction < 1:
        raise ValueError(f"need min_neck_px >= 0, min_speck_px >= 0 and 0 < min_part_fraction < 1, got "
                         f"{min_neck_px}, {min_speck_px}, {min_part_fraction}")
    mask = img > threshold
    lab, n = ndimage.label(mask, structure=np.ones((3, 3)))
    sizes = np.bincount(lab.ravel())[1:] if n else np.zeros(0, int)
    n_comp = int(np.sum(sizes >= max(min_speck_px, 1)))
    holes = ndimage.binary_fill_holes(mask) & ~mask
    _, n_holes = ndimage.label(holes)  # 4-connected background pockets
    bottleneck = False
    if n_comp == 1 and min_neck_px > 0:
        main = lab == (1 + int(np.argmax(sizes)))
        opened = ndimage.binary_opening(main, structure=_disk(min_neck_px))
        olab, on = ndimage.label(opened, structure=np.ones((3, 3)))
        if on >= 2:
            parts = np.bincount(olab.ravel())[1:]
            bottleneck = int(np.sum(parts >= min_part_fraction * main.sum())) >= 2
    physical = n_comp == 1 and n_holes == 0 and not bottleneck
    return Physicality(bool(physical), n_comp, int(n_holes), bool(bottleneck))


@dataclasses.dataclass
class LatentSpace:
    """A trained VAE with the PCA of its training grains' latent means (§5.1)."""

    model: VAE
    mean: np.ndarray
    """[d] mean of the encoder means μ of the training images."""
    components: np.ndarray
    """[d, d] principal axes as rows, by decreasing variance."""
    scale: np.ndarray
    """[d] standard deviation of the training μ along each axis (> 0)."""

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    @classmethod
    def fit_pca(cls, model: VAE, images, *, batch_size: int = 256) -> "LatentSpace":
        """Encode ``images`` [N, 64, 64] (μ), fit the PCA rotation and scaling (§5.1)."""
        images = np.asarray(images, dtype=np.float32)
        if images.ndim != 3 or len(images) < 2:
            raise ValueError(f"fit_pca needs at least 2 images [N, 64, 64], got shape {images.shape}")
        mu = np.concatenate([np.asarray(encode(model, images[s:s + batch_size])[0], dtype=np.float64)
                             for s in range(0, len(images), batch_size)])
        return cls.fit_pca_to(model, mu)

    @classmethod
    def fit_pca_to(cls, model: VAE, mu) -> "LatentSpace":
        """PCA of given latent vectors [N, d] (e.g. encoder means)."""
        mu = np.asarray(mu, dtype=np.float64)
        mean = mu.mean(axis=0)
        cov = np.cov(mu - mean, rowvar=False).reshape(mu.shape[1], mu.shape[1])
        evals, evecs = np.linalg.eigh(cov)
        order = np.argsort(evals)[::-1]
        evals, comps = evals[order], evecs[:, order].T
        # deterministic sign: the largest-magnitude entry of each axis is positive
        signs = np.sign(comps[np.arange(len(comps)), np.argmax(np.abs(comps), axis=1)])
        comps = comps * np.where(signs == 0, 1.0, signs)[:, None]
        floor = max(float(evals.max()), 1e-30) * 1e-12
        return cls(model, mean, comps, np.sqrt(np.maximum(evals, floor)))

    @classmethod
    def from_pca(cls, model: VAE, pca: dict) -> "LatentSpace":
        return cls(model, np.asarray(pca["mean"]), np.asarray(pca["components"]), np.asarray(pca["scale"]))

    def pca(self) -> dict:
        """{'mean', 'components', 'scale'} (for `granjax.latent.save`)."""
        return {"mean": self.mean, "components": self.components, "scale": self.scale}

    def _check(self, v, name):
        if jnp.shape(v)[-1] != self.dim:
            raise ValueError(f"{name} must have last axis d = {self.dim}, got shape {jnp.shape(v)}")

    def to_latent(self, z):
        """z [..., d] → z_L [..., d] (works on numpy and traced JAX arrays)."""
        self._check(z, "z")
        return ((z - self.mean) @ self.components.T) / self.scale

    def from_latent(self, z_latent):
        """z_L [..., d] → z [..., d]; differentiable."""
        self._check(z_latent, "z_L")
        return (z_latent * self.scale) @ self.components + self.mean

    def encode(self, images) -> np.ndarray:
        """z_L of the encoder means of images [N, 64, 64] → [N, d]."""
        return self.to_latent(np.asarray(encode(self.model, images)[0], dtype=np.float64))

    def decode(self, z_latent):
        """Decoded images (pixel probabilities) of z_L [..., d] → [..., 64, 64]; differentiable."""
        z = jnp.asarray(self.from_latent(jnp.asarray(z_latent)))
        flat = z.reshape(-1, self.dim)
        dtype = jnp.result_type(flat.dtype, jnp.float32)
        out = decode(self.model, flat.astype(dtype))
        return out.reshape(z.shape[:-1] + out.shape[-2:])

    def subspace_grid(self, axes: Sequence[int] = SUBSPACE_S["axes"], *, fixed: dict | None = None,
                      lo: float = -4.0, hi: float = 4.0, spacing: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
        """Grid of z_L over a 2D (or k-D) subspace: returns (grid [n, …, n, d], axis values [n]).

        Defaults are S of eq 5.6 with the thesis grid (spacing 0.8 on [−4, 4]:
        11 × 11 points). ``fixed`` maps axis → value for the other axes (rest 0).
        """
        axes = tuple(int(a) for a in axes)
        fixed = dict(SUBSPACE_S["fixed"] if fixed is None and tuple(axes) == SUBSPACE_S["axes"] else (fixed or {}))
        if not axes or len(set(axes)) != len(axes) or not all(0 <= a < self.dim for a in axes):
            raise ValueError(f"axes must be distinct indices in [0, {self.dim}), got {axes}")
        if set(fixed) & set(axes) or not all(0 <= int(a) < self.dim for a in fixed):
            raise ValueError(f"fixed axes {sorted(fixed)} must be in [0, {self.dim}) and not among the free axes {axes}")
        if not hi > lo or spacing <= 0:
            raise ValueError(f"need hi > lo and spacing > 0, got lo={lo}, hi={hi}, spacing={spacing}")
        values = lo + spacing * np.arange(int(np.floor((hi - lo) / spacing + 1e-9)) + 1)
        base = np.zeros(self.dim)
        for a, v in fixed.items():
            base[int(a)] = v
        mesh = np.meshgrid(*([values] * len(axes)), indexing="ij")
        grid = np.broadcast_to(base, mesh[0].shape + (self.dim,)).copy()
        for a, m in zip(axes, mesh):
            grid[..., a] = m
        return grid, values

    def to_template(self, z_latent, *, pixel_size: float = 0.045, n_nodes: int | None = None,
                    density: float = 2650.0, strict: bool = True, **physical_kwargs):
        """Decode one z_L [d] to a grain template (sub-pixel contour; G5, V4).

        The image → grain step is `granjax.shape.from_image` with the given
        pixel edge length (0.045 m in the thesis's packings). With ``strict``
        a non-physical decode (`check_physical`) raises ValueError naming why;
        otherwise the largest component is kept and its holes filled. Specks
        below ``min_speck_px`` are dropped in both modes.
        Returns (template, Physicality).
        """
        from granjax.shape import from_image

        z_latent = np.asarray(z_latent, dtype=np.float64)
        if z_latent.shape != (self.dim,):
            raise ValueError(f"to_template takes one z_L of shape ({self.dim},), got {z_latent.shape}")
        img = np.asarray(self.decode(z_latent))
        phys = check_physical(img, **physical_kwargs)
        if strict and not phys.physical:
            raise ValueError(f"z_L decodes to a non-physical grain: {phys.n_components} component(s), "
                             f"{phys.n_holes} hole(s), bottleneck={phys.bottleneck}")
        # keep_largest drops the sub-``min_speck_px`` specks the check ignores (strict mode has
        # already refused real extra components and holes)
        t = from_image(img, pixel_size=pixel_size, n_nodes=n_nodes, density=density, keep_largest=True)
        return t, phys

    def smooth_template(self, z_latent, **kwargs):
        """Differentiable decode z_L → image → `GrainTemplates` (see `granjax.latent.contour.smooth_template`)."""
        from granjax.latent.contour import smooth_template

        return smooth_template(self.decode(jnp.asarray(z_latent)), **kwargs)


def physicality_report(space: LatentSpace, *, radii=tuple(np.arange(0.0, 8.01, 1.0)), n_directions: int = 64,
                       seed: int = 0, batch_size: int = 256, **physical_kwargs) -> dict:
    """Where in z_L shapes stop being physical (§5.1: "outside ±4 … non-physical").

    Random directions u (isotropic in z_L) are scaled to max-norm r for each
    r in ``radii`` (so z_L lies on the surface of the box [−r, r]^d); the
    fraction of physical decodes is reported per r, with the breakdown by
    cause and the smallest r at which it falls below 0.9 and 0.5.
    """
    radii = np.asarray(radii, dtype=np.float64)
    if radii.ndim != 1 or np.any(radii < 0):
        raise ValueError(f"radii must be a 1-D array of values >= 0, got {radii}")
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((int(n_directions), space.dim))
    u /= np.max(np.abs(u), axis=1, keepdims=True)
    rows = []
    for r in radii:
        z = r * u
        imgs = np.concatenate([np.asarray(space.decode(z[s:s + batch_size])) for s in range(0, len(z), batch_size)])
        checks = [check_physical(im, **physical_kwargs) for im in imgs]
        rows.append({"radius": float(r), "physical": float(np.mean([c.physical for c in checks])),
                     "disconnected": float(np.mean([c.n_components != 1 for c in checks])),
                     "holes": float(np.mean([c.n_holes > 0 for c in checks])),
                     "bottleneck": float(np.mean([c.bottleneck for c in checks]))})
    frac = np.array([r["physical"] for r in rows])

    def first_below(level):
        idx = np.nonzero(frac < level)[0]
        return None if idx.size == 0 else float(radii[idx[0]])

    return {"rows": rows, "radius_below_0.9": first_below(0.9), "radius_below_0.5": first_below(0.5),
            "n_directions": int(n_directions)}
