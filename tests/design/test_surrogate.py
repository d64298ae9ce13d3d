"""The pluviation surrogate (`granjax.design.surrogate`, SPEC O3): E[φ], E[Z] over shape
parameters by a Gaussian process fitted to seed means, its uncertainty and its gradient."""

import math

import numpy as np
import pytest
import jax

import granjax.shape as gs
from granjax.design.surrogate import PackingSurrogate, PluviationSamples, sample_pluviations
from granjax.packing import Pluviation


def _synthetic(n=12, seeds=4, noise=0.004, seed=0):
    """φ(A) = 0.84 + 0.04 sin(2πA), seeds scattered by N(0, noise): a known expectation."""
    rng = np.random.default_rng(seed)
    theta = np.linspace(0.2, 1.0, n)[:, None]
    truth = lambda a: 0.84 + 0.04 * np.sin(2 * np.pi * a)
    phi = truth(theta) + noise * rng.standard_normal((n, seeds))
    z = 4.0 - theta + 0.05 * rng.standard_normal((n, seeds))
    return PluviationSamples(theta=theta, seeds=list(range(seeds)), values={"phi": phi, "Z": z},
                             reached_rest=np.ones((n, seeds), bool),
                             steps=np.zeros((n, seeds), int)), truth


def test_surrogate_recovers_a_known_expectation_with_honest_uncertainty():
    samples, truth = _synthetic()
    sur = PackingSurrogate(samples, [0.2], [1.0])
    held = np.linspace(0.25, 0.95, 15)  # between and at the training points
    mean = np.array([float(sur(a)["phi"][0]) for a in held])
    std = np.array([float(sur(a)["phi"][1]) for a in held])
    # 12 means of 4 seeds, each with a standard error of 0.004 / 2 = 0.002: the GP's mean
    # follows the sine (amplitude 0.04) to within 4 standard errors
    assert np.max(np.abs(mean - truth(held))) < 0.008
    # its uncertainty is of the order of the means' standard errors (not 0, not the prior)
    assert np.all(std > 2e-4) and np.all(std < 0.006)
    # and grows outside the sampled box's interior: extrapolation is less certain
    far = float(sur(1.3)["phi"][1])
    assert far > 2 * np.median(std)
    # the second measure has its own model: Z = 4 - A
    assert float(sur(0.6)["Z"][0]) == pytest.approx(3.4, abs=0.05)


def test_surrogate_gradient_equals_finite_differences():
    samples, _ = _synthetic()
    sur = PackingSurrogate(samples, [0.2], [1.0])
    g = float(jax.grad(lambda a: sur.expected(a, "phi"))(0.55))
    h = 1e-5
    fd = (float(sur.expected(0.55 + h)) - float(sur.expected(0.55 - h))) / (2 * h)
    # the GP mean is smooth (RBF): central differences at h = 1e-5 agree to ~h² · f''' ≈ 1e-9
    assert g == pytest.approx(fd, rel=1e-6, abs=1e-9)
    # d/dA of 0.04 sin(2πA) at 0.55 is 0.08π cos(1.1π) ≈ -0.239; the model's slope is close
    assert g == pytest.approx(0.08 * math.pi * math.cos(2 * math.pi * 0.55), abs=0.06)


def test_surrogate_needs_finite_values():
    samples, _ = _synthetic(n=3)
    samples.values["phi"][:] = np.nan
    with pytest.raises(ValueError, match="finite phi"):
        PackingSurrogate(samples, [0.2], [1.0])
    with pytest.raises(ValueError, match="upper"):
        PackingSurrogate(_synthetic()[0], [1.0], [0.2])


