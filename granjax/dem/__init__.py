"""LS-DEM engine for level-set grains in 2D and 3D, one code path (SPEC D1–D8, D10).

Public API: `State`, `Params` (`make_params`), `init_state`, `step`, `run`,
`remove`, `contact_forces`, `kinetic_energy`, `grain_stress` / `average_stress`
(Love–Weber, D7); contact lists `Contacts` /
`BroadPhase`; walls under `granjax.dem.walls`; periodic boundaries with
`make_params(..., period=..., origin=...)` (minimum image; `granjax.dem.periodic`). See the module docstrings of
`contact` (detection, action–reaction, history), `laws` (traction law,
restitution → damping map, tangential spring), `integrate` (frames, Verlet,
3D splitting rotation), `step` and `run` (driver, rest, overflow).
"""

from granjax.dem import periodic, walls
from granjax.dem.contact import BroadPhase, Contacts
from granjax.dem.run import RunInfo, run, unbalanced_force_ratio
from granjax.dem.state import Params, State, init_state, kinetic_energy, make_params, momentum, remove
from granjax.dem.step import ContactForces, contact_forces, critical_dt, energy, refresh_forces, step
from granjax.dem.stress import average_stress, grain_stress

__all__ = [
    "BroadPhase", "ContactForces", "Contacts", "Params", "RunInfo", "State", "average_stress",
    "contact_forces", "grain_stress",
    "critical_dt", "energy", "init_state", "kinetic_energy", "make_params", "momentum", "remove",
    "periodic", "refresh_forces", "run", "step", "unbalanced_force_ratio", "walls",
]
