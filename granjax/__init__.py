"""granjax: control of granular material attributes in JAX.

Level-set DEM in 2D and 3D (`granjax.dem`), grain geometry and morphology
(`granjax.shape`), packing studies (`granjax.packing`), run folders and configs
(`granjax.io`). Importing granjax never changes JAX's precision or devices. Its one
side effect: before JAX has started a backend it adds
``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS``, which cuts the CPU compile time
of granjax's programs to ~0.7× (`granjax.xla_defaults`; ``GRANJAX_XLA_CPU_DEFAULTS=0`` turns it
off; `XLA_CPU_DEFAULTS` says what was done). `enable_compile_cache` keeps compiled programs on
disk for later processes (``granjax run`` turns it on; `granjax.compile_cache`).
"""

from granjax import xla_defaults
from granjax.compile_cache import enable_compile_cache

__version__ = "0.1.0"

#: What the import did with XLA's CPU flags: "set", or why not (`granjax.xla_defaults`).
XLA_CPU_DEFAULTS = xla_defaults.XLA_CPU_DEFAULTS = xla_defaults.apply_cpu_defaults()
