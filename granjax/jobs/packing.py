"""The ``packing`` job: pluviate grains of chosen shapes, measure φ and Z, picture them (capabilities P1–P4, X1–X4).

Config (``configs/quickstart.yaml``)::

    job: packing
    seeds: [0]                 # one packing per seed (P4: mean and spread over seeds)
    shapes:                    # any canonical shape of granjax.shape, with a grain count each
      - {kind: ellipse, params: {a: 1.73, b: 1.10}, count: 60}
    setup: {per_row: 15, box_width: 108, box_height: null, k_n: 1.0e9, max_steps: 60000}
    measure: {rve_diameter: 50}

Writes into the run folder: ``results.json`` (φ and Z per seed, their mean
and standard deviation, steps, rest flag, timings), ``packing_seed<k>.npz``
(final positions, orientations, velocities, template index, contact pairs,
normal forces, RVE selection), ``templates.npz``, ``plots/packing_seed<k>.png``
(grains coloured per shape, RVE circle), ``plots/force_chains_seed<k>.png``
(line width ∝ normal force), ``vtk/`` (grains and contacts) and
``checkpoints/`` while it runs. Interrupted runs resume with
``granjax run --resume RUN_DIR``: finished seeds are kept, the running seed
continues from its last checkpoint to the same result as an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from granjax.io.config import ConfigError, param
from granjax.io.results import atomic_write
from granjax.jobs.registry import JobSpec
from granjax.jobs.shapes import CANONICAL_SHAPES, build_shape
from granjax.packing.pluviation import Pluviation, PluviationCheckpoint, pluviate

__all__ = ["PACKING_JOB", "MeasureConfig", "PackingConfig", "PackingShape", "build_templates",
           "checkpoint_template", "load_seed_checkpoint", "packing_job", "save_seed_checkpoint", "setup_for"]


@dataclass(frozen=True)
class PackingShape:
    """A grain shape and how many grains of it to pluviate."""

    kind: str = param("disk", choices=CANONICAL_SHAPES, help="constructor in granjax.shape")
    params: dict[str, Any] = param(default_factory=dict, help="constructor keyword arguments (m)")
    count: int = param(90, ge=1, help="number of grains of this shape")
    name: str | None = param(None, help="label in plots and results")


@dataclass(frozen=True)
class MeasureConfig:
    rve_diameter: float = param(50.0, gt=0, unit="m", help="RVE circle diameter (§5.2)")


@dataclass(frozen=True)
class PackingConfig:
    """Config of the ``packing`` job."""

    seeds: tuple[int, ...] = param((0,), ge=0, help="one packing per seed")
    shapes: tuple[PackingShape, ...] = param(
        default_factory=lambda: (PackingShape("disk", {"radius": 1.38}, 90),), help="grain shapes")
    density: float = param(2650.0, gt=0, unit="kg/m^2", help="density unless a shape sets one")
    setup: Pluviation = param(default_factory=Pluviation, exclude=("dim",),
                              help="granjax.packing.Pluviation (dim: that of the shapes)")
    measure: MeasureConfig = param(default_factory=MeasureConfig)
    plots: bool = param(True, help="write the packing and force-chain pictures")
    vtk: bool = param(True, help="write VTK files of grains and contacts")

    def __post_init__(self):
        if not self.shapes:
            raise ValueError("shapes must list at least one shape")
        if not self.seeds:
            raise ValueError("seeds must list at least one seed")


def build_templates(cfg: PackingConfig, source: str = ""):
    """The stacked `GrainTemplates` of the config's shapes (ConfigError if they mix 2D and 3D)."""
    from granjax.shape import stack

    built = [build_shape(s, cfg.density, key=f"shapes[{i}]", source=source) for i, s in enumerate(cfg.shapes)]
    dims = {t.dim for t in built}
    if len(dims) != 1:
        raise ConfigError("shapes mix 2D and 3D grains", key="shapes", source=source)
    return stack(built)


def setup_for(cfg: PackingConfig, dim: int) -> Pluviation:
    """The config's `Pluviation` with the dimension of its shapes."""
    return dataclasses.replace(cfg.setup, dim=dim)


def check(cfg: PackingConfig, source: str) -> None:
    """Before anything is written: shapes build, and the setup fits them."""
    from granjax.packing.pluviation import gas_state

    tpl = build_templates(cfg, source)
    try:
        setup = setup_for(cfg, tpl.dim)
        gas_state(tpl, [s.count for s in cfg.shapes], setup, seed=0)
    except ValueError as err:
        raise ConfigError(str(err), key="setup", source=source) from None


def save_seed_checkpoint(run, k: int, ck: PluviationCheckpoint) -> None:
    """Write seed k's `PluviationCheckpoint` to ``checkpoints/seed<k>.npz`` (atomic)."""
    from flax import serialization

    flat = _flatten(serialization.to_state_dict(ck))
    for name, size in ck.capacities.as_dict().items():  # static sizes: not in the state dict
        flat[f"__capacity/{name}"] = np.asarray(-1 if size is None else size)
    atomic_write(run.checkpoint_dir / f"seed{k}.npz", lambda f: np.savez(f, **flat))


