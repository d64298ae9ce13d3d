"""Shape optimisation with one interface: `optimize(objective, space, method=...)`.

A `Space` is a box of shape parameters θ (a family's parameters, or latent coordinates kept in
the ±4 box where decoded grains are physical) with an ``evaluate(θ) -> dict`` of measures — for
jammed packings a `granjax.design.implicit.DifferentiableJam`, whose "phi" is differentiable.
An `Objective` maximises, minimises or targets one measure. Methods:

* ``"gradient"``: optax (Adam) on θ through the implicit gradient, projected onto the box;
  each step is one forward jam + one adjoint solve (the jam warm-starts from the last one);
* ``"ga"``: DEAP's real-coded GA in the box (blend crossover, Gaussian mutation,
  tournament selection), fitness = a full evaluation per individual, a generation's new
  individuals handed to the space as one batch (`Space.evaluate_many`);
* ``"surrogate"``: sample the box (a Sobol design), fit a Gaussian process (tinygp, RBF
  kernel with fitted length scales) to the evaluations, evaluate the maximiser of its upper
  confidence bound, refit, repeat (SPEC O3's loop).

Every method counts full evaluations (simulations) so that they are compared at equal budgets,
and returns an `OptResult` with the history.
"""

from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class Objective:
    """Maximise, minimise or hit a target of one measure (``measure`` a key of evaluate's dict)."""

    measure: str = "phi"
    goal: str = "max"
    """"max", "min" or "target"."""
    target: float | None = None

    def __post_init__(self):
        if self.goal not in ("max", "min", "target"):
            raise ValueError(f"Objective.goal = {self.goal!r}: expected 'max', 'min' or 'target'")
        if (self.goal == "target") != (self.target is not None):
            raise ValueError("Objective: a target is given exactly when goal = 'target'")

    def loss(self, value):
        """The quantity minimised: −v, v or (v − target)²."""
        if self.goal == "max":
            return -value
        if self.goal == "min":
            return value
        return (value - self.target) ** 2


@dataclass
class Space:
    """A box lower ≤ θ ≤ upper of shape parameters and the evaluation of a θ."""

    evaluate: Callable
    """θ [k] → dict of measures (jnp scalars; differentiable where the method needs it)."""
    lower: np.ndarray
    upper: np.ndarray
    differentiable: bool = True
    """False: ``evaluate`` has no gradient (e.g. pluviation, `design.surrogate.pluviation_space`);
    the gradient method refuses it."""
    evaluate_batch: Callable | None = None
    """θs [m, k] → [m] dicts of measures in one call (e.g. one batched engine run); the GA
    evaluates each generation's new individuals with it. None: ``evaluate`` one by one."""

    def __post_init__(self):
        self.lower = np.atleast_1d(np.asarray(self.lower, float))
        self.upper = np.atleast_1d(np.asarray(self.upper, float))
        if self.lower.shape != self.upper.shape or np.any(self.lower >= self.upper):
            raise ValueError(f"Space: need lower < upper elementwise, got {self.lower}, {self.upper}")

    @property
    def dim(self) -> int:
        return int(self.lower.shape[0])

    def clip(self, theta):
        return np.clip(np.asarray(theta, float), self.lower, self.upper)

    def evaluate_many(self, thetas) -> list:
        """[m] dicts of measures of θs [m, k]: one `evaluate_batch` call, or `evaluate` each."""
        thetas = [np.asarray(t, float) for t in thetas]
        if not thetas:
            return []
        if self.evaluate_batch is not None:
            out = list(self.evaluate_batch(np.stack(thetas)))
            if len(out) != len(thetas):
                raise ValueError(f"Space.evaluate_batch returned {len(out)} results for "
                                 f"{len(thetas)} parameter vectors")
            return out
        return [self.evaluate(jnp.asarray(t)) for t in thetas]


@dataclass
class OptResult:
    """The best θ found, its objective value and measures, and every evaluation made."""

    theta: np.ndarray
    value: float
    measures: dict
    method: str
    history: list = field(default_factory=list)
    """[{"theta", "value", "measures", "evaluations", "wall_s"}] in the order made; the
    gradient method adds "gradient", that of the loss (−value for goal max) at θ."""
    evaluations: int = 0
    wall_time_s: float = 0.0


def _scalar(m: dict) -> dict:
    return {k: float(np.asarray(v)) for k, v in m.items() if np.ndim(np.asarray(v)) == 0}


class _Tracker:
    def __init__(self, objective: Objective, space: Space, method: str):
        self.objective, self.space, self.method = objective, space, method
        self.history, self.t0 = [], time.perf_counter()
        self.best = None

    def record(self, theta, measures, gradient=None):
        m = _scalar(measures)
        value = m[self.objective.measure]
        row = {"theta": np.asarray(theta, float).tolist(), "value": value, "measures": m,
               "evaluations": len(self.history) + 1, "wall_s": time.perf_counter() - self.t0}
        if gradient is not None:
            row["gradient"] = np.asarray(gradient, float).tolist()  # of the loss
        self.history.append(row)
        loss = float(self.objective.loss(value))
        if self.best is None or loss < self.best[0]:
            self.best = (loss, row)
        return loss

    def result(self) -> OptResult:
        _, row = self.best
        return OptResult(theta=np.asarray(row["theta"]), value=row["value"], measures=row["measures"],
                         method=self.method, history=self.history, evaluations=len(self.history),
                         wall_time_s=time.perf_counter() - self.t0)


