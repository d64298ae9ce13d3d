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
(grains coloured per shape, the RVE circle, φ and Z in the title; 3D packings: a
shaded 3D view with the RVE sphere, the core region's φ and Z too),
``plots/force_chains_seed<k>.png`` (2D: line width ∝ normal force, with a force
scale), ``plots/rve_study.png`` (|Z̄_i − Z| against the RVE diameter per seed, the
diameter used dashed; `granjax.viz`), ``vtk/`` (grains and contacts) and
``checkpoints/seed<k>.npz`` (each seed's last checkpoint, kept). Interrupted runs resume
with ``granjax run --resume RUN_DIR``: finished seeds are kept, the running seed
continues from its last checkpoint to the same result as an uninterrupted run (a
checkpoint taken at rest gives the same packing without another step; the
kinetic-energy history and wall time cover all sessions). A checkpoint is restored
only into the config it was written for, every leaf checked (`load_seed_checkpoint`).

A packing that reaches ``setup.max_steps`` before rest is measured all the same, but
its row says ``status: not_at_rest``, results.json says ``all_at_rest: false`` with a
warning, its pictures say so in their title, and the run ends ``not_at_rest``
(``granjax run`` exits with 3).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from granjax.io.config import ConfigError, param, to_dict
from granjax.io.results import CheckpointMismatch, load_pytree, read_pytree_meta, save_pytree
from granjax.jobs.registry import JobSpec
from granjax.jobs.runner import fault_point
from granjax.jobs.shapes import CANONICAL_SHAPES, build_shape
from granjax.packing.pluviation import Pluviation, PluviationCheckpoint, pluviate

__all__ = ["CHECKPOINT_FORMAT", "PACKING_JOB", "MeasureConfig", "PackingConfig", "PackingShape", "RestEta",
           "build_templates", "checkpoint_config", "checkpoint_template", "load_seed_checkpoint",
           "packing_job", "packing_summary", "save_seed_checkpoint", "setup_for"]

#: Version of the layout of ``checkpoints/seed<k>.npz`` (a file of another layout is refused).
CHECKPOINT_FORMAT = 2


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

    seeds: tuple[int, ...] = param((0,), ge=0, unique=True, help="one packing per seed (each once)")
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


def checkpoint_config(cfg: PackingConfig, seed: int) -> dict[str, Any]:
    """What a seed's trajectory depends on (shapes, density, setup, seed): a checkpoint is
    restored only into a config that gives the same."""
    d = to_dict(cfg)
    return {"seed": int(seed), "shapes": d["shapes"], "density": d["density"], "setup": d["setup"]}


def save_seed_checkpoint(run, seed: int, ck: PluviationCheckpoint, cfg: PackingConfig | None = None) -> None:
    """Write seed ``seed``'s `PluviationCheckpoint` to ``checkpoints/seed<seed>.npz`` (atomic).

    The file holds every leaf of the checkpoint with its key path (`granjax.io.save_pytree`),
    and as metadata the static buffer sizes, whether the contact forces at rest are in
    it, and `checkpoint_config` (when ``cfg`` is given).
    """
    meta = {"format": CHECKPOINT_FORMAT, "seed": int(seed), "steps": int(ck.steps),
            "reached_rest": bool(ck.reached_rest), "has_forces": ck.forces is not None,
            "capacities": ck.capacities.as_dict(),
            "config": None if cfg is None else checkpoint_config(cfg, seed)}
    save_pytree(run.checkpoint_dir / f"seed{seed}.npz", ck, meta)


def _config_difference(stored: dict, now: dict) -> str:
    from granjax.jobs.runner import _flat

    a, b = _flat(stored), _flat(now)
    diff = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    return "; ".join(f"{k}: {a.get(k)!r} in the checkpoint, {b.get(k)!r} in the config" for k in diff[:4])


def load_seed_checkpoint(run, seed: int, tpl, cfg: PackingConfig, setup: Pluviation) -> PluviationCheckpoint | None:
    """Seed ``seed``'s checkpoint, every leaf checked against the config (None if there is none).

    The file must be of this layout (`CHECKPOINT_FORMAT`) and written for the same shapes,
    density, setup and seed (`checkpoint_config`); each leaf's key path, shape and dtype must
    be those of the state, contact list and forces that this config gives with the stored
    buffer sizes (`checkpoint_template`). Anything else raises `CheckpointMismatch` naming
    the file and what differs.
    """
    from granjax import dem

    path = run.checkpoint_dir / f"seed{seed}.npz"
    if not path.exists():
        return None
    meta = read_pytree_meta(path)
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointMismatch(f"checkpoint {path} has layout {meta.get('format')!r}, this granjax reads "
                                 f"{CHECKPOINT_FORMAT}: start a new run (or remove the file to redo seed {seed})")
    now = checkpoint_config(cfg, seed)
    if meta.get("config") is not None and meta["config"] != now:
        raise CheckpointMismatch(f"checkpoint {path} was written for another config "
                                 f"({_config_difference(meta['config'], now)}); a resume continues the "
                                 "run it was written for: restore that config.yaml or start a new run")
    caps = dem.Capacities(**meta["capacities"])
    like = checkpoint_template(tpl, cfg, setup, seed=seed, capacities=caps,
                               n_history=int(meta["steps"]), with_forces=bool(meta["has_forces"]))
    ck, _ = load_pytree(path, like)
    ck = ck.replace(contacts=ck.contacts.replace(capacities=caps), capacities=caps)
    if int(ck.steps) != int(meta["steps"]) or ck.ke_history.shape[0] != int(ck.steps):
        raise CheckpointMismatch(f"checkpoint {path}: {int(ck.steps)} steps but {ck.ke_history.shape[0]} "
                                 "kinetic energies recorded")
    return ck


def checkpoint_template(tpl, cfg, setup, *, seed: int = 0, capacities=None, n_history: int = 0,
                        with_forces: bool = False) -> PluviationCheckpoint:
    """The checkpoint this config gives (seed ``seed``'s gas state, a contact list with
    ``capacities``, ``n_history`` kinetic energies, the forces at rest if ``with_forces``):
    the structure, shapes and dtypes a stored checkpoint must have."""
    import jax
    import jax.numpy as jnp
    from granjax import dem
    from granjax.packing.pluviation import gas_state, make_params

    x, ori, v, template, box = gas_state(tpl, [s.count for s in cfg.shapes], setup, seed=seed)
    state = dem.init_state(x, tpl, orientation=ori, v=v, template=template)
    params = make_params(tpl, setup, box)
    bp = dem.BroadPhase(tpl, skin=1.0, capacities=capacities, verbose=False)
    contacts = bp.build(state, params)
    if capacities is not None and contacts.capacities != capacities:
        raise CheckpointMismatch(f"a contact list with the checkpoint's buffer sizes {capacities} cannot "
                                 f"be built for this config (got {contacts.capacities})")
    forces = jax.eval_shape(dem.contact_forces, state, contacts, tpl, params) if with_forces else None
    return PluviationCheckpoint(state=state, contacts=contacts, steps=jnp.asarray(0),
                                reached_rest=np.asarray(False), ke_history=np.zeros(n_history),
                                wall_s=np.asarray(0.0), forces=forces,
                                capacities=contacts.capacities)


class RestEta:
    """Steps (and seconds) left to rest, estimated from the kinetic energy at chunk ends.

    Once the kinetic energy decays (after the grains' fall), log KE is fitted by a line in
    the step count over the last ``window`` chunk ends and extrapolated to the rest
    threshold; seconds are the steps left × the recent seconds per step (the first chunk,
    which compiles, left out). `update` returns (steps at rest, seconds left) or
    (None, None) while no estimate can be made (KE still rising). The estimate is capped at
    the step limit: no ETA runs past ``max_steps``.
    """

    def __init__(self, window: int = 8):
        self.window = window
        self.points: list[tuple[int, float, float]] = []  # (steps, ke, time)

    def update(self, steps: int, ke: float, threshold: float, max_steps: int,
               now: float | None = None) -> tuple[int | None, float | None]:
        now = time.perf_counter() if now is None else now
        self.points.append((int(steps), float(ke), now))
        pts = self.points
        if len(pts) < 3 or not (ke > 0 and threshold > 0):
            return None, None
        rate = None
        recent = pts[1:][-self.window:]
        if len(recent) >= 2 and recent[-1][0] > recent[0][0]:
            rate = (recent[-1][2] - recent[0][2]) / (recent[-1][0] - recent[0][0])
        if ke <= threshold:  # waiting for the unbalanced-force criterion: a chunk or so
            left = 0
        else:
            peak = int(np.argmax([p[1] for p in pts]))
            tail = [p for p in pts[peak:] if p[1] > 0][-self.window:]
            if len(tail) < 3:
                return None, None
            s_ = np.array([p[0] for p in tail], float)
            slope = np.polyfit(s_, np.log([p[1] for p in tail]), 1)[0]
            if not slope < 0:
                return None, None
            left = (math.log(ke) - math.log(threshold)) / -slope
        at_rest = int(min(max_steps, steps + left))
        return at_rest, None if rate is None else rate * (at_rest - steps)


def packing_job(cfg: PackingConfig, run, progress) -> dict[str, Any]:
    """Pluviate one packing per seed, measure φ and Z in the RVE, write pictures and arrays."""
    n = sum(s.count for s in cfg.shapes)
    progress.stage(f"building {len(cfg.shapes)} grain shape(s) for {n} grains × {len(cfg.seeds)} seed(s)")
    t_build = time.perf_counter()
    tpl = build_templates(cfg)
    setup = setup_for(cfg, tpl.dim)
    counts = [s.count for s in cfg.shapes]
    names = [s.name or s.kind for s in cfg.shapes]
    run.add_timing("build_s", time.perf_counter() - t_build)
    run.save_arrays("templates", **{f: np.asarray(getattr(tpl, f)) for f in (
        "phi", "origin", "spacing", "grid_shape", "nodes", "node_weight", "node_mask", "volume",
        "mass", "inertia", "radius", "density")})
    per_seed = dict(run.results().get("per_seed", {}))
    compile_s, run_s = [], []
    simulated = False  # whether this process has stepped a seed (the chunk is compiled then)
    for k, seed in enumerate(cfg.seeds):
        if str(seed) in per_seed:
            continue  # finished before an interruption
        label = f"seed {seed} ({k + 1}/{len(cfg.seeds)})"
        resume = load_seed_checkpoint(run, seed, tpl, cfg, setup)
        if resume is not None:
            progress.stage(f"{label}: resuming at step {int(resume.steps)}"
                           + (" (at rest: no further step)" if bool(resume.reached_rest) else ""))
        if resume is None or not bool(resume.reached_rest):
            progress.stage(f"{label}: gas state of {n} grains, contact list, " + (
                f"compiling the engine's {setup.chunk}-step chunk (a first run compiles for tens of seconds; "
                "later runs load it from the compile cache)" if not simulated else "stepping"))
            simulated = True
        eta = RestEta()

        def report(info, _label=label, _eta=eta):
            at_rest, seconds = _eta.update(info["steps"], info["ke"], info["ke_threshold"], info["max_steps"])
            unb = info.get("unbalanced")
            msg = (f"{_label}: KE {info['ke']:.3g} J (rest < {info['ke_threshold']:.3g})"
                   + ("" if unb is None else f", unbalanced {unb:.3g}"))
            if at_rest is None:
                progress(info["steps"], None, msg + f"; estimating the steps to rest (max {info['max_steps']:,})")
            elif at_rest <= info["steps"]:
                progress(info["steps"], None, msg + f"; KE below the rest threshold, waiting for the "
                         f"unbalanced-force ratio (< {info['unbalanced_threshold']:g}; max {info['max_steps']:,})")
            else:
                progress(info["steps"], at_rest, msg + f"; rest expected near step {at_rest:,} "
                         f"(max {info['max_steps']:,})", eta=seconds)

        def checkpoint(ck, _seed=seed):
            save_seed_checkpoint(run, _seed, ck, cfg)
            fault_point("checkpoint")

        pk = pluviate(tpl, counts, seed=seed, setup=setup, resume=resume, on_checkpoint=checkpoint,
                      progress=report)
        progress.close()
        fault_point("simulated")
        state = "at rest" if pk.reached_rest else f"NOT AT REST at max_steps = {setup.max_steps:,}"
        progress.stage(f"{label}: {state} after {pk.steps:,} steps; measuring φ (set-Voronoi) and Z, "
                       "writing arrays" + (", pictures" if cfg.plots else "") + (", VTK" if cfg.vtk else ""))
        m = pk.measure(rve_diameter=cfg.measure.rve_diameter)
        row = {**m, "seed": seed, "status": "at_rest" if pk.reached_rest else "not_at_rest",
               "steps": pk.steps, "reached_rest": pk.reached_rest, "max_steps": setup.max_steps,
               "wall_s": pk.wall_time_s, "compile_s_estimate": pk.compile_time_s,
               "dt": float(pk.params.dt), "n_grains": pk.n_grains}
        compile_s.append(pk.compile_time_s)
        run_s.append(pk.wall_time_s)
        study = _rve_study(pk)
        row["rve_study"] = {f.name: getattr(study, f.name) for f in dataclasses.fields(study)}
        _write_outputs(run, cfg, pk, seed, names, m)
        per_seed[str(seed)] = row
        run.write_results({"per_seed": per_seed})
        fault_point("seed_done")
    rows = [per_seed[str(s)] for s in cfg.seeds]
    if cfg.plots:
        _plot_rve_study(run, cfg, rows)
    phis = np.array([np.nan if r["phi"] is None else r["phi"] for r in rows], dtype=float)
    zs = np.array([np.nan if r["Z"] is None else r["Z"] for r in rows], dtype=float)
    if compile_s:
        run.add_timing("compile_s", float(np.nansum(compile_s)))
        run.add_timing("run_s", float(np.sum(run_s)))
    moving = [r["seed"] for r in rows if not r["reached_rest"]]
    warnings = [] if not moving else [
        f"seed(s) {', '.join(map(str, moving))} did not reach rest within setup.max_steps = "
        f"{setup.max_steps}: their φ and Z are of grains still moving; raise setup.max_steps"]
    return {
        "status": "not_at_rest" if moving else "at_rest", "warnings": warnings,
        "per_seed": per_seed, "phi_mean": float(phis.mean()), "Z_mean": float(zs.mean()),
        "phi_std": float(phis.std(ddof=1)) if len(phis) > 1 else 0.0,
        "Z_std": float(zs.std(ddof=1)) if len(zs) > 1 else 0.0,
        "n_seeds": len(cfg.seeds), "all_at_rest": not moving,
        "shapes": [{"name": n, "count": c, "area": float(a)}
                   for n, c, a in zip(names, counts, np.asarray(tpl.volume))],
    }


def _fmt(v, digits=3) -> str:
    return "nan" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def packing_summary(results, run) -> list[str]:
    """The lines ``granjax run`` prints when a packing job ends (`JobSpec.summary`)."""
    rows = list(results.get("per_seed", {}).values())
    if not rows:
        return []
    n = len(rows)
    spread = f" ± {_fmt(results.get('phi_std'))}" if n > 1 else ""
    zspread = f" ± {_fmt(results.get('Z_std'), 2)}" if n > 1 else ""
    lines = [f"φ = {_fmt(results.get('phi_mean'))}{spread}, Z = {_fmt(results.get('Z_mean'), 2)}{zspread}"
             + (f"  (mean ± sample std over {n} seeds)" if n > 1 else "")
             + f"  in the RVE of diameter {rows[0].get('rve_diameter', 0):g} m"]
    for r in rows:
        rest = ("at rest" if r.get("reached_rest")
                else f"NOT AT REST (stopped at setup.max_steps = {r.get('max_steps', r['steps']):,})")
        lines.append(f"seed {r['seed']}: φ {_fmt(r.get('phi'))}, Z {_fmt(r.get('Z'), 2)} "
                     f"({r.get('n_rve')} RVE grains of {r.get('n_grains')}), {rest} after {r['steps']:,} steps, "
                     f"{r.get('wall_s', 0):.1f} s")
    for w in results.get("warnings", []):
        lines.append(f"WARNING: {w}")
    pics = sorted(p.name for p in run.plots_dir.glob("*.png")) if run.plots_dir.is_dir() else []
    if pics:
        lines.append(f"pictures: plots/ ({', '.join(pics)})")
    lines.append("numbers: results.json; arrays: packing_seed<k>.npz"
                 + ("; ParaView: vtk/" if (run.path / "vtk").is_dir() else ""))
    return lines


def _rve_study(pk):
    """Z in circles of diameter 1, 2, … m about the mean centroid (§5.5, capabilities P3)."""
    from granjax.packing import rve_study

    x = np.asarray(pk.state.x)
    return rve_study(x, pk.touching_pairs(), active=np.asarray(pk.state.active), box=pk.box,
                     radius=np.asarray(pk.templates.radius)[np.asarray(pk.state.template)],
                     touching_wall=pk.touching_wall())


def _plot_rve_study(run, cfg: PackingConfig, rows) -> None:
    """``plots/rve_study.png``: |Z̄_i − Z| against D for every seed, the RVE used dashed (fig 5.9b)."""
    from granjax.packing import RVEStudy
    from granjax.viz import plot_rve_study

    def as_array(v):
        return np.array([np.nan if x is None else x for x in v], dtype=float) if isinstance(v, list) else v

    studies = [RVEStudy(**{k: as_array(v) for k, v in r["rve_study"].items()}) for r in rows]
    run.plots_dir.mkdir(parents=True, exist_ok=True)
    plot_rve_study(run.plots_dir / "rve_study.png", studies, labels=[f"seed {r['seed']}" for r in rows],
                   rve_diameter=cfg.measure.rve_diameter)


def _view_box(pk, x) -> np.ndarray:
    """The box cropped a little above the packing's top, for pictures."""
    box = np.array(pk.box, dtype=float)
    top = float(x[:, -1].max() + 2 * np.max(np.asarray(pk.templates.radius)))
    box[1, -1] = min(box[1, -1], top)
    return box


def _plot_packing(run, cfg: PackingConfig, pk, seed: int, names, m, x, nodes, mask, pairs, normal, shift) -> None:
    """``plots/packing_seed<k>.png`` and, in 2D, ``plots/force_chains_seed<k>.png``.

    Titles: the seed and grain count, φ and Z of the RVE (``m``: `Packing.measure`), in 3D
    the core region's beside them, and a red warning when the packing did not reach rest.
    2D: `granjax.viz.plot_packing` (grains per shape, RVE circle) and `plot_force_chains`
    (line width ∝ |F_n|, force scale); 3D: `granjax.viz.plot_packing_3d` (shaded grains,
    RVE sphere); 3D contact forces are in ``vtk/contacts_seed<k>.vtp``.
    """
    from granjax.viz import plot_force_chains, plot_packing, plot_packing_3d

    center = x[np.asarray(pk.state.active)].mean(axis=0)
    view = _view_box(pk, x)
    run.plots_dir.mkdir(parents=True, exist_ok=True)
    stopped = "" if pk.reached_rest else f", stopped at max_steps = {pk.steps:,}"
    what = f"seed {seed}: {pk.n_grains} grains{stopped}"
    measures = {"phi": m["phi"], "z": m["Z"], "at_rest": bool(pk.reached_rest)}
    rve = (center, cfg.measure.rve_diameter)
    if pk.state.dim == 3:
        core = None
        if m.get("n_core"):
            core = (f"core region ({m['n_core']} grains): φ = {_fmt(m.get('phi_core'))}, "
                    f"Z = {_fmt(m.get('Z_core'), 2)}")
        plot_packing_3d(run.plots_dir / f"packing_seed{seed}.png", nodes, mask,
                        color_index=np.asarray(pk.state.template), labels=names, box=view, rve=rve,
                        title=f"{what}; φ and Z in the RVE sphere (dashed)", note=core,
                        **measures)
        return
    plot_packing(run.plots_dir / f"packing_seed{seed}.png", nodes, mask, color_index=np.asarray(pk.state.template),
                 labels=names, box=view, rve=rve, title=f"{what}; φ and Z in the RVE (dashed circle)", **measures)
    plot_force_chains(run.plots_dir / f"force_chains_seed{seed}.png", x, pairs, normal, outlines=nodes, mask=mask,
                      box=view, shift=shift, title=f"force chains, {what}; φ and Z in the RVE", **measures)


def _write_outputs(run, cfg: PackingConfig, pk, seed: int, names, m) -> None:
    from granjax.packing import rve

    x = np.asarray(pk.state.x)
    f = pk.forces
    pairs = np.asarray(f.pairs)
    touching = np.asarray(f.touching)
    sel = rve(x, np.asarray(pk.state.active), diameter=cfg.measure.rve_diameter, box=pk.box,
              radius=np.asarray(pk.templates.radius)[np.asarray(pk.state.template)],
              touching_wall=pk.touching_wall())
    run.save_arrays(f"packing_seed{seed}", x=x, orientation=np.asarray(pk.state.orientation),
                    v=np.asarray(pk.state.v), template=np.asarray(pk.state.template),
                    pairs=pairs[touching], normal_force=np.asarray(f.normal)[touching],
                    grain_normal=np.asarray(f.grain_normal), rve=sel, box=pk.box,
                    ke_history=pk.ke_history)
    fault_point("outputs")
    nodes, mask = pk.world_nodes()
    if cfg.plots:
        _plot_packing(run, cfg, pk, seed, names, m, x, nodes, mask, pairs[touching], np.asarray(f.normal)[touching],
                      None if f.shift is None else np.asarray(f.shift)[touching])
    if cfg.vtk:
        from granjax.io.vtk import write_contacts, write_grains

        run.vtk_dir.mkdir(parents=True, exist_ok=True)
        write_grains(run.vtk_dir / f"grains_seed{seed}.vtp", nodes, mask,
                     grain_data={"template": np.asarray(pk.state.template),
                                 "Fn": np.asarray(f.grain_normal)}, encoding="raw")
        write_contacts(run.vtk_dir / f"contacts_seed{seed}.vtp", x, pairs[touching],
                       np.asarray(f.force)[touching], encoding="raw")


PACKING_JOB = JobSpec(name="packing", func=packing_job, schema=PackingConfig, check=check,
                      summary=packing_summary)
"""The ``packing`` job (its description: `granjax.jobs.registry.BUILTIN_JOBS`)."""
