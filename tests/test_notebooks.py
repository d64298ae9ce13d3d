"""The notebooks in notebooks/ run end to end with the public API (capabilities X5)."""

import gc
import os
import runpy
from pathlib import Path

import numpy as np
import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.py"))


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("GRANJAX_NOTEBOOK_OUT", str(tmp_path))
    # The notebooks run late in a worker that has compiled hundreds of programs, each
    # holding ~1,000 memory maps on the CPU; drop them first so a notebook's own compiles
    # stay below the kernel's map limit (a CI worker aborted in a compile here).
    import jax

    jax.clear_caches()
    gc.collect()
    ns = runpy.run_path(str(path), run_name="__main__")
    if path.name == "explore_packing.py":
        # The notebook's packing settles and its measures are physical:
        # φ between a loose random packing of convex grains and the hexagonal
        # maximum π/(2√3); every picture it promises exists.
        assert ns["packing"].reached_rest
        assert 0.6 < ns["m"]["phi"] < np.pi / (2 * np.sqrt(3))
        assert (tmp_path / "notebook_packing.png").exists()
        assert (tmp_path / "notebook_force_chains.png").exists()


def test_there_is_a_notebook():
    assert NOTEBOOKS, "notebooks/ holds no percent-format notebook"
