"""The shape_design job end to end through `granjax run` (CI-sized: 12 ellipses, 2 evaluations per
method): every method spends its budget on the same objective, the stored best packings are
the ones measured, the gradient method steps along the implicit gradient, the figures are
drawn, and bad configs are refused before anything runs."""

from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest

from granjax.cli import main

from .helpers import assert_png

CONFIG = """job: shape_design
family: ellipse
n_grains: 12
n_nodes: 32
lower: 0.7
upper: 1.0
theta0: 0.85
learning_rate: 0.05
methods: [gradient, ga, surrogate]
budget: 2
population: 2
scan: 2
jam: {pressure: 1.0e-4, force_tol: 1.0e-7, pressure_tol: 1.0e-7, max_steps: 200000, chunk: 10000}
"""


def cli(*args):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("design")
    cfg = tmp / "design.yaml"
    cfg.write_text(CONFIG)
    code, out, err = cli("run", str(cfg), "--out", str(tmp / "runs"), "--quiet")
    folder = next(p for p in (tmp / "runs").iterdir() if p.is_dir())
    return code, out, err, folder, json.loads((folder / "results.json").read_text())


def test_every_method_spends_its_budget_and_the_best_is_its_best(run):
    code, out, err, folder, res = run
    assert code == 0, err
    assert [s["theta"] for s in res["scan"]] == [0.7, 1.0]
    for name in ("gradient", "ga", "surrogate"):
        r = res["methods"][name]
        assert r["evaluations"] == 2 and len(r["history"]) == 2
        values = [h["value"] for h in r["history"]]
        assert r["value"] == max(values)  # goal: max φ
        assert all(0.7 <= h["theta"][0] <= 1.0 for h in r["history"])
        # every value is a jammed packing's φ: between random loose and hexagonal close packing
        assert all(0.7 < v < math.pi / (2 * math.sqrt(3)) + 0.01 for v in values), values
    best = res["best_method"]
    assert res["best_value"] == max(r["value"] for r in res["methods"].values())
    assert res["best_theta"] == res["methods"][best]["theta"]
    assert "best:" in out


def test_the_stored_best_packings_are_the_measured_ones(run):
    _, _, _, folder, res = run
    for name, r in res["methods"].items():
        z = np.load(folder / f"best_{name}.npz")
        assert float(z["theta"][0]) == pytest.approx(r["theta"], abs=1e-12)
        # φ = N × grain area / L²: the 256-gon of the ellipse has area π a b (1 − O((2π/256)²/6))
        phi = 12 * math.pi * 0.5 ** 2 / float(z["cell"]) ** 2
        assert r["measures"]["phi"] == pytest.approx(phi, rel=2e-4)
        assert z["x"].shape == (12, 2) and np.all((z["x"] >= 0) & (z["x"] <= float(z["cell"])))


def test_the_gradient_method_steps_along_the_implicit_gradient(run):
    """Adam's first step is −lr · sign(∂loss/∂θ) (loss = −φ for goal max), the gradient the
    one recorded with the evaluation (its value against finite differences:
    tests/design/test_jam.py)."""
    _, _, _, _, res = run
    h = res["methods"]["gradient"]["history"]
    assert h[0]["theta"][0] == 0.85
    g = h[0]["gradient"][0]
    assert np.isfinite(g) and g != 0.0
    # (Adam's ε = 1e-8 makes the step lr · |g| / (|g| + ε): lr to 1e-6 for |g| > 0.01)
    assert h[1]["theta"][0] - 0.85 == pytest.approx(-0.05 * np.sign(g), abs=1e-6)
    assert "gradient" not in res["methods"]["ga"]["history"][0]


def test_the_figures_are_drawn(run):
    _, _, _, folder, _ = run
    for name in ("design_convergence", "design_landscape", "best_packing"):
        assert_png(folder / "plots" / f"{name}.png")


@pytest.mark.parametrize("extra, fragment", [
    ("lower: 1.0\nupper: 0.5\n", "lower"),
    ("measure: Z\n", "gradient method needs a differentiable measure"),
    ("goal: target\n", "target"),
    ("upper: 1.2\n", "at most 1"),
    ("n_grains: 8\n", "use n_grains >= 1"),
])
def test_bad_configs_exit_2_before_anything_runs(tmp_path, extra, fragment):
    text = "\n".join(line for line in CONFIG.splitlines()
                     if not any(line.startswith(k.split(":")[0] + ":") for k in extra.splitlines()))
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text + "\n" + extra)
    code, _, err = cli("run", str(cfg), "--out", str(tmp_path / "runs"), "--quiet")
    assert code == 2 and fragment in err, err
    assert not (tmp_path / "runs").exists()
