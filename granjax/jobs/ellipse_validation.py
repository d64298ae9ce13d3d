"""Frictionless-ellipse validation (§5.5, fig 5.8; capabilities P5): φ and Z against aspect ratio.

Run: ``granjax run configs/ellipse_validation.yaml`` (reduced, CPU) or
``configs/ellipse_validation_thesis.yaml`` (thesis size: 900 identical ellipses
per packing, A = 1.0 … 0.2, 5 seeds). For each aspect ratio A the job packs
identical frictionless ellipses of the same area by pluviation (§5.2) and
measures φ (set-Voronoi) and Z in the RVE; the (A, seed) packings run in batches
of ``batch_size`` (`granjax.packing.sweep.run_sweep`; results written after each). Expected (thesis §5.5): φ
oscillates about 0.88 for A from 1 to 0.5 and decreases below 0.5;
frictionless disks pack almost hexagonally with φ slightly below 0.9.

Writes results.json (one row per A and seed; ``table``: per A the mean and sample
std over seeds of φ and Z, and the number of seeds) and
``plots/phi_z_vs_aspect_ratio.png`` (fig 5.8: φ and Z against A, error bars one
sample std over the seeds, the thesis' φ ≈ 0.88 dashed).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from granjax.io.config import ConfigError, param
from granjax.jobs.registry import JobSpec
from granjax.packing.pluviation import Pluviation

__all__ = ["ELLIPSE_VALIDATION_JOB", "EllipseValidationConfig", "ellipse_validation"]


@dataclass(frozen=True)
class EllipseValidationConfig:
    """Config of the ``ellipse_validation`` job (defaults: thesis §5.5)."""

    aspect_ratios: tuple[float, ...] = param((1.0, 0.8, 0.6, 0.5, 0.4, 0.3, 0.2), gt=0, le=1,
                                             help="ellipse aspect ratios b/a")
    area: float = param(6.0, gt=0, unit="m^2", help="grain area (Table 5.1)")
    n_grains: int = param(900, ge=2)
    n_nodes: int = param(64, ge=8, help="surface nodes per grain")
    seeds: tuple[int, ...] = param((0, 1, 2, 3, 4), ge=0, unique=True)
    setup: Pluviation = param(default_factory=lambda: Pluviation(mu=0.0), exclude=("dim",),
                              help="granjax.packing.Pluviation (2D; frictionless by default)")
    rve_diameter: float = param(50.0, gt=0, unit="m")
    batch_size: int = param(0, ge=0, help="packings per batched engine run (0: as many as fit "
                                          "the device's memory, at most 8 on a CPU)")


def check(cfg: EllipseValidationConfig, source: str) -> None:
    """Before anything runs: the gas-state grid must fit the most elongated ellipse."""
    A = min(cfg.aspect_ratios)
    diameter = 2 * float(np.sqrt(cfg.area / (np.pi * A)))
    if cfg.setup.spacing <= diameter:
        raise ConfigError(f"spacing {cfg.setup.spacing} m must exceed the major axis {diameter:.3g} m "
                          f"of the A = {A} ellipse of area {cfg.area} m²", key="setup.spacing",
                          source=source)


def ellipse_validation(cfg: EllipseValidationConfig, run, progress) -> dict[str, Any]:
    """Pack identical frictionless ellipses per aspect ratio and seed; φ(A) and Z(A) (fig 5.8)."""
    import granjax.shape as gs
    from granjax.packing.sweep import SweepMember, batch_size_for, run_sweep

    if cfg.setup.mu != 0.0:
        progress(0, 1, f"note: mu = {cfg.setup.mu} (the thesis validation is frictionless)")

    before = run.results()
    rows = dict(before.get("rows", {}))
    setup = dataclasses.replace(cfg.setup, dim=2)
    shapes = {A: gs.ellipse(float(np.sqrt(cfg.area / (np.pi * A))),
                            A * float(np.sqrt(cfg.area / (np.pi * A))), n_nodes=cfg.n_nodes)
              for A in cfg.aspect_ratios}
    # Seeds outer: a whole φ(A) curve is done before the next seed starts, so an
    # interrupted run (resumed with `granjax run --resume`) has usable curves.
    members = [SweepMember(key=f"{A:.3f}/{seed}", templates=shapes[A], counts=[cfg.n_grains],
                           seed=seed) for seed in cfg.seeds for A in cfg.aspect_ratios]
    pending = [m for m in members if m.key not in rows]
    batch = int(before.get("batch_size") or cfg.batch_size or
                (batch_size_for(pending, 2) if pending else 1))
    aspect = {f"{A:.3f}/{seed}": A for seed in cfg.seeds for A in cfg.aspect_ratios}

    def record(batch_members, packings):
        for mem, pk in zip(batch_members, packings):
            m = pk.measure(rve_diameter=cfg.rve_diameter)
            rows[mem.key] = {**m, "A": aspect[mem.key], "seed": mem.seed, "steps": pk.steps,
                             "reached_rest": pk.reached_rest,
                             "status": "at_rest" if pk.reached_rest else "not_at_rest",
                             "wall_s": pk.wall_time_s, "batch": len(batch_members)}
        run.write_results({"rows": rows, "batch_size": batch})  # resumable after every batch

    run_sweep(members, setup, batch_size=batch, done=set(rows), on_batch=record,
              progress=progress)
    table = []
    for A in cfg.aspect_ratios:
        sel = [rows[f"{A:.3f}/{s}"] for s in cfg.seeds]
        # NaN (an RVE without a closed set-Voronoi cell) is read back from results.json as None
        phi = np.array([np.nan if r["phi"] is None else r["phi"] for r in sel], float)
        z = np.array([np.nan if r["Z"] is None else r["Z"] for r in sel], float)
        table.append({"A": A, "phi_mean": float(phi.mean()), "Z_mean": float(z.mean()),
                      "phi_std": float(phi.std(ddof=1)) if len(phi) > 1 else 0.0,
                      "Z_std": float(z.std(ddof=1)) if len(z) > 1 else 0.0, "n_seeds": len(sel),
                      "all_at_rest": all(r["reached_rest"] for r in sel)})
    _plot(run, cfg, table)
    moving = sorted(k for k, r in rows.items() if not r["reached_rest"])
    return {"rows": rows, "table": table, "all_at_rest": not moving,
            "warnings": [f"{len(moving)} packing(s) did not reach rest within setup.max_steps = "
                         f"{cfg.setup.max_steps} (A/seed {', '.join(moving[:6])}): their φ and Z are of "
                         "grains still moving"] if moving else []}


def _plot(run, cfg: EllipseValidationConfig, table) -> None:
    """``plots/phi_z_vs_aspect_ratio.png``: fig 5.8 (`granjax.viz.plot_phi_z_vs_aspect_ratio`)."""
    from granjax.viz import plot_phi_z_vs_aspect_ratio

    run.plots_dir.mkdir(parents=True, exist_ok=True)
    plot_phi_z_vs_aspect_ratio(run.plots_dir / "phi_z_vs_aspect_ratio.png", table, n_grains=cfg.n_grains)


ELLIPSE_VALIDATION_JOB = JobSpec(name="ellipse_validation", func=ellipse_validation,
                                 schema=EllipseValidationConfig, check=check)
"""The ``ellipse_validation`` job (its description: `granjax.jobs.registry.BUILTIN_JOBS`)."""
