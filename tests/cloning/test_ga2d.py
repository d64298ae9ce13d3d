"""2D cloner (§5.1, eq 5.4): cost terms, variation operators, convergence, failure, reproducibility."""

import random

import numpy as np
import pytest

from granjax.cloning import GAParams, ShapeLibrary, clone_2d, clone_batch, clone_library, clone_stream
from granjax.cloning.cost import population_cost_fn
from granjax.cloning.ga2d import (crossover, ensure_creator, evaluate_population, mutate, GARun, initial_control_points,
                                 polar_to_xy)
from granjax.shape import descriptors2d as d2


def _cost(xy, target, **kw):
    f = population_cost_fn(GAParams(**kw))
    c, terms = f(np.asarray(xy, dtype=np.float64)[None], np.asarray(target, dtype=np.float64))
    return float(c[0]), {k: np.asarray(v)[0] for k, v in terms.items()}


def test_initial_ellipse_has_target_area_and_aspect():
    p = initial_control_points(0.5, 8, 300.0)
    xy = polar_to_xy(p)
    # 8 points on the ellipse b/a = 0.5, πab = 300: the points lie exactly on it.
    a = np.sqrt(300 / (np.pi * 0.5))
    b = 0.5 * a
    np.testing.assert_allclose((xy[:, 0] / a) ** 2 + (xy[:, 1] / b) ** 2, 1.0, rtol=1e-12)


def test_cost_is_squared_error_of_measured_descriptors():
    xy = polar_to_xy(initial_control_points(0.6, 8, 300.0))
    c0, t = _cost(xy, (0.5, 0.9, 0.4))
    # No penalty is active on the smooth initial ellipse, so the cost is exactly
    # the sum of squared descriptor errors (eq 5.4), up to float rounding.
    assert t["n_sharp"] == 0 and not t["self_intersecting"] and not t["bottleneck"]
    expected = (t["R"] - 0.5) ** 2 + (t["C"] - 0.9) ** 2 + (t["A"] - 0.4) ** 2
    assert c0 == pytest.approx(expected, rel=1e-9, abs=1e-12)
    # The spline through 8 points of an ellipse is convex (C = 1 up to the
    # polygonal sampling, 1e-6) and has aspect ratio close to 0.6 (the spline
    # through 8 points deviates from the ellipse by < 1 %).
    assert t["C"] == pytest.approx(1.0, abs=1e-6)
    assert t["A"] == pytest.approx(0.6, abs=0.01)


def test_self_intersection_penalty_fires_only_on_crossing_outline():
    xy = polar_to_xy(initial_control_points(0.8, 8, 300.0))
    _, good = _cost(xy, (0.8, 1.0, 0.8))
    bad = xy.copy()
    bad[[2, 3]] = bad[[3, 2]]  # swapping two neighbours makes a figure-eight loop
    c_bad, t_bad = _cost(bad, (0.8, 1.0, 0.8))
    assert not good["self_intersecting"]
    assert t_bad["self_intersecting"]
    assert c_bad >= 100.0  # the penalty of eq 5.4 (100) is added


def test_bottleneck_penalty_fires_on_a_waist():
    xy = polar_to_xy(initial_control_points(0.7, 8, 300.0))
    _, good = _cost(xy, (0.7, 1.0, 0.7))
    waist = xy.copy()
    # Pull the two points on the minor axis (θ = π/2, 3π/2; indices 2 and 6)
    # to y = ±3: opposite points 6 apart < 7 length units.
    waist[2] = [0.0, 3.0]
    waist[6] = [0.0, -3.0]
    _, t = _cost(waist, (0.7, 1.0, 0.7))
    assert not good["bottleneck"]
    assert t["bottleneck"]


def test_sharp_corner_penalty_counts_corners():
    # A thin spike: one control point pushed far out makes a corner whose
    # radius of curvature is a small fraction of r_max.
    xy = polar_to_xy(initial_control_points(1.0, 8, 300.0))
    spiky = xy.copy()
    spiky[0] *= 3.0
    c, t = _cost(spiky, (1.0, 1.0, 1.0))
    assert t["n_sharp"] >= 1
    assert c >= 100.0 * t["n_sharp"]
    _, round_t = _cost(xy, (1.0, 1.0, 1.0))
    assert round_t["n_sharp"] == 0


