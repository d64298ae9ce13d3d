"""granjax's XLA CPU default (`granjax.xla_defaults`): set on import when it can be, never when it
must not be (XLA aborts the process on an unknown flag, so these checks guard a crash)."""

import os
import subprocess
import sys

import pytest

from granjax import xla_defaults


def _fresh(code: str, **env) -> str:
    """stdout of ``code`` in a fresh interpreter with XLA_FLAGS / the opt-out as given."""
    e = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", xla_defaults.OPT_OUT)}
    e.update(env)
    out = subprocess.run([sys.executable, "-c", code], env=e, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip()


def test_import_sets_the_flag_and_jax_still_compiles():
    # a fresh process: no backend yet, this jaxlib knows the flag -> set, and XLA accepts it
    # (an unknown flag would abort the jit below with "Unknown flag in XLA_FLAGS")
    out = _fresh("import os, granjax, jax, jax.numpy as jnp;"
                 "print(granjax.XLA_CPU_DEFAULTS, '|', os.environ['XLA_FLAGS'], '|',"
                 " float(jax.jit(lambda a: (a * 2.0).sum())(jnp.arange(4.0))))")
    status, flags, value = (s.strip() for s in out.split("|"))
    assert status == "set"
    assert flags == xla_defaults.FLAG
    assert float(value) == 12.0


def test_user_flags_and_opt_out_are_respected():
    out = _fresh("import os, granjax; print(granjax.XLA_CPU_DEFAULTS, '|', os.environ['XLA_FLAGS'])",
                 XLA_FLAGS="--xla_cpu_use_fusion_emitters=true --xla_force_host_platform_device_count=2")
    status, flags = (s.strip() for s in out.split("|"))
    assert status.startswith("left to XLA_FLAGS")
    assert flags == "--xla_cpu_use_fusion_emitters=true --xla_force_host_platform_device_count=2"
    out = _fresh("import os, granjax; print(granjax.XLA_CPU_DEFAULTS, '|', os.environ.get('XLA_FLAGS'))",
                 GRANJAX_XLA_CPU_DEFAULTS="0")
    status, flags = (s.strip() for s in out.split("|"))
    assert status.startswith("off")
    assert flags == "None"


def test_other_flags_are_kept_and_a_started_backend_is_left_alone():
    out = _fresh("import os, granjax; print(os.environ['XLA_FLAGS'])",
                 XLA_FLAGS="--xla_force_host_platform_device_count=2")
    assert out == "--xla_force_host_platform_device_count=2 " + xla_defaults.FLAG
    # after the first computation XLA has read its flags: the variable is not touched
    out = _fresh("import os, jax; jax.numpy.zeros(1); import granjax;"
                 "print(granjax.XLA_CPU_DEFAULTS, '|', os.environ.get('XLA_FLAGS'))")
    status, flags = (s.strip() for s in out.split("|"))
    assert status.startswith("not set: a JAX backend had already started")
    assert flags == "None"


@pytest.mark.parametrize("name, known", [(b"\0xla_cpu_use_fusion_emitters\0", True),
                                         (b"\0xla_cpu_use_fusion_emitter\0", False),
                                         (b"xla_cpu_no_such_flag_granjax_test", False)])
def test_the_jaxlib_scan_tells_known_flags_from_unknown(name, known):
    assert xla_defaults._jaxlib_knows(name) is known


def test_apply_on_a_given_environment_mapping():
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    assert xla_defaults.apply_cpu_defaults(env).startswith("left to XLA_FLAGS")
    assert env == {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    env = {xla_defaults.OPT_OUT: "off"}
    assert xla_defaults.apply_cpu_defaults(env).startswith("off")
    assert "XLA_FLAGS" not in env
