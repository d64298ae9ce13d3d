"""Checks of the array inputs shared by the packing measures (`granjax.packing.measure`,
`granjax.packing.core`, `granjax.packing.voronoi`): a domain box and an [N] bool mask."""

from __future__ import annotations

import numpy as np


def _as_box(box, d: int) -> np.ndarray | None:
    """Validate a domain box [[lo_1..lo_d], [hi_1..hi_d]] → float array [2, d] (or None)."""
    if box is None:
        return None
    b = np.asarray(box, dtype=np.float64)
    if b.shape != (2, d):
        raise ValueError(f"box must have shape [2, {d}] (lower and upper corner), got {b.shape}")
    if not np.all(b[1] > b[0]):
        raise ValueError(f"box upper corner must exceed the lower corner on every axis, got {b.tolist()}")
    return b


def _as_bool(mask, n: int, name: str) -> np.ndarray:
    if mask is None:
        return np.ones(n, dtype=bool)
    m = np.asarray(mask)
    if m.shape != (n,):
        raise ValueError(f"{name} must have shape [{n}], got {m.shape}")
    return m.astype(bool)
