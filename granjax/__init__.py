"""granjax: control of granular material attributes in JAX.

Level-set DEM in 2D and 3D (`granjax.dem`), grain geometry and morphology
(`granjax.shape`), packing studies (`granjax.packing`), run folders and configs
(`granjax.io`). Importing granjax has no side effects: it never changes JAX's
precision or devices.
"""

__version__ = "0.1.0"
