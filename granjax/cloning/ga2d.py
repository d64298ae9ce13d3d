"""Granular cloning in 2D: a DEAP genetic algorithm to target (R, C, A) (§5.1, eq 5.4).

An individual is a closed grain described by n control points in polar form
(r_i, θ_i) about the origin; the grain outline is the periodic cubic spline
through them (`granjax.cloning.spline`). DEAP does variation and selection on
the host; the cost of the whole population is one jit-compiled, vectorised
call (`granjax.cloning.cost.population_cost`), never one Python call per
individual.

Thesis settings (§5.1), all parameters of `GAParams`: 8 points equally spaced
on an ellipse of the target aspect ratio and area 300; population 50; an
individual mutates with probability 0.5, each of its points with probability
0.5, Δr ~ N(0, 1), Δθ ~ N(0, 0.05); crossover of a pair with probability 0.2
swaps boundary points; pairwise tournament (the costlier of a random pair is
eliminated, survivors are duplicated back to 50); stop when the best cost is
below 0.0005 or after 500 generations.
"""

from __future__ import annotations

import dataclasses
import random
import time
from typing import Any

import numpy as np
from deap import base, creator, tools

from granjax.cloning import cost as cost_mod


@dataclasses.dataclass(frozen=True)
class GAParams:
    """Constants of the 2D cloner; defaults are the thesis values (§5.1, eq 5.4)."""

    n_points: int = 8
    """control points of the initial ellipse."""
    area: float = 300.0
    """area of the initial ellipse, length² (the GA's length unit)."""
    population: int = 50
    p_mutate: float = 0.5
    """probability that an individual is mutated in a generation."""
    p_point: float = 0.5
    """probability that each point of a mutated individual moves."""
    sigma_r: float = 1.0
    """std of the radial step Δr, length."""
    sigma_theta: float = 0.05
    """std of the polar step Δθ, rad."""
    p_crossover: float = 0.2
    """probability that a pair of individuals exchanges boundary points."""
    p_swap: float = 0.5
    """probability that each point is swapped in a crossover."""
    corner_ratio_min: float = 0.08
    """corners with r_i / r_max below this are penalised (eq 5.4)."""
    penalty: float = 100.0
    """cost added per sharp corner, for self-intersection and for a bottleneck."""
    bottleneck_distance: float = 7.0
    """opposite control points closer than this make a bottleneck, length."""
    tolerance: float = 0.0005
    """stop when the best cost falls below this."""
    max_generations: int = 500
    n_samples: int = 500
    """points sampled on the spline for descriptors and predicates (§5.1)."""
    geometry_stride: int = 4
    """convexity and self-intersection use every k-th sample (see cloning.cost)."""
    refine_points: int = 0
    """two-stage refinement: after convergence with n_points, resample the best
    outline to this many control points and run again (0 = off)."""

    def __post_init__(self):
        checks = {
            "n_points": (self.n_points >= 4, ">= 4"),
            "area": (self.area > 0, "> 0"),
            "population": (self.population >= 2 and self.population % 2 == 0, "an even number >= 2"),
            "p_mutate": (0 <= self.p_mutate <= 1, "in [0, 1]"),
            "p_point": (0 <= self.p_point <= 1, "in [0, 1]"),
            "p_crossover": (0 <= self.p_crossover <= 1, "in [0, 1]"),
            "p_swap": (0 <= self.p_swap <= 1, "in [0, 1]"),
            "sigma_r": (self.sigma_r >= 0, ">= 0"),
            "sigma_theta": (self.sigma_theta >= 0, ">= 0"),
            "tolerance": (self.tolerance > 0, "> 0"),
            "max_generations": (self.max_generations >= 1, ">= 1"),
            "n_samples": (self.n_samples >= 50, ">= 50"),
            "geometry_stride": (1 <= self.geometry_stride <= self.n_samples // 16, "in [1, n_samples/16]"),
            "refine_points": (self.refine_points == 0 or self.refine_points > self.n_points,
                              "0 or more than n_points"),
        }
        for name, (ok, allowed) in checks.items():
            if not ok:
                raise ValueError(f"GAParams.{name} = {getattr(self, name)!r}: expected {allowed}")


@dataclasses.dataclass
class CloneResult:
    """Outcome of one clone (one GA run)."""

    target: tuple[float, float, float]
    """(R, C, A) asked for."""
    achieved: tuple[float, float, float]
    """(R, C, A) of the best individual, measured on its sampled outline."""
    cost: float
    cost_history: np.ndarray
    """[generations + 1] best cost per generation (entry 0 = initial population)."""
    generations: int
    success: bool
    """best cost below the tolerance (and no penalty term active)."""
    seed: int
    wall_time_s: float
    control_points: np.ndarray
    """[n, 2] Cartesian control points of the best individual (centroid near 0)."""
    outline: np.ndarray
    """[n_samples, 2] the grain outline (spline samples)."""
    params: GAParams

    def template(self, *, scale: float = 1.0, **kwargs):
        """The grain as a `GrainTemplates` (T = 1), outline scaled by ``scale``."""
        from granjax.shape import from_outline

        return from_outline(self.outline * scale, **kwargs)

    def to_dict(self) -> dict[str, Any]:
        return {
            "target": list(self.target), "achieved": list(self.achieved), "cost": self.cost,
            "generations": self.generations, "success": self.success, "seed": self.seed,
            "wall_time_s": self.wall_time_s, "params": dataclasses.asdict(self.params),
        }


def _ensure_creator():
    # DEAP's creator registers classes globally; create them once per process.
    if not hasattr(creator, "GranjaxFitnessMin"):
        creator.create("GranjaxFitnessMin", base.Fitness, weights=(-1.0,))
    if not hasattr(creator, "GranjaxGrain"):
        creator.create("GranjaxGrain", list, fitness=creator.GranjaxFitnessMin)


def initial_control_points(aspect_ratio: float, n_points: int, area: float) -> np.ndarray:
    """[n, 2] polar (r, θ) of n points equally spaced in angle on an ellipse.

    Semi-axes a ≥ b with b/a = A and π a b = ``area`` (§5.1).
    """
    if not 0 < aspect_ratio <= 1:
        raise ValueError(f"target aspect ratio A = {aspect_ratio}: expected 0 < A <= 1")
    a = np.sqrt(area / (np.pi * aspect_ratio))
    b = aspect_ratio * a
    theta = 2 * np.pi * np.arange(n_points) / n_points
    r = a * b / np.sqrt((b * np.cos(theta)) ** 2 + (a * np.sin(theta)) ** 2)
    return np.stack([r, theta], axis=1)


def polar_to_xy(polar: np.ndarray) -> np.ndarray:
    """[..., n, 2] (r, θ) → [..., n, 2] Cartesian."""
    r, th = polar[..., 0], polar[..., 1]
    return np.stack([r * np.cos(th), r * np.sin(th)], axis=-1)


def _mutate(ind, rng: random.Random, params: GAParams):
    for i in range(len(ind)):
        if rng.random() < params.p_point:
            r, th = ind[i]
            ind[i] = [abs(r + rng.gauss(0.0, params.sigma_r)), th + rng.gauss(0.0, params.sigma_theta)]
    return (ind,)


def _crossover(ind1, ind2, rng: random.Random, params: GAParams):
    for i in range(len(ind1)):
        if rng.random() < params.p_swap:
            ind1[i], ind2[i] = ind2[i], ind1[i]
    return ind1, ind2


def _pairwise_tournament(population, rng: random.Random):
    """Random pairs; the costlier of each pair is eliminated; winners are duplicated."""
    order = list(population)
    rng.shuffle(order)
    winners = []
    for a, b in zip(order[0::2], order[1::2]):
        winners.append(a if a.fitness.values[0] <= b.fitness.values[0] else b)
    return [w for w in winners for _ in range(2)]


class _Evaluator:
    """Evaluates the cost of a whole population in one vectorised call."""

    def __init__(self, target, params: GAParams):
        self.target = np.asarray(target, dtype=np.float64)
        self.params = params
        self.fn = cost_mod.population_cost_fn(params)

    def __call__(self, population):
        polar = np.asarray([list(ind) for ind in population], dtype=np.float64)
        xy = polar_to_xy(polar)
        costs, terms = self.fn(xy, self.target)
        costs = np.asarray(costs)
        for ind, c in zip(population, costs):
            ind.fitness.values = (float(c),)
        return costs, {k: np.asarray(v) for k, v in terms.items()}

    def outline(self, polar) -> np.ndarray:
        """[n_samples, 2] the grain outline of one individual (spline samples)."""
        _, terms = self.fn(polar_to_xy(np.asarray(polar))[None], self.target)
        return np.asarray(terms["samples"][0])


def _run_ga(target, start_polar, params: GAParams, rng: random.Random, history: list):
    _ensure_creator()
    evaluate = _Evaluator(target, params)
    pop = [creator.GranjaxGrain([list(p) for p in start_polar]) for _ in range(params.population)]
    toolbox = base.Toolbox()
    toolbox.register("mutate", _mutate, rng=rng, params=params)
    toolbox.register("mate", _crossover, rng=rng, params=params)
    costs, terms = evaluate(pop)
    history.append(float(costs.min()))
    best = int(np.argmin(costs))
    best_ind, best_terms = toolbox.clone(pop[best]), {k: v[best] for k, v in terms.items()}
    gens = 0
    while history[-1] >= params.tolerance and gens < params.max_generations:
        gens += 1
        offspring = [toolbox.clone(ind) for ind in _pairwise_tournament(pop, rng)]
        rng.shuffle(offspring)
        for a, b in zip(offspring[0::2], offspring[1::2]):
            if rng.random() < params.p_crossover:
                toolbox.mate(a, b)
        for ind in offspring:
            if rng.random() < params.p_mutate:
                toolbox.mutate(ind)
        pop = offspring
        costs, terms = evaluate(pop)
        best = int(np.argmin(costs))
        if costs[best] <= best_ind.fitness.values[0]:
            best_ind, best_terms = toolbox.clone(pop[best]), {k: v[best] for k, v in terms.items()}
        history.append(float(best_ind.fitness.values[0]))
    return np.asarray(list(best_ind)), best_terms, gens


def clone_2d(target, *, key: int | Any, **ga_params) -> CloneResult:
    """Clone a 2D grain with target (R, C, A) by the GA of §5.1.

    Args:
      target: (R, C, A), each in (0, 1].
      key: an int seed or a JAX PRNG key (its first word seeds the host RNG).
      **ga_params: overrides of `GAParams` fields.

    Returns a `CloneResult`; a target the GA cannot reach within
    ``max_generations`` ends with ``success=False`` (never an exception).
    """
    params = GAParams(**ga_params)
    target = tuple(float(t) for t in target)
    if len(target) != 3 or not all(0 < t <= 1 for t in target):
        raise ValueError(f"target (R, C, A) = {target}: expected three values in (0, 1]")
    seed = _seed_of(key)
    rng = random.Random(seed)
    t0 = time.perf_counter()
    history: list[float] = []
    start = initial_control_points(target[2], params.n_points, params.area)
    best, terms, gens = _run_ga(target, start, params, rng, history)
    if params.refine_points and history[-1] < params.tolerance:
        dense = _resample(terms["samples"], params.refine_points)
        polar = np.stack([np.linalg.norm(dense, axis=1), np.unwrap(np.arctan2(dense[:, 1], dense[:, 0]))], 1)
        fine = dataclasses.replace(params, n_points=params.refine_points, refine_points=0,
                                   sigma_r=params.sigma_r / 2)
        best, terms, g2 = _run_ga(target, polar, fine, rng, history)
        gens += g2
    xy = polar_to_xy(best)
    outline = np.asarray(terms["samples"])
    achieved = (float(terms["R"]), float(terms["C"]), float(terms["A"]))
    penalties = float(terms["n_sharp"]) + float(terms["self_intersecting"]) + float(terms["bottleneck"])
    return CloneResult(
        target=target, achieved=achieved, cost=history[-1], cost_history=np.asarray(history),
        generations=gens, success=bool(history[-1] < params.tolerance and penalties == 0),
        seed=seed, wall_time_s=time.perf_counter() - t0, control_points=xy, outline=outline,
        params=params,
    )


def _resample(outline: np.ndarray, n: int) -> np.ndarray:
    """n points equally spaced in arc length along a closed outline [m, 2]."""
    closed = np.vstack([outline, outline[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    t = np.arange(n) * s[-1] / n
    return np.stack([np.interp(t, s, closed[:, k]) for k in range(2)], axis=1)


def _seed_of(key) -> int:
    if isinstance(key, (int, np.integer)):
        return int(key)
    import jax

    data = np.asarray(jax.random.key_data(key)) if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) else np.asarray(key)
    return int(data.ravel()[-1]) & 0x7FFFFFFF
