"""Configs, run folders and file export (capabilities X1–X4): the bottom floor of granjax's orchestration.

`granjax.io.config` validates configs into frozen dataclasses (`param`,
`check_fields`, `load_config`, `ConfigError`) read from YAML files and ``--set``
overrides by `granjax.io.sources`; `granjax.io.results` writes run folders
atomically (`granjax.io.atomic`) and reads them back (`create_run`, `load_run`);
`granjax.io.checkpoints` saves and loads checkpoints checked leaf by leaf (`save_pytree` /
`load_pytree`);
`granjax.io.vtk` exports grains and contacts for ParaView. It imports nothing
from the rest of granjax: the library (`granjax.packing`, `granjax.latent`, …)
uses it, and the jobs that ``granjax run`` runs live one floor up in `granjax.jobs`.
"""

from granjax.io.checkpoints import (CheckpointMismatch, latest_checkpoint, load_checkpoint, load_pytree,
                                    save_checkpoint, save_pytree)
from granjax.io.config import (ConfigError, apply_overrides, check_fields, describe, dump_config, from_dict,
                               load_config, param, read_yaml, to_dict)
from granjax.io.results import Run, RunFolder, create_run, load_run

__all__ = [
    "CheckpointMismatch", "ConfigError", "Run", "RunFolder", "apply_overrides", "check_fields", "create_run",
    "describe", "dump_config", "from_dict", "latest_checkpoint", "load_checkpoint", "load_config",
    "load_pytree", "load_run", "param", "read_yaml", "save_checkpoint", "save_pytree", "to_dict",
]

