"""The packing job end to end through `granjax run` (in-process, CI-sized): a packing that does
not settle is loud (status not_at_rest, exit 3, warning, results and summary marked), the
summary's numbers are the results', and the fault-injection matrix: a run cut at named points
(Ctrl-C or an exception), then resumed, equals the uninterrupted run — results.json but for
timings, every array bit for bit, the whole kinetic-energy history. Checkpoints are restored
only into the config they were written for, every leaf checked (docs/reliability.md)."""

from __future__ import annotations

import contextlib
import io
import json
import random
import shutil

import numpy as np
import pytest

from granjax.cli import main
from granjax.jobs.runner import FAULT_ENV, fault_hits, reset_faults

from .helpers import assert_png, assert_same_run, npz, record_calls, write_config

#: How often the job passes each fault point in the uninterrupted run of helpers.CONFIG: a
#: checkpoint every 200 steps and at rest for seed 0 (200 … 1000, 1100: 6), every 200 steps
#: and at max_steps for seed 2 (200 … 1400, 1500: 8).
HITS = {"start": 1, "checkpoint": 14, "simulated": 2, "outputs": 2, "seed_done": 2, "job_done": 1,
        "results": 1}


def cli(*args) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run: exit code, stdout, stderr, run folder, fault-point hits."""
    import granjax.viz

    tmp = tmp_path_factory.mktemp("ref")
    cfg = write_config(tmp)
    reset_faults()
    with pytest.MonkeyPatch.context() as mp:  # what the job passes to the plotting functions
        plots = record_calls(mp, granjax.viz, "plot_packing", "plot_force_chains", "plot_rve_study",
                             "plot_packing_3d")
        code, out, err = cli("run", str(cfg), "--out", str(tmp / "runs"), "--name", "ref", "--quiet")
    hits = fault_hits()
    return {"code": code, "out": out, "err": err, "path": tmp / "runs" / "ref", "cfg": cfg, "hits": hits,
            "plots": plots}


def test_a_packing_that_does_not_settle_is_loud(reference):
    assert reference["code"] == 3, reference["err"]  # not_at_rest
    path = reference["path"]
    rec = json.loads((path / "record.json").read_text())
    res = json.loads((path / "results.json").read_text())
    assert rec["status"] == "not_at_rest" and rec["seeds"] == [0, 2] and "seed" not in rec
    assert res["status"] == "not_at_rest" and res["all_at_rest"] is False
    s0, s2 = res["per_seed"]["0"], res["per_seed"]["2"]
    assert (s0["status"], s0["reached_rest"], s0["steps"]) == ("at_rest", True, 1100)
    assert (s2["status"], s2["reached_rest"], s2["steps"], s2["max_steps"]) == ("not_at_rest", False, 1500, 1500)
    (warning,) = res["warnings"]
    assert warning.startswith("seed(s) 2 did not reach rest within setup.max_steps = 1500")
    assert "warning: not at rest" in reference["err"] and "raise setup.max_steps" in reference["err"]
    # the summary: φ ± spread and Z ± spread are the results' (sample std of the 2 seeds)
    lines = reference["out"].splitlines()
    assert lines[0].startswith("packing: not_at_rest in ") and lines[-1] == str(path)
    phis, zs = [s0["phi"], s2["phi"]], [s0["Z"], s2["Z"]]
    assert lines[1] == (f"  φ = {np.mean(phis):.3f} ± {np.std(phis, ddof=1):.3f}, Z = {np.mean(zs):.2f} ± "
                        f"{np.std(zs, ddof=1):.2f}  (mean ± sample std over 2 seeds)  in the RVE of diameter 6 m")
    assert lines[2].startswith(f"  seed 0: φ {s0['phi']:.3f}, Z {s0['Z']:.2f} ({s0['n_rve']} RVE grains of 12), "
                               "at rest after 1,100 steps, ")
    assert lines[3].startswith(f"  seed 2: φ {s2['phi']:.3f}, Z {s2['Z']:.2f} ({s2['n_rve']} RVE grains of 12), "
                               "NOT AT REST (stopped at setup.max_steps = 1,500) after 1,500 steps, ")
    assert lines[4] == "  WARNING: " + warning
    assert lines[5] == ("  pictures: plots/ (force_chains_seed0.png, force_chains_seed2.png, packing_seed0.png, "
                        "packing_seed2.png, rve_study.png)")
    # the rest criterion from the saved arrays: seed 0's last kinetic energy is below the
    # threshold 1e-4 Σm g R̄, seed 2's history is complete to max_steps
    tpl = npz(path / "templates.npz")
    a0 = npz(path / "packing_seed0.npz")
    m = tpl["mass"][a0["template"]]
    assert a0["ke_history"][-1] < 1e-4 * m.sum() * 9.81 * tpl["radius"][a0["template"]].mean()
    assert npz(path / "packing_seed2.npz")["ke_history"].shape == (1500,)
    assert rec["last_checkpoint"] in ("seed0.npz", "seed2.npz")
    assert (path / "checkpoints" / rec["last_checkpoint"]).is_file()


def test_the_pictures_are_pngs_titled_with_the_measures(reference):
    path = reference["path"]
    res = json.loads((path / "results.json").read_text())
    for name in ("packing_seed0", "packing_seed2", "force_chains_seed0", "force_chains_seed2", "rve_study"):
        assert_png(path / "plots" / f"{name}.png")
    calls = {(name, p.name): kw for name, p, kw in reference["plots"]}
    assert sorted(calls) == [("plot_force_chains", "force_chains_seed0.png"),
                             ("plot_force_chains", "force_chains_seed2.png"),
                             ("plot_packing", "packing_seed0.png"), ("plot_packing", "packing_seed2.png"),
                             ("plot_rve_study", "rve_study.png")]  # 2D: no 3D view
    nan = float("nan")
    for seed in (0, 2):
        row = res["per_seed"][str(seed)]
        for name, fig in (("plot_packing", "packing"), ("plot_force_chains", "force_chains")):
            kw = calls[(name, f"{fig}_seed{seed}.png")]
            # the RVE's φ and Z of results.json (a NaN is null there), and whether at rest
            for arg, key in (("phi", "phi"), ("z", "Z")):
                assert kw[arg] == pytest.approx(nan if row[key] is None else row[key], nan_ok=True)
            assert kw["at_rest"] is row["reached_rest"]
            assert kw["title"].startswith(f"{'force chains, ' if fig == 'force_chains' else ''}seed {seed}: "
                                          "12 grains")
        assert ("stopped at max_steps = 1,500" in kw["title"]) is (seed == 2)
    kw = calls[("plot_packing", "packing_seed0.png")]
    assert kw["labels"] == ["disk", "ellipse"] and kw["rve"][1] == 6.0
    kw = calls[("plot_rve_study", "rve_study.png")]
    assert kw["labels"] == ["seed 0", "seed 2"] and kw["rve_diameter"] == 6.0


def test_the_uninterrupted_run_passes_every_fault_point(reference):
    assert reference["hits"] == HITS


def _cases():
    """Every (point, k) the run passes, a reproducible random half of them, plus the cases that
    matter most: at seed 0's rest checkpoint, after its simulation, between its output files,
    after its row, at seed 2's step-limit checkpoint, after results.json."""
    every = [(name, k) for name, n in HITS.items() for k in range(1, n + 1)]
    must = [("start", 1), ("checkpoint", 6), ("simulated", 1), ("outputs", 1), ("seed_done", 1),
            ("checkpoint", 14), ("outputs", 2), ("results", 1)]
    rest = [c for c in every if c not in must]
    picked = random.Random(33).sample(rest, 4)
    return [(*c, "interrupt" if i % 2 == 0 else "error") for i, c in enumerate(must + picked)]


