"""Contact force laws: node traction, restitution → damping map, tangential spring.

Normal law (capabilities D2; Kawamoto et al. 2016 with the per-node quadrature fix)
--------------------------------------------------------------------------
``law="node"`` (default): every penetrating node carries a traction
t = k_n·pen^α (α = ``hertz_exponent``, 1 = linear) times its quadrature weight w
(boundary length in 2D, area in 3D), so the force converges as nodes are
refined. Units of k_n: force / length^(d-1) / length^α (2D quantities are per
unit thickness, so N/m³ for α = 1; 3D N/m³ too: traction Pa per m of
penetration). Continuum answers of the linear law (derived by integrating the
traction over the wetted arc / cap):

* 2D disk of radius R on a plane, overlap δ, θ0 = acos(1 − δ/R):
  F = 2 k_n R [R sin θ0 − (R − δ) θ0] ≈ (4√2/3) k_n √R δ^{3/2};
* 3D sphere on a plane: F = π k_n R δ² (exact for any δ ≤ 2R).

``law="point"``: the single deepest node carries a bare linear spring
F = k_n δ (k_n in N/m): the Kawamoto / YADE model, contact duration π√(m/k).
Both directions are searched (i's nodes in Φ_j and j's in Φ_i), and the force is
along the host's ∇Φ at that node.

``law="master_slave"``: the same spring, with YADE 2023.02a's one-sided rule
(`Ig2_LevelSet_LevelSet_ScGeom`, peer README §3.8): only the slave's nodes are
tested against the other grain's Φ, the slave being the grain of smaller template
volume (the lower index on a tie, `culling.slave_direction`); the force −k_n δ n̂
on the slave is along its own outward normal n̂ = R_S ∇̂Φ_S(p) at its deepest
node p, acting at C = x_p − (δ/2) n̂. It exists to compare with YADE like for
like: an overlap that only the other grain's nodes see (its surface between the
slave's nodes) gives no force, so packings interpenetrate more than with
``"point"``. Only the slave's side is culled in, so the narrow phase looks up
about half the nodes of ``"point"``. Walls use the deepest node either way.

Damping from the coefficient of restitution
-------------------------------------------
A contact whose elastic force is a power of the overlap, F = K δ^p, gets the
damping force F_d = −β √(m_eff k_eff) v_n with k_eff = dF/dδ (the instantaneous
contact stiffness, N/m). Scaling δ and t by the impact velocity turns the 1D
impact m δ'' = −F − F_d into s'' = −(s^p + β √p s^{(p−1)/2} s') (total force
clipped at 0, no tension), independent of the impact speed, so e depends only
on (β, p). `restitution_table` solves that ODE with scipy (root-finding on β
for each e, p) once on the host; the engine interpolates β(e, p) in JAX with
p_eff = δ k_eff / F read from the contact itself (exactly p for a power law;
1.5 for a 2D disk and 2 for a 3D sphere with the linear traction law, 1 for
the point law and for flat-on-flat contacts). For p = 1 this reproduces the
classical linear-dashpot result β = −2 ln e / √(π² + ln² e).

Tangential law
--------------
One spring per contact pair with stiffness K_t = (k_s / k_n)·k_eff (so k_s has
k_n's units, and K_t grows with the contact like Mindlin's), stored as the
spring *force* F_s (incremental form, YADE's CundallStrack): each step F_s is
rotated into the current tangent plane (keeping its length), incremented by
−K_t v_t dt, shear damping −β(e_t, p_eff) √(m_eff K_t) v_t is added, and the
sum is capped at μ|F_n| (Coulomb), the history being set to the capped force.
"""

from __future__ import annotations

import functools

import numpy as np
import jax
import jax.numpy as jnp

P_MIN, P_MAX = 1.0, 3.5
E_MIN = 0.01
#: The tabulated β(e, p), package data (`restitution_table`).
TABLE_FILE = "data/restitution_table.json"


def _safe_norm(v, axis=-1, keepdims=False):
    sq = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    ok = sq > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def safe_sqrt(x):
    """√max(x, 0) with a zero (not NaN) derivative at 0 (double-where)."""
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def _safe_div(a, b):
    ok = b != 0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


