"""Configs, run folders, jobs and file export (SPEC X1–X4).

Run folders are read with `load_run(path)`; configs are validated frozen
dataclasses (`param`, `load_config`, `ConfigError`); jobs are registered with
`register_job` and run with `run_config` (the library form of ``granjax run``).
"""

from granjax.io.config import (ConfigError, apply_overrides, describe, dump_config, from_dict,
                               load_config, param, read_yaml, to_dict)
from granjax.io.jobs import (JobSpec, Progress, default_config_path, get_job, list_jobs, register_job,
                             run_config)
from granjax.io.results import (Run, RunFolder, create_run, latest_checkpoint, load_checkpoint, load_run,
                                save_checkpoint)

__all__ = [
    "ConfigError", "JobSpec", "Progress", "Run", "RunFolder", "apply_overrides", "create_run",
    "default_config_path", "describe", "dump_config", "from_dict", "get_job", "latest_checkpoint",
    "list_jobs", "load_checkpoint", "load_config", "load_run", "param", "read_yaml", "register_job",
    "run_config", "save_checkpoint", "to_dict",
]
