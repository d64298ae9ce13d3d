"""The (R, C, A) cloning sweep of §5.1 (capabilities C2): a shape library over a grid of targets, fig 5.3.

Run: ``granjax run configs/rca_sweep.yaml`` (reduced, CPU) or
``configs/rca_sweep_full.yaml`` (thesis size: R 0.2–1.0, C 0.7–1.0,
A 0.2–1.0, step 0.1, 10 realisations = 3,240 clones). Every grid point
(R, C, A) is cloned ``realisations`` times by the GA of §5.1
(`granjax.cloning.clone_library`, batched lockstep GAs); clone k of the
target list (realisation-major: realisation 0 of every grid point, in R-,
then C-, then A-major order, then realisation 1, …) uses seed ``seed + k``.
With ``time_budget_s`` the job stops cloning after that wall time and writes
its outputs for the clones done so far (results.json ``complete`` false,
success rates over the realisations done per point); ``granjax run
--resume RUN_DIR`` continues the sweep.

Writes into the run folder:

* ``library.npz`` — the `ShapeLibrary` (outlines, control points, target,
  achieved, cost, generations, success, seed, wall time, provenance). It is
  saved after every batch: ``granjax run --resume RUN_DIR`` continues where
  an interrupted run stopped and ends with the same library.
* ``sweep.npz`` — the grid axes ``R``, ``C``, ``A`` and ``success_rate``
  [nR, nC, nA] (fraction of the realisations of a point that reached the
  GA tolerance), ``example`` [nR, nC, nA] (library index of the example
  grain of each point, −1 where none succeeded).
* ``plots/rca_grid.png`` — the fig 5.3 layout: one panel per convexity,
  A as rows and R as columns, one example grain per point (the successful
  realisation with the lowest cost), empty where unreachable.
* ``plots/success_rate.png`` — success rate maps, one panel per C.
* results.json — counts, success rate per point, and per descriptor the
  Wasserstein-1 distance and the two-sample Kolmogorov–Smirnov statistic
  between the targets and the achieved values of the successful clones
  (and of all clones), plus wall times.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from granjax.cloning.ga2d import GAParams
from granjax.io.config import ConfigError, param
from granjax.jobs.registry import JobSpec

__all__ = ["RCASweepConfig", "RCA_SWEEP_JOB", "grid_axis", "rca_sweep", "sweep_targets"]


@dataclass(frozen=True)
class RCASweepConfig:
    """Config of the (R, C, A) sweep (defaults: the thesis sweep of §5.1)."""

    R: tuple[float, float, float] = param((0.2, 1.0, 0.1), help="roundness grid (first, last, step)")
    C: tuple[float, float, float] = param((0.7, 1.0, 0.1), help="convexity grid (first, last, step)")
    A: tuple[float, float, float] = param((0.2, 1.0, 0.1), help="aspect-ratio grid (first, last, step)")
    realisations: int = param(10, ge=1, help="clones per grid point")
    seed: int = param(0, ge=0, help="seed of clone 0; clone k uses seed + k")
    batch_size: int = param(64, ge=1, help="GAs advanced in lockstep per process (one cost call per generation)")
    workers: int = param(1, ge=1, help="cloning processes (one JAX cost call uses ~one CPU core; "
                                       "set to the number of cores)")
    ga: GAParams = param(default_factory=GAParams,
                         help="granjax.cloning.GAParams (defaults: the GA of §5.1)")
    figure_columns: int = param(0, ge=0, help="convexity panels per row in rca_grid.png (0: all in one row)")
    time_budget_s: float = param(0.0, ge=0, unit="s",
                                 help="stop cloning after this wall time per session (0: no limit); "
                                      "the outputs cover the clones done, --resume continues")


def grid_axis(spec, name: str = "axis") -> np.ndarray:
    """Grid values first, first + step, …, last (inclusive), rounded to 1e-9.

    ``spec``: (first, last, step). Each value must lie in (0, 1].
    """
    first, last, step = (float(v) for v in spec)
    if not (step > 0 and last >= first):
        raise ValueError(f"{name} = {tuple(spec)}: expected (first, last, step) with step > 0 "
                         "and last >= first")
    n = int(np.floor((last - first) / step + 1e-9)) + 1
    values = np.round(first + step * np.arange(n), 9)
    if not (values[0] > 0 and values[-1] <= 1):
        raise ValueError(f"{name} = {tuple(spec)}: grid values must lie in (0, 1], got "
                         f"{values[0]} … {values[-1]}")
    return values


def sweep_targets(cfg: RCASweepConfig):
    """(axes (R, C, A), targets [K, 3], grid index [K, 3]) in the sweep's clone order."""
    axes = tuple(grid_axis(getattr(cfg, n), n) for n in "RCA")
    # Realisation-major: the first n_points clones are one realisation of every
    # point, so a sweep stopped early (time budget) still covers the whole grid.
    idx = np.array([(i, j, k) for _ in range(cfg.realisations) for i in range(len(axes[0]))
                    for j in range(len(axes[1])) for k in range(len(axes[2]))], dtype=np.int64)
    targets = np.stack([axes[d][idx[:, d]] for d in range(3)], axis=1)
    return axes, targets, idx