@pytest.mark.parametrize("point, k, action", _cases(), ids=lambda v: str(v))
def test_a_run_cut_anywhere_resumes_to_the_uninterrupted_result(reference, tmp_path, monkeypatch,
                                                                  point, k, action):
    monkeypatch.setenv(FAULT_ENV, f"{point}@{k}:{action}")
    reset_faults()
    code, _, err = cli("run", str(reference["cfg"]), "--out", str(tmp_path), "--name", "cut", "--quiet")
    cut = tmp_path / "cut"
    rec = json.loads((cut / "record.json").read_text())
    assert (code, rec["status"]) == ((130, "interrupted") if action == "interrupt" else (1, "failed")), err
    ckpts = sorted(p.name for p in (cut / "checkpoints").glob("*.npz")) if (cut / "checkpoints").is_dir() else []
    if ckpts:  # the record names the newest checkpoint, which exists
        assert rec["last_checkpoint"] in ckpts
    else:
        assert rec["last_checkpoint"] is None and point == "start"
    monkeypatch.delenv(FAULT_ENV)
    reset_faults()
    code, out, err = cli("run", "--resume", str(cut), "--quiet")
    assert code == 3, err
    assert_same_run(cut, reference["path"])
    rec = json.loads((cut / "record.json").read_text())
    assert [s["status"] for s in rec["sessions"]] == [rec["sessions"][0]["status"], "not_at_rest"]
    assert rec["wall_s"] == pytest.approx(sum(s["wall_s"] for s in rec["sessions"]))
    if (point, k) == ("simulated", 1):  # cut after seed 0 came to rest: its resume takes no step,
        assert fault_hits()["checkpoint"] == 8  # only seed 2's 8 checkpoints are written again
    if (point, k) == ("checkpoint", 14) or point in ("job_done", "results"):
        assert fault_hits().get("checkpoint", 0) == 0  # every seed was done: nothing simulated


