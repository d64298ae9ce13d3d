"""Run folders, run records, atomic writes and simulation checkpoints (capabilities X1, X3).

A run folder holds one run of one job::

    <out>/<name>/
      config.yaml     resolved config (every default filled in), with ``job:``
      record.json     seed(s), package versions, device, platform, start / end time,
                      sessions (one per start or resume), wall / compile / run times,
                      status: running|complete|not_at_rest|failed|interrupted,
                      last_checkpoint
      results.json    scalar results (φ, Z, spreads, …)
      <name>.npz      arrays
      plots/*.png     pictures
      vtk/            ParaView files (optional)
      checkpoints/    ckpt_<step>.npz (or a job's own names, e.g. seed<k>.npz) of the
                      simulation state (for resume)

Every file is written atomically (`granjax.io.atomic`: a temporary file in the same
folder, fsynced, renamed over the target with `os.replace`): a crash mid-write leaves
the previous complete file (or none) plus at most a stray ``.tmp`` file, never a
truncated file under the real name. `load_run` ignores temporary files.

Checkpoints are npz files of a pytree's leaves with their key paths
(`granjax.io.checkpoints`: `save_pytree` / `load_pytree`): loading checks every leaf's
path, shape and dtype against a template and names the first that differs.

The names of `granjax.io.atomic` and `granjax.io.checkpoints` are importable from here too.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import io
import json
import os
import platform
import re
import sys
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from granjax.io.atomic import atomic_write, to_jsonable, utc_now, write_json
from granjax.io.checkpoints import (CheckpointMismatch, latest_checkpoint, load_checkpoint, load_pytree,
                                    read_pytree_meta, save_checkpoint, save_pytree)

__all__ = [
    "FINISHED", "STATUSES", "CheckpointMismatch", "Run", "RunFolder", "atomic_write", "create_run",
    "device_info", "latest_checkpoint", "load_checkpoint", "load_pytree", "load_run", "package_versions",
    "read_pytree_meta", "save_checkpoint", "save_pytree", "to_jsonable", "utc_now", "write_json",
]

#: ``running`` (or a process that was killed while running), ``complete``, ``not_at_rest`` (the job
#: ran to its end but a simulation hit its step limit before rest: its φ, Z are of moving grains),
#: ``failed`` (an exception; the record holds the traceback), ``interrupted`` (Ctrl-C / SIGTERM).
STATUSES = ("running", "complete", "not_at_rest", "failed", "interrupted")
#: Statuses of a run that ran to its end (a resume has nothing to do).
FINISHED = ("complete", "not_at_rest")
_PACKAGES = ("granjax", "jax", "jaxlib", "flax", "optax", "jax-md", "orbax-checkpoint", "numpy",
             "scipy", "shapely", "scikit-image", "matplotlib", "deap", "pyyaml", "filelock", "tqdm")


# --------------------------------------------------------------------------- environment


def package_versions() -> dict[str, str | None]:
    """Installed versions of granjax and its main dependencies (None if absent), plus Python."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def device_info() -> dict[str, Any]:
    """JAX backend and devices, CPU count, OS platform and XLA flags of this run."""
    import granjax

    info: dict[str, Any] = {"platform": platform.platform(), "machine": platform.machine(),
                            "cpu_count": os.cpu_count(), "xla_flags": os.environ.get("XLA_FLAGS"),
                            "granjax_xla_cpu_defaults": granjax.XLA_CPU_DEFAULTS}
    try:
        import jax

        devs = jax.devices()
        info.update(backend=jax.default_backend(), devices=[str(d) for d in devs],
                    device_kind=devs[0].device_kind if devs else None,
                    x64=bool(jax.config.jax_enable_x64),
                    compile_cache=jax.config.jax_compilation_cache_dir or None)
    except Exception as err:  # a broken accelerator setup must not stop the record being written
        info["backend_error"] = repr(err)
    return info


# --------------------------------------------------------------------------- run folders


