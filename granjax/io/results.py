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

Every file is written atomically: the bytes go to a temporary file in the same
folder (named ``.<name>.<random>.tmp``), are flushed and fsynced, and the
temporary file is renamed over the target with `os.replace`. A crash mid-write
leaves the previous complete file (or none) plus at most a stray ``.tmp`` file,
never a truncated file under the real name. `load_run` ignores temporary files.
Files get the mode the process's umask gives a new file (``0o666 & ~umask``), as
``open()`` would, not the 0600 of a bare temporary file.

Checkpoints are npz files of a pytree's leaves with their key paths
(`save_pytree` / `load_pytree`): loading checks every leaf's path, shape and
dtype against a template and names the first that differs.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import io
import json
import math
import os
import platform
import re
import sys
import tempfile
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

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


# --------------------------------------------------------------------------- atomic writes


def _umask() -> int:
    """The process's umask (read without changing it where /proc allows; else set and restored)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def atomic_write(path: str | Path, writer: Callable[[Any], None] | bytes | str, *, binary: bool = True) -> Path:
    """Write a file atomically: temp file in the same folder, fsync, `os.replace`.

    ``writer`` is the content (bytes / str) or a function that writes to the
    open file object. On any exception the temp file is removed and the target
    is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # what open() would give a new file (mkstemp: 0600)
        with os.fdopen(fd, "wb" if binary else "w") as f:
            if callable(writer):
                writer(f)
            else:
                f.write(writer)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def to_jsonable(obj: Any) -> Any:
    """Plain JSON data from numpy / JAX scalars and arrays, tuples, Paths, dataclasses.

    Non-finite floats (NaN, ±inf) become null so that the file is strict JSON.
    """
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if hasattr(obj, "__dataclass_fields__"):
        return {k: to_jsonable(getattr(obj, k)) for k in obj.__dataclass_fields__}
    if hasattr(obj, "shape") and hasattr(obj, "dtype"):
        return to_jsonable(np.asarray(obj).tolist())
    return obj


def write_json(path: str | Path, data: Any) -> Path:
    """Atomically write strict JSON (see `to_jsonable`)."""
    text = json.dumps(to_jsonable(data), indent=2, allow_nan=False) + "\n"
    return atomic_write(path, text.encode())