def _grain(points):
    ensure_creator()
    from deap import creator

    return creator.GranjaxGrain([list(map(float, p)) for p in points])


def _within(measured, expected, se, k=5.0):
    """|measured − expected| ≤ k standard errors: for a correct operator a deviation beyond
    5 SE has probability 6e-7 (normal approximation, n ≥ 4000 draws here); the draws are
    seeded, so the test is also deterministic."""
    return abs(measured - expected) <= k * se


def test_mutation_moves_selected_points_by_gaussian_steps_of_the_configured_sigma():
    # Non-default σ and probability, so a hard-wired default (σ_r = 1, σ_θ = 0.05, p = 0.5)
    # fails. Radii far from 0 (100 ≫ σ_r), so the reflection |r + Δr| never acts here.
    params = GAParams(p_point=0.3, sigma_r=0.7, sigma_theta=0.03)
    n_points, trials = 8, 4000
    start = np.column_stack([np.full(n_points, 100.0), 2 * np.pi * np.arange(n_points) / n_points])
    rng = random.Random(11)
    steps, moved = [], np.zeros((trials, n_points), bool)
    for t in range(trials):
        ind = _grain(start)
        out = mutate(ind, rng, params)
        assert out == (ind,) and out[0] is ind  # DEAP's contract: mutated in place, as a 1-tuple
        after = np.asarray(list(ind))
        assert after.shape == (n_points, 2) and np.all(np.isfinite(after))
        d = after - start
        # A point moves in r and θ together or not at all (one draw per point selects it).
        changed = d != 0
        np.testing.assert_array_equal(changed[:, 0], changed[:, 1])
        moved[t] = changed[:, 0]
        steps.append(d[changed[:, 0]])
    steps = np.concatenate(steps)
    n = len(steps)
    # Each point moves with probability p_point, independently of its index.
    p = params.p_point
    assert _within(moved.mean(), p, np.sqrt(p * (1 - p) / moved.size))
    for i in range(n_points):
        assert _within(moved[:, i].mean(), p, np.sqrt(p * (1 - p) / trials)), i
    # Steps are N(0, σ): mean 0 (SE σ/√n), std σ (SE ≈ σ/√(2n)), a Gaussian's share within
    # ±1σ, 0.6827 (SE √(q(1 − q)/n)), and Δr, Δθ uncorrelated (SE of r ≈ 1/√n).
    for k, sigma in ((0, params.sigma_r), (1, params.sigma_theta)):
        x = steps[:, k]
        assert _within(x.mean(), 0.0, sigma / np.sqrt(n)), (k, x.mean())
        assert _within(x.std(ddof=1), sigma, sigma / np.sqrt(2 * n)), (k, x.std(ddof=1))
        q = 0.6826894921370859
        assert _within(np.mean(np.abs(x) < sigma), q, np.sqrt(q * (1 - q) / n)), k
    assert _within(np.corrcoef(steps[:, 0], steps[:, 1])[0, 1], 0.0, 1 / np.sqrt(n))


def test_mutation_reflects_radii_at_zero_and_obeys_its_probability_bounds():
    # Near the origin the radial step is reflected, r' = |r + Δr|: never negative, no mass
    # at 0 (as clipping would make), and distributed as a folded normal. With r = 0.1 and
    # σ_r = 1: mean 0.8019 (a redraw of negative radii instead would give 0.835, 10 SE
    # away), and P(r' < 0.1) = Φ(0) − Φ(−0.2) = 0.0793.
    from scipy.stats import foldnorm

    params = GAParams(p_point=1.0)
    rng = random.Random(5)
    r, th = [], []
    for _ in range(4000):
        ind = _grain(np.column_stack([np.full(8, 0.1), np.zeros(8)]))
        mutate(ind, rng, params)
        after = np.asarray(list(ind))
        r.append(after[:, 0])
        th.append(after[:, 1])
    r, th = np.concatenate(r), np.concatenate(th)
    assert np.all(th != 0)  # p_point = 1: every point moved
    assert np.all(r > 0)
    mu = 0.1 / params.sigma_r
    mean, var = (float(v) for v in foldnorm.stats(mu, scale=params.sigma_r, moments="mv"))
    assert _within(r.mean(), mean, np.sqrt(var / r.size)), r.mean()
    below = float(foldnorm.cdf(0.1, mu, scale=params.sigma_r))
    assert _within(np.mean(r < 0.1), below, np.sqrt(below * (1 - below) / r.size))
    # p_point = 0: no point moves.
    start = initial_control_points(0.5, 8, 300.0)
    ind = _grain(start)
    for _ in range(100):
        mutate(ind, rng, GAParams(p_point=0.0))
    np.testing.assert_array_equal(np.asarray(list(ind)), start)


