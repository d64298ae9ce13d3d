"""The ``shapes`` job: build canonical grain shapes from a config, picture them, tabulate them.

Config (``configs/shapes_demo.yaml``)::

    job: shapes
    shapes:
      - {kind: disk, params: {radius: 1.0}}
      - {kind: ellipse, params: {a: 2.0, b: 1.0}, name: "ellipse 2:1"}
    density: 2650.0

Writes ``plots/shapes_2d.png`` / ``plots/shapes_3d.png`` (one panel per shape, its
area or volume and, for 2D shapes, its R, C, A in the panel's title), ``templates_2d.npz`` /
``templates_3d.npz`` (the stacked `GrainTemplates` arrays), ``vtk/shapes_2d.vtp``
and results.json with per shape: area or volume, mass, inertia, bounding
radius, node count and, for 2D shapes when `granjax.shape` provides them, the
descriptors R, C, A of eqs 5.1–5.3 (capabilities G6, M1–M3).
"""

from __future__ import annotations

import importlib
import inspect
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from granjax.io.config import ConfigError, param, validate_value
from granjax.jobs.registry import JobSpec

__all__ = ["CANONICAL_SHAPES", "SHAPES_JOB", "ShapeSpec", "ShapesConfig", "available_shapes", "build_shape",
           "shapes_job"]

#: Constructor names of capabilities G6, looked up in `granjax.shape` then `granjax.shape.library`.
CANONICAL_SHAPES = ("disk", "ellipse", "rounded_polygon", "capsule", "superellipse", "three_disk_clump",
                    "sphere", "ellipsoid", "rounded_box", "superquadric")


@dataclass(frozen=True)
class ShapeSpec:
    """One shape: a `granjax.shape` constructor and its keyword arguments."""

    kind: str = param("disk", choices=CANONICAL_SHAPES, help="constructor in granjax.shape")
    params: dict[str, Any] = param(default_factory=dict,
                                   help="keyword arguments of the constructor (lengths in m)")
    name: str | None = param(None, help="label in plots and results (default: kind)")


@dataclass(frozen=True)
class ShapesConfig:
    """Config of the ``shapes`` job."""

    shapes: tuple[ShapeSpec, ...] = param(
        default_factory=lambda: (ShapeSpec("disk", {"radius": 1.0}),), help="shapes to build")
    density: float = param(2650.0, gt=0, unit="kg/m^d", help="density unless a shape's params set one")
    descriptors: bool = param(True, help="compute R, C, A of 2D shapes (if granjax.shape has them)")
    vtk: bool = param(True, help="write vtk/shapes_2d.vtp")
    columns: int = param(4, ge=1, le=12, help="panels per row in the pictures")

    def __post_init__(self):
        if not self.shapes:
            raise ValueError("shapes must list at least one shape")


def available_shapes() -> dict[str, Any]:
    """Canonical shape constructors present in this installation: name → function."""
    found = {}
    modules = [importlib.import_module("granjax.shape")]
    try:
        modules.append(importlib.import_module("granjax.shape.library"))
    except ImportError:
        pass
    for name in CANONICAL_SHAPES:
        for mod in modules:
            if callable(getattr(mod, name, None)):
                found[name] = getattr(mod, name)
                break
    return found


def _descriptor_function():
    for mod, attr in (("granjax.shape", "descriptors_2d"), ("granjax.shape.descriptors2d", "descriptors_2d"),
                      ("granjax.shape.descriptors", "descriptors_2d")):
        try:
            fn = getattr(importlib.import_module(mod), attr, None)
        except ImportError:
            continue
        if callable(fn):
            return fn
    return None


def _kwargs(spec, density: float, fn, key: str, source: str) -> dict[str, Any]:
    """Constructor keyword arguments of a shape, typed by the constructor's annotations."""
    sig = inspect.signature(fn, eval_str=True)
    try:
        sig.bind(**spec.params)
    except TypeError as err:
        raise ConfigError(f"params do not fit {spec.kind}{inspect.signature(fn)}: {err}",
                          key=f"{key}.params", source=source) from None
    kwargs = {}
    for k, v in spec.params.items():
        ann = sig.parameters[k].annotation
        try:
            kwargs[k] = v if ann is inspect.Parameter.empty else validate_value(
                ann, v, key=f"{key}.params.{k}", source=source)
        except TypeError:  # an annotation the config types do not cover: pass the value as given
            kwargs[k] = v
    if "density" not in kwargs and "density" in sig.parameters:
        kwargs["density"] = density
    return kwargs


def build_shape(spec, density: float, *, key: str = "shape", source: str = ""):
    """The `GrainTemplates` of one shape entry (``spec.kind``, ``spec.params``) of a config.

    ``density`` applies unless the params set one; ``key`` (e.g. ``shapes[2]``) and
    ``source`` (the config file) name the entry in the ConfigError raised when the
    kind is not available, the params do not fit the constructor, or it rejects
    them. Built templates are cached (a job's `check` and the job build once).
    """
    ctors = available_shapes()
    if spec.kind not in ctors:
        raise ConfigError(f"shape kind {spec.kind!r} is not available in this granjax",
                          key=f"{key}.kind", source=source, allowed=", ".join(ctors))
    fn = ctors[spec.kind]
    kwargs = _kwargs(spec, density, fn, key, source)
    cache_key = (spec.kind, repr(sorted(kwargs.items())))
    if cache_key not in _BUILT:
        try:
            _BUILT[cache_key] = fn(**kwargs)
        except ValueError as err:
            raise ConfigError(f"{spec.kind} rejected its params: {err}", key=f"{key}.params",
                              source=source) from None
        while len(_BUILT) > 64:
            _BUILT.pop(next(iter(_BUILT)))
    return _BUILT[cache_key]


