"""The job registry: a config's ``job:`` name → a `JobSpec` (function, config schema, check).

A job is ``job(config, run_folder, progress) -> dict | None``: ``config`` is the
validated frozen dataclass of its schema, ``run_folder`` a `granjax.io.RunFolder`
to write arrays / plots / checkpoints into, ``progress(done, total, message)``
reports progress; a returned dict is merged into results.json.

Three ways to name a job:

* a built-in job of granjax (`BUILTIN_JOBS`: one loader function per job that
  imports its module when the job is first asked for, so ``granjax list`` and a
  config naming one job import nothing else);
* a job registered in this process with ``@register_job("mine", schema=MyConfig)``;
* ``job: package.module:attribute`` (a plug-in outside granjax: the attribute is a
  `JobSpec` or a function decorated with `register_job`). A config never makes
  granjax import a module by itself: ``package.module`` must be one of granjax's own,
  be already imported, or be opted in — ``granjax run --plugin package.module`` or
  ``$GRANJAX_PLUGINS=package.module[,other.module]`` (`PLUGINS_ENV`, `load_plugins`).
  A plug-in module's `register_job` jobs are then also known by their names.

A job's results may say ``all_at_rest: false`` (a simulation hit its step limit
before rest): the runner then ends the run ``not_at_rest``, not ``complete``.
`JobSpec.summary` gives the lines ``granjax run`` prints when the job ends;
`JobSpec.resume_keys` the config keys a ``--resume`` may change (none by default:
a resume continues the stored run).
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import sys
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from granjax.io.config import ConfigError

__all__ = ["BUILTIN_JOBS", "PLUGINS_ENV", "BuiltinJob", "JobSpec", "allowed_plugins", "check_job_name",
           "folder_base",
           "get_job", "job_names", "list_jobs", "load_plugins", "register_job"]

#: Environment variable naming plug-in modules (comma-separated) that configs may name jobs in.
PLUGINS_ENV = "GRANJAX_PLUGINS"


@dataclass(frozen=True)
class JobSpec:
    """A registered job: its function, its config schema and an optional pre-run check."""

    name: str
    func: Callable[[Any, Any, Any], Mapping[str, Any] | None]
    """func(config, run_folder, progress) -> results dict or None."""
    schema: type
    doc: str = ""
    check: Callable[[Any, str], None] | None = None
    """check(config, source) raises ConfigError for problems the schema cannot express."""
    resume_keys: tuple[str, ...] = ()
    """dotted config keys (``plots``, ``setup.chunk``) that ``--resume --set`` may change: keys that
    change neither the physics nor the shapes nor what is already written. Any other
    changed key is refused (a resume continues the stored run; start a new run instead)."""
    summary: Callable[[Mapping[str, Any], Any], list[str]] | None = None
    """summary(results, run_folder) -> the lines printed when the job ends (None: a generic one)."""


@dataclass(frozen=True)
class BuiltinJob:
    """A job of granjax itself: its one-line description and the function that imports it."""

    doc: str
    load: Callable[[], JobSpec]


def _shapes() -> JobSpec:
    from granjax.jobs.shapes import SHAPES_JOB
    return SHAPES_JOB


def _packing() -> JobSpec:
    from granjax.jobs.packing import PACKING_JOB
    return PACKING_JOB


def _vae_train() -> JobSpec:
    from granjax.jobs.vae import VAE_TRAIN_JOB
    return VAE_TRAIN_JOB


def _vae_latent_dim() -> JobSpec:
    from granjax.jobs.vae import VAE_LATENT_DIM_JOB
    return VAE_LATENT_DIM_JOB


def _rca_sweep() -> JobSpec:
    from granjax.jobs.rca_sweep import RCA_SWEEP_JOB
    return RCA_SWEEP_JOB


def _rca_packing_sweep() -> JobSpec:
    from granjax.jobs.rca_packing_sweep import RCA_PACKING_JOB
    return RCA_PACKING_JOB


def _shape_design() -> JobSpec:
    from granjax.jobs.shape_design import SHAPE_DESIGN_JOB
    return SHAPE_DESIGN_JOB


def _ellipse_validation() -> JobSpec:
    from granjax.jobs.ellipse_validation import ELLIPSE_VALIDATION_JOB
    return ELLIPSE_VALIDATION_JOB


#: The jobs of granjax: name → (one-line description, loader). The description is
#: the job's `JobSpec.doc`; the loader imports the job's module.
BUILTIN_JOBS: dict[str, BuiltinJob] = {
    "shapes": BuiltinJob("build canonical grain shapes, picture them, tabulate area / mass / R, C, A",
                         _shapes),
    "packing": BuiltinJob("pluviate grains into a box, run to rest, measure φ and Z (§5.2)", _packing),
    "vae_train": BuiltinJob("train the grain VAE (Tables 5.2/5.3), evaluate it, map latent space S",
                            _vae_train),
    "vae_latent_dim": BuiltinJob("held-out reconstruction quality of the grain VAE vs latent size d",
                                 _vae_latent_dim),
    "rca_sweep": BuiltinJob("GA clones over the (R, C, A) grid of §5.1: library, success rates, fig 5.3",
                            _rca_sweep),
    "rca_packing_sweep": BuiltinJob("φ and Z of packings of cloned grains over (R, C, A) (§5.3, fig 5.5)",
                                    _rca_packing_sweep),
    "ellipse_validation": BuiltinJob("φ and Z of frictionless ellipses vs aspect ratio (§5.5, fig 5.8)",
                                     _ellipse_validation),
    "shape_design": BuiltinJob("the grain shape that optimises a jammed packing's φ or Z: gradient, GA, "
                               "surrogate", _shape_design),
}

_REGISTRY: dict[str, JobSpec] = {}


def register_job(name: str, *, schema: type, check: Callable[[Any, str], None] | None = None,
                 doc: str | None = None, resume_keys: tuple[str, ...] = (),
                 summary: Callable[[Mapping[str, Any], Any], list[str]] | None = None):
    """Decorator registering ``func`` as job ``name`` with config dataclass ``schema``.

    ``doc`` defaults to the first line of the function's docstring. The function
    gets a ``job_spec`` attribute (so ``job: module:function`` finds it).
    ``resume_keys`` and ``summary``: see `JobSpec`.
    """
    if name in BUILTIN_JOBS:
        raise ValueError(f"job name {name!r} is a built-in job of granjax")

    def deco(func):
        lines = (func.__doc__ or "").strip().splitlines()
        spec = JobSpec(name=name, func=func, schema=schema,
                       doc=doc if doc is not None else (lines[0] if lines else ""), check=check,
                       resume_keys=tuple(resume_keys), summary=summary)
        _REGISTRY[name] = spec
        func.job_spec = spec
        return func
    return deco


def allowed_plugins(extra=()) -> list[str]:
    """Plug-in modules a config may name jobs in: ``extra`` and those of `PLUGINS_ENV`."""
    env = [m.strip() for m in os.environ.get(PLUGINS_ENV, "").split(",") if m.strip()]
    return list(dict.fromkeys([*extra, *env]))


def load_plugins(modules=None) -> list[str]:
    """Import the plug-in modules (default: `allowed_plugins`) so their `register_job` jobs are
    known by name. ConfigError (key ``job``) names a module that cannot be imported."""
    modules = allowed_plugins() if modules is None else list(modules)
    for mod in modules:
        try:
            importlib.import_module(mod)
        except ImportError as err:
            raise ConfigError(f"cannot import plug-in module {mod!r}: {err}", key="job",
                              source=f"--plugin / ${PLUGINS_ENV}") from None
    return modules


def _importable(module: str, plugins=()) -> bool:
    """Whether a config may name a job in ``module``: granjax's own, imported, or opted in."""
    return module in sys.modules or module.startswith("granjax.") or module in allowed_plugins(plugins)