# ---------------------------------------------------------------- host: 1D impact ODE
def impact_restitution(beta: float, p: float, *, return_duration: bool = False):
    """Coefficient of restitution of the scaled 1D impact s'' = −max(s^p + β√p s^{(p−1)/2} s', 0).

    Host-side (scipy, rtol 1e-11). With ``return_duration`` also returns the
    contact duration in units of δ*/v0, δ* = (m v0²/K)^{1/(p+1)}.
    """
    from scipy.integrate import solve_ivp

    sp = np.sqrt(p)

    def force(s, u):
        s = max(s, 0.0)
        return s**p + beta * sp * s ** (0.5 * (p - 1)) * u

    def rhs(t, y):
        return [y[1], -max(force(y[0], y[1]), 0.0)]

    def ev(t, y):
        # After the first instant the contact ends when the total force drops to 0
        # while separating (free flight from then on, see module docstring).
        if t <= 0:
            return 1.0
        return y[0] if y[0] < 0 else force(y[0], y[1])

    ev.terminal = True
    ev.direction = -1
    sol = solve_ivp(rhs, (0.0, 100.0), [0.0, 1.0], events=ev, rtol=1e-11, atol=1e-13,
                    method="DOP853", max_step=0.05)
    if sol.t_events[0].size == 0:
        raise RuntimeError(f"impact ODE did not end (beta={beta}, p={p})")
    t_end = float(sol.t_events[0][0])
    y_end = sol.y_events[0][0]
    # Remaining overlap is crossed at constant speed (force is 0 from here on).
    t_free = max(y_end[0], 0.0) / max(-y_end[1], 1e-300)
    e = float(-y_end[1])
    return (e, t_end + t_free) if return_duration else e


def impact_beta(e: float, p: float) -> float:
    """Damping coefficient β giving restitution ``e`` for the force law F ∝ δ^p (host, brentq)."""
    from scipy.optimize import brentq

    if not (0.0 < e <= 1.0):
        raise ValueError(f"restitution must be in (0, 1], got {e}")
    if e == 1.0:
        return 0.0
    hi = 1.0
    while impact_restitution(hi, p) > e:
        hi *= 2.0
    return float(brentq(lambda b: impact_restitution(b, p) - e, 0.0, hi, xtol=1e-12, rtol=1e-12))


def restitution_table(n_e: int = 100, n_p: int = 21):
    """(e_grid [n_e], p_grid [n_p], beta [n_p, n_e]) solved on the host (slow: minutes).

    The result is stored in ``granjax/dem/data/restitution_table.json`` (regenerate with
    ``python -m granjax.dem.laws``).
    """
    e_grid = np.linspace(E_MIN, 1.0, n_e)
    p_grid = np.linspace(P_MIN, P_MAX, n_p)
    beta = np.array([[impact_beta(e, p) for e in e_grid] for p in p_grid])
    return e_grid, p_grid, beta


@functools.lru_cache(maxsize=1)
def _table():
    import json
    from importlib import resources

    tab = json.loads(resources.files("granjax.dem").joinpath(TABLE_FILE).read_text())
    return (np.asarray(tab["e_grid"]), np.asarray(tab["p_grid"]), np.asarray(tab["beta"]))


def damping_beta(e, p):
    """β(e, p) by bilinear interpolation of the tabulated impact solutions (JAX, traced e).

    e is clipped to [0.01, 1], p to [1, 3.5].
    """
    e_grid, p_grid, beta = _table()
    e = jnp.clip(e, e_grid[0], e_grid[-1])
    p = jnp.clip(p, p_grid[0], p_grid[-1])
    de = e_grid[1] - e_grid[0]
    dp = p_grid[1] - p_grid[0]
    ue = (e - e_grid[0]) / de
    up = (p - p_grid[0]) / dp
    ie = jnp.clip(jnp.floor(ue), 0, len(e_grid) - 2).astype(jnp.int32)
    ip = jnp.clip(jnp.floor(up), 0, len(p_grid) - 2).astype(jnp.int32)
    te = ue - ie
    tp = up - ip
    b = jnp.asarray(beta, dtype=jnp.result_type(e, p, float))
    return ((1 - tp) * ((1 - te) * b[ip, ie] + te * b[ip, ie + 1])
            + tp * ((1 - te) * b[ip + 1, ie] + te * b[ip + 1, ie + 1]))


# ---------------------------------------------------------------- traced: node traction
def penetration(phi, smooth_eps: float = 0.0):
    """Penetration depth of a node from its Φ value: max(−Φ, 0), or ε·softplus(−Φ/ε) if ε > 0."""
    if smooth_eps > 0:
        return smooth_eps * jax.nn.softplus(-phi / smooth_eps)
    return jnp.maximum(-phi, 0.0)


