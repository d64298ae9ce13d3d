"""Shape design (capabilities O1–O3): the grain shape that maximises, minimises or hits a target
of a jammed packing's measure, by gradient, GA and Gaussian-process surrogate at equal budgets.

Run: ``granjax run configs/shape_design.yaml``. The objective is a function of the shape
parameter θ of a differentiable family (``family``: ellipse aspect ratio A, or the corner
radius ρ of a rounded regular polygon): the packing of ``n_grains`` such grains jammed in a
periodic cell under the pressure ``jam.pressure`` from the random start of ``seed``
(`granjax.design.jam`), every evaluation from the same start, so all methods optimise the same
function. The gradient method follows the implicit gradient dφ/dθ
(`granjax.design.implicit.DifferentiableJam`). An optional ``scan`` evaluates the objective on
a grid of θ to show the landscape the methods search.

Outputs: ``results.json`` (per method the best θ, its measures, every evaluation), the scan,
``arrays/best_<method>.npz`` (the best packing's positions, orientations and cell), plots
``design_convergence.png`` (best objective so far vs evaluations), ``design_landscape.png``
(the scan and every method's evaluations, 1D families) and ``best_packing.png``. A resumed run
keeps the scan points and the methods already finished; an interrupted method starts again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from granjax.design.jam import JamSetup
from granjax.io.config import ConfigError, param
from granjax.jobs.registry import JobSpec

__all__ = ["SHAPE_DESIGN_JOB", "ShapeDesignConfig", "shape_design", "shape_design_summary"]

_GRADIENT_MEASURES = ("phi", "cell")


@dataclass(frozen=True)
class ShapeDesignConfig:
    """Config of the ``shape_design`` job (defaults: a 32-ellipse search for the densest A)."""

    family: str = param("ellipse", choices=("ellipse", "rounded_polygon"),
                        help="ellipse: θ = aspect ratio A = b/a at fixed area; rounded_polygon: θ = "
                             "corner radius ρ of a regular polygon of fixed apothem")
    size: float = param(0.5, gt=0, help="ellipse: radius of the equal-area disk; rounded_polygon: "
                                        "apothem")
    n_sides: int = param(4, ge=3, help="rounded_polygon: number of sides")
    n_nodes: int = param(64, ge=8, help="surface nodes per grain")
    n_grains: int = param(32, ge=4)
    lower: float = param(0.4, gt=0, help="smallest θ searched")
    upper: float = param(1.0, gt=0, help="largest θ searched")
    theta0: float | None = param(None, help="start of the gradient method (default: the box centre)")
    measure: str = param("phi", choices=("phi", "Z", "cell"),
                         help="the measure optimised (the gradient method: phi or cell)")
    goal: str = param("max", choices=("max", "min", "target"))
    target: float | None = param(None, help="the value aimed at when goal = target")
    methods: tuple[str, ...] = param(("gradient", "ga", "surrogate"), unique=True,
                                     choices=("gradient", "ga", "surrogate"))
    budget: int = param(10, ge=1, help="full evaluations (jammed packings) per method")
    learning_rate: float = param(0.05, gt=0, help="gradient: Adam step, in units of θ")
    population: int = param(4, ge=2, help="ga: population size")
    sigma: float = param(0.15, gt=0, le=1, help="ga: mutation σ as a fraction of the box")
    kappa: float = param(2.0, ge=0, help="surrogate: upper-confidence-bound weight")
    scan: int = param(0, ge=0, help="θ grid points of a brute-force scan of the objective (0: none)")
    seed: int = param(0, ge=0, help="random start of every packing; the GA's and surrogate's seed")
    jam: JamSetup = param(default_factory=lambda: JamSetup(pressure=1e-4, force_tol=1e-8,
                                                           pressure_tol=1e-8, max_steps=400_000,
                                                           chunk=10_000),
                          exclude=("mu", "rotations"),
                          help="granjax.design.JamSetup (frictionless; orientations free)")


def check(cfg: ShapeDesignConfig, source: str) -> None:
    """Before anything runs: a consistent box, objective and family."""
    if cfg.lower >= cfg.upper:
        raise ConfigError(f"lower = {cfg.lower} must be below upper = {cfg.upper}", key="lower",
                          source=source)
    if cfg.family == "ellipse" and cfg.upper > 1.0:
        raise ConfigError(f"an ellipse's aspect ratio is at most 1, got upper = {cfg.upper}",
                          key="upper", source=source)
    if cfg.family == "rounded_polygon" and cfg.upper >= cfg.size:
        raise ConfigError(f"the corner radius must stay below the apothem size = {cfg.size}, got "
                          f"upper = {cfg.upper}", key="upper", source=source)
    if cfg.theta0 is not None and not cfg.lower <= cfg.theta0 <= cfg.upper:
        raise ConfigError(f"theta0 = {cfg.theta0} outside [lower, upper] = [{cfg.lower}, {cfg.upper}]",
                          key="theta0", source=source)
    if (cfg.goal == "target") != (cfg.target is not None):
        raise ConfigError("give target exactly when goal = target", key="target", source=source)
    # the jammed cell must be wider than 2 × the pair reach (`granjax.design.jam`): estimated
    # at φ = 0.92 (denser than any jammed packing of these shapes) for the smallest grain
    if cfg.family == "ellipse":
        r_max, area = cfg.size / math.sqrt(cfg.lower), math.pi * cfg.size ** 2
    else:
        n, rho = cfg.n_sides, cfg.upper
        r_max = cfg.size / math.cos(math.pi / n)
        area = (n * (cfg.size - rho) ** 2 * math.tan(math.pi / n)
                + 2 * n * (cfg.size - rho) * math.tan(math.pi / n) * rho + math.pi * rho ** 2)
    # 2 × (r_max + the culling margin h √2 / 2 ≤ 0.1 size) + the default skin (0.2 r̄ ≤ 0.2 r_max)
    reach = 2.2 * r_max + 0.2 * cfg.size
    if math.sqrt(cfg.n_grains * area / 0.92) <= 2 * reach:
        need = math.ceil(0.92 * (2 * reach) ** 2 / area) + 1
        raise ConfigError(f"{cfg.n_grains} grains jam in a periodic cell smaller than 2 × the pair "
                          f"reach of the most elongated grain (θ = {cfg.lower if cfg.family == 'ellipse' else cfg.upper}): "
                          f"use n_grains >= {need}", key="n_grains", source=source)
    if "gradient" in cfg.methods and cfg.measure not in _GRADIENT_MEASURES:
        raise ConfigError(f"the gradient method needs a differentiable measure ({', '.join(_GRADIENT_MEASURES)});"
                          f" {cfg.measure!r} is piecewise constant in θ: use ga / surrogate",
                          key="measure", source=source)


def family_of(cfg: ShapeDesignConfig):
    """The differentiable shape family the config names."""
    from granjax.design import shapes

    if cfg.family == "ellipse":
        return shapes.ellipse(area=math.pi * cfg.size ** 2, n_nodes=cfg.n_nodes, min_aspect=cfg.lower)
    return shapes.rounded_polygon(cfg.n_sides, size=cfg.size, n_nodes=cfg.n_nodes)


def _draw_cell(path, jammed, title):
    """The jammed packing in its periodic cell, every grain drawn with the images that cross
    the cell's sides."""
    from granjax.packing.measure import world_nodes
    from granjax.viz import plot_packing

    L = float(jammed.cell)
    st = jammed.state
    x = np.mod(np.asarray(st.x), L)
    tpl = jammed.templates
    outlines, masks = [], []
    for sx in (-1, 0, 1):
        for sy in (-1, 0, 1):
            nodes, mask = world_nodes(tpl.nodes, tpl.node_mask, st.template, x + L * np.array([sx, sy]),
                                      np.asarray(st.orientation))
            outlines.append(nodes)
            masks.append(mask)
    plot_packing(path, np.concatenate(outlines), np.concatenate(masks), box=[[0, 0], [L, L]],
                 title=title)