class RunFolder:
    """One run's output folder; all writes are atomic (see module docstring)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._record: dict[str, Any] | None = None

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

    @property
    def plots_dir(self) -> Path:
        return self.path / "plots"

    @property
    def checkpoint_dir(self) -> Path:
        return self.path / "checkpoints"

    @property
    def vtk_dir(self) -> Path:
        return self.path / "vtk"

    # record ------------------------------------------------------------
    @property
    def record(self) -> dict[str, Any]:
        """The run record (read from record.json on first access)."""
        if self._record is None:
            p = self.path / "record.json"
            self._record = json.loads(p.read_text()) if p.exists() else {}
        return self._record

    def update_record(self, **fields: Any) -> dict[str, Any]:
        """Set record fields and rewrite record.json atomically."""
        self.record.update(to_jsonable(fields))
        write_json(self.path / "record.json", self.record)
        return self.record

    def set_status(self, status: str, *, error: str | None = None) -> None:
        """Mark the run running / complete / not_at_rest / failed / interrupted.

        Any status but running closes the current session (`begin_session`): its end time
        and wall time, and the record's ``wall_s``, the sum of all sessions' wall times (the
        time the run ran, not the time since its first start).
        """
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        fields: dict[str, Any] = {"status": status, "error": error}
        if status == "running":
            fields["end_time"] = None
        else:
            now = time.time()
            fields["end_time"] = utc_now()
            sessions = [dict(x) for x in self.record.get("sessions", [])]
            if sessions and sessions[-1].get("end_time") is None:
                sessions[-1].update(end_time=fields["end_time"], status=status,
                                    wall_s=now - sessions[-1]["start_unix"])
                fields["sessions"] = sessions
                fields["wall_s"] = sum(float(x.get("wall_s") or 0.0) for x in sessions)
            elif self.record.get("start_unix") is not None:  # a record without sessions
                fields["wall_s"] = now - self.record["start_unix"]
        self.update_record(**fields)

    def begin_session(self) -> None:
        """Start a new session of this run (a resume): status running, a new ``sessions`` entry.

        A previous session still open (its process was killed: SIGKILL, power loss) is closed
        as ``killed``, ending at the newest file it wrote into the run folder.
        """
        sessions = [dict(x) for x in self.record.get("sessions", [])]
        if sessions and sessions[-1].get("end_time") is None:
            last = max((p.stat().st_mtime for p in self.path.rglob("*") if p.is_file()),
                       default=sessions[-1]["start_unix"])
            end = max(last, sessions[-1]["start_unix"])
            sessions[-1].update(status="killed", wall_s=end - sessions[-1]["start_unix"],
                                end_time=_dt.datetime.fromtimestamp(end, _dt.timezone.utc)
                                .isoformat(timespec="seconds"))
        start = time.time()
        sessions.append({"start_time": utc_now(), "start_unix": start, "end_time": None,
                         "wall_s": None, "status": "running"})
        self.update_record(sessions=sessions, resumes=[*self.record.get("resumes", []), utc_now()],
                           status="running", error=None, end_time=None)

    def add_timing(self, name: str, seconds: float) -> None:
        """Record a timing in seconds: ``compile_s`` and ``run_s`` at top level, others under ``timings``."""
        if name in ("compile_s", "run_s"):
            self.update_record(**{name: float(seconds)})
        else:
            self.update_record(timings={**self.record.get("timings", {}), name: float(seconds)})

    @contextlib.contextmanager
    def timer(self, name: str):
        """Context manager that records the wall time of its body under ``name``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add_timing(name, time.perf_counter() - t0)

    # content -----------------------------------------------------------
    def write_config(self, cfg: Any, *, job: str | None = None) -> Path:
        """Write the resolved config (a schema dataclass or a dict) to config.yaml."""
        from granjax.io.config import dump_config

        return atomic_write(self.path / "config.yaml", dump_config(cfg, job=job).encode())

    def write_results(self, results: Mapping[str, Any], *, merge: bool = True) -> Path:
        """Write results.json (merged into what is there unless ``merge=False``)."""
        old = self.results() if merge else {}
        return write_json(self.path / "results.json", {**old, **results})

    def results(self) -> dict[str, Any]:
        p = self.path / "results.json"
        return json.loads(p.read_text()) if p.exists() else {}

    def save_arrays(self, name: str, **arrays: Any) -> Path:
        """Write ``<name>.npz`` with the given arrays."""
        if not re.fullmatch(r"[A-Za-z0-9_\-]+", name):
            raise ValueError(f"array file name must be letters, digits, _ or -, got {name!r}")
        data = {k: np.asarray(v) for k, v in arrays.items()}
        return atomic_write(self.path / f"{name}.npz", lambda f: np.savez(f, **data))

    def savefig(self, fig: Any, name: str, *, dpi: int = 150) -> Path:
        """Save a matplotlib figure as ``plots/<name>.png``, cropped to its drawn content
        (``bbox_inches="tight"``: no empty margins, nothing cut off at the edges)."""
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
        return atomic_write(self.plots_dir / f"{name}.png", buf.getvalue())

    # checkpoints --------------------------------------------------------
    def save_checkpoint(self, pytree: Any, step: int, *, keep: int | None = 3) -> Path:
        return save_checkpoint(self.checkpoint_dir, pytree, step, keep=keep)

    def latest_checkpoint(self) -> Path | None:
        """The ``ckpt_<step>.npz`` of highest step, else the newest other ``*.npz`` of
        ``checkpoints/`` (a job's own names, e.g. ``seed<k>.npz``); None if there is none."""
        found = latest_checkpoint(self.checkpoint_dir)
        if found is not None or not self.checkpoint_dir.is_dir():
            return found
        other = [p for p in self.checkpoint_dir.glob("*.npz") if not p.name.startswith(".")]
        return max(other, key=lambda p: (p.stat().st_mtime_ns, p.name), default=None)

    def load_checkpoint(self, template: Any, path: str | Path | None = None) -> tuple[Any, int] | None:
        """Load the newest (or the given) checkpoint into ``template``; None if there is none."""
        path = self.latest_checkpoint() if path is None else path
        return None if path is None else load_checkpoint(path, template)