def utc_now() -> str:
    """The current UTC time as ISO 8601 to the second (the record's time stamps)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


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


# --------------------------------------------------------------------------- checkpoints

_CKPT = re.compile(r"ckpt_(\d+)\.npz")


def _is_key(leaf) -> bool:
    try:
        import jax

        return jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)
    except (AttributeError, TypeError):
        return False


class CheckpointMismatch(ValueError):
    """A checkpoint does not fit what it is restored into (a leaf's path, shape or dtype, or
    the config it was written for); the message names the file and the first difference."""


def save_pytree(path: str | Path, pytree: Any, meta: Mapping[str, Any] | None = None) -> Path:
    """Save a pytree's leaves with their key paths (and JSON ``meta``) as one npz, atomically.

    Leaves are stored in flattening order (``leaf_0`` …) beside ``__paths__`` (their key
    paths) and ``__keys__`` (which are typed PRNG keys, stored as their key data). `load_pytree`
    restores it into a template of the same structure and checks every leaf.
    """
    import jax

    flat, _ = jax.tree_util.tree_flatten_with_path(pytree)
    arrays = {"__paths__": np.asarray([jax.tree_util.keystr(p) for p, _ in flat], dtype=str),
              "__keys__": np.asarray([_is_key(v) for _, v in flat], dtype=bool),
              "__meta__": np.asarray(json.dumps(to_jsonable(dict(meta or {})), allow_nan=False))}
    for i, (_, leaf) in enumerate(flat):
        arrays[f"leaf_{i}"] = np.asarray(jax.random.key_data(leaf) if _is_key(leaf) else leaf)
    return atomic_write(path, lambda f: np.savez(f, **arrays))


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise
    except Exception as err:  # a zip that is not one, a truncated copy made by hand, …
        raise CheckpointMismatch(f"checkpoint {path} cannot be read: {type(err).__name__}: {err}") from None


def read_pytree_meta(path: str | Path) -> dict[str, Any]:
    """The ``meta`` dict a `save_pytree` file was written with ({} if none)."""
    stored = _read_npz(Path(path))
    return json.loads(str(stored["__meta__"])) if "__meta__" in stored else {}


def load_pytree(path: str | Path, template: Any) -> tuple[Any, dict[str, Any]]:
    """Load a `save_pytree` / `save_checkpoint` file into the structure of ``template`` → (pytree, meta).

    Every leaf must match the template leaf's key path (where the file records paths),
    shape and dtype: `CheckpointMismatch` (a ValueError) names the file and the first leaf
    that does not. Leaves come back as JAX arrays where the template has JAX arrays or
    ``jax.ShapeDtypeStruct``, numpy arrays where it has numpy arrays, Python scalars where
    it has Python scalars.
    """
    import jax
    import jax.numpy as jnp

    path = Path(path)
    stored = _read_npz(path)
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    n = sum(1 for k in stored if k.startswith("leaf_"))
    if n != len(flat):
        raise CheckpointMismatch(f"checkpoint {path} has {n} leaves, the template has {len(flat)}")
    paths = stored.get("__paths__")
    leaves = []
    for i, (kp, ref) in enumerate(flat):
        val = stored[f"leaf_{i}"]
        name = jax.tree_util.keystr(kp) or "<root>"
        if paths is not None and str(paths[i]) != jax.tree_util.keystr(kp):
            raise CheckpointMismatch(f"checkpoint {path}: leaf {i} is {str(paths[i]) or '<root>'}, "
                                     f"the template's is {name}")
        if _is_key(ref):
            ref_data = jax.random.key_data(ref)
            if val.shape != ref_data.shape or val.dtype != ref_data.dtype:
                raise CheckpointMismatch(f"checkpoint {path} leaf {name}: key data {val.shape} {val.dtype} "
                                         f"does not match the template's {ref_data.shape} {ref_data.dtype}")
            leaves.append(jax.random.wrap_key_data(jnp.asarray(val), impl=jax.random.key_impl(ref)))
            continue
        if isinstance(ref, jax.ShapeDtypeStruct):
            shape, dtype = tuple(ref.shape), np.dtype(ref.dtype)
        else:
            ref_arr = np.asarray(ref)
            shape, dtype = ref_arr.shape, ref_arr.dtype
        if val.shape != shape or val.dtype != dtype:
            raise CheckpointMismatch(f"checkpoint {path} leaf {name}: stored {val.shape} {val.dtype} does "
                                     f"not match the template's {shape} {dtype}")
        if isinstance(ref, (jax.Array, jax.ShapeDtypeStruct)):
            leaves.append(jnp.asarray(val))
        elif isinstance(ref, np.ndarray):
            leaves.append(val)
        else:
            leaves.append(val.item())
    meta = json.loads(str(stored["__meta__"])) if "__meta__" in stored else {}
    if "__step__" in stored and "step" not in meta:  # the checkpoints of granjax before the meta
        meta["step"] = int(stored["__step__"])
    return jax.tree_util.tree_unflatten(treedef, leaves), meta


def save_checkpoint(directory: str | Path, pytree: Any, step: int, *, keep: int | None = 3) -> Path:
    """Save a state pytree as ``directory/ckpt_<step>.npz`` (atomic); keep the newest ``keep``.

    The file is a `save_pytree` file with the step in its meta; reload with
    `load_checkpoint` and a template pytree of the same structure (X3).
    """
    if step < 0:
        raise ValueError(f"checkpoint step must be >= 0, got {step}")
    if keep is not None and keep < 1:
        raise ValueError(f"keep must be >= 1 or None, got {keep}")
    directory = Path(directory)
    path = save_pytree(directory / f"ckpt_{step:010d}.npz", pytree, {"step": int(step)})
    if keep is not None:
        for old in _checkpoints(directory)[:-keep]:
            with contextlib.suppress(FileNotFoundError):
                old[1].unlink()
    return path


def _checkpoints(directory: Path) -> list[tuple[int, Path]]:
    if not directory.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in directory.iterdir() if (m := _CKPT.fullmatch(p.name))]
    return sorted(found)


def latest_checkpoint(directory: str | Path) -> Path | None:
    """Path of the checkpoint with the highest step in ``directory`` (None if there is none)."""
    found = _checkpoints(Path(directory))
    return found[-1][1] if found else None


def load_checkpoint(path: str | Path, template: Any) -> tuple[Any, int]:
    """Load a checkpoint into the structure of ``template`` → (pytree, step).

    Every leaf must match the template leaf's path, shape and dtype (`load_pytree`: a clear
    `CheckpointMismatch`, a ValueError, names the first that does not).
    """
    tree, meta = load_pytree(path, template)
    return tree, int(meta.get("step", -1))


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
        """Save a matplotlib figure as ``plots/<name>.png``."""
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi)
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