def shape_design(cfg: ShapeDesignConfig, run, progress) -> dict[str, Any]:
    """Search θ with each method at the same budget; results, best packings and plots."""
    import jax
    import jax.numpy as jnp

    from granjax.design import Objective, Space, measures, optimize
    from granjax.design.implicit import DifferentiableJam

    fam = family_of(cfg)
    key = jax.random.PRNGKey(cfg.seed)
    objective = Objective(cfg.measure, cfg.goal, cfg.target)
    stored = run.results()
    methods = dict(stored.get("methods", {}))
    scan = list(stored.get("scan", []))
    total = cfg.scan + cfg.budget * len(cfg.methods)
    done = [len(scan) + sum(cfg.budget for m in cfg.methods if m in methods)]

    # one packing function for the scan and every method: its compiled minimiser and buffer
    # sizes carry over from one evaluation to the next (each evaluation still jams from the
    # random start of ``seed``)
    fn = DifferentiableJam(fam, [cfg.n_grains], setup=cfg.jam, key=key)

    def evaluator(label, keep: dict | None = None):
        """A Space.evaluate that reports progress and keeps (in ``keep``) the best packing."""

        def evaluate(theta):
            out = fn(jnp.reshape(theta, ()))
            done[0] += 1
            m, th = fn.last_measures, float(np.ravel(fn.last_theta)[0])
            progress(done[0], total, f"{label}: θ = {th:.4f}, φ = {m['phi']:.4f}, Z = {m['Z']:.2f}")
            if keep is not None:
                loss = float(objective.loss(m[cfg.measure]))
                if "loss" not in keep or loss < keep["loss"]:
                    keep.update(loss=loss, jammed=fn.last, theta=th)
            return out

        def evaluate_batch(thetas):
            # a GA generation: its new individuals jammed as one batch (`jam_batch`), each from
            # the same random start as `fn`, with fn's buffer sizes to start from
            from granjax.design.jam_batch import jam_batch

            caps = None if fn.last is None else fn.last.contacts.capacities
            packs = jam_batch([fam(jnp.reshape(jnp.asarray(th), ())) for th in thetas],
                              [cfg.n_grains], setup=cfg.jam, key=key, capacities=caps)
            out = []
            for th, jm in zip(thetas, packs):
                m = {k: float(v) for k, v in measures(jm).items()
                     if not isinstance(v, dict) and np.ndim(v) == 0}
                done[0] += 1
                progress(done[0], total, f"{label}: θ = {float(np.ravel(th)[0]):.4f}, "
                                         f"φ = {m['phi']:.4f}, Z = {m['Z']:.2f} (batch)")
                if keep is not None:
                    loss = float(objective.loss(m[cfg.measure]))
                    if "loss" not in keep or loss < keep["loss"]:
                        keep.update(loss=loss, jammed=jm, theta=float(np.ravel(th)[0]))
                out.append(m)
            return out

        evaluate.batch = evaluate_batch
        return evaluate

    # the landscape: a brute-force scan on a grid of θ
    grid = np.linspace(cfg.lower, cfg.upper, cfg.scan) if cfg.scan else np.zeros(0)
    ev = evaluator("scan")
    for th in grid[len(scan):]:
        m = {k: float(v) for k, v in ev(jnp.asarray(th)).items()}
        scan.append({"theta": float(th), **m})
        run.write_results({"scan": scan})

    best_state = {}
    for name in cfg.methods:
        if name in methods:
            continue
        keep: dict = {}
        ev = evaluator(name, keep)
        # the GA hands each generation to the space as one batch of jams
        space = Space(ev, lower=[cfg.lower], upper=[cfg.upper],
                      evaluate_batch=ev.batch if name == "ga" else None)
        res = optimize(objective, space, method=name, budget=cfg.budget,
                       theta0=None if cfg.theta0 is None else [cfg.theta0],
                       learning_rate=cfg.learning_rate, population=cfg.population, seed=cfg.seed,
                       sigma=cfg.sigma, kappa=cfg.kappa)
        jammed = keep["jammed"]  # the packing of res.theta (the same objective decides both)
        run.save_arrays(f"best_{name}", x=np.asarray(jammed.state.x),
                        orientation=np.asarray(jammed.state.orientation), cell=float(jammed.cell),
                        theta=res.theta)
        best_state[name] = jammed
        methods[name] = {"theta": float(res.theta[0]), "value": res.value, "measures": res.measures,
                         "evaluations": res.evaluations, "wall_time_s": res.wall_time_s,
                         "history": res.history, "Z": measures(jammed)["Z"]}
        run.write_results({"methods": methods})

    _plot(run, cfg, scan, methods, best_state, fam)
    loss = {n: float(objective.loss(r["value"])) for n, r in methods.items()}
    winner = min(loss, key=loss.get)
    return {"scan": scan, "methods": methods, "best_method": winner,
            "best_theta": methods[winner]["theta"], "best_value": methods[winner]["value"]}


