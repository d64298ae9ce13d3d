"""Shape libraries: many clones for many targets, in one documented file format.

File format (``.npz``, written atomically; load with `ShapeLibrary.load`):

* ``outlines``  [K, n_samples, 2] float64 — grain outlines (spline samples), GA length unit.
* ``control_points`` [K, n, 2] float64 — the GA's control points (Cartesian).
* ``target``    [K, 3] — (R, C, A) asked for.
* ``achieved``  [K, 3] — (R, C, A) measured on the outline.
* ``cost``      [K], ``generations`` [K] int, ``success`` [K] bool, ``seed`` [K] int,
  ``wall_time_s`` [K].
* ``provenance_json`` — JSON string: granjax version, GA parameters, creation time,
  the library's base seed.

All clones of one library share ``n_samples`` and the control-point count.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

import granjax
from granjax.cloning.ga2d import CloneResult, GAParams

_KEYS = ("outlines", "control_points", "target", "achieved", "cost", "generations", "success",
         "seed", "wall_time_s")


@dataclasses.dataclass
class ShapeLibrary:
    """A set of cloned 2D grains with their descriptors and provenance."""

    outlines: np.ndarray
    control_points: np.ndarray
    target: np.ndarray
    achieved: np.ndarray
    cost: np.ndarray
    generations: np.ndarray
    success: np.ndarray
    seed: np.ndarray
    wall_time_s: np.ndarray
    provenance: dict

    def __len__(self) -> int:
        return int(self.outlines.shape[0])

    @classmethod
    def from_results(cls, results: Sequence[CloneResult], provenance: dict | None = None):
        if not results:
            raise ValueError("a shape library needs at least one clone result")
        return cls(
            outlines=np.stack([r.outline for r in results]),
            control_points=np.stack([r.control_points for r in results]),
            target=np.asarray([r.target for r in results]),
            achieved=np.asarray([r.achieved for r in results]),
            cost=np.asarray([r.cost for r in results]),
            generations=np.asarray([r.generations for r in results], dtype=np.int64),
            success=np.asarray([r.success for r in results], dtype=bool),
            seed=np.asarray([r.seed for r in results], dtype=np.int64),
            wall_time_s=np.asarray([r.wall_time_s for r in results]),
            provenance=dict(provenance or {}),
        )

    def save(self, path) -> Path:
        """Write the library to ``path`` (.npz) atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {k: getattr(self, k) for k in _KEYS}
        arrays["provenance_json"] = np.asarray(json.dumps(self.provenance))
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **arrays)
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return path

    @classmethod
    def load(cls, path) -> "ShapeLibrary":
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"shape library {path} does not exist")
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _KEYS + ("provenance_json",) if k not in z]
            if missing:
                raise ValueError(f"{path}: not a granjax shape library (missing {missing})")
            data = {k: z[k] for k in _KEYS}
            prov = json.loads(str(z["provenance_json"]))
        return cls(**data, provenance=prov)

    def select(self, mask) -> "ShapeLibrary":
        mask = np.asarray(mask)
        return dataclasses.replace(self, **{k: getattr(self, k)[mask] for k in _KEYS})

    def templates(self, *, scale: float = 1.0, only_successful: bool = True, **kwargs):
        """`GrainTemplates` of the clones (stacked), outlines scaled by ``scale``.

        ``kwargs`` go to `granjax.shape.from_outline` (spacing, n_nodes, density).
        """
        from granjax.shape import from_outline, stack

        lib = self.select(self.success) if only_successful else self
        if len(lib) == 0:
            raise ValueError("the shape library holds no successful clones")
        return stack([from_outline(o * scale, **kwargs) for o in lib.outlines])