def check(cfg: RCASweepConfig, source: str) -> None:
    """Before any file is written: the grid specs are valid (GAParams checks itself on loading)."""
    for n in "RCA":
        try:
            grid_axis(getattr(cfg, n), n)
        except ValueError as err:
            raise ConfigError(str(err), key=n, source=source) from None


def distances(target: np.ndarray, achieved: np.ndarray) -> dict[str, dict[str, float]]:
    """Per descriptor: Wasserstein-1 distance and KS statistic between target and achieved values."""
    from scipy import stats

    out = {}
    for d, name in enumerate("RCA"):
        if len(target) == 0:
            out[name] = {"wasserstein": float("nan"), "ks": float("nan"), "ks_pvalue": float("nan")}
            continue
        ks = stats.ks_2samp(target[:, d], achieved[:, d])
        out[name] = {"wasserstein": float(stats.wasserstein_distance(target[:, d], achieved[:, d])),
                     "ks": float(ks.statistic), "ks_pvalue": float(ks.pvalue),
                     "max_abs_error": float(np.max(np.abs(target[:, d] - achieved[:, d])))}
    return out


def rca_sweep(cfg: RCASweepConfig, run, progress) -> dict[str, Any]:
    """Clone the (R, C, A) grid of §5.1; library, success rates, fig 5.3 grid, distances."""
    from granjax.cloning import clone_library

    axes, targets, idx = sweep_targets(cfg)
    path = run.path / "library.npz"
    t0 = time.perf_counter()
    state = {"n": 0, "ok": 0}

    def report(done, total, res):
        state["n"] += 1
        state["ok"] += bool(res.success)
        progress(done, total, f"{state['ok']}/{state['n']} succeeded (this session)")

    lib = clone_library([tuple(t) for t in targets], key=cfg.seed, path=path, ga_params=dataclasses.asdict(cfg.ga),
                        batch_size=cfg.batch_size, progress=report, time_budget_s=cfg.time_budget_s,
                        workers=cfg.workers)
    run.add_timing("clone_s", time.perf_counter() - t0)
    shape = tuple(len(a) for a in axes)
    tried = np.zeros(shape)
    hits = np.zeros(shape)
    example = np.full(shape, -1, dtype=np.int64)
    best = np.full(shape, np.inf)
    for n, k in enumerate(lib.seed - cfg.seed):
        i, j, m = idx[k]
        tried[i, j, m] += 1
        hits[i, j, m] += lib.success[n]
        if lib.success[n] and lib.cost[n] < best[i, j, m]:
            best[i, j, m], example[i, j, m] = lib.cost[n], n
    # Success rate over the realisations done at each point (all of them
    # when the sweep is complete); NaN where none was done yet.
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(tried > 0, hits / np.maximum(tried, 1), np.nan)
    complete = len(lib) == len(targets)
    run.save_arrays("sweep", R=axes[0], C=axes[1], A=axes[2], success_rate=rate, example=example,
                    realisations_done=tried)
    _plot(run, cfg, axes, lib, example, rate, tried)
    ok = lib.success
    points = [{"R": float(axes[0][i]), "C": float(axes[1][j]), "A": float(axes[2][k]),
               "success_rate": float(rate[i, j, k]), "realisations": int(tried[i, j, k])}
              for i in range(shape[0]) for j in range(shape[1]) for k in range(shape[2])]
    wall = lib.wall_time_s
    return {
        "complete": complete, "n_targets": len(targets),
        "n_clones": len(lib), "n_success": int(ok.sum()), "success_fraction": float(ok.mean()),
        "n_points": int(np.prod(shape)), "n_points_reached": int((hits > 0).sum()),
        "points": points,
        "distances_successful": distances(lib.target[ok], lib.achieved[ok]),
        "distances_all": distances(lib.target, lib.achieved),
        "generations": {"mean": float(lib.generations.mean()),
                        "mean_successful": float(lib.generations[ok].mean()) if ok.any() else None},
        "wall_per_clone_s": {"median": float(np.median(wall)), "p90": float(np.percentile(wall, 90)),
                             "total": float(wall.sum())},
        "ga_params": dataclasses.asdict(cfg.ga),
    }


def _plot(run, cfg: RCASweepConfig, axes, lib, example, rate, tried) -> None:
    """``plots/rca_grid.png`` (fig 5.3) and ``plots/success_rate.png`` (`granjax.viz.figures`)."""
    from granjax.viz import plot_rca_grid, plot_success_rate

    lo, hi = int(tried.min()), int(tried.max())
    per_point = f"{lo} of {cfg.realisations}" if lo == hi else f"{lo}–{hi} of {cfg.realisations}"
    run.plots_dir.mkdir(parents=True, exist_ok=True)
    plot_rca_grid(run.plots_dir / "rca_grid.png", axes, lib.outlines, example, columns=cfg.figure_columns,
                  title=f"{int(lib.success.sum())} of {len(lib)} clones succeeded ({per_point} realisations "
                        "per point)\neach cell: the lowest-cost successful clone (empty: none succeeded)")
    # the colour bar names the realisations per point when every point has had the same number
    plot_success_rate(run.plots_dir / "success_rate.png", axes, rate, realisations=hi if lo == hi else None)


RCA_SWEEP_JOB = JobSpec(name="rca_sweep", func=rca_sweep, schema=RCASweepConfig, check=check)
"""The ``rca_sweep`` job (its description: `granjax.jobs.registry.BUILTIN_JOBS`)."""
