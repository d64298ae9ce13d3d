"""LS-DEM engine for level-set grains in 2D and 3D, one code path (capabilities D1–D8, D10).

Public API: `State`, `Params` (`make_params`), `init_state`, `step` (`checked_step`,
`check_contacts`: its contract kept on the host, `ContactOverflowError`), `run` (with its
options `Rest`, `Checks`, `Capacities`, its outcome `RunInfo` / `RunStatus` and its
`RunawayError`), `run_batch` (B independent simulations in one program, sharded over the
local devices; `BatchInfo`), `remove`,
`contact_forces`, `kinetic_energy`, `grain_stress` / `average_stress` (Love–Weber, D7);
contact lists `Contacts` / `BroadPhase`; walls under `granjax.dem.walls`; periodic
boundaries with `make_params(..., period=..., origin=...)` (minimum image;
`granjax.dem.periodic`).

Modules, one concept each: `state` (State, Params), `contacts` (the contact list and its
buffers), `broad` (jax-md candidates → pair list), `pairlist` (pruning and the in-chunk
rebuild, pure functions), `sizing` (buffer-size rules), `culling`
(node and wall lists), `lookup` (level-set lookups), `narrow` (narrow and wall phases),
`laws` (contact laws, restitution → damping), `integrate` (rotations, Verlet), `step` (one
time step, forces), `run` (the driver), `batch` (the batched driver), `batching` (its
padding, stacking and batch-aware branch), `guards` (the run's checks: inputs, overlaps,
runaways, buffer bounds, overflows), `walls`, `periodic`, `stress`.
"""

from granjax.dem import periodic, walls
from granjax.dem.batch import BatchInfo, run_batch
from granjax.dem.broad import BroadPhase
from granjax.dem.contacts import Capacities, Contacts, Needs
from granjax.dem.guards import Checks, ContactOverflowError, RunawayError, check_contacts
from granjax.dem.run import Rest, RunInfo, RunStatus, checked_step, run, unbalanced_force_ratio
from granjax.dem.state import Params, State, init_state, kinetic_energy, make_params, momentum, remove
from granjax.dem.step import ContactForces, contact_forces, critical_dt, energy, refresh_forces, step
from granjax.dem.stress import average_stress, grain_stress

__all__ = [
    "BatchInfo", "BroadPhase", "Capacities", "Checks", "ContactForces", "ContactOverflowError", "Contacts",
    "Needs", "Params", "Rest", "RunInfo", "RunStatus", "RunawayError", "State",
    "average_stress", "check_contacts", "checked_step", "contact_forces", "critical_dt",
    "energy", "grain_stress", "init_state", "kinetic_energy", "make_params", "momentum",
    "periodic", "refresh_forces", "remove", "run", "run_batch", "step", "unbalanced_force_ratio", "walls",
]
