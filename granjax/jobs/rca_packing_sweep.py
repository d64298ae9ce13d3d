"""The (R, C, A) → (φ, Z) packing sweep of §5.2–5.3 (capabilities P6, fig 5.5).

Run after a cloning sweep (the ``rca_sweep`` job, `granjax.jobs.rca_sweep`):
``granjax run configs/rca_packing_sweep.yaml --set library=RUN/library.npz``
(reduced, CPU) or ``configs/rca_packing_sweep_full.yaml`` (thesis size: 10
shapes × 90 grains per packing, 5 seeds per (R, C, A) point).

For each grid point of the library, the first ``shapes_per_packing``
successful clones of that target (fewer, down to ``min_shapes``, where the
GA produced fewer; points below that are skipped: white cells of fig 5.5)
are scaled to area ``area`` (6 m², Table 5.1) and made templates
(`granjax.shape.from_outline`); ``grains_per_shape`` grains of each rain into
the box (pluviation, §5.2) for every seed, and φ (set-Voronoi) and Z are
measured in the RVE. The (point, seed) packings run in batches of
``batch_size`` (`granjax.packing.sweep.run_sweep`, one batched engine run per
batch; 0: sized to the device's memory, `batch_size_for`).

Writes: results.json (one row per point and seed: φ, Z, steps, rest flag,
wall time of its batch; per point mean and std over seeds; ``batch_size``), ``maps.npz`` (``R``, ``C``,
``A`` axes and ``phi`` / ``Z`` means [nR, nC, nA], NaN where not packed),
``plots/phi_Z_maps.png`` (fig 5.5a layout, `granjax.viz.plot_phi_z_maps`: top
row φ, bottom row Z, one column per convexity C that holds packed points, A rows
× R columns cropped to the packed points, each cell's mean over seeds written in
it). Results are written after every batch; ``granjax run --resume RUN``
skips the (point, seed) packings already in results.json and cuts the batches
as the first run did (the recorded ``batch_size``), so it gets the numbers an
uninterrupted run gets.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from granjax.io.config import ConfigError, param
from granjax.jobs.registry import JobSpec
from granjax.jobs.runner import fault_point
from granjax.packing.pluviation import Pluviation

__all__ = ["RCAPackingConfig", "RCA_PACKING_JOB", "point_templates", "rca_packing_sweep"]


@dataclass(frozen=True)
class RCAPackingConfig:
    """Config of the (R, C, A) packing sweep (defaults: thesis §5.2–5.3)."""

    library: str = param("", help="shape library (.npz) of an rca_sweep run")
    shapes_per_packing: int = param(10, ge=1, help="distinct clones per packing (§5.3: 10)")
    min_shapes: int = param(10, ge=1, help="skip points with fewer successful clones")
    grains_per_shape: int = param(90, ge=1, help="grains of each clone per packing (§5.3: 90)")
    seeds: tuple[int, ...] = param((0, 1, 2, 3, 4), ge=0, unique=True, help="one packing per seed (§5.3: 5)")
    area: float = param(6.0, gt=0, unit="m^2", help="grain area (Table 5.1)")
    n_nodes: int = param(64, ge=8, help="surface nodes per grain template")
    density: float = param(2650.0, gt=0, unit="kg/m^2")
    points: tuple[tuple[float, float, float], ...] = param(
        default_factory=tuple, help="restrict to these (R, C, A) points (empty: all in the library)")
    max_points: int = param(0, ge=0, help="pack at most this many points (0: all)")
    setup: Pluviation = param(default_factory=Pluviation, exclude=("dim",),
                              help="granjax.packing.Pluviation (2D)")
    rve_diameter: float = param(50.0, gt=0, unit="m", help="RVE circle diameter (§5.2)")
    batch_size: int = param(0, ge=0, help="packings per batched engine run (0: as many as fit "
                                          "the device's memory, at most 8 on a CPU)")


def check(cfg: RCAPackingConfig, source: str) -> None:
    from pathlib import Path

    if not cfg.library or not Path(cfg.library).is_file():
        raise ConfigError(f"shape library {cfg.library!r} not found (the library.npz of an rca_sweep run)",
                          key="library", source=source)
    if cfg.min_shapes > cfg.shapes_per_packing:
        raise ConfigError(f"min_shapes = {cfg.min_shapes} exceeds shapes_per_packing = "
                          f"{cfg.shapes_per_packing}", key="min_shapes", source=source)


def point_templates(outlines, *, area: float, n_nodes: int, density: float):
    """Stacked `GrainTemplates` of outlines [T, n, 2], each scaled to ``area`` (m²)."""
    from granjax.shape import descriptors2d as d2
    from granjax.shape import from_outline, stack

    out = []
    for o in outlines:
        o = np.asarray(o, np.float64)
        scale = np.sqrt(area / float(d2.polygon_area(o)))
        out.append(from_outline((o - o.mean(axis=0)) * scale, n_nodes=n_nodes, density=density))
    return stack(out)


def _points(cfg, lib):
    """{(R, C, A): library indices of its successful clones}, in library order."""
    groups: dict[tuple, list[int]] = {}
    for n, (t, ok) in enumerate(zip(lib.target, lib.success)):
        key = tuple(round(float(v), 6) for v in t)
        groups.setdefault(key, [])
        if ok:
            groups[key].append(n)
    if cfg.points:
        wanted = {tuple(round(float(v), 6) for v in p) for p in cfg.points}
        groups = {k: v for k, v in groups.items() if k in wanted}
    return groups


def rca_packing_sweep(cfg: RCAPackingConfig, run, progress) -> dict[str, Any]:
    """Pack grains cloned at each (R, C, A) point; φ and Z maps (fig 5.5)."""
    from granjax.cloning import ShapeLibrary
    from granjax.packing.sweep import SweepMember, batch_size_for, run_sweep
    from granjax.viz import plot_phi_z_maps

    lib = ShapeLibrary.load(cfg.library)
    groups = _points(cfg, lib)
    usable = {k: v[:cfg.shapes_per_packing] for k, v in groups.items() if len(v) >= cfg.min_shapes}
    n_too_few = len(groups) - len(usable)
    if cfg.max_points:
        usable = dict(list(usable.items())[:cfg.max_points])
    setup = dataclasses.replace(cfg.setup, dim=2)
    before = run.results()
    rows = list(before.get("rows", []))
    done = {(tuple(r["point"]), r["seed"]) for r in rows}
    templates = {}

    def tpl(point):
        if point not in templates:
            templates[point] = point_templates(lib.outlines[usable[point]], area=cfg.area,
                                               n_nodes=cfg.n_nodes, density=cfg.density)
        return templates[point]

    members = [SweepMember(key=(point, seed), templates=None,
                           counts=[cfg.grains_per_shape] * len(ids), seed=seed)
               for point, ids in usable.items() for seed in cfg.seeds]
    pending = [m for m in members if m.key not in done]
    for m in pending:
        m.templates = tpl(m.key[0])
    batch = int(before.get("batch_size") or cfg.batch_size or
                (batch_size_for(pending, 2) if pending else 1))

    def record(batch_members, packings):
        for mem, pk in zip(batch_members, packings):
            m = pk.measure(rve_diameter=cfg.rve_diameter)
            rows.append({"point": list(mem.key[0]), "seed": mem.seed, "phi": m["phi"],
                         "Z": m["Z"], "n_rve": m["n_rve"], "n_shapes": len(mem.counts),
                         "steps": pk.steps, "reached_rest": pk.reached_rest,
                         "wall_s": pk.wall_time_s, "batch": len(batch_members)})
        run.write_results({"rows": rows, "batch_size": batch})  # resumable after every batch
        fault_point("batch_done")

    t0 = time.perf_counter()
    run_sweep(members, setup, batch_size=batch, done=done, on_batch=record,
              progress=lambda k, n, msg: progress(k, n, msg))
    run.add_timing("packing_s", time.perf_counter() - t0)
    Rs, Cs, As = (np.unique(np.round(lib.target[:, d], 6)) for d in range(3))
    phi = np.full((len(Rs), len(Cs), len(As)), np.nan)
    z = np.full_like(phi, np.nan)
    summary = []
    for point in usable:
        sel = [r for r in rows if tuple(r["point"]) == point]
        if not sel:
            continue
        i, j, kk = (int(np.argmin(np.abs(ax - v))) for ax, v in zip((Rs, Cs, As), point))
        # (NaN, an RVE without a closed cell, is read back from results.json as None)
        ph, zz = (np.array([np.nan if r[k] is None else r[k] for r in sel], float)
                  for k in ("phi", "Z"))
        phi[i, j, kk], z[i, j, kk] = ph.mean(), zz.mean()
        summary.append({"point": list(point), "phi_mean": float(ph.mean()), "phi_std": float(ph.std()),
                        "Z_mean": float(zz.mean()), "Z_std": float(zz.std()), "n_seeds": len(sel)})
    run.save_arrays("maps", R=Rs, C=Cs, A=As, phi=phi, Z=z)
    run.plots_dir.mkdir(parents=True, exist_ok=True)
    plot_phi_z_maps(run.plots_dir / "phi_Z_maps.png", (Rs, Cs, As), phi, z)
    moving = [f"{r['point']}/{r['seed']}" for r in rows if not r["reached_rest"]]
    return {"rows": rows, "points": summary, "n_points_packed": len(summary),
            "n_points_skipped": n_too_few, "n_points_left_out": len(groups) - n_too_few - len(usable),
            "all_at_rest": not moving,
            "warnings": [f"{len(moving)} packing(s) did not reach rest within setup.max_steps = "
                         f"{cfg.setup.max_steps} (point/seed {', '.join(moving[:4])}): their φ and Z are of "
                         "grains still moving"] if moving else []}


RCA_PACKING_JOB = JobSpec(name="rca_packing_sweep", func=rca_packing_sweep, schema=RCAPackingConfig,
                          check=check)
"""The ``rca_packing_sweep`` job (its description: `granjax.jobs.registry.BUILTIN_JOBS`)."""
