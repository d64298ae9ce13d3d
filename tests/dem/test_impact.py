"""Normal impacts on a wall: restitution, contact duration, point law (capabilities D2, issue "Must show")."""

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import beta as beta_fn

from granjax import dem
from granjax.dem import walls
from granjax.shape import disk, sphere

from .helpers import simulate

R = 0.01
V0 = 1.0


def disk_wall_force(k_n, delta):
    """Continuum linear-traction force of a disk (radius R) pressed δ into a plane (2D)."""
    th = np.arccos(1 - delta / R)
    return 2 * k_n * R * (R * np.sin(th) - (R - delta) * th)


def impact_duration(force, m, v0):
    """2∫dδ/v(δ) for the undamped impact m δ'' = −F(δ), by quadrature."""
    from scipy.optimize import brentq

    energy = lambda d: quad(force, 0, d, epsabs=0, epsrel=1e-8)[0]
    dmax = brentq(lambda d: energy(d) - 0.5 * m * v0**2, 1e-12, R)
    # Substitute δ = δmax(1 − u²) to remove the 1/√ singularity at the turning point.
    integrand = lambda u: 2 * dmax * u / np.sqrt(max(v0**2 - 2 * energy(dmax * (1 - u * u)) / m, 1e-300))
    return 2 * quad(integrand, 0, 1, epsabs=0, epsrel=1e-9, limit=200)[0], dmax


def _bounce(tmpl, params, n_steps):
    d = tmpl.dim
    x0 = np.zeros((1, d))
    x0[0, -1] = R * 1.0005
    v = np.zeros((1, d))
    v[0, -1] = -V0
    s = dem.init_state(x0, tmpl, v=v)
    s, _, traj = simulate(s, tmpl, params, n_steps, skin=R)
    f = traj["force"][:, 0, -1]
    on = np.flatnonzero(np.abs(f) > 0)
    return traj["v"][-1, 0, -1], on, f


# 2D: k_n chosen so the deepest overlap is ≈ 0.02 R (≈ 25 of 400 nodes wetted).
K2 = 9.75e9
DT2 = 2e-7
# 3D: sphere on a plane, F = π k_n R δ² exactly; δmax ≈ 0.03 R, ≈ 60 of 4000 nodes wetted.
K3 = 1.96e10
DT3 = 5e-7


@pytest.fixture(scope="module")
def disk400():
    return disk(R, n_nodes=400)


@pytest.fixture(scope="module")
def sphere4k():
    return sphere(R, n_nodes=4000)


def _params(d, k, dt, e):
    return dem.make_params(d, dt=dt, k_n=k, e_n=e, mu=0.0, gravity=np.zeros(d),
                           walls=walls.plane(np.zeros(d), np.eye(d)[-1]))


@pytest.mark.parametrize("e", [0.1, 0.5, 0.9])
def test_restitution_disk_on_wall(disk400, e):
    v_out, on, _ = _bounce(disk400, _params(2, K2, DT2, e), 6000)
    assert on.size > 0 and on[-1] < 5999, "the disk must have left the wall"
    # The requirement: measured e within 1% of the value set.
    assert abs(v_out / V0 - e) / e < 0.01


@pytest.mark.parametrize("e", [0.1, 0.5, 0.9])
def test_restitution_sphere_on_plane(sphere4k, e):
    v_out, on, _ = _bounce(sphere4k, _params(3, K3, DT3, e), 2400)
    assert on.size > 0 and on[-1] < 2399
    assert abs(v_out / V0 - e) / e < 0.01


def test_undamped_duration_disk(disk400):
    _, on, _ = _bounce(disk400, _params(2, K2, DT2, 1.0), 6000)
    measured = (on[-1] - on[0] + 1) * DT2
    m = float(disk400.mass[0])
    t_c, dmax = impact_duration(lambda d: disk_wall_force(K2, d), m, V0)
    assert 0.01 * R < dmax < 0.03 * R  # the regime the node count was sized for
    # 2% (issue); the step resolution is dt/t_c ≈ 3e-4 and the node quadrature of the
    # wetted arc ≈ 25 nodes contributes well under 1%.
    assert abs(measured - t_c) / t_c < 0.02


def test_undamped_duration_sphere(sphere4k):
    _, on, _ = _bounce(sphere4k, _params(3, K3, DT3, 1.0), 2400)
    measured = (on[-1] - on[0] + 1) * DT3
    m = float(sphere4k.mass[0])
    kk = np.pi * K3 * R  # F = K δ², closed form duration for p = 2
    dstar = (m * V0**2 / kk) ** (1 / 3)
    t_c = 2 * (1.5) ** (1 / 3) * beta_fn(1 / 3, 0.5) / 3 * dstar / V0
    assert abs(measured - t_c) / t_c < 0.02


def test_point_law_duration_is_pi_sqrt_m_over_k():
    tmpl = disk(R, n_nodes=400)  # node 300 sits exactly at the bottom (−π/2)
    k = 1e6
    m = float(tmpl.mass[0])
    t_c = np.pi * np.sqrt(m / k)
    dt = t_c / 2000
    p = dem.make_params(2, dt=dt, k_n=k, e_n=1.0, mu=0.0, gravity=[0, 0], law="point",
                        walls=walls.plane([0, 0], [0, 1]))
    v_out, on, _ = _bounce(tmpl, p, 3000)
    measured = (on[-1] - on[0] + 1) * dt
    # A single linear spring: exactly half a period of √(k/m), resolved to dt = t_c/2000.
    assert abs(measured - t_c) / t_c < 2e-3
    assert abs(v_out - V0) < 1e-3 * V0  # elastic: Verlet conserves the spring energy