def load_seed_checkpoint(run, k: int, like: PluviationCheckpoint) -> PluviationCheckpoint | None:
    """Seed k's checkpoint restored into the structure of ``like`` (None if there is none)."""
    import jax
    import jax.numpy as jnp
    from flax import serialization
    from granjax import dem

    path = run.checkpoint_dir / f"seed{k}.npz"
    if not path.exists():
        return None
    with np.load(path) as z:
        flat = {key: z[key] for key in z.files}
    sizes = {}
    for name in dem.Capacities().as_dict():
        v = int(flat.pop(f"__capacity/{name}", -1))
        sizes[name] = None if v < 0 else v
    caps = dem.Capacities(**sizes)
    restored = serialization.from_state_dict(like, _unflatten(flat))
    restored = jax.tree_util.tree_map(jnp.asarray, restored)
    return restored.replace(contacts=restored.contacts.replace(capacities=caps),
                            capacities=caps, steps=jnp.asarray(restored.steps))


def _flatten(d, prefix=""):
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            if not v:
                out[key + "/__empty"] = np.zeros(0)
            out.update(_flatten(v, key + "/"))
        elif v is None:
            out[key + "/__none"] = np.zeros(0)  # e.g. the empty bond slot of Contacts
        else:
            out[key] = np.asarray(v)
    return out


def _unflatten(flat):
    out: dict = {}
    for key, v in flat.items():
        parts = key.split("/")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        if parts[-1] == "__none":
            parent = out
            for p in parts[:-2]:
                parent = parent[p]
            parent[parts[-2]] = None
        elif parts[-1] != "__empty":
            node[parts[-1]] = v
    return out


def checkpoint_template(tpl, cfg, setup) -> PluviationCheckpoint:
    """A checkpoint-shaped pytree to restore into (leaf shapes are replaced on load)."""
    import jax.numpy as jnp
    from granjax import dem
    from granjax.packing.pluviation import gas_state, make_params

    x, ori, v, template, box = gas_state(tpl, [s.count for s in cfg.shapes], setup, seed=0)
    state = dem.init_state(x, tpl, orientation=ori, v=v, template=template)
    params = make_params(tpl, setup, box)
    bp = dem.BroadPhase(tpl, skin=1.0, verbose=False)
    contacts = bp.build(state, params)
    return PluviationCheckpoint(state=state, contacts=contacts, steps=jnp.asarray(0))


def packing_job(cfg: PackingConfig, run, progress) -> dict[str, Any]:
    """Pluviate one packing per seed, measure φ and Z in the RVE, write pictures and arrays."""
    t_build = time.perf_counter()
    tpl = build_templates(cfg)
    setup = setup_for(cfg, tpl.dim)
    counts = [s.count for s in cfg.shapes]
    names = [s.name or s.kind for s in cfg.shapes]
    run.add_timing("build_s", time.perf_counter() - t_build)
    run.save_arrays("templates", **{f: np.asarray(getattr(tpl, f)) for f in (
        "phi", "origin", "spacing", "grid_shape", "nodes", "node_weight", "node_mask", "volume",
        "mass", "inertia", "radius", "density")})
    run.update_record(seeds=list(cfg.seeds))
    per_seed = dict(run.results().get("per_seed", {}))
    studies = {}
    like = None
    compile_s, run_s = [], []
    for k, seed in enumerate(cfg.seeds):
        if str(seed) in per_seed:
            continue  # finished before an interruption
        resume = None
        if run.checkpoint_dir.joinpath(f"seed{seed}.npz").exists():
            like = like or checkpoint_template(tpl, cfg, setup)
            resume = load_seed_checkpoint(run, seed, like)

        def report(info, _k=k):
            unb = info.get("unbalanced")
            progress(info["steps"], info["max_steps"],
                     f"seed {cfg.seeds[_k]} ({_k + 1}/{len(cfg.seeds)}): KE {info['ke']:.3g} J"
                     + ("" if unb is None else f", unbalanced {unb:.3g}"))

        pk = pluviate(tpl, counts, seed=seed, setup=setup, resume=resume,
                      on_checkpoint=lambda ck, _s=seed: save_seed_checkpoint(run, _s, ck),
                      progress=report)
        m = pk.measure(rve_diameter=cfg.measure.rve_diameter)
        row = {**m, "seed": seed, "steps": pk.steps, "reached_rest": pk.reached_rest,
               "wall_s": pk.wall_time_s, "compile_s_estimate": pk.compile_time_s,
               "dt": float(pk.params.dt), "n_grains": pk.n_grains}
        compile_s.append(pk.compile_time_s)
        run_s.append(pk.wall_time_s)
        study = _rve_study(pk)
        row["rve_study"] = {"diameters": study.diameters, "deviation": study.deviation,
                            "z": study.z, "n_grains": study.n_grains}
        studies[seed] = study
        _write_outputs(run, cfg, pk, seed, names)
        per_seed[str(seed)] = row
        run.write_results({"per_seed": per_seed})
    if cfg.plots and studies:
        from granjax.viz import plot_rve_study

        run.plots_dir.mkdir(parents=True, exist_ok=True)
        plot_rve_study(run.plots_dir / "rve_study.png", list(studies.values()),
                       title="RVE size study (§5.5): |Z̄_i − Z| vs D")
    phis = np.array([per_seed[str(s)]["phi"] for s in cfg.seeds])
    zs = np.array([per_seed[str(s)]["Z"] for s in cfg.seeds])
    if compile_s:
        run.add_timing("compile_s", float(np.nansum(compile_s)))
        run.add_timing("run_s", float(np.sum(run_s)))
    return {
        "per_seed": per_seed, "phi_mean": float(phis.mean()), "Z_mean": float(zs.mean()),
        "phi_std": float(phis.std(ddof=1)) if len(phis) > 1 else 0.0,
        "Z_std": float(zs.std(ddof=1)) if len(zs) > 1 else 0.0,
        "n_seeds": len(cfg.seeds), "all_at_rest": all(per_seed[str(s)]["reached_rest"] for s in cfg.seeds),
        "shapes": [{"name": n, "count": c, "area": float(a)}
                   for n, c, a in zip(names, counts, np.asarray(tpl.volume))],
    }


