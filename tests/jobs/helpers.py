"""Shared by the job tests: a CI-sized packing config and the comparison of two run folders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

#: 12 grains (6 disks, 6 ellipses) in a 9 m box, two seeds: seed 0 comes to rest (after 1,100
#: steps in the tests' float64), seed 2 does not before max_steps = 1,500 (a grain keeps
#: rocking: the unbalanced-force ratio stays ≈ 0.1), so both endings of a packing are
#: exercised; a checkpoint every 200 steps. φ of the one or two closed set-Voronoi cells in the RVE.
CONFIG = """job: packing
seeds: [0, 2]
shapes:
  - {kind: disk, params: {radius: 0.8, n_nodes: 16}, count: 6}
  - {kind: ellipse, params: {a: 1.0, b: 0.6, n_nodes: 16}, count: 6}
setup: {per_row: 4, spacing: 2.2, box_width: 9.0, box_height: null, speed: 0.5, k_n: 1.0e8,
        local_damping: 0.3, max_steps: 1500, checkpoint_every: 200, chunk: 100}
measure: {rve_diameter: 6.0}
"""

#: Keys of results.json that are timings (they differ between any two runs).
TIMINGS = ("wall_s", "compile_s_estimate")


def assert_png(path: Path) -> None:
    """``path`` is a PNG picture that decodes, and something is drawn on it (not a blank canvas)."""
    from matplotlib.image import imread

    path = Path(path)
    assert path.is_file(), f"{path} was not written"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    img = imread(path)
    assert img.ndim == 3 and min(img.shape[:2]) >= 100, f"{path}: {img.shape}"
    assert (img[..., :3] < 0.9).any(-1).mean() > 0.005, f"{path} is blank"


def record_calls(monkeypatch, module, *names) -> list[tuple[str, Path, dict]]:
    """Wrap ``module``'s functions ``names`` (each still runs): the list gets (name, path, keyword
    arguments) of every call, so a test sees what a job passed to the plotting functions."""
    calls = []
    for name in names:
        def wrapped(target, *args, _orig=getattr(module, name), _name=name, **kwargs):
            calls.append((_name, Path(target), kwargs))
            return _orig(target, *args, **kwargs)

        monkeypatch.setattr(module, name, wrapped)
    return calls


def write_config(folder: Path, text: str = CONFIG, name: str = "pack.yaml") -> Path:
    path = Path(folder) / name
    path.write_text(text)
    return path


def without_timings(value):
    """results.json data with the timing keys removed, recursively."""
    if isinstance(value, dict):
        return {k: without_timings(v) for k, v in value.items() if k not in TIMINGS}
    if isinstance(value, list):
        return [without_timings(v) for v in value]
    return value


def npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def assert_same_run(got: Path, ref: Path) -> None:
    """Two packing run folders hold the same results: results.json equal but for timings,
    every array file bit-identical (final state, contacts, forces, the whole ke_history),
    the same pictures; the record names a checkpoint that exists."""
    res_got = json.loads((got / "results.json").read_text())
    res_ref = json.loads((ref / "results.json").read_text())
    assert without_timings(res_got) == without_timings(res_ref)
    arrays = sorted(p.name for p in ref.glob("*.npz"))
    assert sorted(p.name for p in got.glob("*.npz")) == arrays
    for name in arrays:
        a, b = npz(got / name), npz(ref / name)
        assert a.keys() == b.keys(), name
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name}:{k}")
    for seed, row in res_got["per_seed"].items():  # a complete history: one energy per step
        assert npz(got / f"packing_seed{seed}.npz")["ke_history"].shape == (row["steps"],)
        assert row["wall_s"] > 0
    assert sorted(p.name for p in (got / "plots").glob("*.png")) == sorted(
        p.name for p in (ref / "plots").glob("*.png"))
    rec = json.loads((got / "record.json").read_text())
    assert rec["status"] == json.loads((ref / "record.json").read_text())["status"]
    assert rec["last_checkpoint"] and (got / "checkpoints" / rec["last_checkpoint"]).is_file()
