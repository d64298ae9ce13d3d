"""Gradients of jammed-packing measures with respect to grain shape, by implicit differentiation.

At a jammed state q* (scaled positions, orientations, log cell side: `granjax.design.jam`)
the enthalpy's gradient vanishes, G(q*, θ) = ∇_q H(q*, θ) = 0, for the shape parameters θ
that built the grains. The implicit function theorem gives dq*/dθ = −A⁻¹ ∂G/∂θ with the
Hessian A = ∂²H/∂q², so for a measure m(q, θ) (φ = Σ V_i(θ) / L(q)^d, the cell side)

    dm/dθ = ∂m/∂θ − λᵀ ∂G/∂θ,      A λ = ∂m/∂qᵀ,

one adjoint solve per measure cotangent, matrix-free: Hessian-vector products by forward-over-
reverse autodiff of H and conjugate gradients (`jax.scipy.sparse.linalg.cg`). A is singular:
the d translations of the whole packing, the rotations of round grains and every degree of
freedom of a rattler cost no energy. The right-hand side has no component along them (m is
invariant under translation and does not depend on grains that carry no force), so the
system is consistent; it is solved with the translations projected out and a Tikhonov term
ε = ``tikhonov`` × the contact stiffness, which leaves the components along the other zero
modes at 0. The solve is checked: a residual above ``solve_tol`` raises (an unstable state,
a Hessian with negative curvature), never a silent wrong gradient.

`DifferentiableJam` wraps it as a `jax.custom_vjp`: its forward pass jams the packing on the
host (θ must be concrete: use it under `jax.grad`, not inside `jax.jit`), so
``jax.grad(lambda th: jam_fn(th)["phi"])(theta)`` just works.
"""

from __future__ import annotations

import functools
import itertools
from typing import Callable

import numpy as np
import jax
import jax.numpy as jnp

from granjax.design.jam import (JamSetup, Jammed, Layout, enthalpy_terms, jam, reference_aux,
                                reference_q)


class NotJammedError(RuntimeError):
    """The packing did not reach a jammed state within its step budget."""


class SingularHessianError(RuntimeError):
    """The adjoint system could not be solved (an unstable state or a non-minimum)."""


def _measure_fn(layout: Layout, aux: dict, shape_fn: Callable):
    """m(q, θ) → {"phi", "cell"}: the packing fraction and the cell side."""
    tid = aux["state"].template

    def m(q, theta):
        tpl = shape_fn(theta)
        L = aux["cell_ref"] * jnp.exp(q[-1])
        vol = jnp.sum(tpl.volume[tid])
        return {"phi": vol / L ** layout.d, "cell": L}

    return m


def _stiffness(jammed: Jammed) -> float:
    """The contact stiffness at the jammed state's pressure (the scale of the Hessian in the
    scaled degrees of freedom; see `granjax.design.jam`)."""
    from granjax.design.jam import _fire_params

    d = jammed.dim
    r_mean = float(np.mean(np.asarray(jammed.templates.radius)[np.asarray(jammed.state.template)]))
    fp = _fire_params(jammed.setup, jammed.templates, r_mean, d)
    return 0.25 / (fp.dt_max ** 2 * 2 * d)  # k_c of `_fire_params`: dt_max = 0.5 / √(2 d k_c)


@functools.lru_cache(maxsize=16)
def _adjoint_program(layout: Layout, shape_fn: Callable, rotations: bool, maxiter: int):
    """One compiled program per (layout, shape family, rotations, maxiter): the adjoint solve
    and θ̄ as a function of arrays only, so an optimisation loop compiles it once."""

    @jax.jit
    def solve(q0, theta, aux, scale, eps, cot):
        n, d = layout.n, layout.d
        dtype = q0.dtype

        def grad_q(q, th):
            a = {**aux, "templates": shape_fn(th)}
            return jax.grad(lambda qq: enthalpy_terms(qq, a, layout)[0])(q)

        m = _measure_fn(layout, aux, shape_fn)
        _, vjp_m = jax.vjp(m, q0, theta)
        b, m_theta = vjp_m(cot)
        # translations of the whole packing in the scaled coordinates (unit vectors)
        trans = []
        for k in range(d):
            t = jnp.zeros(layout.size, dtype).at[k:n * d:d].set(1.0) * scale
            trans.append(t / jnp.linalg.norm(t))
        free = layout.free(rotations, dtype)  # fixed orientations stay fixed
        proj = lambda v: free * (v - sum(t * jnp.vdot(t, v) for t in trans))

        def op(v):  # D⁻¹ A D⁻¹ v, translations projected out, + ε v
            w = proj(v) / scale
            hv = jax.jvp(lambda q: grad_q(q, theta), (q0,), (w,))[1]
            return proj(hv / scale) + eps * v

        rhs = proj(b / scale)
        rhs_norm = jnp.linalg.norm(rhs)
        lam_s, _ = jax.scipy.sparse.linalg.cg(op, rhs, tol=1e-12, maxiter=maxiter)
        res = jnp.linalg.norm(op(lam_s) - rhs) / jnp.where(rhs_norm > 0, rhs_norm, 1.0)
        lam = jnp.where(rhs_norm > 0, proj(lam_s) / scale, 0.0)
        _, vjp_g = jax.vjp(lambda th: grad_q(q0, th), theta)
        (g_theta,) = vjp_g(lam)
        return m_theta - g_theta, res

    return solve


