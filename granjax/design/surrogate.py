"""A surrogate of the thesis protocol's packing measures (SPEC O3): E[φ], E[Z] of pluviation as
smooth, differentiable functions of shape parameters, with their uncertainty.

A pluviation's φ and Z are random variables over seeds (the gas state's shuffle, angles and
speeds), not smooth functions of the shape: their expectation is. `sample_pluviations`
evaluates shapes × seeds with the thesis's own protocol in batches
(`granjax.packing.sweep.run_sweep` → `pluviate_batch`), and `PackingSurrogate` fits, per
measure, a Gaussian process (`granjax.design.optimize.fit_gp`, tinygp) to the seed means over
the parameter box, each mean's squared standard error entered as a known noise variance.
``surrogate(theta)`` gives {measure: (mean, std)} — the std is the GP's uncertainty of the
expectation — and ``surrogate.expected(theta, "phi")`` is a scalar that `jax.grad` and optax
differentiate.

`pluviation_space` makes the same protocol a `granjax.design.optimize.Space` (one evaluation =
one shape pluviated with every seed as a batch), for the GA and surrogate optimisers.

θ is any continuous shape input with a family θ → `GrainTemplates` (a canonical shape's
parameters, (R, C, A) through clones, a latent vector through the decoder); the surrogate works
in the box [lower, upper] scaled to the unit cube.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import jax.numpy as jnp

from granjax.design.optimize import fit_gp

MEASURES = ("phi", "Z")


@dataclasses.dataclass
class PluviationSamples:
    """Packing measures of shapes × seeds from pluviations."""

    theta: np.ndarray
    """[n, k] shape parameters."""
    seeds: list
    values: dict
    """{measure: [n, s] value per shape and seed (NaN where the RVE gave none)}."""
    reached_rest: np.ndarray
    """[n, s] bool."""
    steps: np.ndarray
    """[n, s] int."""

    def mean_and_sem(self, measure: str):
        """Per shape, the mean over the seeds with a finite value and its squared standard
        error (NaN where no seed gave one; the sample variance needs 2 seeds: 0 with 1)."""
        v = np.asarray(self.values[measure], np.float64)
        ok = np.isfinite(v)
        n = ok.sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(n > 0, np.nansum(np.where(ok, v, 0.0), 1) / np.maximum(n, 1), np.nan)
            dev = np.where(ok, v - mean[:, None], 0.0)
            var = np.where(n > 1, (dev**2).sum(1) / np.maximum(n - 1, 1), 0.0)
        return mean, var / np.maximum(n, 1)


def sample_pluviations(family, thetas, seeds, *, counts, setup, batch_size: int = 8,
                       rve_diameter: float = 50.0, progress=None) -> PluviationSamples:
    """Pluviate every shape ``family(theta)`` of ``thetas`` [n, k] with every seed; measure φ
    and Z in the RVE (`Packing.measure`). ``counts``: the [T] grain counts of a packing (T
    templates per shape). Batches of ``batch_size`` packings (`run_sweep`)."""
    from granjax.packing.sweep import SweepMember, run_sweep

    thetas = np.atleast_2d(np.asarray(thetas, np.float64))
    if thetas.shape[0] == 0:
        raise ValueError("sample_pluviations: no shape parameters given")
    seeds = [int(s) for s in seeds]
    tpl = [family(th if th.size > 1 else float(th[0])) for th in thetas]
    members = [SweepMember(key=(i, j), templates=tpl[i], counts=list(counts), seed=s)
               for i in range(len(thetas)) for j, s in enumerate(seeds)]
    shape = (len(thetas), len(seeds))
    values = {m: np.full(shape, np.nan) for m in MEASURES}
    rest = np.zeros(shape, bool)
    steps = np.zeros(shape, np.int64)

    def record(batch, packings):
        for mem, pk in zip(batch, packings):
            i, j = mem.key
            with warnings.catch_warnings():  # (a NaN φ is recorded as NaN, not warned about)
                warnings.simplefilter("ignore", RuntimeWarning)
                m = pk.measure(rve_diameter=rve_diameter)
            for name in MEASURES:
                values[name][i, j] = m[name]
            rest[i, j], steps[i, j] = pk.reached_rest, pk.steps

    run_sweep(members, setup, batch_size=batch_size, done=set(), on_batch=record,
              progress=progress)
    return PluviationSamples(theta=thetas, seeds=seeds, values=values, reached_rest=rest,
                             steps=steps)


class PackingSurrogate:
    """Gaussian-process models of E[measure](θ) fitted to `PluviationSamples` (module
    docstring). ``lower``, ``upper``: the parameter box [k] (the GP's unit cube)."""

    def __init__(self, samples: PluviationSamples, lower, upper, *,
                 measures=MEASURES, steps: int = 300):
        self.lower = np.atleast_1d(np.asarray(lower, np.float64))
        self.upper = np.atleast_1d(np.asarray(upper, np.float64))
        theta = np.atleast_2d(samples.theta)
        if theta.shape[1] != self.lower.size or self.upper.size != self.lower.size:
            raise ValueError(f"PackingSurrogate: parameters have {theta.shape[1]} coordinates, "
                             f"the box {self.lower.size} / {self.upper.size}")
        if not np.all(self.upper > self.lower):
            raise ValueError(f"PackingSurrogate: upper {self.upper} must exceed lower {self.lower}")
        self.samples = samples
        self.models, self.used = {}, {}
        for name in measures:
            mean, sem2 = samples.mean_and_sem(name)
            ok = np.isfinite(mean)
            if ok.sum() < 2:
                raise ValueError(f"PackingSurrogate: {int(ok.sum())} shape(s) with a finite "
                                 f"{name}: need >= 2 (larger packings or RVE give one)")
            if not ok.all():
                warnings.warn(f"PackingSurrogate: {int((~ok).sum())} shape(s) without a finite "
                              f"{name} left out of its model", RuntimeWarning, stacklevel=2)
            x = (theta[ok] - self.lower) / (self.upper - self.lower)
            self.models[name] = fit_gp(x, mean[ok], y_var=sem2[ok], steps=steps)
            self.used[name] = int(ok.sum())

    def _unit(self, theta):
        th = jnp.atleast_1d(jnp.asarray(theta, jnp.float64))
        return (th - self.lower) / (self.upper - self.lower)

    def __call__(self, theta) -> dict:
        """{measure: (mean, std)} of the expectation at θ [k] (jax scalars)."""
        u = self._unit(theta)[None]
        out = {}
        for name, model in self.models.items():
            m, s = model(u)
            out[name] = (m[0], s[0])
        return out

    def expected(self, theta, measure: str = "phi"):
        """E[measure](θ), the GP mean: a scalar to differentiate (`jax.grad`) or optimise."""
        if measure not in self.models:
            raise KeyError(f"PackingSurrogate has no model of {measure!r} (has {sorted(self.models)})")
        return self.models[measure](self._unit(theta)[None])[0][0]


def pluviation_space(family, lower, upper, *, seeds, counts, setup, rve_diameter: float = 50.0):
    """A `granjax.design.optimize.Space` whose evaluation of θ is the thesis protocol: the
    shape ``family(θ)`` pluviated with every seed of ``seeds`` as one batch
    (`pluviate_batch`), measured in the RVE. The measures are the means over the seeds with a
    finite value ("phi", "Z"), their sample standard deviations ("phi_std", "Z_std") and the
    count of seeds at rest ("at_rest"). Not differentiable: optimise it by "ga" or
    "surrogate" (each evaluation is a full batch of pluviations; the GA's generation, every
    new individual × every seed, is one batch: ``evaluate_batch``)."""
    from granjax.design.optimize import Space
    from granjax.packing.batch import pluviate_batch

    seeds = [int(s) for s in seeds]

    def shape(theta):
        th = np.atleast_1d(np.asarray(theta, np.float64))
        return family(th if th.size > 1 else float(th[0]))

    def summary(pks):
        out = {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            ms = [pk.measure(rve_diameter=rve_diameter) for pk in pks]
        for name in MEASURES:
            v = np.array([m[name] for m in ms], np.float64)
            v = v[np.isfinite(v)]
            out[name] = float(v.mean()) if v.size else float("nan")
            out[f"{name}_std"] = float(v.std(ddof=1)) if v.size > 1 else 0.0
        out["at_rest"] = float(sum(pk.reached_rest for pk in pks))
        return out

    def evaluate(theta):
        return summary(pluviate_batch(shape(theta), list(counts), seeds, setup=setup))

    def evaluate_batch(thetas):
        """Every θ × every seed as one batch (a GA generation in one engine run)."""
        tpls = [shape(th) for th in thetas]
        members = [(t, s) for t in tpls for s in seeds]
        pks = pluviate_batch([t for t, _ in members], [list(counts)] * len(members),
                             [s for _, s in members], setup=setup)
        k = len(seeds)
        return [summary(pks[i * k:(i + 1) * k]) for i in range(len(tpls))]

    return Space(evaluate=evaluate, lower=lower, upper=upper, differentiable=False,
                 evaluate_batch=evaluate_batch)
