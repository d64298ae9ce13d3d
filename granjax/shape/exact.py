"""Exact geometry shared by the canonical shapes (capabilities G6).

* `ellipse_sdf`, `ellipsoid_sdf`: the exact signed distance to an ellipse and
  to an ellipsoid, by Eberly's bisection on the distance equation (converges
  to round-off; not the algebraic approximation), robust for every point,
  those on the axes and coordinate planes included. The 2D closest-point
  routine also solves the ellipsoid's sub-problems on the coordinate planes.
* `positive`, `check_exponent`: the argument checks that the 2D
  (`granjax.shape.canonical2d`) and 3D (`granjax.shape.canonical3d`)
  constructors share.
"""

from __future__ import annotations

import numpy as np

__all__ = ["check_exponent", "ellipse_sdf", "ellipsoid_sdf", "positive"]


def positive(name, v):
    """A finite float > 0 from v, or ValueError naming the argument."""
    v = float(v)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {v}")
    return v


def check_exponent(p):
    """A finite superellipse/superquadric exponent >= 1 from p, or ValueError."""
    p = float(p)
    if not np.isfinite(p) or p < 1:
        raise ValueError(f"exponent must be >= 1 (convex superellipse/superquadric), got {p}")
    return p


# ============================================================================ ellipse / ellipsoid distance

_BISECT = 160  # bisection steps: the bracket shrinks by 2^-160, far below float64 round-off


def _robust_length(*xs):
    m = np.max(np.abs(np.stack(xs)), axis=0)
    safe = np.where(m > 0, m, 1.0)
    return m * np.sqrt(sum((x / safe) ** 2 for x in xs))


def _root2(r0, z0, z1, g):
    n0 = r0 * z0
    s0, s1 = z1 - 1, np.where(g < 0, 0.0, _robust_length(n0, z1) - 1)
    for _ in range(_BISECT):
        s = 0.5 * (s0 + s1)
        gs = (n0 / (s + r0)) ** 2 + (z1 / (s + 1)) ** 2 - 1
        s0, s1 = np.where(gs > 0, s, s0), np.where(gs > 0, s1, s)
    return 0.5 * (s0 + s1)


def _ellipse_closest(e0, e1, y0, y1):
    """Closest point (x0, x1) on the ellipse (e0 ≥ e1 > 0) to points y0, y1 ≥ 0 (Eberly 2011)."""
    y0, y1 = np.asarray(y0, dtype=np.float64), np.asarray(y1, dtype=np.float64)
    x0, x1 = np.empty_like(y0), np.empty_like(y1)
    gen = (y1 > 0) & (y0 > 0)
    if gen.any():
        z0, z1 = y0[gen] / e0, y1[gen] / e1
        g = z0 * z0 + z1 * z1 - 1
        r0 = (e0 / e1) ** 2
        sb = _root2(r0, z0, z1, g)
        x0[gen] = np.where(g == 0, y0[gen], r0 * y0[gen] / (sb + r0))
        x1[gen] = np.where(g == 0, y1[gen], y1[gen] / (sb + 1))
    on_minor = (y1 > 0) & ~(y0 > 0)
    x0[on_minor], x1[on_minor] = 0.0, e1
    on_major = ~(y1 > 0)
    if on_major.any():
        numer, denom = e0 * y0[on_major], e0 * e0 - e1 * e1
        ok = numer < denom
        xde = np.where(ok, numer / np.where(denom > 0, denom, 1.0), 1.0)
        x0[on_major] = np.where(ok, e0 * xde, e0)
        x1[on_major] = np.where(ok, e1 * np.sqrt(np.clip(1 - xde * xde, 0, None)), 0.0)
    return x0, x1


def ellipse_sdf(a: float, b: float, points) -> np.ndarray:
    """Exact signed distance [N] from points [N, 2] to the ellipse x²/a² + y²/b² = 1 (negative inside).

    Eberly, "Distance from a point to an ellipse, an ellipsoid, or a
    hyperellipsoid" (2011): the closest point from a bisection on the
    monotone root function, robust for all points including the axes.
    """
    p = np.asarray(points, dtype=np.float64)
    swap = a < b
    e = (b, a) if swap else (a, b)
    y = np.abs(p[:, ::-1] if swap else p)
    x0, x1 = _ellipse_closest(e[0], e[1], y[:, 0], y[:, 1])
    d = np.hypot(x0 - y[:, 0], x1 - y[:, 1])
    inside = (y[:, 0] / e[0]) ** 2 + (y[:, 1] / e[1]) ** 2 < 1
    return np.where(inside, -d, d)


