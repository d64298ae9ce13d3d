"""The packing job on 3D grains (CI-sized): the 3D view of the packing (`granjax.viz.plot_packing_3d`)
and the RVE study are written, titled with the measures; no 2D force-chain picture."""

from __future__ import annotations

import json

import pytest

import granjax.viz
from granjax.jobs import run_config

from .helpers import assert_png, record_calls, write_config

#: 8 spheres in a 5 m box, 600 steps: the pictures' plumbing, not the physics (the 3D quick
#: start, docs/quickstart_3d.md, is the settled packing)
CONFIG_3D = """job: packing
seeds: [0]
shapes:
  - {kind: sphere, params: {radius: 1.0, n_nodes: 40}, count: 8, name: sphere}
setup: {spacing: 2.4, per_row: 2, box_width: 5.0, box_height: null, speed: 0.5, local_damping: 0.3,
        k_n: 1.0e8, max_steps: 600, checkpoint_every: 600, chunk: 200}
measure: {rve_diameter: 4.0}
vtk: false
"""


@pytest.mark.slow
def test_a_3d_packing_is_pictured_in_3d(tmp_path, monkeypatch):
    calls = record_calls(monkeypatch, granjax.viz, "plot_packing", "plot_force_chains", "plot_packing_3d",
                         "plot_rve_study")
    run = run_config(write_config(tmp_path, CONFIG_3D), out=tmp_path / "runs", name="p3d", progress=False)
    plots = run.path / "plots"
    assert sorted(p.name for p in plots.glob("*.png")) == ["packing_seed0.png", "rve_study.png"]
    assert_png(plots / "packing_seed0.png")
    assert_png(plots / "rve_study.png")
    assert [(name, p.name) for name, p, _ in calls] == [("plot_packing_3d", "packing_seed0.png"),
                                                        ("plot_rve_study", "rve_study.png")]
    row = json.loads((run.path / "results.json").read_text())["per_seed"]["0"]
    kw = calls[0][2]
    for arg, key in (("phi", "phi"), ("z", "Z")):  # the RVE's measures (a NaN is null in results.json)
        assert kw[arg] == pytest.approx(float("nan") if row[key] is None else row[key], nan_ok=True)
    assert kw["at_rest"] is row["reached_rest"]
    assert kw["labels"] == ["sphere"] and kw["rve"][1] == 4.0 and len(kw["rve"][0]) == 3
    assert kw["box"].shape == (2, 3)
    # the core region's measures in the title when it holds grains (none in so small a box)
    assert (kw["note"] is None) is (row["n_core"] == 0)
