"""Packing studies: pluviation setups and mesoscale measures (φ, Z, RVE; capabilities P1–P5)."""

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
    "rve", "rve_study", "world_nodes", "Packing", "Pluviation", "PluviationCheckpoint",
    "gas_state", "pluviate",
]
