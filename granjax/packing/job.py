"""Transitional alias: the ``packing`` job moved to `granjax.jobs.packing`.

Kept only until ``tests/packing/test_pluviation.py`` imports `granjax.jobs.packing`
(its names there: ``SetupConfig`` → `granjax.packing.Pluviation`, ``_templates`` →
``build_templates``, ``_setup`` → ``setup_for``, ``_save_checkpoint`` /
``_load_checkpoint`` → ``save_seed_checkpoint`` / ``load_seed_checkpoint``, ``_like`` →
``checkpoint_template``); then delete this file. Nothing in granjax imports it.
"""

import warnings

_RENAMED = {"_templates": "build_templates", "_setup": "setup_for", "_save_checkpoint": "save_seed_checkpoint",
            "_load_checkpoint": "load_seed_checkpoint", "_like": "checkpoint_template"}


def __getattr__(name: str):
    warnings.warn("granjax.packing.job moved to granjax.jobs.packing", DeprecationWarning, stacklevel=2)
    if name == "SetupConfig":
        from granjax.packing.pluviation import Pluviation
        return Pluviation
    from granjax.jobs import packing
    return getattr(packing, _RENAMED.get(name, name))
