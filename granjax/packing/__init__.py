"""Packing studies: pluviation setups and mesoscale measures (φ, Z, RVE; capabilities P1–P5).

Modules: `pluviation` (the setups and runs), `batch` (many pluviations in one batched run), `measure` (RVE, Z, RVE study, exclusions;
re-exports the rest), `voronoi` (set-Voronoi φ), `core` (the core region away from walls and
the free surface), `inputs` (the measures' shared input checks).
"""

from granjax.packing.batch import pluviate_batch
from granjax.packing.core import CoreRegion, core_region, free_surface_height
from granjax.packing.measure import (
    PackingFraction,
    RVEStudy,
    contact_degree,
    coordination_number,
    packing_fraction,
    rve,
    rve_study,
    world_nodes,
)
from granjax.packing.pluviation import Packing, Pluviation, PluviationCheckpoint, gas_state, pluviate

__all__ = [
    "PackingFraction", "RVEStudy", "contact_degree", "coordination_number", "packing_fraction",
    "rve", "rve_study", "world_nodes", "CoreRegion", "core_region", "free_surface_height",
    "Packing", "Pluviation", "PluviationCheckpoint", "gas_state", "pluviate",
    "pluviate_batch",
]