def _unique_dir(out_dir: Path, name: str) -> Path:
    path = out_dir / name
    k = 2
    while path.exists():
        path = out_dir / f"{name}-{k}"
        k += 1
    return path


def create_run(out_dir: str | Path, name: str, *, config: Any = None, job: str | None = None,
               seed: int | None = None, seeds: list[int] | tuple[int, ...] | None = None,
               argv: list[str] | None = None, exist_ok: bool = False) -> RunFolder:
    """Create a run folder ``out_dir/name`` (``name-2``, ``name-3`` … if taken) and start its record.

    Writes config.yaml (when ``config`` is given) and record.json with status
    ``running``, the seed (``seed``, or ``seeds`` for a job of several; the record holds
    whichever is given), package versions, device, start time and the first session.
    """
    if not name or not re.fullmatch(r"[A-Za-z0-9_.\-]+", name) or name.startswith("."):
        raise ValueError(f"run name must be letters, digits, '.', '_' or '-', got {name!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / name if exist_ok else _unique_dir(out_dir, name)
    path.mkdir(parents=True, exist_ok=exist_ok)
    run = RunFolder(path)
    if config is not None:
        run.write_config(config, job=job)
    start = time.time()
    seed_fields: dict[str, Any] = {}
    if seed is not None or seeds is None:
        seed_fields["seed"] = seed
    if seeds is not None:
        seed_fields["seeds"] = list(seeds)
    run.update_record(
        name=path.name, job=job, status="running", **seed_fields,
        argv=list(sys.argv if argv is None else argv), cwd=os.getcwd(),
        start_time=utc_now(), end_time=None, start_unix=start, wall_s=None, compile_s=None, run_s=None,
        timings={}, versions=package_versions(), device=device_info(), error=None, resumes=[],
        sessions=[{"start_time": utc_now(), "start_unix": start, "end_time": None, "wall_s": None,
                   "status": "running"}], last_checkpoint=None)
    return run


@dataclass(frozen=True)
class Run:
    """A finished (or interrupted) run read back by `load_run`."""

    path: Path
    config: dict[str, Any]
    """config.yaml as plain data ({} if absent)."""
    record: dict[str, Any]
    results: dict[str, Any]
    arrays: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    """``<name>.npz`` files: name → {array name → array}."""
    plots: tuple[Path, ...] = ()

    @property
    def status(self) -> str:
        return self.record.get("status", "unknown")


def load_run(path: str | Path) -> Run:
    """Read a run folder: config, record, results, arrays and the list of plots."""
    from granjax.io.config import read_yaml

    path = Path(path)
    if not (path / "record.json").is_file():
        raise ValueError(f"{path} is not a run folder (no record.json)")
    record = json.loads((path / "record.json").read_text())
    config = read_yaml(path / "config.yaml") if (path / "config.yaml").exists() else {}
    results = json.loads((path / "results.json").read_text()) if (path / "results.json").exists() else {}
    arrays = {}
    for p in sorted(path.glob("*.npz")):
        with np.load(p, allow_pickle=False) as data:
            arrays[p.stem] = {k: data[k] for k in data.files}
    plots = tuple(sorted(p for p in (path / "plots").glob("*.png"))) if (path / "plots").is_dir() else ()
    return Run(path=path, config=config, record=record, results=results, arrays=arrays, plots=plots)