def implicit_vjp(jammed: Jammed, shape_fn: Callable, theta, cotangent: dict, *,
                 tikhonov: float = 1e-9, solve_tol: float = 1e-6, maxiter: int | None = None):
    """θ̄ = cotangentᵀ dm/dθ for the measures m = {"phi", "cell"} of ``jammed``, whose grains
    are ``shape_fn(theta)`` (the templates of ``jammed``). Raises `SingularHessianError`
    when the adjoint solve's relative residual exceeds ``solve_tol``. The solve is compiled
    once per grain count, shape family (``shape_fn``, by identity) and ``maxiter``."""
    n, d = jammed.n_grains, jammed.dim
    layout = Layout(n, d)
    aux = reference_aux(jammed)
    q0 = reference_q(jammed)
    dtype = q0.dtype
    theta = jnp.asarray(theta)
    cot = {k: jnp.asarray(cotangent.get(k, 0.0), dtype) for k in ("phi", "cell")}
    r_mean = float(np.mean(np.asarray(jammed.templates.radius)[np.asarray(jammed.state.template)]))
    scale = layout.scale(jnp.asarray(jammed.cell, dtype), r_mean, dtype)
    eps = jnp.asarray(tikhonov * _stiffness(jammed), dtype)
    it = maxiter if maxiter is not None else 20 * layout.size
    solve = _adjoint_program(layout, shape_fn, bool(jammed.setup.rotations), int(it))
    g, res = solve(q0, theta, aux, scale, eps, cot)
    res = float(res)
    if not np.isfinite(res) or res > solve_tol:
        raise SingularHessianError(
            f"the adjoint solve of the jammed packing did not converge (relative residual "
            f"{res:.3g} > {solve_tol:g}): the state is not a stable minimum, or the Hessian "
            "is singular beyond its translations and rattlers")
    return g


class DifferentiableJam:
    """θ ↦ {"phi", "cell", "Z", "pressure", ...} of the jammed packing of ``counts[t]``
    grains of each template of ``shape_fn(θ)``, with gradients of "phi" and "cell" by
    implicit differentiation (the other entries have zero gradients).

    Each call jams afresh from the same random start (``key``) — or, with
    ``warm_start=True``, from the previous call's jammed state (a continuation as θ
    changes: the same packing followed). ``last`` holds the latest `Jammed`, ``last_theta``
    and ``last_measures`` (floats) its θ and measures.
    """

    def __init__(self, shape_fn: Callable, counts, *, setup: JamSetup, key=None,
                 init: Jammed | None = None, warm_start: bool = False, **solve_kw):
        if key is None and init is None:
            raise ValueError("DifferentiableJam needs a key (random start) or init (a Jammed)")
        self.shape_fn = shape_fn
        self.counts = tuple(int(c) for c in np.asarray(counts).tolist())
        self.setup = setup
        self.key = key
        self.init = init
        self.warm_start = warm_start
        self.solve_kw = solve_kw
        self.last: Jammed | None = None
        self.last_theta = None
        self.last_measures: dict = {}
        self._store: dict = {}
        self._next = itertools.count()

        @jax.custom_vjp
        def f(theta):
            return self._forward(theta)[0]

        def fwd(theta):
            out, jammed = self._forward(theta)
            token = next(self._next)
            self._store[token] = (jammed, theta)
            return out, jnp.asarray(token)

        def bwd(token, cot):
            jammed, theta = self._store.pop(int(token))
            tbar = implicit_vjp(jammed, self.shape_fn, theta,
                                {k: cot[k] for k in ("phi", "cell")}, **self.solve_kw)
            return (tbar,)

        f.defvjp(fwd, bwd)
        self._f = f

    def _forward(self, theta):
        try:
            theta_c = np.asarray(theta)
        except jax.errors.TracerArrayConversionError:
            raise TypeError("DifferentiableJam runs the jamming on the host: call it with a "
                            "concrete θ (under jax.grad is fine, inside jax.jit is not)") from None
        templates = self.shape_fn(jnp.asarray(theta_c))
        init = self.last if (self.warm_start and self.last is not None) else self.init
        # the last packing's buffers: one compiled minimiser for the whole loop over θ
        caps = self.last.contacts.capacities if self.last is not None else None
        jammed = jam(templates, self.counts, setup=self.setup, key=self.key if init is None else None,
                     init=init, capacities=caps)
        if not jammed.converged:
            raise NotJammedError(f"the packing did not jam within {self.setup.max_steps} steps "
                                 f"(residuals {jammed.residual}); raise JamSetup.max_steps or "
                                 "the pressure")
        self.last = jammed
        self.last_theta = theta_c
        from granjax.design.measures import measures

        mm = measures(jammed)
        dtype = jammed.state.x.dtype
        self.last_measures = {k: float(mm[k]) for k in ("phi", "cell", "Z", "pressure")}
        out = {k: jnp.asarray(v, dtype) for k, v in self.last_measures.items()}
        return out, jammed

    def __call__(self, theta) -> dict:
        out = self._f(theta)
        return {**{k: out[k] for k in ("phi", "cell")},
                **{k: jax.lax.stop_gradient(out[k]) for k in ("Z", "pressure")}}


__all__ = ["DifferentiableJam", "NotJammedError", "SingularHessianError", "implicit_vjp"]