def test_mutation_and_crossover_are_deterministic_for_a_seed():
    params = GAParams()
    start = initial_control_points(0.5, 8, 300.0)

    def run(seed):
        rng = random.Random(seed)
        a, b = _grain(start), _grain(start * [1.1, 1.0])
        for _ in range(50):
            mutate(a, rng, params)
            crossover(a, b, rng, params)
        return np.asarray(list(a)), np.asarray(list(b))

    first, again, other = run(7), run(7), run(8)
    for x, y in zip(first, again):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(first[0], other[0])


def test_crossover_swaps_selected_points_and_keeps_the_rest():
    # Parents with distinct points at every position, so each child's point says where
    # it came from.
    params = GAParams(p_swap=0.3)
    n_points, trials = 8, 4000
    p1 = initial_control_points(0.5, n_points, 300.0)
    p2 = p1 * [1.2, 1.0] + [0.0, 0.01]
    rng = random.Random(13)
    swapped = np.zeros((trials, n_points), bool)
    for t in range(trials):
        a, b = _grain(p1), _grain(p2)
        out = crossover(a, b, rng, params)
        assert out[0] is a and out[1] is b  # in place, DEAP's mate contract
        ca, cb = np.asarray(list(a)), np.asarray(list(b))
        from_2 = np.all(ca == p2, axis=1)
        # Per position the children hold the parents' two points, exchanged or not: the
        # point of a is p1's or p2's, b holds the other one; nothing is blended or mutated.
        assert np.all(from_2 | np.all(ca == p1, axis=1))
        np.testing.assert_array_equal(cb, np.where(from_2[:, None], p1, p2))
        # The children do not share a point object (a later in-place change to one
        # child's point must not change the other).
        assert not any(x is y for x in a for y in b)
        swapped[t] = from_2
    # Each position is swapped with probability p_swap, independently of the others: the
    # rate per position within 5 SE, and the number of swaps per crossover binomial
    # (variance n p (1 − p), whose SE is ≈ var·√(2/trials) for this many draws).
    p = params.p_swap
    for i in range(n_points):
        assert _within(swapped[:, i].mean(), p, np.sqrt(p * (1 - p) / trials)), i
    k = swapped.sum(1)
    var = n_points * p * (1 - p)
    assert _within(k.var(ddof=1), var, var * np.sqrt(2 / trials))
    # p_swap = 0 and 1: the parents unchanged / exchanged whole.
    a, b = _grain(p1), _grain(p2)
    crossover(a, b, rng, GAParams(p_swap=0.0))
    np.testing.assert_array_equal(np.asarray(list(a)), p1)
    crossover(a, b, rng, GAParams(p_swap=1.0))
    np.testing.assert_array_equal(np.asarray(list(a)), p2)
    np.testing.assert_array_equal(np.asarray(list(b)), p1)


def test_reachable_target_converges_and_remeasures():
    target = (0.6, 0.95, 0.6)
    res = clone_2d(target, key=1)
    assert res.success
    assert res.cost < 0.0005
    assert res.cost_history[-1] == res.cost and np.all(np.diff(res.cost_history) <= 0)
    # Independent re-measurement on the produced outline (500 spline samples,
    # full resolution) agrees with what the GA recorded: R is re-fitted on a
    # spline through the 500 samples instead of the 8 control points and C is
    # evaluated on all samples instead of every 4th: both differences are
    # well under 1e-2 (the GA tolerance allows errors of √0.0005 ≈ 0.022).
    R, C, A = (float(v) for v in d2.descriptors_2d(res.outline))
    assert R == pytest.approx(res.achieved[0], abs=1e-2)
    assert C == pytest.approx(res.achieved[1], abs=1e-2)
    assert A == pytest.approx(res.achieved[2], abs=1e-3)
    err = np.sum((np.array([R, C, A]) - np.array(target)) ** 2)
    assert err < 2e-3