def _cut_after_seed_0(reference, tmp_path, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "checkpoint@3:interrupt")
    reset_faults()
    assert cli("run", str(reference["cfg"]), "--out", str(tmp_path), "--name", "cut", "--quiet")[0] == 130
    monkeypatch.delenv(FAULT_ENV)
    return tmp_path / "cut"


def test_a_resume_refuses_a_set_that_changes_the_physics(reference, tmp_path, monkeypatch):
    cut = _cut_after_seed_0(reference, tmp_path, monkeypatch)
    before = {p: p.read_bytes() for p in cut.rglob("*") if p.is_file()}
    code, _, err = cli("run", "--resume", str(cut), "--set", "setup.k_n=2e8", "--quiet")
    assert code == 2
    assert ("--set setup.k_n=2e8: key 'setup.k_n': a resume continues the stored run, and this changes "
            "setup.k_n from 100000000.0 to 200000000.0") in err
    assert "may change: none" in err and f"granjax run {cut / 'config.yaml'} --set setup.k_n=2e8" in err
    assert {p: p.read_bytes() for p in cut.rglob("*") if p.is_file()} == before


def test_a_checkpoint_is_restored_only_into_its_own_config(reference, tmp_path, monkeypatch):
    cut = _cut_after_seed_0(reference, tmp_path, monkeypatch)
    # config.yaml edited by hand: the checkpoint says which value it was computed with
    cfg = cut / "config.yaml"
    text = cfg.read_text()
    cfg.write_text(text.replace("k_n: 100000000.0", "k_n: 200000000.0"))
    code, _, err = cli("run", "--resume", str(cut), "--quiet")
    assert code == 1
    assert (f"checkpoint {cut / 'checkpoints' / 'seed0.npz'} was written for another config (setup.k_n: "
            "100000000.0 in the checkpoint, 200000000.0 in the config)") in err
    assert json.loads((cut / "record.json").read_text())["status"] == "failed"
    cfg.write_text(text)
    # a leaf of the wrong shape (a grain fewer) is named with the file
    path = cut / "checkpoints" / "seed0.npz"
    stored = npz(path)
    k = int(np.flatnonzero(stored["__paths__"] == ".state.x")[0])
    stored[f"leaf_{k}"] = stored[f"leaf_{k}"][:-1]
    np.savez(path, **stored)
    code, _, err = cli("run", "--resume", str(cut), "--quiet")
    assert code == 1
    assert f"checkpoint {path} leaf .state.x: stored (11, 2) float64 does not match the template's (12, 2)" in err