def _rve_study(pk):
    """Z in circles of diameter 1, 2, … m about the mean centroid (§5.5, capabilities P3)."""
    from granjax.packing import measure

    x = np.asarray(pk.state.x)
    return measure.rve_study(x, pk.touching_pairs(), active=np.asarray(pk.state.active), box=pk.box,
                             radius=np.asarray(pk.templates.radius)[np.asarray(pk.state.template)],
                             touching_wall=pk.touching_wall())


def _view_box(pk, x) -> np.ndarray:
    """The box cropped a little above the packing's top, for pictures."""
    box = np.array(pk.box, dtype=float)
    top = float(x[:, -1].max() + 2 * np.max(np.asarray(pk.templates.radius)))
    box[1, -1] = min(box[1, -1], top)
    return box


def _write_outputs(run, cfg: PackingConfig, pk, seed: int, names) -> None:
    from granjax.packing import measure

    x = np.asarray(pk.state.x)
    f = pk.forces
    pairs = np.asarray(f.pairs)
    touching = np.asarray(f.touching)
    sel = measure.rve(x, np.asarray(pk.state.active), diameter=cfg.measure.rve_diameter, box=pk.box,
                      radius=np.asarray(pk.templates.radius)[np.asarray(pk.state.template)],
                      touching_wall=pk.touching_wall())
    run.save_arrays(f"packing_seed{seed}", x=x, orientation=np.asarray(pk.state.orientation),
                    v=np.asarray(pk.state.v), template=np.asarray(pk.state.template),
                    pairs=pairs[touching], normal_force=np.asarray(f.normal)[touching],
                    grain_normal=np.asarray(f.grain_normal), rve=sel, box=pk.box,
                    ke_history=pk.ke_history)
    nodes, mask = pk.world_nodes()
    if cfg.plots and pk.state.dim == 2:
        from granjax.viz import plot_force_chains, plot_packing

        center = x[np.asarray(pk.state.active)].mean(axis=0)
        run.plots_dir.mkdir(parents=True, exist_ok=True)
        view = _view_box(pk, x)
        plot_packing(run.plots_dir / f"packing_seed{seed}.png", nodes, mask,
                     color_index=np.asarray(pk.state.template), labels=names, box=view,
                     rve=(center, cfg.measure.rve_diameter), title=f"seed {seed}")
        plot_force_chains(run.plots_dir / f"force_chains_seed{seed}.png", x, pairs[touching],
                          np.asarray(f.normal)[touching], outlines=nodes, mask=mask, box=view,
                          shift=None if f.shift is None else np.asarray(f.shift)[touching],
                          title=f"force chains, seed {seed}")
    if cfg.vtk:
        from granjax.io.vtk import write_contacts, write_grains

        run.vtk_dir.mkdir(parents=True, exist_ok=True)
        write_grains(run.vtk_dir / f"grains_seed{seed}.vtp", nodes, mask,
                     grain_data={"template": np.asarray(pk.state.template),
                                 "Fn": np.asarray(f.grain_normal)}, encoding="raw")
        write_contacts(run.vtk_dir / f"contacts_seed{seed}.vtp", x, pairs[touching],
                       np.asarray(f.force)[touching], encoding="raw")


PACKING_JOB = JobSpec(name="packing", func=packing_job, schema=PackingConfig, check=check)
"""The ``packing`` job (its description: `granjax.jobs.registry.BUILTIN_JOBS`)."""