# Templates built by `check` are reused by the job (built once per run, not twice).
_BUILT: dict[tuple, Any] = {}


def check(cfg: ShapesConfig, source: str) -> None:
    """Before any file is written: every kind exists here, its params fit the
    constructor's signature and types, and the constructor accepts them."""
    for i, spec in enumerate(cfg.shapes):
        build_shape(spec, cfg.density, key=f"shapes[{i}]", source=source)


def _build(cfg: ShapesConfig, progress):
    built = []
    for i, s in enumerate(cfg.shapes):
        built.append((s.name or s.kind, s, build_shape(s, cfg.density, key=f"shapes[{i}]")))
        progress(i + 1, len(cfg.shapes), f"built {s.name or s.kind}")
    return built


def shapes_job(cfg: ShapesConfig, run, progress) -> dict[str, Any]:
    """Build the canonical shapes of the config; picture and tabulate them."""
    from granjax.io.vtk import write_grains
    from granjax.shape import stack
    from granjax.viz import plot_templates

    t0 = time.perf_counter()
    built = _build(cfg, progress)
    run.add_timing("build_s", time.perf_counter() - t0)
    rows = []
    for name, spec, t in built:
        d = t.dim
        rows.append({
            "name": name, "kind": spec.kind, "params": spec.params, "dim": d,
            "area" if d == 2 else "volume": float(np.asarray(t.volume)[0]),
            "mass": float(np.asarray(t.mass)[0]),
            "inertia": np.asarray(t.inertia)[0].tolist() if d == 3 else float(np.asarray(t.inertia)[0]),
            "radius": float(np.asarray(t.radius)[0]), "density": float(np.asarray(t.density)[0]),
            "n_nodes": int(np.asarray(t.node_mask)[0].sum()), "spacing": float(np.asarray(t.spacing)[0]),
        })
    note = None
    flat2 = [(i, t) for i, (_, _, t) in enumerate(built) if t.dim == 2]
    if cfg.descriptors and flat2:
        fn = _descriptor_function()
        if fn is None:
            note = "granjax.shape provides no descriptors_2d here: R, C, A not computed"
        else:
            t1 = time.perf_counter()
            by_count: dict[int, list[int]] = {}
            outlines = {i: np.asarray(t.nodes)[0][np.asarray(t.node_mask)[0]] for i, t in flat2}
            for i, o in outlines.items():
                by_count.setdefault(len(o), []).append(i)
            for k, (n, idx) in enumerate(by_count.items()):  # one compile per node count
                r, c, a = (np.asarray(v) for v in fn(np.stack([outlines[i] for i in idx])))
                progress(k + 1, len(by_count), f"descriptors of {len(idx)} outline(s) with {n} nodes")
                for j, i in enumerate(idx):
                    rows[i]["descriptors"] = {"R": float(r[j]), "C": float(c[j]), "A": float(a[j])}
            run.add_timing("descriptors_s", time.perf_counter() - t1)
    results: dict[str, Any] = {"shapes": rows, "n_shapes": len(rows)}
    if note:
        results["descriptors_note"] = note
    for d in (2, 3):
        sel = [(name, t) for name, _, t in built if t.dim == d]
        if not sel:
            continue
        names = [n for n, _ in sel]
        # R, C, A in each panel's title where they were computed (2D shapes)
        desc = [r.get("descriptors") for r in rows if r["dim"] == d]
        batch = stack([t for _, t in sel])
        run.save_arrays(f"templates_{d}d", **{f: np.asarray(getattr(batch, f)) for f in (
            "phi", "origin", "spacing", "grid_shape", "nodes", "node_weight", "node_mask", "volume", "mass",
            "inertia", "radius", "density")}, names=np.asarray(names))
        run.plots_dir.mkdir(parents=True, exist_ok=True)
        title = f"{len(sel)} canonical {d}D shape{'s' if len(sel) != 1 else ''}"
        if any(desc):
            title += "\nR roundness, C convexity, A aspect ratio (eqs 5.1–5.3)"
        plot_templates(run.plots_dir / f"shapes_{d}d.png", batch, names=names, columns=cfg.columns,
                       title=title, descriptors=desc if any(desc) else None)
        if cfg.vtk:
            # lay the shapes out in a row, two bounding radii apart
            rad = np.asarray(batch.radius)
            shift = np.concatenate([[0.0], np.cumsum(rad[:-1] + rad[1:] + 0.5 * rad.max())])
            offset = np.zeros((len(sel), d))
            offset[:, 0] = shift
            write_grains(run.vtk_dir / f"shapes_{d}d.vtp", np.asarray(batch.nodes) + offset[:, None, :],
                         np.asarray(batch.node_mask), grain_data={"template": np.arange(len(sel))})
    run.add_timing("run_s", time.perf_counter() - t0)
    return results


SHAPES_JOB = JobSpec(name="shapes", func=shapes_job, schema=ShapesConfig, check=check)
"""The ``shapes`` job (its description: `granjax.jobs.registry.BUILTIN_JOBS`)."""
