"""A batch split over processes and hosts (SPEC X6): `initialize`, `run_batch_distributed`.

JAX's distributed runtime is the engine (`jax.distributed.initialize`: the coordinator, the
process ids, the collectives; gloo on CPUs). Every process is given the whole batch; process
p of P runs the contiguous block of members ``split(B, P)[p]`` as its own `run_batch`, sharded
over its local devices, and the members' results are then gathered to every process
(`jax.experimental.multihost_utils.process_allgather`). Members are independent, so
a member's numbers do not depend on which process ran it: they equal a single-process
`run_batch` of the same block (and, blocks differing only in padding, the whole batch's to
round-off; `tests/dem/test_distributed.py` measures it).

Why blocks per process rather than one program over a global mesh: `run_batch`'s host side
(contact-list builds, rest checks, buffer growth) would otherwise have to run in lockstep on
every host, every chunk, with each chunk's results gathered; with blocks, processes meet only
at the end, and a slow member holds back its own process alone.

What is gathered: the final states (positions, orientations, velocities, spins, forces,
torques) and each member's steps, status, rebuilds and last kinetic energy. Histories and
forces at rest stay with the process that ran the member (``BatchInfo.members[b]`` holds
them there; elsewhere ``ke_history`` and ``forces`` are empty / None). docs/scale.md gives
the commands for a SLURM cluster and for several GPUs on one node.
"""

from __future__ import annotations

import numpy as np
import jax

from granjax.dem.batch import BatchInfo, run_batch
from granjax.dem.run import RunInfo, RunStatus

_STATUS = list(RunStatus)


def initialize(coordinator_address: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, *, cpu_collectives: str = "gloo") -> None:
    """`jax.distributed.initialize`, with CPU collectives (gloo) switched on first. Without
    arguments JAX reads the cluster from its environment (SLURM, Open MPI, Kubernetes, ...).
    Call it once per process before any JAX computation."""
    jax.config.update("jax_cpu_collectives_implementation", cpu_collectives)
    kw = {k: v for k, v in dict(coordinator_address=coordinator_address,
                               num_processes=num_processes, process_id=process_id).items()
          if v is not None}
    jax.distributed.initialize(**kw)


def split(n_members: int, n_processes: int) -> list[range]:
    """Contiguous blocks of members per process, sizes differing by at most one."""
    base, extra = divmod(n_members, n_processes)
    out, start = [], 0
    for p in range(n_processes):
        k = base + (p < extra)
        out.append(range(start, start + k))
        start += k
    return out


def run_batch_distributed(states, templates, params, **kwargs):
    """`run_batch` of the whole batch, its members split over the processes of the JAX
    distributed runtime (module docstring); returns ([B] states, BatchInfo) on every process,
    the same on each. One process: `run_batch` itself."""
    from jax.experimental import multihost_utils

    states = list(states)
    B = len(states)
    P, p = jax.process_count(), jax.process_index()
    if P == 1:
        return run_batch(states, templates, params, **kwargs)
    if B < P:
        raise ValueError(f"run_batch_distributed: {B} members for {P} processes (need >= 1 each)")
    pick = lambda v, idx: [v[i] for i in idx] if isinstance(v, (list, tuple)) else v
    blocks = split(B, P)
    mine = blocks[p]
    kwargs.setdefault("devices", jax.local_devices())
    out, info = run_batch(states[mine.start:mine.stop], pick(templates, mine),
                          pick(params, mine), **kwargs)
    k_max = max(len(b) for b in blocks)
    n_max = max(s.n_grains for s in states)
    fields = ("x", "orientation", "v", "w", "force", "torque")

    def packed(name):
        ref = getattr(states[0], name)
        shape = (k_max, n_max) + tuple(ref.shape[1:])
        a = np.zeros(shape, np.asarray(ref).dtype)
        for j, s in enumerate(out):
            a[j, :s.n_grains] = np.asarray(getattr(s, name))
        return a

    local = {name: packed(name) for name in fields}
    summary = np.zeros((k_max, 5), np.float64)  # steps, status, rebuilds, last ke, time
    for j, m in enumerate(info.members):
        summary[j] = (m.steps, _STATUS.index(m.status), m.rebuilds,
                      m.ke_history[-1] if m.ke_history else np.nan, float(out[j].time))
    local["summary"] = summary
    everyone = multihost_utils.process_allgather(local)  # {name: [P, k_max, ...]}
    states_out, members = [None] * B, [None] * B
    for q, block in enumerate(blocks):
        for j, b in enumerate(block):
            if q == p:
                states_out[b], members[b] = out[j], info.members[j]
                continue
            n = states[b].n_grains
            steps, status, rebuilds, ke, t = everyone["summary"][q, j]
            states_out[b] = states[b].replace(
                time=jax.numpy.asarray(t, states[b].time.dtype),
                **{name: jax.numpy.asarray(everyone[name][q, j, :n]) for name in fields})
            members[b] = RunInfo(steps=int(steps), status=_STATUS[int(status)],
                                 rebuilds=int(rebuilds), ke_history=[] if np.isnan(ke) else [ke])
    return states_out, BatchInfo(members=members, chunks=info.chunks,
                                 redone_chunks=info.redone_chunks, capacities=info.capacities,
                                 n_grains=[s.n_grains for s in states],
                                 padded_grains=info.padded_grains, devices=len(jax.devices()),
                                 bytes_per_member=info.bytes_per_member,
                                 wall_time_s=info.wall_time_s)
