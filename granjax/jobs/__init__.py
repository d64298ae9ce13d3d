"""Jobs: what ``granjax run`` runs (capabilities X1–X3), the top floor of granjax.

A config names its job (``job: packing``); the job's config schema is a frozen
dataclass validated by `granjax.io.config`, and the library's own parameter
dataclasses are its sections (`granjax.packing.Pluviation`,
`granjax.latent.VAEConfig` / `TrainConfig`, `granjax.cloning.GAParams`).

===========================  ==============================================================
module                       job(s)
===========================  ==============================================================
`granjax.jobs.shapes`        ``shapes``: canonical shapes built, pictured, tabulated
`granjax.jobs.packing`       ``packing``: pluviation, φ and Z per seed, pictures, VTK, resume
`granjax.jobs.vae`           ``vae_train``, ``vae_latent_dim``: the grain VAE of §5.1
`granjax.jobs.rca_sweep`     ``rca_sweep``: GA clones over the (R, C, A) grid (§5.1, fig 5.3)
`granjax.jobs.rca_packing_sweep`  ``rca_packing_sweep``: φ, Z maps over (R, C, A) (fig 5.5)
`granjax.jobs.ellipse_validation` ``ellipse_validation``: φ, Z of ellipses vs A (fig 5.8)
`granjax.jobs.registry`      `JobSpec`, `register_job`, `get_job`, `list_jobs`, `BUILTIN_JOBS`, plug-ins
`granjax.jobs.runner`        `run_config` (run folder, record, status, signals, resume), `Progress`,
                             `summary_lines`, `fault_point`
===========================  ==============================================================

A job of your own::

    @register_job("mine", schema=MyConfig)
    def mine(config, run, progress): ...

and ``job: mine`` (or ``job: package.module:function``) in a config, with the module
opted in: ``granjax run --plugin package.module CONFIG`` or ``$GRANJAX_PLUGINS``.
"""

from granjax.jobs.registry import (BUILTIN_JOBS, PLUGINS_ENV, JobSpec, get_job, list_jobs, load_plugins,
                                   register_job)
from granjax.jobs.runner import (EXIT_CODES, QUICKSTART_ENV, Progress, default_config_path, fault_point,
                                 resolve_config, run_config, summary_lines)

__all__ = [
    "BUILTIN_JOBS", "EXIT_CODES", "JobSpec", "PLUGINS_ENV", "Progress", "QUICKSTART_ENV",
    "default_config_path", "fault_point", "get_job", "list_jobs", "load_plugins", "register_job",
    "resolve_config", "run_config", "summary_lines",
]