def _gradient(objective, space, *, theta0, budget, learning_rate, tracker):
    import optax

    theta = jnp.asarray(space.clip(theta0 if theta0 is not None else 0.5 * (space.lower + space.upper)))
    opt = optax.adam(learning_rate)
    state = opt.init(theta)
    for _ in range(budget):
        def loss_fn(th):
            m = space.evaluate(th)
            return objective.loss(m[objective.measure]), m

        (_, m), g = jax.value_and_grad(loss_fn, has_aux=True)(theta)
        if not np.all(np.isfinite(np.asarray(g))):
            raise FloatingPointError(f"the objective's gradient at θ = {np.asarray(theta).tolist()} "
                                     f"is not finite: {np.asarray(g).tolist()}")
        tracker.record(theta, m, gradient=g)
        updates, state = opt.update(g, state, theta)
        theta = jnp.asarray(space.clip(optax.apply_updates(theta, updates)))


def _ga(objective, space, *, budget, population, seed, sigma, tracker):
    """DEAP's operators on real vectors in the box: blend crossover (α = 0.5), Gaussian
    mutation (σ × the box width, each coordinate with probability 1/k), tournament selection
    (size 3), (μ + λ) survival; each new individual costs one evaluation, a revisited θ none;
    a generation's new individuals are evaluated as one batch (`Space.evaluate_many`)."""
    from deap import base, creator, tools

    if not hasattr(creator, "GranjaxDesignFitness"):
        creator.create("GranjaxDesignFitness", base.Fitness, weights=(-1.0,))
        creator.create("GranjaxDesignIndividual", list, fitness=creator.GranjaxDesignFitness)
    random.seed(seed)  # DEAP's operators draw from the random module
    width = space.upper - space.lower
    seen = {}

    def evaluate(inds):
        """Fitness of every individual: the unseen ones (in order, as many as the budget has
        left; the rest get none) evaluated as one batch (`Space.evaluate_many`)."""
        todo, keys = [], []
        for ind in inds:
            key = tuple(np.round(ind, 12))
            if key not in seen and key not in keys and \
                    len(tracker.history) + len(todo) < budget:
                todo.append(ind)
                keys.append(key)
        for ind, key, m in zip(todo, keys, space.evaluate_many([list(i) for i in todo])):
            seen[key] = tracker.record(list(ind), m)
        for ind in inds:
            key = tuple(np.round(ind, 12))
            if key in seen:
                ind.fitness.values = (seen[key],)

    def fresh(values):
        return creator.GranjaxDesignIndividual(list(space.clip(values)))

    pop = [fresh(space.lower + width * np.asarray([random.random() for _ in range(space.dim)]))
           for _ in range(population)]
    evaluate(pop)
    pop = [ind for ind in pop if ind.fitness.valid]
    while len(tracker.history) < budget:
        parents = [creator.GranjaxDesignIndividual(p) for p in tools.selTournament(pop, len(pop), 3)]
        for a, b in zip(parents[::2], parents[1::2]):
            tools.cxBlend(a, b, 0.5)
        children = []
        for c in parents:
            tools.mutGaussian(c, 0.0, list(sigma * width), 1.0 / space.dim)
            children.append(fresh(c))
        evaluate(children)
        children = [c for c in children if c.fitness.valid]
        pop = sorted(pop + children, key=lambda i: i.fitness.values[0])[:population]


def _sobol(n, dim, seed):
    from scipy.stats import qmc

    return qmc.Sobol(dim, scramble=True, seed=seed).random(n)