def _root3(r0, r1, z0, z1, z2, g):
    n0, n1 = r0 * z0, r1 * z1
    s0, s1 = z2 - 1, np.where(g < 0, 0.0, _robust_length(n0, n1, z2) - 1)
    for _ in range(_BISECT):
        s = 0.5 * (s0 + s1)
        gs = (n0 / (s + r0)) ** 2 + (n1 / (s + r1)) ** 2 + (z2 / (s + 1)) ** 2 - 1
        s0, s1 = np.where(gs > 0, s, s0), np.where(gs > 0, s1, s)
    return 0.5 * (s0 + s1)


def ellipsoid_sdf(a: float, b: float, c: float, points) -> np.ndarray:
    """Exact signed distance [N] from points [N, 3] to the ellipsoid with semi-axes a, b, c (along x, y, z).

    Eberly (2011) bisection, with the 2D sub-problems for points on the
    coordinate planes; negative inside.
    """
    p = np.asarray(points, dtype=np.float64)
    ax = np.array([a, b, c], dtype=np.float64)
    perm = np.argsort(-ax, kind="stable")
    e0, e1, e2 = ax[perm]
    y = np.abs(p[:, perm])
    y0, y1, y2 = y[:, 0], y[:, 1], y[:, 2]
    x = np.zeros_like(y)
    gen = (y0 > 0) & (y1 > 0) & (y2 > 0)
    if gen.any():
        z0, z1, z2 = y0[gen] / e0, y1[gen] / e1, y2[gen] / e2
        g = z0 * z0 + z1 * z1 + z2 * z2 - 1
        r0, r1 = (e0 / e2) ** 2, (e1 / e2) ** 2
        sb = _root3(r0, r1, z0, z1, z2, g)
        x[gen, 0] = np.where(g == 0, y0[gen], r0 * y0[gen] / (sb + r0))
        x[gen, 1] = np.where(g == 0, y1[gen], r1 * y1[gen] / (sb + r1))
        x[gen, 2] = np.where(g == 0, y2[gen], y2[gen] / (sb + 1))
    # y2 > 0 with y0 == 0 or y1 == 0: the closest point is in that coordinate plane
    m = (y2 > 0) & (y1 > 0) & ~(y0 > 0)
    x[m, 1], x[m, 2] = _ellipse_closest(e1, e2, y1[m], y2[m])
    m = (y2 > 0) & ~(y1 > 0) & (y0 > 0)
    x[m, 0], x[m, 2] = _ellipse_closest(e0, e2, y0[m], y2[m])
    m = (y2 > 0) & ~(y1 > 0) & ~(y0 > 0)
    x[m, 2] = e2
    # y2 == 0: either the closest point leaves the plane (inside, near the xy-plane) or not
    m = ~(y2 > 0)
    if m.any():
        d0, d1 = e0 * e0 - e2 * e2, e1 * e1 - e2 * e2
        n0, n1 = e0 * y0[m], e1 * y1[m]
        with np.errstate(divide="ignore", invalid="ignore"):
            xd0 = np.where(d0 > 0, n0 / d0, np.inf)
            xd1 = np.where(d1 > 0, n1 / d1, np.inf)
        discr = 1 - xd0**2 - xd1**2
        off = (n0 < d0) & (n1 < d1) & (discr > 0)
        q0, q1 = _ellipse_closest(e0, e1, y0[m], y1[m])
        x[m, 0] = np.where(off, e0 * np.where(off, xd0, 0), q0)
        x[m, 1] = np.where(off, e1 * np.where(off, xd1, 0), q1)
        x[m, 2] = np.where(off, e2 * np.sqrt(np.where(off, discr, 0)), 0.0)
    d = np.linalg.norm(x - y, axis=1)
    inside = np.sum((y / np.array([e0, e1, e2])) ** 2, axis=1) < 1
    return np.where(inside, -d, d)
