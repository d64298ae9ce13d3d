"""jax-md's `partition` and `space`, imported without the rest of jax-md.

``import jax_md`` runs the package's ``__init__``, which imports every jax-md module;
``jax_md.rigid_body`` and ``jax_md.energy`` evaluate arrays at import time, op by op, and on
the CPU each op compiles: seconds per process, paid by every `granjax run` and every test
worker, against a fraction of a second for the small modules the broad phase uses
(``partition``, ``space`` and their ``util`` / ``dataclasses``;
`tests/dem/test_jaxmd_import.py`). `module` loads those through a placeholder parent package and
then removes the placeholder, so a later ``import jax_md`` (by the user) still runs the real
``__init__``, which binds the same submodule objects. If jax-md is already imported, or the
placeholder route fails (a jax-md whose submodules need the package's ``__init__``), the
normal import is used.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import threading
import types

_LOCK = threading.Lock()


def module(name: str):
    """``jax_md.<name>`` (``"partition"`` or ``"space"``)."""
    full = f"jax_md.{name}"
    if full in sys.modules:
        return sys.modules[full]
    with _LOCK:
        if "jax_md" in sys.modules or full in sys.modules:
            return importlib.import_module(full)
        spec = importlib.util.find_spec("jax_md")
        if spec is None or not spec.submodule_search_locations:
            return importlib.import_module(full)  # the ImportError names what is missing
        placeholder = types.ModuleType("jax_md")
        placeholder.__path__ = list(spec.submodule_search_locations)
        placeholder.__spec__ = spec
        sys.modules["jax_md"] = placeholder
        try:
            mod = importlib.import_module(full)
        except (ImportError, AttributeError):
            for key in [k for k in sys.modules if k == "jax_md" or k.startswith("jax_md.")]:
                del sys.modules[key]
            return importlib.import_module(full)  # the normal route
        finally:
            if sys.modules.get("jax_md") is placeholder:
                del sys.modules["jax_md"]
        return mod