def test_clone_is_reproducible_for_a_seed():
    a = clone_2d((0.4, 0.85, 0.7), key=7, max_generations=15)
    b = clone_2d((0.4, 0.85, 0.7), key=7, max_generations=15)
    np.testing.assert_array_equal(a.control_points, b.control_points)
    np.testing.assert_array_equal(a.cost_history, b.cost_history)


def test_lockstep_batch_equals_separate_runs():
    targets = [(0.4, 0.85, 0.7), (0.6, 0.95, 0.6), (0.8, 0.98, 0.9)]
    batch = clone_batch(targets, seeds=[5, 6, 7], max_generations=12)
    for tgt, seed, res in zip(targets, [5, 6, 7], batch):
        alone = clone_2d(tgt, key=seed, max_generations=12)
        # Same seed, same operators. XLA may vectorise a batch of 64 and a
        # batch of 192 differently, so costs agree to rounding (1e-16 relative
        # seen; 1e-12 allowed), and the GA takes the same decisions: the
        # control points (made by the RNG alone) are bit-identical.
        np.testing.assert_allclose(res.cost_history, alone.cost_history, rtol=1e-12)
        np.testing.assert_array_equal(res.control_points, alone.control_points)


def test_unreachable_target_is_a_reported_failure():
    # C = 0.7 with R = 1 and A = 1 cannot be reached (a strongly non-convex
    # grain has concavities, so its corners cannot all be as round as the
    # inscribed circle); the GA must end with success=False, not raise or hang.
    res = clone_2d((1.0, 0.7, 1.0), key=0, max_generations=25)
    assert not res.success
    assert res.generations == 25
    assert res.cost > 0.0005


def test_bad_targets_and_params_are_errors():
    with pytest.raises(ValueError, match="target"):
        clone_2d((0.5, 1.2, 0.5), key=0)
    with pytest.raises(ValueError, match="population"):
        clone_2d((0.5, 0.9, 0.5), key=0, population=7)


def test_library_save_load_and_resume(tmp_path):
    targets = [(0.6, 0.95, 0.6), (0.5, 0.9, 0.5), (0.7, 0.97, 0.8)]
    kw = dict(max_generations=20)
    full = clone_library(targets, key=11, ga_params=kw, batch_size=2)
    path = tmp_path / "lib.npz"
    # An "interrupted" run that finished only the first clone, then a resume.
    clone_library(targets[:1], key=11, path=path, ga_params=kw)
    resumed = clone_library(targets, key=11, path=path, ga_params=kw, batch_size=2)
    # The GA's decisions (hence the control points) are the same bit for bit;
    # the outlines are spline samples computed in cost calls of another batch
    # size, equal to rounding (see test_lockstep_batch_equals_separate_runs).
    np.testing.assert_array_equal(resumed.control_points, full.control_points)
    np.testing.assert_allclose(resumed.outlines, full.outlines, rtol=1e-12, atol=1e-12)
    loaded = ShapeLibrary.load(path)
    # Descriptors are recomputed in batches of another size: equal to rounding
    # (see test_lockstep_batch_equals_separate_runs).
    np.testing.assert_allclose(loaded.achieved, full.achieved, rtol=1e-12)
    np.testing.assert_array_equal(loaded.seed, [11, 12, 13])
    assert loaded.provenance["base_seed"] == 11
    with pytest.raises(ValueError, match="seed"):
        clone_library(targets, key=12, path=path, ga_params=kw)