def fit_gp(x, y, *, noise: float = 1e-6, steps: int = 300, y_var=None):
    """A Gaussian process (tinygp, RBF kernel with one length scale per coordinate) fitted to
    points x [n, k] in the unit box and values y [n] by maximising the marginal likelihood over
    (amplitude, length scales, noise, mean) with ``steps`` Adam steps. ``y_var`` [n]: a known
    variance of each value (e.g. the squared standard error of a mean over seeds), added to
    the learned noise. Returns a jitted predict(xs [m, k]) -> (mean [m], std [m]) of the
    latent function, differentiable in xs."""
    import optax
    import tinygp

    x = jnp.asarray(x, jnp.float64)
    y = jnp.asarray(y, jnp.float64)
    ym, ys = float(jnp.mean(y)), float(jnp.std(y)) or 1.0
    yn = (y - ym) / ys
    known = 0.0 if y_var is None else jnp.asarray(y_var, jnp.float64) / ys**2

    def kernel(p):
        # one length scale per coordinate (ARD): the inputs scaled, an isotropic RBF on them
        return jnp.exp(p["log_amp"]) * tinygp.transforms.Linear(
            jnp.exp(-p["log_scale"]), tinygp.kernels.ExpSquared())

    def nll(p):
        gp = tinygp.GaussianProcess(kernel(p), x, diag=jnp.exp(p["log_noise"]) + noise + known,
                                    mean=p["mean"])
        return -gp.log_probability(yn)

    p0 = {"log_amp": jnp.zeros(()), "log_scale": jnp.full((x.shape[1],), math.log(0.3)),
          "log_noise": jnp.asarray(math.log(1e-4)), "mean": jnp.zeros(())}
    opt = optax.adam(0.05)

    @jax.jit
    def fit(p):
        def body(carry, _):
            p, state = carry
            upd, state = opt.update(jax.grad(nll)(p), state)
            return (optax.apply_updates(p, upd), state), None

        (p, _), _ = jax.lax.scan(body, (p, opt.init(p)), None, length=steps)
        return p

    p = fit(p0)
    k = kernel(p)
    diag = (jnp.exp(p["log_noise"]) + noise + known) * jnp.ones(x.shape[0])
    chol = jnp.linalg.cholesky(k(x, x) + jnp.diag(diag))
    alpha = jax.scipy.linalg.cho_solve((chol, True), yn - p["mean"])
    amp = jnp.exp(p["log_amp"])

    @jax.jit
    def predict(xs):
        xs = jnp.atleast_2d(jnp.asarray(xs, jnp.float64))
        ks = k(xs, x)  # [m, n]
        v = jax.scipy.linalg.solve_triangular(chol, ks.T, lower=True)
        var = jnp.maximum(amp - jnp.sum(v * v, axis=0), 0.0)
        return (p["mean"] + ks @ alpha) * ys + ym, jnp.sqrt(var) * ys

    predict.params = p
    predict.nll = float(nll(p))
    return predict


def _ascend(predict, z, kappa, steps: int = 50, lr: float = 0.01):
    """Projected gradient ascent in the unit box on the upper confidence bound μ + κσ."""
    ucb = lambda z: (lambda m, s: (m + kappa * s)[0])(*predict(z[None]))

    @jax.jit
    def run(z):
        return jax.lax.fori_loop(0, steps, lambda _, z: jnp.clip(z + lr * jax.grad(ucb)(z), 0.0, 1.0), z)

    return run(z)


def _surrogate(objective, space, *, budget, n_init, seed, kappa, tracker):
    width = space.upper - space.lower
    u = _sobol(n_init, space.dim, seed)
    xs, losses = [], []
    for ui in u[:budget]:
        th = space.lower + width * ui
        losses.append(tracker.record(th, space.evaluate(jnp.asarray(th))))
        xs.append(ui)
    rng = np.random.default_rng(seed)
    while len(tracker.history) < budget:
        predict = fit_gp(np.asarray(xs), -np.asarray(losses))  # model the reward −loss
        cand = np.concatenate([rng.random((2048, space.dim)), np.asarray(xs)], 0)
        mu, sd = predict(cand)
        ucb = np.asarray(mu + kappa * sd)
        # the best candidate, refined by a few projected gradient-ascent steps on the bound
        z = _ascend(predict, jnp.asarray(cand[int(np.argmax(ucb))]), kappa)
        th = space.lower + width * np.asarray(z)
        losses.append(tracker.record(th, space.evaluate(jnp.asarray(th))))
        xs.append(np.asarray(z))


def optimize(objective: Objective, space: Space, *, method: str = "gradient", budget: int = 20,
             theta0=None, learning_rate: float = 0.02, population: int = 8, seed: int = 0,
             sigma: float = 0.1, n_init: int | None = None, kappa: float = 2.0) -> OptResult:
    """Optimise ``objective`` over ``space`` with ``budget`` full evaluations.

    ``method``: "gradient" (``theta0``, ``learning_rate``), "ga" (``population``,
    ``sigma`` of the mutation as a fraction of the box, ``seed``) or "surrogate"
    (``n_init`` Sobol points, default 2 k + 2; ``kappa`` of the upper confidence bound).
    """
    if budget < 1:
        raise ValueError(f"optimize: budget must be >= 1, got {budget}")
    tracker = _Tracker(objective, space, method)
    if method == "gradient":
        if not space.differentiable:
            raise ValueError("optimize: method 'gradient' needs a differentiable space; this "
                             "one's evaluate has no gradient (pluviation is random over seeds): "
                             "use 'ga' or 'surrogate', or a PackingSurrogate's expected()")
        _gradient(objective, space, theta0=theta0, budget=budget, learning_rate=learning_rate,
                  tracker=tracker)
    elif method == "ga":
        if population < 2:
            raise ValueError(f"optimize: population must be >= 2, got {population}")
        _ga(objective, space, budget=budget, population=population, seed=seed, sigma=sigma,
            tracker=tracker)
    elif method == "surrogate":
        n0 = n_init if n_init is not None else 2 * space.dim + 2
        _surrogate(objective, space, budget=budget, n_init=n0, seed=seed, kappa=kappa,
                   tracker=tracker)
    else:
        raise ValueError(f"optimize: method {method!r}: expected 'gradient', 'ga' or 'surrogate'")
    return tracker.result()


__all__ = ["Objective", "OptResult", "Space", "fit_gp", "optimize"]