def test_sampled_pluviations_feed_the_surrogate():
    """Real pluviations (3 aspect ratios × 2 seeds, 12 ellipses each, one batch; disks are left out: a pile of frictional disks keeps rocking past max_steps) → a Z model."""
    setup = Pluviation(box_height=None, box_width=9.0, per_row=4, spacing=2.2, speed=0.5,
                       k_n=1.0e8, local_damping=0.3, max_steps=6000, checkpoint_every=6000,
                       chunk=500, skin=0.25)

    def family(aspect):
        a = math.sqrt(1.5 / (math.pi * aspect))  # area 1.5 m²
        return gs.ellipse(a, aspect * a, n_nodes=32)

    samples = sample_pluviations(family, [[0.5], [0.65], [0.8]], [0, 1], counts=[12],
                                 setup=setup, batch_size=6, rve_diameter=6.0)
    z = samples.values["Z"]
    assert z.shape == (3, 2) and np.isfinite(z).all()
    # each packing either came to rest or ran to max_steps (a rocking grain); both recorded
    assert np.all(samples.reached_rest | (samples.steps == setup.max_steps))
    assert samples.reached_rest.sum() >= 4
    # a resting 2D pile of frictional grains: 2 < Z < 6 (isostatic frictional 3, frictionless 4)
    assert np.all((z > 2.0) & (z < 6.0))
    sur = PackingSurrogate(samples, [0.5], [0.8], measures=("Z",))
    mean, sem2 = samples.mean_and_sem("Z")
    for i, a in enumerate((0.5, 0.65, 0.8)):
        m, s = sur(a)["Z"]
        # at a sampled shape the model's mean lies within the seeds' spread (+ its own std)
        assert abs(float(m) - mean[i]) <= 3 * math.sqrt(sem2[i]) + 3 * float(s) + 1e-6


def _tiny_space(max_steps: int):
    """Ellipses of area 1.5 m² (A in [0.5, 0.9], a fixed-grid family), 10 per packing, 2 seeds."""
    from granjax.design import pluviation_space
    from granjax.design import shapes as fam

    setup = Pluviation(box_height=None, box_width=9.0, per_row=4, spacing=2.2, speed=0.5,
                       k_n=1.0e8, local_damping=0.3, max_steps=max_steps,
                       checkpoint_every=max_steps, chunk=500, skin=0.25)
    family = fam.ellipse(area=1.5, n_nodes=32, min_aspect=0.5, density=2650.0)
    return pluviation_space(family, [0.5], [0.9], seeds=[0, 1], counts=[10], setup=setup,
                            rve_diameter=6.0)


def test_optimisers_search_the_pluviation_protocol():
    """`pluviation_space`: one evaluation = one shape pluviated with every seed (a batch); the
    surrogate optimiser searches it at a budget of 3 evaluations, the gradient method refuses."""
    from granjax.design import Objective, optimize

    space = _tiny_space(3000)
    res = optimize(Objective("Z", "max"), space, method="surrogate", budget=3, n_init=2, seed=0)
    assert res.evaluations == 3 and len(res.history) == 3
    for row in res.history:
        assert 0.5 <= row["theta"][0] <= 0.9
        m = row["measures"]
        # a 2-seed mean of a frictional pile's Z, its spread, and how many seeds came to rest
        assert 2.0 < m["Z"] < 6.0 and m["Z_std"] >= 0.0 and 0 <= m["at_rest"] <= 2
    # the best is the largest Z seen
    assert res.value == max(r["measures"]["Z"] for r in res.history)
    with pytest.raises(ValueError, match="differentiable space"):
        optimize(Objective("Z", "max"), space, method="gradient", budget=1)


def test_a_ga_generation_is_one_batch_of_pluviations(monkeypatch):
    """The GA's first generation (3 shapes × 2 seeds) is one `pluviate_batch` call of 6
    packings, and each individual's measures are its own seeds' (the batch is cut back)."""
    import granjax.packing.batch as pb
    from granjax.design import Objective, optimize

    calls = []
    real = pb.pluviate_batch

    def counting(shapes, counts, seeds, **kw):
        calls.append(len(seeds))
        return real(shapes, counts, seeds, **kw)

    monkeypatch.setattr(pb, "pluviate_batch", counting)
    space = _tiny_space(2000)
    res = optimize(Objective("Z", "max"), space, method="ga", budget=3, population=3, seed=1)
    assert calls == [6]  # one batch: 3 individuals x 2 seeds
    assert res.evaluations == 3
    # an individual evaluated alone (its own batch of 2 seeds) gives the numbers the batch gave
    # it, to round-off amplified by the packings' contacts (the buffers and skin differ)
    row = res.history[0]
    alone = space.evaluate(row["theta"])
    assert calls == [6, 2]
    assert alone["at_rest"] == row["measures"]["at_rest"]
    assert alone["Z"] == pytest.approx(row["measures"]["Z"], abs=0.3)