def test_unchanged_offspring_keep_a_cost_equal_to_reevaluation():
    # Offspring untouched by crossover and mutation are not evaluated again
    # (DEAP's invalid_ind rule). Their kept cost must equal a fresh
    # evaluation of their control points: the cost is a deterministic
    # function of the points; a call of another size may round differently
    # (1e-16 relative seen in float64, 1e-12 allowed).
    ensure_creator()
    params = GAParams(max_generations=10)
    fn = population_cost_fn(params)
    target = (0.5, 0.9, 0.6)
    run = GARun(0, target, initial_control_points(0.6, 8, 300.0), params, random.Random(3), [])
    kept = 0
    for _ in range(6):
        offspring = run.propose()
        stale = [ind for ind in offspring if ind.fitness.valid]
        kept += len(stale)
        cached = [ind.fitness.values[0] for ind in stale]
        evaluate_population(fn, [[ind for ind in offspring if not ind.fitness.valid]], [target])
        run.accept(offspring)
        fresh = [_creator_copy(ind) for ind in stale]
        evaluate_population(fn, [fresh], [target])
        np.testing.assert_allclose([ind.fitness.values[0] for ind in fresh], cached, rtol=1e-12)
    # p_mutate = 0.5 and p_crossover = 0.2: about 0.5 · 0.8 = 40 % of the
    # offspring are untouched; over 5 generations of 50 that is ~100 ± 11.
    assert 60 < kept < 140


def _creator_copy(ind):
    from deap import creator

    return creator.GranjaxGrain([p[:] for p in ind])


def test_patience_stops_a_stalled_ga_and_leaves_converging_ones_alone():
    # Unreachable target: with patience k the GA stops at the first
    # generation g >= k whose best cost is not below generation g − k's, and
    # the history up to there is the one of the GA without the rule (the
    # rule only truncates).
    full = clone_2d((1.0, 0.7, 1.0), key=0, max_generations=60)
    short = clone_2d((1.0, 0.7, 1.0), key=0, max_generations=60, patience=5)
    h, g = short.cost_history, short.generations
    assert not short.success and g < 60
    assert not h[g] < h[g - 5]
    assert all(h[j] < h[j - 5] for j in range(5, g))
    np.testing.assert_allclose(h, full.cost_history[:g + 1], rtol=1e-12)
    # A target reached in fewer generations than it ever stalls is unaffected.
    a = clone_2d((0.6, 0.95, 0.6), key=1)
    b = clone_2d((0.6, 0.95, 0.6), key=1, patience=25)
    assert a.success and b.success
    np.testing.assert_array_equal(a.control_points, b.control_points)
    with pytest.raises(ValueError, match="patience"):
        GAParams(patience=-1)


def test_stream_with_a_small_pool_equals_the_batch():
    # Three targets through a pool of two lockstep GAs (the third starts when
    # one finishes): each clone equals its clone_batch result, and results
    # are reported as clones finish.
    targets = [(0.4, 0.85, 0.7), (0.6, 0.95, 0.6), (0.8, 0.98, 0.9)]
    batch = clone_batch(targets, seeds=[5, 6, 7], max_generations=12)
    got = {}
    clone_stream(targets, seeds=[5, 6, 7], pool=2, max_generations=12,
                 on_result=lambda k, r: got.__setitem__(k, r))
    assert sorted(got) == [0, 1, 2]
    for k, res in enumerate(batch):
        np.testing.assert_array_equal(got[k].control_points, res.control_points)
        np.testing.assert_allclose(got[k].cost_history, res.cost_history, rtol=1e-12)
        assert got[k].wall_time_s > 0
        # Generation 0 evaluates all 50; afterwards only changed offspring
        # (~60 %), so the count lies strictly between one and all per generation.
        g = got[k].generations
        assert 50 + g < got[k].evaluations < 50 * (g + 1)