def _plot(run, cfg, scan, methods, best_state, fam) -> None:
    from matplotlib.figure import Figure

    objective_label = {"phi": "packing fraction φ", "Z": "coordination number Z",
                       "cell": "cell side L"}[cfg.measure]
    theta_label = "aspect ratio A" if cfg.family == "ellipse" else "corner radius ρ"
    sign = -1.0 if cfg.goal == "min" else 1.0
    fig = Figure(figsize=(6.0, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    for name, r in methods.items():
        vals = np.array([h["value"] for h in r["history"]])
        if cfg.goal == "target":
            best = np.minimum.accumulate(np.abs(vals - cfg.target))
        else:
            best = sign * np.maximum.accumulate(sign * vals)
        ax.plot(np.arange(1, len(vals) + 1), best, marker="o", ms=3, label=name)
    ax.set_xlabel("evaluations (jammed packings)")
    ax.set_ylabel(f"best |{cfg.measure} − target|" if cfg.goal == "target" else f"best {objective_label}")
    ax.legend(fontsize="small")
    ax.set_title(f"{cfg.goal} {cfg.measure}: {cfg.n_grains} grains, p = {cfg.jam.pressure:g}")
    fig.tight_layout()
    run.savefig(fig, "design_convergence")

    fig = Figure(figsize=(6.0, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    if scan:
        ax.plot([s["theta"] for s in scan], [s[cfg.measure] for s in scan], "k-", lw=1, marker=".",
                label="scan")
    for k, (name, r) in enumerate(methods.items()):
        th = [h["theta"][0] for h in r["history"]]
        ax.scatter(th, [h["value"] for h in r["history"]], s=14, marker="osd"[k % 3], label=name,
                   zorder=3)
    if cfg.goal == "target":
        ax.axhline(cfg.target, color="grey", ls="--", lw=1, label="target")
    ax.set_xlabel(theta_label)
    ax.set_ylabel(objective_label)
    ax.legend(fontsize="small")
    fig.tight_layout()
    run.savefig(fig, "design_landscape")

    if best_state:
        loss = {n: abs(methods[n]["value"] - cfg.target) if cfg.goal == "target"
                else -sign * methods[n]["value"] for n in best_state}
        name = min(loss, key=loss.get)
        j = best_state[name]
        r = methods[name]
        _draw_cell(run.plots_dir / "best_packing.png", j,
                   f"best ({name}): {theta_label} = {r['theta']:.3f}, φ = {r['measures']['phi']:.4f}, "
                   f"Z = {r['Z']:.2f}")


def shape_design_summary(results, run) -> list[str]:
    """The lines ``granjax run`` prints when the job ends."""
    lines = []
    for name, r in results.get("methods", {}).items():
        lines.append(f"{name}: θ = {r['theta']:.4f}, φ = {r['measures']['phi']:.4f}, Z = {r['Z']:.2f} "
                     f"after {r['evaluations']} evaluations ({r['wall_time_s']:.0f} s)")
    if "best_method" in results:
        lines.append(f"best: {results['best_method']}, θ = {results['best_theta']:.4f}, "
                     f"value = {results['best_value']:.4f}")
    return lines


SHAPE_DESIGN_JOB = JobSpec(name="shape_design", func=shape_design, schema=ShapeDesignConfig, check=check,
                           summary=shape_design_summary)
"""The ``shape_design`` job (its description: `granjax.jobs.registry.BUILTIN_JOBS`)."""
