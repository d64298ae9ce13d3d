"""`granjax` command line and job runner (capabilities X1–X3): default config, --set, errors,
run records, Ctrl-C / SIGTERM marking, and resume == uninterrupted."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from granjax.cli import main
from granjax.io import load_run, read_yaml
from granjax.io.vtk import read_vtp
from granjax.jobs import QUICKSTART_ENV, default_config_path

REPO = Path(__file__).resolve().parents[1]
# disk() builds float32 arrays under the default precision; a relative error of
# 1e-6 covers float32 rounding (eps 1.2e-7) of r² and π r².
F32 = 1e-6

TINY = """job: shapes
descriptors: false
shapes:
  - {kind: disk, params: {radius: 0.5, n_nodes: 16}, name: small}
"""

# A deterministic toy job with a checkpoint each step: a PRNG random walk whose
# whole state (position, key, step) is checkpointed; `stop_at` raises
# KeyboardInterrupt as a Ctrl-C arriving during step `stop_at` would.
TOY = '''
from dataclasses import dataclass
import time
import jax, jax.numpy as jnp
from granjax.io import param
from granjax.jobs import register_job

@dataclass(frozen=True)
class WalkConfig:
    seed: int = param(0, ge=0)
    steps: int = param(8, ge=1)
    stop_at: int | None = param(None, ge=0)
    sleep: float = param(0.0, ge=0)

@register_job("toy_walk", schema=WalkConfig, resume_keys=("stop_at", "sleep"))
def walk(cfg, run, progress):
    """Random walk with a checkpoint every step."""
    state = {"x": jnp.zeros(3), "key": jax.random.key(cfg.seed), "step": 0}
    loaded = run.load_checkpoint(state)
    if loaded is not None:
        state, _ = loaded
    while state["step"] < cfg.steps:
        if cfg.stop_at is not None and state["step"] == cfg.stop_at:
            raise KeyboardInterrupt
        key, sub = jax.random.split(state["key"])
        state = {"x": state["x"] + jax.random.normal(sub, (3,)), "key": key, "step": state["step"] + 1}
        run.save_checkpoint(state, state["step"])
        progress(state["step"], cfg.steps)
        time.sleep(cfg.sleep)
    run.save_arrays("final", x=state["x"])
    return {"x_norm": float(jnp.linalg.norm(state["x"])), "steps": state["step"]}
'''


@pytest.fixture
def toy_module(tmp_path, monkeypatch):
    monkeypatch.delitem(sys.modules, "granjax_toy_walk", raising=False)  # registers again
    mod = tmp_path / "mods"
    mod.mkdir()
    (mod / "granjax_toy_walk.py").write_text(TOY)
    monkeypatch.syspath_prepend(str(mod))
    import importlib
    importlib.import_module("granjax_toy_walk")
    return mod


def only_run(out: Path) -> Path:
    runs = [p for p in out.iterdir() if p.is_dir()]
    assert len(runs) == 1, runs
    return runs[0]


def test_run_without_arguments_uses_quickstart_env(tmp_path, monkeypatch, capsys):
    cfg = tmp_path / "quick.yaml"
    cfg.write_text(TINY)
    monkeypatch.setenv(QUICKSTART_ENV, str(cfg))
    out = tmp_path / "runs"
    assert main(["run", "--out", str(out), "--quiet"]) == 0
    path = only_run(out)
    lines = capsys.readouterr().out.strip().splitlines()
    # the summary, then the run folder as the last line
    assert lines[-1] == str(path)
    assert lines[0].startswith("shapes: complete in ")
    assert "  pictures: plots/ (shapes_2d.png)" in lines and "  results.json: shapes, n_shapes" in lines
    run = load_run(path)
    assert run.status == "complete" and run.record["config_file"] == str(cfg)
    assert run.config["job"] == "shapes" and run.config["shapes"][0]["params"]["radius"] == 0.5
    (shape,) = run.results["shapes"]
    assert shape["area"] == pytest.approx(np.pi * 0.25, rel=F32)  # π r²
    assert shape["mass"] == pytest.approx(2650 * np.pi * 0.25, rel=F32)  # ρ π r²
    assert shape["inertia"] == pytest.approx(2650 * np.pi * 0.25 * 0.25 / 2, rel=F32)  # m r² / 2
    assert shape["n_nodes"] == 16
    assert [p.name for p in run.plots] == ["shapes_2d.png"]
    assert run.arrays["templates_2d"]["nodes"].shape == (1, 16, 2)
    vtk = read_vtp(path / "vtk" / "shapes_2d.vtp")
    assert len(vtk["polys"]) == 1 and vtk["points"].shape == (16, 3)
    assert run.record["versions"]["numpy"] == np.__version__
    assert run.record["wall_s"] > 0 and "job_s" in run.record["timings"]


def _cache_entries(folder):
    return sorted(f.name for f in folder.iterdir() if f.is_file() and not f.name.endswith(".lock"))


def test_compile_cache_is_filled_by_one_run_and_used_by_the_next(tmp_path):
    """`granjax run` keeps its compiled programs on disk (granjax.compile_cache): a second process
    running the same config compiles nothing (JAX logs a cache hit for every program and
    no miss; the folder's entries are unchanged) and writes the same results."""
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(TINY)
    cache = tmp_path / "cc"
    env = {**os.environ, "GRANJAX_COMPILE_CACHE": str(cache), "GRANJAX_COMPILE_CACHE_MIN_S": "0",
           "JAX_LOG_COMPILES": "1", "JAX_EXPLAIN_CACHE_MISSES": "1"}  # JAX logs hits, misses
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    entries, results, hits, misses = [], [], [], []
    for name in ("first", "second"):
        proc = subprocess.run([sys.executable, "-m", "granjax.cli", "run", str(cfg), "--out",
                               str(tmp_path / "runs"), "--name", name, "--quiet"], env=env,
                              check=True, capture_output=True, text=True)
        hits.append(proc.stderr.count("Persistent compilation cache hit"))
        misses.append(proc.stderr.count("PERSISTENT COMPILATION CACHE MISS"))
        entries.append(_cache_entries(cache))
        run = load_run(tmp_path / "runs" / name)
        assert run.record["device"]["compile_cache"] == str(cache)
        results.append(run.results["shapes"])
    assert misses[0] > 0 and hits[0] == 0  # a fresh folder: every program compiled and stored
    assert hits[1] == misses[0] and misses[1] == 0  # every one loaded, none compiled
    assert len(entries[0]) > 0 and entries[1] == entries[0]
    assert results[1] == results[0]
    subprocess.run([sys.executable, "-m", "granjax.cli", "run", str(cfg), "--out",
                    str(tmp_path / "runs"), "--name", "off", "--quiet"], check=True,
                   env={**env, "GRANJAX_COMPILE_CACHE": "0"}, capture_output=True)
    assert load_run(tmp_path / "runs" / "off").record["device"]["compile_cache"] is None


def test_compile_cache_settings(tmp_path, monkeypatch, capsys):
    from granjax import compile_cache

    monkeypatch.delenv(compile_cache.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.default_path() == str(tmp_path / "xdg" / "granjax" / "jax")
    for off in ("0", "off", "", " False "):
        monkeypatch.setenv(compile_cache.ENV, off)
        assert compile_cache.default_path() is None
    monkeypatch.setenv(compile_cache.ENV, "~/somewhere")
    assert compile_cache.default_path() == os.path.join(os.path.expanduser("~"), "somewhere")
    # a folder configured before (here: the test session's) is kept as it is
    import jax
    assert compile_cache.enable_compile_cache(tmp_path / "other") == jax.config.jax_compilation_cache_dir
    # a malformed threshold is a config error naming the variable (exit 2, nothing run)
    monkeypatch.setenv(compile_cache.MIN_ENV, "soon")
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(TINY)
    assert main(["run", str(cfg), "--out", str(tmp_path / "runs"), "--quiet"]) == 2
    assert "GRANJAX_COMPILE_CACHE_MIN_S" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_run_without_arguments_finds_configs_under_cwd(tmp_path, monkeypatch):
    monkeypatch.delenv(QUICKSTART_ENV, raising=False)
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "quickstart.yaml").write_text(TINY)
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--quiet", "--name", "q"]) == 0
    assert load_run(tmp_path / "runs" / "q").status == "complete"


def test_default_is_the_repository_quickstart(tmp_path, monkeypatch):
    monkeypatch.delenv(QUICKSTART_ENV, raising=False)
    monkeypatch.chdir(tmp_path)  # no configs/ here: falls back to the checkout's file
    path = default_config_path()
    assert path == REPO / "configs" / "quickstart.yaml"
    from granjax.jobs import resolve_config
    job, spec, cfg = resolve_config(path)  # validates (and checks) without running
    assert job == spec.name
    monkeypatch.setenv(QUICKSTART_ENV, str(tmp_path / "nope.yaml"))
    with pytest.raises(ValueError, match="does not exist"):
        default_config_path()


def test_set_overrides_reach_the_job(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(TINY)
    out = tmp_path / "runs"
    assert main(["run", str(cfg), "--out", str(out), "--quiet", "--set", "shapes.0.params.radius=2",
                 "--set", "density=1000", "--set", "vtk=false"]) == 0
    run = load_run(only_run(out))
    assert run.results["shapes"][0]["mass"] == pytest.approx(1000 * np.pi * 4, rel=F32)
    assert run.config["density"] == 1000.0 and run.config["shapes"][0]["params"]["radius"] == 2
    assert not (run.path / "vtk").exists()
    assert run.record["overrides"] == ["shapes.0.params.radius=2", "density=1000", "vtk=false"]


@pytest.mark.parametrize("args, fragments", [
    (["--set", "density=-1"], ["--set density=-1", "key 'density'", "out of range", "(0, inf) kg/m^d"]),
    (["--set", "shapes.0.kind=hexagon"], ["key 'shapes[0].kind'", "not one of the choices"]),
    (["--set", "shapes.0.params.radius=oops"], ["key 'shapes[0].params.radius'", "must be a number"]),
    # errors the job's own check finds (building the shape) name the override too, not the file
    (["--set", "shapes.0.params.radius=-1"], ["--set shapes.0.params.radius=-1: key 'shapes[0].params'",
                                             "disk rejected its params", "radius must be > 0"]),
    (["--set", "shapes.0.params.colour=1"], ["--set shapes.0.params.colour=1: key 'shapes[0].params'",
                                             "do not fit disk", "colour"]),
    (["--set", "job=nojob"], ["--set job=nojob", "unknown job 'nojob'", "shapes", "rca_sweep"]),
    # a config never imports a module by itself: plug-ins are opted in
    (["--set", "job=no_such_module:job"], ["--set job=no_such_module:job", "cannot load job 'no_such_module:job'",
                                           "not an opted-in plug-in", "--plugin no_such_module",
                                           "GRANJAX_PLUGINS=no_such_module"]),
    (["--plugin", "no_such_module", "--set", "job=no_such_module:job"],
     ["cannot import plug-in module 'no_such_module'", "No module named 'no_such_module'"]),
    (["--set", "vtk=maybe"], ["--set vtk=maybe: key 'vtk'", "must be true or false"]),
    (["--set", "job=granjax.jobs.packing:check"], ["neither a JobSpec nor a function decorated"]),
    (["--set", "shaeps=1"], ["unknown key", "did you mean 'shapes'"]),
])
def test_config_errors_exit_2_and_write_nothing(tmp_path, capsys, args, fragments):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(TINY)
    out = tmp_path / "runs"
    code = main(["run", str(cfg), "--out", str(out), "--quiet", *args])
    err = capsys.readouterr().err
    assert code == 2
    for frag in fragments:
        assert frag in err, err
    assert not out.exists()
    if "--set" in args:  # blamed on the override, never on the file it overrides
        assert f"{cfg}:" not in err, err


def test_list_and_defaults(capsys, tmp_path):
    from granjax.jobs import BUILTIN_JOBS, register_job

    assert main(["list"]) == 0
    listed = capsys.readouterr().out.splitlines()
    for name, b in BUILTIN_JOBS.items():
        assert any(line.split()[0] == name and line.endswith(b.doc) for line in listed), name
    with pytest.raises(ValueError, match="built-in"):
        register_job("packing", schema=dict)
    assert main(["defaults", "shapes"]) == 0
    text = capsys.readouterr().out
    p = tmp_path / "d.yaml"
    p.write_text(text)
    data = read_yaml(p)
    assert data["job"] == "shapes" and data["shapes"][0]["kind"] == "disk"
    assert "density: float = 2650.0" in text


def test_interrupt_marks_record_and_resume_equals_uninterrupted(tmp_path, toy_module, capsys):
    cfg = tmp_path / "walk.yaml"
    cfg.write_text("job: toy_walk\nseed: 11\nsteps: 8\n")
    out = tmp_path / "runs"
    assert main(["run", str(cfg), "--out", str(out), "--name", "full", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["run", str(cfg), "--out", str(out), "--name", "cut", "--quiet", "--set", "stop_at=5"]) == 130
    assert (f"its last checkpoint (ckpt_0000000005.npz) is kept: continue with granjax run --resume {out / 'cut'}"
            in capsys.readouterr().err)
    cut = load_run(out / "cut")
    assert cut.status == "interrupted" and cut.record["error"] == "KeyboardInterrupt"
    assert cut.record["last_checkpoint"] == "ckpt_0000000005.npz"
    assert sorted(p.name for p in (out / "cut" / "checkpoints").iterdir())[-1] == "ckpt_0000000005.npz"
    assert "final" not in cut.arrays and cut.results == {}
    assert main(["run", "--resume", str(out / "cut"), "--set", "stop_at=null", "--quiet"]) == 0
    done, full = load_run(out / "cut"), load_run(out / "full")
    assert done.status == "complete" and len(done.record["resumes"]) == 1
    assert done.results == full.results and done.results["steps"] == 8
    np.testing.assert_array_equal(done.arrays["final"]["x"], full.arrays["final"]["x"])  # bit-identical
    assert done.config["stop_at"] is None and done.record["resume_overrides"] == ["stop_at=null"]
    # two sessions; the run's wall time is their sum (not the time since the first start)
    sessions = done.record["sessions"]
    assert [x["status"] for x in sessions] == ["interrupted", "complete"]
    assert done.record["wall_s"] == pytest.approx(sum(x["wall_s"] for x in sessions), rel=1e-12)
    assert done.record["last_checkpoint"] == "ckpt_0000000008.npz"
    assert (out / "cut" / "checkpoints" / done.record["last_checkpoint"]).is_file()


def test_sigterm_kill_then_resume(tmp_path, toy_module):
    """A real signal to a running `granjax run` process, then resume in-process."""
    cfg = tmp_path / "walk.yaml"
    cfg.write_text("job: granjax_toy_walk:walk\nseed: 3\nsteps: 40\nsleep: 0.05\n")
    out = tmp_path / "runs"
    # the child runs in float64 like this test session, so its checkpoint fits our template
    env = {**os.environ, "JAX_ENABLE_X64": "1", "GRANJAX_PLUGINS": "granjax_toy_walk",
           "PYTHONPATH": os.pathsep.join([str(toy_module), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "granjax.cli", "run", str(cfg), "--out", str(out),
                             "--name", "killed", "--quiet"], env=env, stderr=subprocess.PIPE)
    ckpts = out / "killed" / "checkpoints"
    deadline = time.time() + 60
    while time.time() < deadline and not (ckpts.is_dir() and any(ckpts.glob("ckpt_*.npz"))):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 130, proc.stderr.read().decode()
    rec = json.loads((out / "killed" / "record.json").read_text())
    assert rec["status"] == "interrupted" and rec["error"] == "SIGTERM"
    # the record names the newest checkpoint, and it exists
    newest = sorted(p.name for p in ckpts.glob("ckpt_*.npz"))[-1]
    assert rec["last_checkpoint"] == newest and (ckpts / newest).is_file()
    cfg_full = tmp_path / "walk_full.yaml"
    cfg_full.write_text("job: granjax_toy_walk:walk\nseed: 3\nsteps: 40\n")
    assert main(["run", str(cfg_full), "--out", str(out), "--name", "ref", "--quiet"]) == 0
    assert main(["run", "--resume", str(out / "killed"), "--set", "sleep=0", "--quiet"]) == 0
    np.testing.assert_array_equal(load_run(out / "killed").arrays["final"]["x"],
                                  load_run(out / "ref").arrays["final"]["x"])


def test_failed_job_records_traceback(tmp_path, toy_module, capsys):

    def boom(*a, **k):
        raise RuntimeError("engine exploded")

    from granjax.jobs import get_job, register_job
    register_job("toy_boom", schema=get_job("toy_walk").schema)(boom)
    cfg = tmp_path / "walk.yaml"
    cfg.write_text("job: toy_boom\n")
    out = tmp_path / "runs"
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 1
    run = load_run(only_run(out))
    assert run.status == "failed" and "RuntimeError: engine exploded" in run.record["error"]
    assert "engine exploded" in capsys.readouterr().err


def test_progress_line_format():
    import io
    from granjax.jobs import Progress

    buf = io.StringIO()  # not a terminal: one full line per update
    prog = Progress("pack", stream=buf, log_interval=0.0)
    prog.t0 -= 10.0  # pretend 10 s have passed
    prog(25, 100, "settling")
    prog(100, 100)
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("[pack]   25.0% 25/100  eta 30 s")  # 10 s for 25 %: 30 s to go
    assert lines[0].endswith("settling") and lines[1].startswith("[pack]  100.0% 100/100")
    quiet = io.StringIO()
    Progress("pack", stream=quiet, enabled=False)(1, 2)
    assert quiet.getvalue() == ""


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_resume_refuses_a_set_that_changes_the_run(tmp_path, toy_module, capsys):
    """`--resume RUN --set ...` may change only the job's resume_keys: a changed seed (or steps)
    would make the checkpoints and results disagree with config.yaml; refused, nothing written."""
    cfg = tmp_path / "walk.yaml"
    cfg.write_text("job: toy_walk\nseed: 11\nsteps: 8\n")
    out = tmp_path / "runs"
    assert main(["run", str(cfg), "--out", str(out), "--name", "cut", "--quiet", "--set", "stop_at=3"]) == 130
    before = _snapshot(out / "cut")
    capsys.readouterr()
    for bad, key in (("seed=12", "seed"), ("steps=9", "steps")):
        assert main(["run", "--resume", str(out / "cut"), "--set", bad, "--set", "stop_at=null", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert f"--set {bad}: key '{key}': a resume continues the stored run" in err, err
        assert "resume of job 'toy_walk' may change: stop_at, sleep" in err
        assert f"granjax run {out / 'cut' / 'config.yaml'} --set {bad} --set stop_at=null" in err
        assert _snapshot(out / "cut") == before  # config, record, checkpoints untouched
    # an override that sets the stored value changes nothing, so it is no change
    assert main(["run", "--resume", str(out / "cut"), "--set", "seed=11", "--set", "stop_at=null",
                 "--quiet"]) == 0
    assert load_run(out / "cut").results["steps"] == 8


def test_resume_of_a_finished_run_recomputes_nothing(tmp_path, toy_module, capsys):
    cfg = tmp_path / "walk.yaml"
    cfg.write_text("job: toy_walk\nseed: 2\nsteps: 4\n")
    out = tmp_path / "runs"
    assert main(["run", str(cfg), "--out", str(out), "--name", "done", "--quiet"]) == 0
    before = _snapshot(out / "done")
    capsys.readouterr()
    assert main(["run", "--resume", str(out / "done"), "--quiet"]) == 0
    io = capsys.readouterr()
    assert f"{out / 'done'} is already complete" in io.err and "nothing was recomputed" in io.err
    assert io.out.strip().splitlines()[-1] == str(out / "done")  # its summary again
    assert _snapshot(out / "done") == before  # not one byte changed (record.json included)
    # even with an override: a finished run is not re-entered
    assert main(["run", "--resume", str(out / "done"), "--set", "steps=9", "--quiet"]) == 0
    assert _snapshot(out / "done") == before
    # the library form returns it as it is
    from granjax.jobs import run_config
    assert run_config(resume=out / "done", progress=False).path == out / "done"
    assert _snapshot(out / "done") == before


def test_interrupt_before_any_checkpoint_says_so(tmp_path, toy_module, capsys):
    cfg = tmp_path / "walk.yaml"
    cfg.write_text("job: toy_walk\nseed: 2\nsteps: 4\nstop_at: 0\n")
    out = tmp_path / "runs"
    assert main(["run", str(cfg), "--out", str(out), "--name", "early", "--quiet"]) == 130
    err = capsys.readouterr().err
    assert "no checkpoint had been written yet" in err and "is kept" not in err
    assert load_run(out / "early").record["last_checkpoint"] is None


def test_run_help_examples_are_valid(capsys):
    """Every `--set KEY=VALUE` shown by `granjax run --help` is a valid override of the quickstart."""
    import re
    from granjax.jobs import resolve_config

    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = capsys.readouterr().out
    sets = [s for s in re.findall(r"--set (\S+=\S+)", text) if not s.startswith("KEY=")]
    assert "setup.max_steps=20000" in sets and "seeds=[0,1]" in sets
    job, _, cfg = resolve_config(REPO / "configs" / "quickstart.yaml", sets)
    assert job == "packing" and cfg.setup.max_steps == 20000 and cfg.seeds == (0, 1)
    assert "3 not at rest" in text and "130 interrupted" in text


def test_list_shows_every_job_with_its_configs(capsys, monkeypatch):
    from granjax.jobs import BUILTIN_JOBS

    monkeypatch.chdir(REPO)
    assert main(["list"]) == 0
    text = capsys.readouterr().out
    listed, configs, current = {}, {}, None
    for line in text.splitlines():
        if line.strip().startswith("configs:"):
            configs[current] = line.split("configs:", 1)[1].strip().split(", ")
        else:
            current, doc = line.split("  ", 1)
            listed[current.strip()] = doc.strip()
    assert {k: listed[k] for k in BUILTIN_JOBS} == {name: b.doc for name, b in BUILTIN_JOBS.items()}
    from granjax.jobs.registry import _REGISTRY
    assert set(listed) == set(BUILTIN_JOBS) | set(_REGISTRY)  # and the jobs registered in this process
    # every config of configs/ is listed under the job it names
    expected = {}
    for path in sorted((REPO / "configs").glob("*.yaml")):
        expected.setdefault(read_yaml(path)["job"], []).append(path.name)
    assert configs == expected and len(configs) == len(BUILTIN_JOBS)


_PROBE = """
import json, sys
from granjax.cli import main
code = main(sys.argv[1:])
print(json.dumps({"code": code, "jax": "jax" in sys.modules}))
"""


@pytest.mark.parametrize("text, fragments", [
    (b"job: packing\nseeds: [0\n", ["not valid YAML"]),
    (b"job: pakcing\n", ["unknown job 'pakcing'", "packing"]),
    (b"job: packing\nseeds: [0]\nseeds: [1]\n", ["duplicate key at line 3"]),
    (b"job: packing\n# caf\xe9\n", ["not UTF-8 text: byte 0xe9 at line 2"]),
    (b"job: mymod_not_imported:job\n", ["not an opted-in plug-in"]),
])
def test_config_errors_are_answered_before_jax_is_imported(tmp_path, text, fragments):
    cfg = tmp_path / "bad.yaml"
    cfg.write_bytes(text)
    proc = subprocess.run([sys.executable, "-c", _PROBE, "run", str(cfg), "--out", str(tmp_path / "runs")],
                          capture_output=True, text=True, timeout=120)
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res == {"code": 2, "jax": False}, proc.stderr
    for frag in fragments:
        assert frag in proc.stderr, proc.stderr
    assert str(cfg) in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "runs").exists()


def test_a_config_does_not_import_a_module_unless_opted_in(tmp_path, monkeypatch, capsys):
    mod = tmp_path / "mods"
    mod.mkdir()
    (mod / "granjax_side_effect.py").write_text(
        "open(__file__ + '.imported', 'w').close()\n" + TOY.replace("toy_walk", "toy_side"))
    monkeypatch.syspath_prepend(str(mod))
    cfg = tmp_path / "c.yaml"
    cfg.write_text("job: granjax_side_effect:walk\nsteps: 2\n")
    out = tmp_path / "runs"
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 2
    assert "not an opted-in plug-in" in capsys.readouterr().err
    assert not (mod / "granjax_side_effect.py.imported").exists()  # never imported
    assert "granjax_side_effect" not in sys.modules
    # opted in: imported, and its registered job is known by name too
    assert main(["run", str(cfg), "--out", str(out), "--quiet", "--plugin", "granjax_side_effect"]) == 0
    assert (mod / "granjax_side_effect.py.imported").exists()
    cfg.write_text("job: toy_side\nsteps: 2\n")
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0


def test_progress_on_a_terminal_is_a_tqdm_bar_with_the_given_eta():
    import io

    from granjax.jobs import Progress

    class Tty(io.StringIO):
        def isatty(self):
            return True

    buf = Tty()
    prog = Progress("pack", stream=buf, min_interval=0.0)
    prog.stage("building 2 shapes")
    prog(300, 1200, "seed 0: KE 3 J", eta=95.0)
    prog(1200, 1200, "done")
    text = buf.getvalue()
    assert text.startswith("[pack] building 2 shapes  (")
    frames = [f for f in text.replace("\n", "\r").split("\r") if f.startswith("[pack]") and "|" in f]
    mid = [f for f in frames if "300/1200" in f]
    assert mid and "25.0%|" in mid[0] and "eta 1 min 35 s  seed 0: KE 3 J" in mid[0], frames
    assert "100.0%|" in frames[-1] and "1200/1200" in frames[-1] and "eta" not in frames[-1]


def test_rest_eta_extrapolates_the_energy_decay_to_the_threshold():
    from granjax.jobs.packing import RestEta

    eta = RestEta()
    # free fall: the energy rises, no estimate; then it decays as KE = 1e6 e^(-s/500)
    assert eta.update(100, 1e5, 1.0, 40_000, now=0.0) == (None, None)
    assert eta.update(200, 4e5, 1.0, 40_000, now=1.0) == (None, None)
    for k, s in enumerate(range(300, 1300, 100)):
        at_rest, seconds = eta.update(s, 1e6 * np.exp(-(s - 300) / 500), 1.0, 40_000, now=2.0 + k)
    # at step 1200: KE = 1e6 e^(-1.8); rest (KE = 1) at s = 300 + 500 ln 1e6 = 7208
    assert at_rest == pytest.approx(300 + 500 * np.log(1e6), abs=2)
    assert seconds == pytest.approx((at_rest - 1200) / 100, rel=1e-6)  # 1 s per 100 steps
    # never past the step limit, and 0 steps left once below the threshold
    capped = RestEta()
    for k, s in enumerate(range(100, 1100, 100)):
        got = capped.update(s, 1e6 * np.exp(-s / 500), 1.0, 2_000, now=float(k))
    assert got[0] == 2_000
    low = RestEta()
    for k, s in enumerate((100, 200, 300)):
        got = low.update(s, 0.5, 1.0, 2_000, now=float(k))
    assert got[0] == 300
