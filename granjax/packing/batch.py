"""Many pluviations at once (SPEC X6): `pluviate_batch` rains B members — shapes × counts ×
seeds — into their boxes as one batched engine run (`granjax.dem.batch.run_batch`) and
returns one `Packing` per member, measured as `pluviate`'s.

Each member is the gas state, box and material `pluviate` would build for it
(`gas_state`, `make_params`: the same seed gives the same gas), run to its own rest under
the same criteria. What differs from B `pluviate` calls: one skin for the batch (the
setup's, or 0.35 × the batch's mean bounding radius), buffers padded to the batch's
largest, and no checkpoints inside the run (a batch is one call; a sweep checkpoints
between batches). The packings' trajectories equal separate runs' to round-off (not bit
for bit: the skin and buffer sizes differ; `tests/packing/test_pluviate_batch.py`).
"""

from __future__ import annotations

import time

import numpy as np

from granjax import dem
from granjax.dem.batch import run_batch
from granjax.packing.pluviation import Packing, Pluviation, gas_state, make_params


def _broadcast(value, b: int, name: str, nested: bool = False) -> list:
    many = isinstance(value, (list, tuple)) and (not nested or (
        len(value) > 0 and isinstance(value[0], (list, tuple, np.ndarray))))
    if many:
        if len(value) != b:
            raise ValueError(f"pluviate_batch: {len(value)} {name} for {b} members")
        return list(value)
    return [value] * b


def pluviate_batch(shapes, counts, seeds, *, setup: Pluviation | None = None, devices=None,
                   progress=None, verbose: bool = False) -> list[Packing]:
    """Pluviate B members in one batched run; returns [B] `Packing` (input order).

    Args:
      shapes: [B] `GrainTemplates`, or one shared by every member.
      counts: [B] per-member [T] grain counts, or one [T] list shared.
      seeds: [B] seeds (its length sets B when shapes and counts are shared).
      setup: `Pluviation` parameters shared by the batch (default: Table 5.1).
      devices: devices to split the batch over (`run_batch`; default every local device).
      progress: called after every chunk with `run_batch`'s progress dict.

    Each `Packing` holds its own state, templates, params, box, steps, rest flag,
    kinetic-energy history and the forces of its last step; ``contacts`` is None (a member's
    contact list indexes the batch's padded arrays); ``wall_time_s`` is the batch's wall time
    and ``compile_time_s`` its first chunk's time minus its second's (as `pluviate`).
    """
    setup = Pluviation() if setup is None else setup
    seeds = list(np.atleast_1d(np.asarray(seeds)).tolist())
    B = max(len(seeds), len(shapes) if isinstance(shapes, (list, tuple)) else 1,
            len(counts) if isinstance(counts, (list, tuple)) and counts and
            isinstance(counts[0], (list, tuple, np.ndarray)) else 1)
    shapes = _broadcast(shapes, B, "shapes")
    counts = _broadcast(counts, B, "count lists", nested=True)
    seeds = _broadcast(seeds if len(seeds) > 1 else seeds[0], B, "seeds")
    states, params, boxes, rests = [], [], [], []
    for b in range(B):
        try:
            x, orientation, v, template, box = gas_state(shapes[b], counts[b], setup,
                                                         seed=int(seeds[b]))
        except ValueError as e:
            raise ValueError(f"pluviate_batch member {b}: {e}") from None
        states.append(dem.init_state(x, shapes[b], orientation=orientation, v=v,
                                     template=template))
        params.append(make_params(shapes[b], setup, box))
        boxes.append(box)
        r_mean = float(np.mean(np.asarray(shapes[b].radius)[template]))
        m = np.asarray(shapes[b].mass)[template]
        rests.append(dem.Rest(ke_threshold=setup.ke_ratio * m.sum() * max(setup.gravity, 1e-12)
                              * r_mean, unbalanced_threshold=setup.unbalanced))
    r_all = np.concatenate([np.asarray(t.radius)[np.asarray(s.template)]
                            for t, s in zip(shapes, states)])
    skin = 0.35 * float(np.mean(r_all)) if setup.skin is None else setup.skin
    domain = (np.min([bx[0] for bx in boxes], 0), np.max([bx[1] for bx in boxes], 0))
    stamps = []

    def report(info):
        stamps.append(time.perf_counter())
        if progress is not None:
            progress(info)

    t0 = time.perf_counter()
    out, info = run_batch(states, shapes, params, max_steps=setup.max_steps, rest=rests,
                          chunk=setup.chunk, skin=skin, devices=devices, domain=domain,
                          progress=report, verbose=verbose)
    wall = time.perf_counter() - t0
    times = np.diff([t0] + stamps)
    compile_s = max(0.0, times[0] - times[1]) if len(times) > 1 else float("nan")
    return [Packing(state=out[b], contacts=None, templates=shapes[b], params=params[b],
                    box=boxes[b], steps=info.members[b].steps,
                    reached_rest=info.members[b].reached_rest, wall_time_s=wall,
                    compile_time_s=compile_s, ke_history=np.asarray(info.members[b].ke_history),
                    forces=info.members[b].forces)
            for b in range(B)]
