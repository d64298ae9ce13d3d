"""Simulation checkpoints: npz files of a pytree's leaves, every leaf checked on load (capabilities X3).

Checkpoints are npz files of a pytree's leaves with their key paths (`save_pytree` /
`load_pytree`, written atomically by `granjax.io.atomic.atomic_write`): loading checks every
leaf's path, shape and dtype against a template and names the first that differs
(`CheckpointMismatch`, a ValueError). `save_checkpoint` / `latest_checkpoint` /
`load_checkpoint` keep numbered ``ckpt_<step>.npz`` files in a folder (a run folder's
``checkpoints/``, `granjax.io.results.RunFolder`). JAX is imported only inside the
functions that need it. `granjax.io.results` re-exports these names.
"""

from __future__ import annotations

import contextlib
import json
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from granjax.io.atomic import atomic_write, to_jsonable

__all__ = [
    "CheckpointMismatch", "latest_checkpoint", "load_checkpoint", "load_pytree", "read_pytree_meta",
    "save_checkpoint", "save_pytree",
]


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