def check_job_name(name: str, plugins=()) -> None:
    """ConfigError (key ``job``) for a name that names no job, without importing anything:
    not a built-in or registered name, nor ``module:attr`` of an importable module."""
    if ":" not in name:
        if name not in job_names():
            raise ConfigError(f"unknown job {name!r}", key="job", allowed=", ".join(job_names()))
        return
    module = name.partition(":")[0]
    if not _importable(module, plugins):
        raise ConfigError(f"cannot load job {name!r}: module {module!r} is not an opted-in plug-in "
                          f"(a config does not import modules by itself; pass --plugin {module} or "
                          f"set {PLUGINS_ENV}={module})", key="job")


def _resolve(target: str, plugins=()) -> JobSpec:
    """The job of ``package.module:attribute`` (a `JobSpec` or a `register_job` function).

    The module is imported only when it is an opted-in plug-in (``plugins`` or
    `PLUGINS_ENV`); otherwise it must already be imported (a module that registered its
    jobs in this process). A config alone never imports a module.
    """
    module, _, attr = target.partition(":")
    check_job_name(target, plugins)
    try:
        mod = importlib.import_module(module)
    except ImportError as err:
        raise ConfigError(f"cannot load job {target!r}: {err}", key="job") from None
    obj = getattr(mod, attr, None)
    spec = obj if isinstance(obj, JobSpec) else getattr(obj, "job_spec", None)
    if obj is None:
        raise ConfigError(f"cannot load job {target!r}: module {module!r} has no attribute {attr!r}",
                          key="job")
    if not isinstance(spec, JobSpec):
        raise ConfigError(f"{target} is neither a JobSpec nor a function decorated with register_job",
                          key="job")
    return spec


def job_names() -> list[str]:
    """Names of the built-in and registered jobs (nothing is imported)."""
    return sorted({*BUILTIN_JOBS, *_REGISTRY})


def get_job(name: str, *, plugins=()) -> JobSpec:
    """The job called ``name`` (built in, registered, or ``package.module:attribute`` of an
    imported module or an opted-in plug-in, ``plugins`` or `PLUGINS_ENV`).

    Raises ConfigError (key ``job``) listing the known names if there is none.
    """
    if name in BUILTIN_JOBS:
        b = BUILTIN_JOBS[name]
        spec = b.load()
        if spec.name != name or spec.doc != b.doc:  # one name and one description per job
            spec = dataclasses.replace(spec, name=name, doc=b.doc)
        return spec
    if name in _REGISTRY:
        return _REGISTRY[name]
    if ":" in name:
        return _resolve(name, plugins)
    raise ConfigError(f"unknown job {name!r}", key="job", allowed=", ".join(job_names()))


def list_jobs() -> list[tuple[str, str]]:
    """(name, one-line description) of every built-in and registered job, by name; imports nothing."""
    docs = {**{k: s.doc for k, s in _REGISTRY.items()}, **{k: b.doc for k, b in BUILTIN_JOBS.items()}}
    return sorted(docs.items())


def folder_base(spec: JobSpec) -> str:
    """Run-folder prefix of a job: its name, or for ``package.module:attr`` the module's last part."""
    name = spec.name.split(":")[0].rsplit(".", 1)[-1] if ":" in spec.name else spec.name
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