def test_library_resumes_from_clones_finished_out_of_order(tmp_path):
    # With a pool, clones finish out of target order, so a saved library may
    # hold clones 0 and 2 but not 1; the resume must clone only 1 and return
    # the library in target order, equal to an uninterrupted one.
    targets = [(0.6, 0.95, 0.6), (0.5, 0.9, 0.5), (0.7, 0.97, 0.8)]
    kw = dict(max_generations=15)
    full = clone_library(targets, key=3, ga_params=kw, batch_size=3)
    path = tmp_path / "lib.npz"
    full.select(np.array([True, False, True])).save(path)
    seen = []
    resumed = clone_library(targets, key=3, path=path, ga_params=kw, batch_size=2,
                            progress=lambda done, total, res: seen.append(res.seed))
    assert seen == [4]
    np.testing.assert_array_equal(resumed.seed, [3, 4, 5])
    np.testing.assert_array_equal(resumed.control_points, full.control_points)
    np.testing.assert_array_equal(ShapeLibrary.load(path).seed, [3, 4, 5])


def test_stream_stops_when_asked_and_a_rerun_repeats_the_rest():
    # stop() ends the stream at once: GAs still running are not reported, and
    # running them again later (same seeds) gives what an uninterrupted
    # stream gives — the basis of clone_library's time budget and resume.
    targets = [(0.6, 0.95, 0.6), (1.0, 0.7, 1.0), (0.5, 0.9, 0.5)]
    kw = dict(max_generations=30)
    full = {}
    clone_stream(targets, seeds=[0, 1, 2], pool=3, on_result=lambda k, r: full.__setitem__(k, r), **kw)
    part = {}
    clone_stream(targets, seeds=[0, 1, 2], pool=3, on_result=lambda k, r: part.__setitem__(k, r),
                 stop=lambda: len(part) >= 1, **kw)
    assert len(part) == 1
    (k0, r0), = part.items()
    assert full[k0].generations < 30  # the first to finish converged; (1, 0.7, 1) runs to 30
    np.testing.assert_array_equal(r0.control_points, full[k0].control_points)
    rest = [k for k in range(3) if k != k0]
    again = {}
    clone_stream([targets[k] for k in rest], seeds=rest, pool=2,
                 on_result=lambda k, r: again.__setitem__(rest[k], r), **kw)
    for k in rest:
        np.testing.assert_array_equal(again[k].control_points, full[k].control_points)


def test_library_in_worker_processes_equals_one_process(tmp_path):
    # workers=2 spawns two processes drawing targets from one queue; clone k
    # has its own seed, so the library must equal the single-process one
    # exactly (the GA's decisions do not depend on the batch; see
    # test_lockstep_batch_equals_separate_runs), be in target order, and
    # resume from a file like the single-process path.
    targets = [(0.6, 0.95, 0.6), (0.5, 0.9, 0.5), (0.7, 0.97, 0.8), (1.0, 0.7, 1.0)]
    kw = dict(max_generations=12)
    one = clone_library(targets, key=21, ga_params=kw, batch_size=2)
    path = tmp_path / "lib.npz"
    one.select(np.array([False, True, False, False])).save(path)
    seen = []
    two = clone_library(targets, key=21, path=path, ga_params=kw, batch_size=2, workers=2,
                        progress=lambda done, total, res: seen.append(res.seed))
    assert sorted(seen) == [21, 23, 24]  # only the clones the file lacked
    np.testing.assert_array_equal(two.seed, [21, 22, 23, 24])
    for key in ("control_points", "outlines", "achieved", "cost", "generations", "success"):
        np.testing.assert_array_equal(getattr(two, key), getattr(one, key), err_msg=key)
    np.testing.assert_array_equal(ShapeLibrary.load(path).control_points, one.control_points)


def test_library_workers_argument_and_worker_errors():
    from granjax.cloning.library import clone_in_workers

    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        clone_library([(0.6, 0.95, 0.6)], key=0, workers=0)
    with pytest.raises(ValueError, match=r"target \(R, C, A\) = \(0.5, 0.9, 1.5\)"):
        clone_library([(0.6, 0.95, 0.6), (0.5, 0.9, 1.5)], key=0, workers=2)
    # An exception inside a worker process reaches the caller with the
    # worker's traceback (here an aspect ratio of 0 that skipped validation).
    got = []
    with pytest.raises(RuntimeError, match=r"a worker failed(.|\n)*target aspect ratio A = 0.0"):
        clone_in_workers([(0, (0.5, 0.9, 0.0), 0)], {"max_generations": 2}, 2, 2,
                          lambda k, r: got.append(k), None)
    assert got == []
