"""Run folders, run records, atomic writes and simulation checkpoints (capabilities X1, X3).

A run folder holds one run of one job::

    <out>/<name>/
      config.yaml     resolved config (every default filled in), with ``job:``
      record.json     seed, package versions, device, platform, start / end time,
                      compile and run times, status: running|complete|failed|interrupted
      results.json    scalar results (φ, Z, spreads, …)
      <name>.npz      arrays
      plots/*.png     pictures
      vtk/            ParaView files (optional)
      checkpoints/    ckpt_<step>.npz of the simulation state (for resume)

Every file is written atomically: the bytes go to a temporary file in the same
folder (named ``.<name>.<random>.tmp``), are flushed and fsynced, and the
temporary file is renamed over the target with `os.replace`. A crash mid-write
leaves the previous complete file (or none) plus at most a stray ``.tmp`` file,
never a truncated file under the real name. `load_run` ignores temporary files.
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
    "STATUSES", "Run", "RunFolder", "atomic_write", "create_run", "device_info",
    "latest_checkpoint", "load_checkpoint", "load_run", "package_versions", "save_checkpoint",
    "to_jsonable", "utc_now", "write_json",
]

STATUSES = ("running", "complete", "failed", "interrupted")
_PACKAGES = ("granjax", "jax", "jaxlib", "flax", "optax", "jax-md", "orbax-checkpoint", "numpy",
             "scipy", "shapely", "scikit-image", "matplotlib", "deap", "pyyaml")


# --------------------------------------------------------------------------- atomic writes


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


def save_checkpoint(directory: str | Path, pytree: Any, step: int, *, keep: int | None = 3) -> Path:
    """Save a state pytree as ``directory/ckpt_<step>.npz`` (atomic); keep the newest ``keep``.

    Leaves are stored in flattening order (``leaf_0`` …) with their key paths;
    typed PRNG keys are stored as their key data. Reload with `load_checkpoint`
    and a template pytree of the same structure (X3).
    """
    import jax

    if step < 0:
        raise ValueError(f"checkpoint step must be >= 0, got {step}")
    if keep is not None and keep < 1:
        raise ValueError(f"keep must be >= 1 or None, got {keep}")
    directory = Path(directory)
    flat, _ = jax.tree_util.tree_flatten_with_path(pytree)
    arrays = {"__step__": np.asarray(step, dtype=np.int64),
              "__paths__": np.asarray([jax.tree_util.keystr(p) for p, _ in flat], dtype=str),
              "__keys__": np.asarray([_is_key(v) for _, v in flat], dtype=bool)}
    for i, (_, leaf) in enumerate(flat):
        arrays[f"leaf_{i}"] = np.asarray(jax.random.key_data(leaf) if _is_key(leaf) else leaf)
    path = atomic_write(directory / f"ckpt_{step:010d}.npz", lambda f: np.savez(f, **arrays))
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

    Every leaf must match the template leaf's shape and dtype (a clear
    ValueError names the first that does not). Leaves come back as JAX arrays
    where the template has JAX arrays, numpy arrays where it has numpy arrays,
    Python scalars where it has Python scalars.
    """
    import jax
    import jax.numpy as jnp

    with np.load(Path(path), allow_pickle=False) as data:
        stored = {k: data[k] for k in data.files}
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    n = sum(1 for k in stored if k.startswith("leaf_"))
    if n != len(flat):
        raise ValueError(f"checkpoint {path} has {n} leaves, the template has {len(flat)}")
    leaves = []
    for i, (kp, ref) in enumerate(flat):
        val = stored[f"leaf_{i}"]
        name = jax.tree_util.keystr(kp) or "<root>"
        if _is_key(ref):
            ref_data = jax.random.key_data(ref)
            if val.shape != ref_data.shape or val.dtype != ref_data.dtype:
                raise ValueError(f"checkpoint leaf {name}: key data {val.shape} {val.dtype} does not "
                                 f"match the template's {ref_data.shape} {ref_data.dtype}")
            leaves.append(jax.random.wrap_key_data(jnp.asarray(val), impl=jax.random.key_impl(ref)))
            continue
        ref_arr = np.asarray(ref)
        if val.shape != ref_arr.shape or val.dtype != ref_arr.dtype:
            raise ValueError(f"checkpoint leaf {name}: stored {val.shape} {val.dtype} does not match "
                             f"the template's {ref_arr.shape} {ref_arr.dtype}")
        if isinstance(ref, jax.Array):
            leaves.append(jnp.asarray(val))
        elif isinstance(ref, np.ndarray):
            leaves.append(val)
        else:
            leaves.append(val.item())
    return jax.tree_util.tree_unflatten(treedef, leaves), int(stored["__step__"])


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
        """Mark the run running / complete / failed / interrupted (end time set unless running)."""
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        fields: dict[str, Any] = {"status": status, "error": error}
        if status == "running":
            fields["end_time"] = None
        else:
            fields["end_time"] = utc_now()
            start = self.record.get("start_unix")
            if start is not None:
                fields["wall_s"] = time.time() - start
        self.update_record(**fields)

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
        return latest_checkpoint(self.checkpoint_dir)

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
               seed: int | None = None, argv: list[str] | None = None, exist_ok: bool = False) -> RunFolder:
    """Create a run folder ``out_dir/name`` (``name-2``, ``name-3`` … if taken) and start its record.

    Writes config.yaml (when ``config`` is given) and record.json with status
    ``running``, the seed, package versions, device and start time.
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
    run.update_record(
        name=path.name, job=job, status="running", seed=seed,
        argv=list(sys.argv if argv is None else argv), cwd=os.getcwd(),
        start_time=utc_now(), end_time=None, start_unix=time.time(), wall_s=None, compile_s=None, run_s=None,
        timings={}, versions=package_versions(), device=device_info(), error=None, resumes=[])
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
