"""Sweeps of many pluviations, batched (SPEC X6): `SweepMember`, `run_sweep`, `batch_size_for`.

A sweep is a list of members — (key, templates, counts, seed) — cut, in its given order, into
fixed batches of ``batch_size`` members, each one `pluviate_batch` run. After each batch
``on_batch`` receives its packings (the caller writes its results atomically: a checkpoint per
batch), and a resumed sweep skips the members already done. Batches are cut from the full
member list, not from what is left, so a resumed sweep runs the same batches as an
uninterrupted one and gets the same numbers (a batch's padding, skin and buffers depend on its
members); a batch that was only partly done is run again for its missing members alone.

``batch_size`` 0 asks `batch_size_for`: as many members as fit a share of the device's memory
by `member_bytes` (a bound on one member's arrays and the chunk's temporaries), at most
``MAX_AUTO_BATCH[platform]``: on a CPU batching buys no throughput (benchmarks/bench_batch.py:
batched ≈ separate), so a modest batch keeps checkpoints frequent; on a GPU a batch fills it.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Callable

import numpy as np

#: largest automatic batch per platform (see the module docstring)
MAX_AUTO_BATCH = {"cpu": 8, "gpu": 256, "tpu": 256}
#: share of the device's memory a batch may take (the rest: XLA's temporaries, the host)
MEMORY_SHARE = 0.25


@dataclasses.dataclass
class SweepMember:
    """One packing of a sweep."""

    key: Any
    """what the caller's results are keyed by (e.g. (point, seed))."""
    templates: Any
    counts: list
    seed: int


def member_bytes(templates, n_grains: int, dim: int) -> int:
    """A rough upper bound of one batch member's device memory, bytes: its templates (Φ grids,
    nodes), its state, and contact buffers for a dense packing (≈ 3 (2D) or 7 (3D) pairs per
    grain, each with up to all nodes of both grains listed), × 4 for the chunk's temporaries."""
    phi = int(np.prod(np.asarray(templates.phi).shape)) * 8
    m = int(templates.max_nodes)
    nodes = int(np.prod(np.asarray(templates.nodes).shape)) * 8 * 3
    state = n_grains * (4 * dim + 16) * 8
    pairs = (3 if dim == 2 else 7) * n_grains
    contacts = pairs * (2 * m * (2 * dim + 4) * 4 // 2 + 16 * dim)
    return int(4 * (phi + nodes + state + contacts))


def device_memory_bytes() -> tuple[str, int]:
    """(platform, bytes a program may use) of the default device: the allocator's limit on a
    GPU, the available host memory on a CPU."""
    import jax

    dev = jax.local_devices()[0]
    platform = dev.platform
    stats = None
    try:
        stats = dev.memory_stats()
    except Exception:  # (the CPU backend has none)
        stats = None
    if stats and stats.get("bytes_limit"):
        return platform, int(stats["bytes_limit"])
    try:
        return platform, int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError):
        return platform, 4 * 2**30


def batch_size_for(members: list[SweepMember], dim: int) -> int:
    """The automatic batch size (see the module docstring); ≥ 1."""
    if not members:
        return 1
    platform, memory = device_memory_bytes()
    per = max(member_bytes(m.templates, int(sum(m.counts)), dim) for m in members)
    fit = int(MEMORY_SHARE * memory // max(per, 1))
    return int(max(1, min(fit, MAX_AUTO_BATCH.get(platform, 8), len(members))))


def run_sweep(members: list[SweepMember], setup, *, batch_size: int, done: set,
              on_batch: Callable[[list, list], None],
              progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Pluviate every member not in ``done`` (keys) in fixed batches (module docstring).

    ``on_batch(members, packings)`` is called after each batch with the batch's pending members
    and their `Packing`s (write the results there). ``progress(done, total, message)`` after
    each batch: members done of all, and the estimated time left at the rate of this run's
    batches so far. Returns {"batches_run", "members_run", "batch_size", "wall_s"}.
    """
    from granjax.packing.batch import pluviate_batch

    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    total = len(members)
    n_done = sum(m.key in done for m in members)
    t0 = time.perf_counter()
    ran = run_members = 0
    for start in range(0, total, batch_size):
        batch = [m for m in members[start:start + batch_size] if m.key not in done]
        if not batch:
            continue
        pks = pluviate_batch([m.templates for m in batch], [list(m.counts) for m in batch],
                             [int(m.seed) for m in batch], setup=setup)
        on_batch(batch, pks)
        ran += 1
        run_members += len(batch)
        n_done += len(batch)
        if progress is not None:
            rate = (time.perf_counter() - t0) / run_members
            left = total - n_done
            progress(n_done, total, f"{n_done}/{total} packings done (batch of {len(batch)}); "
                                    f"ETA {left * rate:.0f} s")
    return {"batches_run": ran, "members_run": run_members, "batch_size": batch_size,
            "wall_s": time.perf_counter() - t0}
