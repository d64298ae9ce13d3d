"""The shapes job's pictures: one PNG per dimension, 2D panels titled with R, C, A."""

from __future__ import annotations

import json

import pytest

import granjax.viz
from granjax.jobs import run_config

from .helpers import assert_png, record_calls, write_config

CONFIG = """job: shapes
shapes:
  - {kind: disk, params: {radius: 1.0, n_nodes: 48}}
  - {kind: ellipse, params: {a: 2.0, b: 1.0, n_nodes: 48}, name: "ellipse 2:1"}
  - {kind: sphere, params: {radius: 1.0}}
vtk: false
"""


def test_shapes_job_pictures_carry_the_descriptors(tmp_path, monkeypatch):
    calls = record_calls(monkeypatch, granjax.viz, "plot_templates")
    run = run_config(write_config(tmp_path, CONFIG, "shapes.yaml"), out=tmp_path / "runs", name="s",
                     progress=False)
    for d in (2, 3):
        assert_png(run.path / "plots" / f"shapes_{d}d.png")
    rows = json.loads((run.path / "results.json").read_text())["shapes"]
    (n2, p2, kw2), (n3, p3, kw3) = calls
    assert (p2.name, p3.name) == ("shapes_2d.png", "shapes_3d.png")
    assert kw2["names"] == ["disk", "ellipse 2:1"] and kw3["names"] == ["sphere"]
    # the descriptors results.json gives, in the 2D panels; none for 3D shapes
    assert kw2["descriptors"] == [rows[0]["descriptors"], rows[1]["descriptors"]]
    assert kw2["descriptors"][1]["A"] == pytest.approx(0.5, abs=0.01)
    assert "R roundness, C convexity, A aspect ratio" in kw2["title"]
    assert kw3["descriptors"] is None and kw3["title"] == "1 canonical 3D shape"
