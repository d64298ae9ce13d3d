"""The ellipse_validation job (§5.5, fig 5.8) on a CI-sized config: the table of φ and Z per aspect
ratio, its picture, and a resume of the finished run (NaN φ read back from results.json as null)."""

from __future__ import annotations

import json
import math

import pytest

import granjax.viz
from granjax.jobs import run_config

from .helpers import assert_png, record_calls, write_config

#: 6 frictionless ellipses per packing, 2 aspect ratios × 2 seeds, 300 steps: not settled
#: (φ may be NaN: no closed set-Voronoi cell in the RVE); the bookkeeping and the picture
CONFIG = """job: ellipse_validation
aspect_ratios: [1.0, 0.6]
area: 1.0
n_grains: 6
n_nodes: 16
seeds: [0, 1]
setup: {mu: 0.0, per_row: 3, spacing: 2.0, box_width: 6.5, box_height: null, speed: 0.5, k_n: 1.0e8,
        local_damping: 0.3, max_steps: 300, checkpoint_every: 300, chunk: 100}
rve_diameter: 4.0
"""


def _same(a, b):
    return a == b or (a is None and b is None) or (isinstance(a, float) and isinstance(b, float)
                                                   and math.isnan(a) and math.isnan(b))


@pytest.mark.slow
def test_ellipse_validation_tabulates_pictures_and_resumes(tmp_path, monkeypatch):
    calls = record_calls(monkeypatch, granjax.viz, "plot_phi_z_vs_aspect_ratio")
    run = run_config(write_config(tmp_path, CONFIG, "ell.yaml"), out=tmp_path / "runs", name="e",
                     progress=False)
    res = json.loads((run.path / "results.json").read_text())
    assert sorted(res["rows"]) == ["0.600/0", "0.600/1", "1.000/0", "1.000/1"]
    table = res["table"]
    assert [t["A"] for t in table] == [1.0, 0.6] and all(t["n_seeds"] == 2 for t in table)
    for t in table:
        rows = [res["rows"][f"{t['A']:.3f}/{s}"] for s in (0, 1)]
        assert t["Z_mean"] == pytest.approx(sum(r["Z"] for r in rows) / 2)
        assert t["all_at_rest"] is all(r["reached_rest"] for r in rows)
    assert_png(run.path / "plots" / "phi_z_vs_aspect_ratio.png")
    ((_, path, kw),) = calls
    assert path.name == "phi_z_vs_aspect_ratio.png" and kw["n_grains"] == 6
    # a resume of the finished run packs nothing and rebuilds the same table from results.json
    again = run_config(resume=run.path, progress=False)
    table2 = json.loads((again.path / "results.json").read_text())["table"]
    assert all(_same(a[k], b[k]) for a, b in zip(table, table2) for k in a)
    assert_png(again.path / "plots" / "phi_z_vs_aspect_ratio.png")