def clone_library(targets: Iterable, *, key, path=None, ga_params: dict | None = None,
                  batch_size: int = 32,
                  progress: Callable[[int, int, CloneResult], None] | None = None,
                  save_every_s: float = 60.0, time_budget_s: float = 0.0,
                  workers: int = 1) -> ShapeLibrary:
    """Clone one grain per target (R, C, A); resumable when ``path`` is given.

    At most ``batch_size`` GAs run in lockstep (one vectorised cost call per
    generation, `granjax.cloning.ga2d.clone_stream`); as a GA finishes, the
    next target starts, so the calls stay full. Clone k uses seed
    ``base_seed + k``, so a library is reproducible and a resumed library
    equals an uninterrupted one. With ``path``, the finished clones are saved
    (atomically) every ``save_every_s`` seconds of wall time and at the end;
    a rerun skips the clones the file holds. The returned library is in
    target order. ``time_budget_s`` > 0 stops cloning after that much wall
    time: the library then holds the clones finished so far (check
    ``len(lib)``), and a rerun with ``path`` continues.

    ``workers`` > 1 runs that many worker processes (``spawn`` context),
    each with its own pool of ``batch_size`` lockstep GAs, drawing targets
    from one shared queue: one JAX cost call uses about one core of a CPU,
    so on a machine with spare physical cores the library is built up to
    ``workers`` times faster (on 2 vCPUs hardly faster: benchmarks/bench_cloning.py
    --library). Clone k is the same whichever process makes it (its own seed;
    the cost of an individual does not depend on its batch beyond ~1e-16),
    and saving, resuming and the time budget work as with one process.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if not (isinstance(workers, (int, np.integer)) and workers >= 1):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    from granjax.cloning.ga2d import check_targets, seed_of, clone_stream

    targets = [tuple(float(v) for v in t) for t in targets]
    check_targets(targets, range(len(targets)))
    base_seed = seed_of(key)
    ga_params = dict(ga_params or {})
    provenance = {
        "granjax": granjax.__version__, "base_seed": base_seed,
        "ga_params": dataclasses.asdict(GAParams(**ga_params)), "created": time.time(),
    }
    lib = None
    if path is not None and Path(path).exists():
        lib = ShapeLibrary.load(path)
        stored = lib.provenance.get("ga_params")
        if stored is not None:  # libraries written before a GA parameter existed lack it
            stored = {**dataclasses.asdict(GAParams()), **stored}
        if lib.provenance.get("base_seed") != base_seed or stored != provenance["ga_params"]:
            raise ValueError(f"{path}: existing library was made with another seed or GA parameters; "
                             "use another path to start a new library")
        ks = lib.seed.astype(np.int64) - base_seed
        if np.any(ks < 0) or np.any(ks >= len(targets)) or any(
                tuple(lib.target[i].tolist()) != targets[k] for i, k in enumerate(ks)):
            raise ValueError(f"{path}: existing library's targets differ from the requested ones")
        provenance = lib.provenance
    done = set() if lib is None else set((lib.seed.astype(np.int64) - base_seed).tolist())
    todo = [k for k in range(len(targets)) if k not in done]
    new: list[CloneResult] = []
    state = {"saved": time.perf_counter(), "count": len(done)}

    def current():
        parts = ([lib] if lib is not None else []) + (
            [ShapeLibrary.from_results(new, provenance)] if new else [])
        out = parts[0]
        for p in parts[1:]:
            out = _concat(out, p)
        return out.select(np.argsort(out.seed, kind="stable"))

    def finished(i, res):
        new.append(res)
        state["count"] += 1
        if progress is not None:
            progress(state["count"], len(targets), res)
        if path is not None and time.perf_counter() - state["saved"] >= save_every_s:
            current().save(path)
            state["saved"] = time.perf_counter()

    if time_budget_s < 0:
        raise ValueError(f"time_budget_s must be >= 0 (0 = no limit), got {time_budget_s}")
    t_end = time.perf_counter() + time_budget_s
    stop = (lambda: time.perf_counter() > t_end) if time_budget_s else None
    if todo and workers > 1:
        try:
            clone_in_workers([(k, targets[k], base_seed + k) for k in todo], ga_params, batch_size,
                              int(workers), finished,
                              time.time() + time_budget_s if time_budget_s else None)
        except BaseException:
            # Keep what the workers finished (a crash or Ctrl-C loses no clone).
            if path is not None and new:
                current().save(path)
            raise
    elif todo:
        clone_stream([targets[k] for k in todo], seeds=[base_seed + k for k in todo], pool=batch_size,
                     on_result=finished, stop=stop, **ga_params)
    if lib is None and not new:
        if not targets:
            raise ValueError("clone_library: no targets")
        raise ValueError(f"clone_library: the time budget of {time_budget_s} s ended before any clone "
                         "finished; nothing was saved (raise time_budget_s)")
    out = current()
    if path is not None and new:
        out.save(path)
    return out


def _worker(tasks, results, ga_params: dict, pool: int, deadline, x64: bool):
    """Body of a `clone_library` worker process: clone targets drawn from ``tasks``.

    Sends ("result", k, CloneResult) per clone, then ("done", None, None);
    an exception is sent as ("error", None, traceback text).
    """
    import traceback

    try:
        import jax

        jax.config.update("jax_enable_x64", x64)  # the parent's precision
        from granjax.cloning.ga2d import GAParams, clone_items

        params = GAParams(**ga_params)

        def items():
            # Blocking reads up to this worker's sentinel (None): a non-blocking
            # read can see an empty queue before the parent's puts arrive.
            while (item := tasks.get()) is not None:
                yield item

        stop = (lambda: time.time() > deadline) if deadline is not None else None
        clone_items(items(), params, pool, lambda k, res: results.put(("result", k, res)), stop)
        results.put(("done", None, None))
    except BaseException:
        results.put(("error", None, traceback.format_exc()))


def clone_in_workers(items, ga_params: dict, pool: int, workers: int, on_result, deadline):
    """Clone ``items`` [(k, target, seed)] in ``workers`` spawned processes.

    Calls ``on_result(k, CloneResult)`` in this process as clones arrive.
    Workers draw from one queue, so a worker stuck with slow (failing) GAs
    does not hold back the others.
    """
    import multiprocessing as mp
    import queue

    import jax

    ctx = mp.get_context("spawn")  # fork is unsafe with JAX's threads
    tasks, results = ctx.Queue(), ctx.Queue()
    n_workers = min(workers, len(items))
    for item in items:
        tasks.put(item)
    for _ in range(n_workers):
        tasks.put(None)
    procs = [ctx.Process(target=_worker, args=(tasks, results, ga_params, pool, deadline,
                                                    bool(jax.config.jax_enable_x64)),
                         daemon=True, name=f"granjax-clone-{w}") for w in range(n_workers)]
    for p in procs:
        p.start()
    running = len(procs)
    try:
        while running:
            try:
                kind, k, payload = results.get(timeout=1.0)
            except queue.Empty:
                dead = [p for p in procs if not p.is_alive() and p.exitcode not in (0, None)]
                if dead:
                    raise RuntimeError(f"clone_library: worker {dead[0].name} died with exit code "
                                       f"{dead[0].exitcode} (out of memory?)") from None
                continue
            if kind == "result":
                on_result(k, payload)
            elif kind == "done":
                running -= 1
            else:
                raise RuntimeError(f"clone_library: a worker failed:\n{payload}")
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join(timeout=10)


def _concat(a: ShapeLibrary, b: ShapeLibrary) -> ShapeLibrary:
    return dataclasses.replace(a, **{k: np.concatenate([getattr(a, k), getattr(b, k)]) for k in _KEYS})
