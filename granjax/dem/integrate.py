"""Rotation helpers and the time integrator pieces (capabilities D3).

Orientation: 2D an angle θ [rad]; 3D a unit quaternion q = (w, x, y, z) mapping
body to world, x_world = x_c + R(q) x_body. Angular velocity: 2D the scalar
ω = dθ/dt; 3D **the body-frame (principal-axis) angular velocity ω_b**, so the
angular momentum in the body frame is L_b = I ω_b with I the principal moments.

Integrator: velocity Verlet (kick–drift–kick). Translation
v_{n+½} = v_n + dt/2·a_n, x_{n+1} = x_n + dt·v_{n+½}, forces at (x_{n+1},
v_{n+½}), v_{n+1} = v_{n+½} + dt/2·a_{n+1}. 3D rotation: the same kicks act on
L_b (torque taken to the body frame), and the drift is the torque-free rigid
body flow split into exact rotations about the principal axes in the symmetric
order x(dt/2) y(dt/2) z(dt) y(dt/2) x(dt/2) (Dullweber, Leimkuhler & McLachlan
1997, J. Chem. Phys. 107): symplectic, time-reversible, second order, |L|
conserved exactly, gyroscopic term ω × Iω included by construction; the
quaternion is renormalised after the drift.
"""

from __future__ import annotations

import jax.numpy as jnp


def rotation_matrix(q):
    """[d, d] body→world rotation from an angle (2D, scalar) or a quaternion (3D, [4])."""
    if q.ndim == 0:
        c, s = jnp.cos(q), jnp.sin(q)
        return jnp.array([[c, -s], [s, c]])
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_mul(a, b):
    """Hamilton product a ⊗ b of quaternions (w, x, y, z)."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return jnp.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def cross(a, b):
    """a × b: [3] in 3D, the scalar z-component in 2D."""
    if a.shape[-1] == 2:
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return jnp.cross(a, b)


def omega_cross(w, r):
    """ω × r with ω scalar (2D) or [3] (3D, world frame)."""
    if r.shape[-1] == 2:
        return jnp.stack([-w * r[..., 1], w * r[..., 0]], axis=-1)
    return jnp.cross(w, r)


def _axis_rotation(q, lb, inertia, k: int, h):
    """Exact free rotation about principal axis k for time h: update q and body-frame L.

    q ⊗ (cos φ/2, sin φ/2 e_k) written out per component (the other two components of the
    half-angle quaternion are zero), so no array is built and updated index by index:
    under `vmap` those index updates compiled to ~8 fusions per sub-rotation."""
    phi = h * lb[k] / inertia[k]
    c, s = jnp.cos(phi), jnp.sin(phi)
    ch, sh = jnp.cos(0.5 * phi), jnp.sin(0.5 * phi)
    i, j = (k + 1) % 3, (k + 2) % 3
    w, vk, vi, vj = q[0], q[1 + k], q[1 + i], q[1 + j]
    qn = [None] * 4
    qn[0] = ch * w - sh * vk
    qn[1 + k] = ch * vk + sh * w
    qn[1 + i] = ch * vi + sh * vj
    qn[1 + j] = ch * vj - sh * vi
    # The body turns by φ about e_k, so the fixed world L has body components rotated by −φ.
    ln = [None] * 3
    ln[k] = lb[k]
    ln[i] = c * lb[i] + s * lb[j]
    ln[j] = -s * lb[i] + c * lb[j]
    return jnp.stack(qn), jnp.stack(ln)


def free_rotation(q, w_body, inertia, dt):
    """Torque-free rigid-body drift over dt (one grain): (q [4], ω_b [3]) → (q, ω_b)."""
    lb = inertia * w_body
    for k, h in ((0, 0.5), (1, 0.5), (2, 1.0), (1, 0.5), (0, 0.5)):
        q, lb = _axis_rotation(q, lb, inertia, k, h * dt)
    q = q / jnp.sqrt(jnp.sum(q * q))
    return q, lb / inertia


def kick_rotation(q, w, torque_world, inertia, h):
    """Angular half kick: ω += h I⁻¹ T (2D) or L_b += h R(q)ᵀ T (3D, body-frame ω)."""
    if q.ndim == 0:
        return w + h * torque_world / inertia
    tb = rotation_matrix(q).T @ torque_world
    return w + h * tb / inertia


def drift_rotation(q, w, inertia, dt):
    """Orientation drift: θ += dt ω (2D) or the splitting free rotation (3D)."""
    if q.ndim == 0:
        return q + dt * w, w
    return free_rotation(q, w, inertia, dt)


def world_angular_velocity(q, w):
    """ω in the world frame: w itself in 2D, R(q) ω_b in 3D."""
    if q.ndim == 0:
        return w
    return rotation_matrix(q) @ w
