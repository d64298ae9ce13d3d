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
from granjax.io.config import check_fields, param


@dataclasses.dataclass(frozen=True)
class GAParams:
    """Constants of the 2D cloner; defaults are the thesis values (§5.1, eq 5.4).

    The ``ga:`` section of the ``rca_sweep`` job; lengths are in the GA's unit
    (the initial ellipse has area ``area``).
    """

    n_points: int = param(8, ge=4, help="control points of the initial ellipse")
    area: float = param(300.0, gt=0, help="area of the initial ellipse, length^2 (the GA's length unit)")
    population: int = param(50, ge=2, help="individuals (an even number)")
    p_mutate: float = param(0.5, ge=0, le=1, help="probability that an individual is mutated in a generation")
    p_point: float = param(0.5, ge=0, le=1, help="probability that each point of a mutated individual moves")
    sigma_r: float = param(1.0, ge=0, help="std of the radial step dr, length")
    sigma_theta: float = param(0.05, ge=0, unit="rad", help="std of the polar step dtheta")
    p_crossover: float = param(0.2, ge=0, le=1,
                               help="probability that a pair of individuals exchanges boundary points")
    p_swap: float = param(0.5, ge=0, le=1, help="probability that each point is swapped in a crossover")
    corner_ratio_min: float = param(0.08, help="corners with r_i / r_max below this are penalised (eq 5.4)")
    penalty: float = param(100.0, help="cost added per sharp corner, for self-intersection and for a bottleneck")
    bottleneck_distance: float = param(7.0, help="opposite control points closer than this make a "
                                                 "bottleneck, length")
    tolerance: float = param(0.0005, gt=0, help="stop when the best cost falls below this")
    max_generations: int = param(500, ge=1, help="generation limit")
    n_samples: int = param(500, ge=50, help="points sampled on the spline for descriptors and predicates (§5.1)")
    geometry_stride: int = param(4, ge=1, help="convexity and self-intersection use every k-th sample "
                                               "(at most n_samples / 16; see cloning.cost)")
    refine_points: int = param(0, ge=0, help="two-stage refinement: after convergence with n_points, resample "
                                             "the best outline to this many control points and run again "
                                             "(0 = off)")
    patience: int = param(0, ge=0, help="stop a GA whose best cost has not decreased in this many "
                                        "generations (0 = off, the thesis: every unconverged GA runs "
                                        "max_generations)")

    def __post_init__(self):
        check_fields(self)
        checks = {
            "population": (self.population % 2 == 0, "an even number >= 2"),
            "geometry_stride": (self.geometry_stride <= self.n_samples // 16, "in [1, n_samples/16]"),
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
    evaluations: int = 0
    """individuals whose cost was computed (offspring untouched by variation keep theirs)."""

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


def ensure_creator():
    """DEAP's fitness and individual classes (its creator registers classes globally:
    created once per process)."""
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


def mutate(ind, rng: random.Random, params: GAParams):
    """§5.1 mutation, in place: each control point moves with probability ``p_point`` by
    Gaussian steps (σ_r, σ_θ); radii are reflected at 0."""
    for i in range(len(ind)):
        if rng.random() < params.p_point:
            r, th = ind[i]
            ind[i] = [abs(r + rng.gauss(0.0, params.sigma_r)), th + rng.gauss(0.0, params.sigma_theta)]
    return (ind,)


def crossover(ind1, ind2, rng: random.Random, params: GAParams):
    """§5.1 mating, in place: each position's control points are swapped between the two
    parents with probability ``p_swap``."""
    for i in range(len(ind1)):
        if rng.random() < params.p_swap:
            ind1[i], ind2[i] = ind2[i], ind1[i]
    return ind1, ind2


def _copy(ind):
    """Copy of an individual (points, fitness and its measured terms): what
    ``toolbox.clone`` (deepcopy) does for this representation, ~10x faster."""
    new = creator.GranjaxGrain([p[:] for p in ind])
    if ind.fitness.valid:
        new.fitness.values = ind.fitness.values
        new.terms = ind.terms
    return new


def _pairwise_tournament(population, rng: random.Random):
    """Random pairs; the costlier of each pair is eliminated; winners are duplicated."""
    order = list(population)
    rng.shuffle(order)
    winners = []
    for a, b in zip(order[0::2], order[1::2]):
        winners.append(a if a.fitness.values[0] <= b.fitness.values[0] else b)
    return [w for w in winners for _ in range(2)]


#: Individuals per cost call: a batch is cut into calls of the largest size
#: it fills, the rest padded up to the smallest, so a whole sweep (whose
#: batch shrinks as GAs finish) compiles at most len(CALL_SIZES) shapes
#: instead of one per batch size, and pads fewer than 64 individuals.
CALL_SIZES = (64, 128)


def evaluate_population(fn, populations, targets):
    """Cost of several lists of individuals in vectorised calls of a few fixed sizes.

    ``populations``: list of K lists of individuals (equal control-point
    count; a list may be empty); ``targets``: [K, 3]. Sets each
    individual's fitness and ``terms`` (its R, C, A, penalty flags and
    outline samples). All calls are dispatched before any result is read,
    so the host and the device overlap.
    """
    sizes = [len(p) for p in populations]
    total = sum(sizes)
    if total == 0:
        return
    polar = np.asarray([list(ind) for pop in populations for ind in pop], dtype=np.float64)
    tgt = np.repeat(np.asarray(targets, dtype=np.float64).reshape(-1, 3), sizes, axis=0)
    xy = polar_to_xy(polar)
    calls, o = [], 0
    while o < total:
        # The largest call size that the remainder fills, else the smallest
        # one that holds it: padding stays below the smallest size.
        left = total - o
        size = max([c for c in CALL_SIZES if c <= left], default=CALL_SIZES[0])
        n = min(left, size)
        idx = np.minimum(np.arange(o, o + size), total - 1)  # pad with the last individual
        calls.append((n, fn(xy[idx], tgt[idx])))
        o += n
    costs = np.concatenate([np.asarray(c)[:n] for n, (c, _) in calls])
    terms = {k: np.concatenate([np.asarray(t[k])[:n] for n, (_, t) in calls]) for k in calls[0][1][1]}
    inds = [ind for pop in populations for ind in pop]
    for i, ind in enumerate(inds):
        ind.fitness.values = (float(costs[i]),)
        ind.terms = {k: v[i] for k, v in terms.items()}


class GARun:
    """The state of one GA (one target), advanced in lockstep with others."""

    def __init__(self, index, target, start_polar, params: GAParams, rng: random.Random,
                 history: list, generations_before: int = 0, wall: float = 0.0):
        self.index = index
        self.target = np.asarray(target, dtype=np.float64)
        self.params = params
        self.rng = rng
        self.history = history
        self.toolbox = base.Toolbox()
        self.toolbox.register("mutate", mutate, rng=rng, params=params)
        self.toolbox.register("mate", crossover, rng=rng, params=params)
        self.pop = [creator.GranjaxGrain([list(p) for p in start_polar])
                    for _ in range(params.population)]
        self.best = None
        self.generations = -1  # the evaluation of the initial population makes it 0
        self.generations_before = generations_before  # of an earlier stage (refinement)
        self.wall = wall
        self.evaluations = 0
        self.n_points = len(start_polar)

    @property
    def converged(self) -> bool:
        return self.generations >= 0 and self.history[-1] < self.params.tolerance

    @property
    def stalled(self) -> bool:
        """No decrease of the best cost in the last ``patience`` generations."""
        k = self.params.patience
        return bool(k) and self.generations >= k and not self.history[-1] < self.history[-1 - k]

    @property
    def done(self) -> bool:
        return self.generations >= 0 and (self.converged or self.stalled
                                          or self.generations >= self.params.max_generations)

    def propose(self):
        """Offspring of the current population (selection, crossover, mutation).

        An offspring that neither crossover nor mutation touched keeps its
        parent's cost (DEAP's ``invalid_ind`` rule), so only changed
        individuals are evaluated again: the cost is a deterministic function
        of the control points, so the GA's decisions are those of
        re-evaluating everyone, up to rounding of the batch (~1e-16).
        """
        if self.generations < 0:
            return self.pop
        offspring = [_copy(ind) for ind in _pairwise_tournament(self.pop, self.rng)]
        self.rng.shuffle(offspring)
        for a, b in zip(offspring[0::2], offspring[1::2]):
            if self.rng.random() < self.params.p_crossover:
                self.toolbox.mate(a, b)
                del a.fitness.values, b.fitness.values
        for ind in offspring:
            if self.rng.random() < self.params.p_mutate:
                self.toolbox.mutate(ind)
                if ind.fitness.valid:
                    del ind.fitness.values
        return offspring

    def accept(self, offspring):
        self.pop = offspring
        self.generations += 1
        costs = [ind.fitness.values[0] for ind in offspring]
        k = int(np.argmin(costs))
        if self.best is None or costs[k] <= self.best.fitness.values[0]:
            self.best = _copy(offspring[k])
        self.history.append(float(self.best.fitness.values[0]))


def _run_stream(runs, fn_of, pool: int, on_done, stop=None):
    """Advance up to ``pool`` GAs a generation at a time, one cost call per generation.

    ``runs`` is an iterator of `GARun`; a finished GA is handed to
    ``on_done(run)``, which may return a follow-up run (the refinement
    stage) that joins the pool; the pool is refilled from ``runs``, so the
    cost calls stay full while GAs finish. ``fn_of(params)`` gives the cost
    function of a run. Each generation's wall time is shared among the
    active GAs in proportion to the individuals evaluated for each. When
    ``stop()`` turns true the stream returns at once; unfinished GAs are
    dropped (a rerun with the same seed repeats them exactly).
    """
    runs = iter(runs)
    active: list[GARun] = []
    while stop is None or not stop():
        while len(active) < pool:
            nxt = next(runs, None)
            if nxt is None:
                break
            active.append(nxt)
        if not active:
            return
        t0 = time.perf_counter()
        proposals = [r.propose() for r in active]
        todo = [[ind for ind in prop if not ind.fitness.valid] for prop in proposals]
        # One group per control-point count (the refinement stage has more).
        for n in sorted({r.n_points for r in active}):
            group = [i for i, r in enumerate(active) if r.n_points == n]
            evaluate_population(fn_of(active[group[0]].params), [todo[i] for i in group],
                      [active[i].target for i in group])
        dt = time.perf_counter() - t0
        work = np.asarray([len(t) for t in todo], dtype=np.float64)
        share = work / work.sum() if work.sum() > 0 else np.full(len(active), 1 / len(active))
        still = []
        for r, prop, w, t in zip(active, proposals, share, todo):
            r.accept(prop)
            r.wall += dt * w
            r.evaluations += len(t)
            if r.done:
                follow = on_done(r)
                if follow is not None:
                    still.append(follow)
            else:
                still.append(r)
        active = still


def clone_2d(target, *, key: int | Any, **ga_params) -> CloneResult:
    """Clone a 2D grain with target (R, C, A) by the GA of §5.1.

    Args:
      target: (R, C, A), each in (0, 1].
      key: an int seed or a JAX PRNG key (its last word seeds the host RNG).
      **ga_params: overrides of `GAParams` fields.

    Returns a `CloneResult`; a target the GA cannot reach within
    ``max_generations`` ends with ``success=False`` (never an exception).
    """
    return clone_batch([target], seeds=[seed_of(key)], **ga_params)[0]


def clone_batch(targets, *, seeds, **ga_params) -> list[CloneResult]:
    """Clone one grain per target, all GAs advanced in lockstep.

    Each generation evaluates the populations of every unfinished GA in one
    vectorised cost call, so K clones cost far less than K separate runs.
    GA k has its own host RNG seeded with ``seeds[k]``; its grain equals
    ``clone_2d(targets[k], key=seeds[k])``: an individual's cost depends on
    its batch only through rounding (~1e-16 relative), which does not change
    the GA's decisions except in an exact tie (checked by a test).
    ``wall_time_s`` of each result is its share of the batch's wall time
    (each generation's time split by the individuals evaluated per GA).
    """
    out: dict[int, CloneResult] = {}
    clone_stream(targets, seeds=seeds, pool=max(1, len(targets)),
                 on_result=lambda k, res: out.__setitem__(k, res), **ga_params)
    return [out[k] for k in range(len(targets))]


def check_targets(targets, seeds):
    """Validated (targets as (R, C, A) float tuples, seeds as ints), one seed per target."""
    targets = [tuple(float(t) for t in tgt) for tgt in targets]
    seeds = [int(s) for s in seeds]
    if len(seeds) != len(targets):
        raise ValueError(f"clone_batch: {len(targets)} targets but {len(seeds)} seeds")
    for tgt in targets:
        if len(tgt) != 3 or not all(0 < t <= 1 for t in tgt):
            raise ValueError(f"target (R, C, A) = {tgt}: expected three values in (0, 1]")
    return targets, seeds


def clone_stream(targets, *, seeds, pool: int = 64, on_result=None, stop=None, **ga_params) -> None:
    """Clone one grain per target with at most ``pool`` GAs in lockstep at a time.

    As GAs finish, the next targets start, so every generation's cost calls
    stay full. ``on_result(k, CloneResult)`` is called as clone k finishes
    (not in target order). Clone k equals ``clone_2d(targets[k], key=seeds[k])``
    (see `clone_batch`). ``stop``: optional callable checked every
    generation; when it returns true, the stream ends and the clones not yet
    finished are not reported.
    """
    params = GAParams(**ga_params)
    targets, seeds = check_targets(targets, seeds)
    clone_items(zip(range(len(targets)), targets, seeds), params, pool, on_result, stop)


def clone_items(items, params: GAParams, pool: int, on_result, stop) -> None:
    """`clone_stream` over an iterator of (k, target, seed), read lazily.

    The iterator is advanced only when the pool has room, so a worker
    process can draw its targets from a shared queue (`clone_library`'s
    ``workers``).
    """
    if pool < 1:
        raise ValueError(f"clone_stream: pool = {pool}, expected >= 1")
    ensure_creator()
    fine = None
    if params.refine_points:
        fine = dataclasses.replace(params, n_points=params.refine_points, refine_points=0,
                                   sigma_r=params.sigma_r / 2)

    def fn_of(p):
        return cost_mod.population_cost_fn(p)

    def starts():
        for k, tgt, seed in items:
            r = GARun(k, tgt, initial_control_points(tgt[2], params.n_points, params.area), params,
                     random.Random(seed), [])
            r.key = (tuple(tgt), int(seed))
            yield r

    def done(r: GARun):
        if fine is not None and r.params is params and r.converged:
            dense = _resample(r.best.terms["samples"], params.refine_points)
            polar = np.stack([np.linalg.norm(dense, axis=1),
                              np.unwrap(np.arctan2(dense[:, 1], dense[:, 0]))], 1)
            # The refined stage starts over with its own tolerance check, so
            # the coarse stage's final cost is dropped from its history.
            r2 = GARun(r.index, r.target, polar, fine, r.rng, r.history,
                      generations_before=r.generations, wall=r.wall)
            r2.evaluations = r.evaluations
            r2.key = r.key
            return r2
        if on_result is not None:
            on_result(r.index, _result(r, r.key[0], r.key[1], params))
        return None

    _run_stream(starts(), fn_of, pool, done, stop)


def _result(r: GARun, target, seed, params: GAParams) -> CloneResult:
    t = r.best.terms
    penalties = float(t["n_sharp"]) + float(t["self_intersecting"]) + float(t["bottleneck"])
    return CloneResult(
        target=target, achieved=(float(t["R"]), float(t["C"]), float(t["A"])),
        cost=r.history[-1], cost_history=np.asarray(r.history),
        generations=r.generations_before + r.generations,
        success=bool(r.history[-1] < r.params.tolerance and penalties == 0), seed=seed,
        wall_time_s=r.wall, control_points=polar_to_xy(np.asarray(list(r.best))),
        outline=np.asarray(t["samples"]), params=params, evaluations=r.evaluations,
    )


def _resample(outline: np.ndarray, n: int) -> np.ndarray:
    """n points equally spaced in arc length along a closed outline [m, 2]."""
    closed = np.vstack([outline, outline[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    t = np.arange(n) * s[-1] / n
    return np.stack([np.interp(t, s, closed[:, k]) for k in range(2)], axis=1)


def seed_of(key) -> int:
    """An integer seed from an int or a JAX PRNG key."""
    if isinstance(key, (int, np.integer)):
        return int(key)
    import jax

    data = np.asarray(jax.random.key_data(key)) if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) else np.asarray(key)
    return int(data.ravel()[-1]) & 0x7FFFFFFF