def traction(pen, k_n, alpha: float):
    """(t, dt/dpen, elastic energy density) of the traction law t = k_n pen^α (per unit weight)."""
    if alpha == 1.0:
        return k_n * pen, k_n * jnp.ones_like(pen), 0.5 * k_n * pen * pen
    pos = pen > 0
    ps = jnp.where(pos, pen, 1.0)
    t = jnp.where(pos, k_n * ps**alpha, 0.0)
    dt = jnp.where(pos, alpha * k_n * ps ** (alpha - 1.0), 0.0)
    return t, dt, jnp.where(pos, k_n * ps ** (alpha + 1.0) / (alpha + 1.0), 0.0)


def pair_law(f_el, k_eff, delta, v_rel, m_eff, ft_old, w_sum=None, *, k_ratio, mu, e_n, e_t,
             dt, increment=True):
    """Damped normal + tangential force on body a of one contact (unbatched).

    Args:
      f_el: [d] elastic normal force on a (sum over nodes), N.
      k_eff: dF/dδ, N/m. delta: overlap measure (deepest penetration), m.
      v_rel: [d] velocity of a minus velocity of b at the contact point, m/s.
      m_eff: reduced mass, kg. ft_old: [d] tangential spring force history, N.
      w_sum: ω_a + ω_b, world angular velocities (3D: [3], rad/s; a wall's ω is 0), or
        None. In 3D the stored spring turns with the contact about the normal by
        ½ dt n·(ω_a + ω_b) each step (the twist of YADE's ScGeom and Šmilauer's thesis),
        so a pair spinning rigidly about its normal carries its shear force with it.
        In 2D ω is normal to the plane, so there is no twist (ignored).
      k_ratio: k_s / k_n. mu: friction coefficient. e_n, e_t: restitutions.
      increment: add −K_t v_t dt to the spring and twist it (False: re-evaluate without
        advancing the history, used to refresh forces of a given state).
    Returns: (force [d] on a, new history [d], |F_n|, |F_t|).
    """
    fmag = _safe_norm(f_el)
    touching = fmag > 0
    n = _safe_div(f_el, fmag)
    p_eff = jnp.clip(_safe_div(delta * k_eff, fmag), P_MIN, P_MAX)
    vn = jnp.dot(v_rel, n)
    c_n = damping_beta(e_n, p_eff) * safe_sqrt(m_eff * k_eff)
    fn = jnp.maximum(fmag - c_n * vn, 0.0)
    v_t = v_rel - vn * n
    k_t = k_ratio * k_eff
    # Rotate the stored spring into the current tangent plane, keeping its length.
    old_len = _safe_norm(ft_old)
    proj = ft_old - jnp.dot(ft_old, n) * n
    ft = proj * _safe_div(old_len, _safe_norm(proj))
    if increment:
        if w_sum is not None and n.shape[-1] == 3:
            # exact rotation about n (ft ⊥ n here): ft cos θ + (n × ft) sin θ
            theta = 0.5 * dt * jnp.dot(w_sum, n)
            ft = jnp.cos(theta) * ft + jnp.sin(theta) * jnp.cross(n, ft)
        ft = ft - k_t * v_t * dt
    c_t = damping_beta(e_t, p_eff) * safe_sqrt(m_eff * k_t)
    f_t = ft - c_t * v_t
    cap = mu * fn
    f_t_len = _safe_norm(f_t)
    slip = f_t_len > cap
    f_t = jnp.where(slip, f_t * _safe_div(cap, f_t_len), f_t)
    ft = jnp.where(slip, f_t, ft)
    force = jnp.where(touching, fn * n + f_t, 0.0)
    ft = jnp.where(touching, ft, 0.0)
    return force, ft, jnp.where(touching, fn, 0.0), jnp.where(touching, _safe_norm(f_t), 0.0)


if __name__ == "__main__":  # regenerate the stored table
    import json
    import os
    import sys

    e_grid, p_grid, beta = restitution_table()
    path = os.path.join(os.path.dirname(__file__), TABLE_FILE)
    doc = {"description": "beta(e, p) of the scaled impact ODE s'' = -(s^p + beta sqrt(p) "
                          "s^((p-1)/2) s'), the damping ratio that gives restitution e for a "
                          "contact force proportional to overlap^p (granjax.dem.laws."
                          "restitution_table; regenerate with python -m granjax.dem.laws).",
           "e_grid": e_grid.tolist(), "p_grid": p_grid.tolist(), "beta": beta.tolist()}
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(doc, fh, separators=(",", ":"))
        fh.write("\n")
    os.replace(tmp, path)
    sys.stdout.write(f"wrote {path}\n")
