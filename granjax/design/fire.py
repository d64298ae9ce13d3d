"""FIRE 2.0 energy minimisation (Guénolé et al., Comput. Mater. Sci. 175, 109584, 2020) on a
flat vector of degrees of freedom, as pure JAX functions: `fire_init` / `fire_step`, and
`fire_run`, a `lax.while_loop` of steps that stops when a caller's test says so.

The dynamics is m q̈ = F with unit masses and the semi-implicit Euler integrator, the
velocity mixed towards the force, v ← (1 − α) v + α |v| F̂, while the power P = F·v stays
positive; after ``n_delay`` such steps dt grows by ``f_inc`` (up to ``dt_max``) and α decays
by ``f_alpha``. When P ≤ 0 the step is undone by half, the velocity zeroed, dt cut by
``f_dec`` (not below ``dt_min``) and α reset ("inertia correction" of FIRE 2.0). Scale the
degrees of freedom so that their forces are comparable (`granjax.design.jam` does).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class FireParams:
    """The FIRE 2.0 constants (the paper's defaults) and the time-step bounds."""

    dt_max: float
    dt_start: float
    dt_min: float = 0.0
    n_delay: int = 20
    f_inc: float = 1.1
    f_dec: float = 0.5
    alpha_start: float = 0.25
    f_alpha: float = 0.99

    def __post_init__(self):
        if not (self.dt_max > 0 and 0 < self.dt_start <= self.dt_max and self.dt_min >= 0):
            raise ValueError(f"FireParams: need 0 < dt_start <= dt_max and dt_min >= 0, got "
                             f"dt_start={self.dt_start}, dt_max={self.dt_max}, dt_min={self.dt_min}")


class FireState(NamedTuple):
    """The minimiser's state: positions, velocities, the force and energy at ``q``."""

    q: jnp.ndarray
    v: jnp.ndarray
    force: jnp.ndarray
    energy: jnp.ndarray
    dt: jnp.ndarray
    alpha: jnp.ndarray
    n_pos: jnp.ndarray
    """steps since the power was last ≤ 0."""
    it: jnp.ndarray
    """steps taken."""


def fire_init(q, energy_and_force: Callable, params: FireParams, aux=None) -> FireState:
    """The state at ``q`` at rest (``energy_and_force(q, aux) -> (E, F)``)."""
    e, f = energy_and_force(q, aux)
    dtype = q.dtype
    return FireState(q=q, v=jnp.zeros_like(q), force=f, energy=e,
                     dt=jnp.asarray(params.dt_start, dtype), alpha=jnp.asarray(params.alpha_start, dtype),
                     n_pos=jnp.zeros((), jnp.int32), it=jnp.zeros((), jnp.int32))


def fire_step(st: FireState, energy_and_force: Callable, params: FireParams, aux=None) -> FireState:
    """One FIRE 2.0 step (semi-implicit Euler, inertia correction)."""
    power = jnp.vdot(st.force, st.v)
    up = power > 0
    n_pos = jnp.where(up, st.n_pos + 1, 0)
    grow = up & (n_pos > params.n_delay)
    dt = jnp.where(grow, jnp.minimum(st.dt * params.f_inc, params.dt_max), st.dt)
    alpha = jnp.where(grow, st.alpha * params.f_alpha, st.alpha)
    dt = jnp.where(up, dt, jnp.maximum(st.dt * params.f_dec, params.dt_min))
    alpha = jnp.where(up, alpha, params.alpha_start)
    q = jnp.where(up, st.q, st.q - 0.5 * st.dt * st.v)
    v = jnp.where(up, st.v, 0.0)
    v = v + dt * st.force
    fnorm = jnp.linalg.norm(st.force)
    vnorm = jnp.linalg.norm(v)
    fhat = st.force / jnp.where(fnorm > 0, fnorm, 1.0)
    v = jnp.where(up, (1.0 - alpha) * v + alpha * vnorm * fhat, v)
    q = q + dt * v
    e, f = energy_and_force(q, aux)
    return FireState(q=q, v=v, force=f, energy=e, dt=dt, alpha=alpha, n_pos=n_pos, it=st.it + 1)


def fire_run(st: FireState, energy_and_force: Callable, params: FireParams, stop: Callable,
             max_steps, aux=None) -> FireState:
    """FIRE steps until ``stop(state, aux)`` ([] bool) or ``max_steps`` more steps (a
    `lax.while_loop`: jittable, one compiled program for any ``max_steps``)."""
    last = st.it + max_steps

    def cond(s):
        return (s.it < last) & ~stop(s, aux)

    return jax.lax.while_loop(cond, lambda s: fire_step(s, energy_and_force, params, aux), st)
