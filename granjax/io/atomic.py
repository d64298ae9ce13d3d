"""Atomic writes and strict JSON: the way every file of a run folder is written (capabilities X1).

The bytes go to a temporary file in the same folder (named ``.<name>.<random>.tmp``), are
flushed and fsynced, and the temporary file is renamed over the target with `os.replace`
(`atomic_write`). A crash mid-write leaves the previous complete file (or none) plus at most
a stray ``.tmp`` file, never a truncated file under the real name. Files get the mode the
process's umask gives a new file (``0o666 & ~umask``), as ``open()`` would, not the 0600 of
a bare temporary file. `write_json` writes strict JSON (`to_jsonable`: NaN/inf → null);
`utc_now` is the records' time stamp. `granjax.io.results` re-exports these names.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

__all__ = ["atomic_write", "to_jsonable", "utc_now", "write_json"]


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
