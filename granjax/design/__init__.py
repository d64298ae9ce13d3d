"""Shape design: packings whose measures are differentiable functions of grain shape.

`jam` makes a jammed packing in a periodic cell under a prescribed pressure (FIRE 2.0 on the
enthalpy, the cell size a degree of freedom), `jam_batch` those of many shapes at once;
`measures` gives φ, Z, the pressure and the stress; `optimize` searches a box of shape parameters by gradient (through the implicit
gradient of `granjax.design.implicit.DifferentiableJam`), GA or Gaussian-process surrogate;
`PackingSurrogate` models E[φ], E[Z] of the thesis's pluviation over shape parameters from
`sample_pluviations` (batched shapes × seeds).
Capabilities O1–O3, D10 (docs/capabilities.md); choices: docs/design.md.
"""

from granjax.design.fire import FireParams, FireState, fire_init, fire_run, fire_step
from granjax.design.jam import JamSetup, Jammed, jam
from granjax.design.jam_batch import jam_batch
from granjax.design.measures import measures
from granjax.design.optimize import Objective, OptResult, Space, fit_gp, optimize
from granjax.design.surrogate import (PackingSurrogate, PluviationSamples, pluviation_space,
                                      sample_pluviations)

__all__ = ["FireParams", "FireState", "JamSetup", "Jammed", "Objective", "OptResult",
           "PackingSurrogate", "PluviationSamples", "Space", "fire_init", "fire_run", "fire_step",
           "fit_gp", "jam", "jam_batch", "measures", "optimize", "pluviation_space",
           "sample_pluviations"]
