"""Run folders, atomic writes and checkpoints (capabilities X1, X3)."""

import json
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from granjax.io.results import (atomic_write, create_run, latest_checkpoint, load_checkpoint,
                                load_run, save_checkpoint, write_json)


@struct.dataclass
class ToyState:
    x: jnp.ndarray
    step: jnp.ndarray
    key: jax.Array
    extra: dict


def test_run_folder_contents_round_trip(tmp_path):
    cfg = {"seed": 4, "box": {"width": 64.0}}
    run = create_run(tmp_path, "demo", config=cfg, job="toy", seed=4, argv=["granjax", "run"])
    rec = json.loads((run.path / "record.json").read_text())
    assert rec["status"] == "running" and rec["seed"] == 4 and rec["job"] == "toy"
    assert rec["versions"]["jax"] == jax.__version__ and rec["versions"]["numpy"] == np.__version__
    assert rec["device"]["backend"] == jax.default_backend()
    assert rec["start_time"] and rec["end_time"] is None
    run.add_timing("compile_s", 1.5)
    with run.timer("measure"):
        pass
    run.write_results({"phi": 0.81, "z": np.float64(3.9), "bad": float("nan")})
    run.write_results({"n": np.int64(12)})  # merges
    run.save_arrays("final", x=np.arange(6.0).reshape(3, 2), ok=np.array([True, False, True]))
    import matplotlib.figure
    fig = matplotlib.figure.Figure()
    fig.add_subplot().plot([0, 1], [0, 1])
    run.savefig(fig, "line")
    run.set_status("complete")
    loaded = load_run(run.path)
    assert loaded.status == "complete" and loaded.record["end_time"] and loaded.record["wall_s"] >= 0
    assert loaded.record["compile_s"] == 1.5 and "measure" in loaded.record["timings"]
    assert loaded.config == {"job": "toy", **cfg}
    assert loaded.results == {"phi": 0.81, "z": 3.9, "bad": None, "n": 12}  # NaN → null: strict JSON
    np.testing.assert_array_equal(loaded.arrays["final"]["x"], np.arange(6.0).reshape(3, 2))
    assert loaded.arrays["final"]["ok"].dtype == bool
    assert [p.name for p in loaded.plots] == ["line.png"]
    assert (run.path / "plots" / "line.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a second run of the same name gets its own folder
    assert create_run(tmp_path, "demo").path.name == "demo-2"
    with pytest.raises(ValueError, match="status"):
        run.set_status("done")
    with pytest.raises(ValueError, match="run name"):
        create_run(tmp_path, "../escape")
    with pytest.raises(ValueError, match="not a run folder"):
        load_run(tmp_path)


def test_failed_write_keeps_old_file_and_no_temp(tmp_path):
    target = tmp_path / "results.json"
    write_json(target, {"phi": 0.8})

    def half_then_fail(f):
        f.write(b'{"phi": 0.')
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, half_then_fail)
    assert json.loads(target.read_text()) == {"phi": 0.8}
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_process_killed_mid_write_leaves_no_half_file(tmp_path):
    """A real crash: the writing process dies (os._exit, no cleanup) halfway through an npz."""
    script = textwrap.dedent(f"""
        import os, numpy as np
        from granjax.io.results import create_run, atomic_write
        run = create_run({str(tmp_path)!r}, "crash")
        run.save_arrays("state", x=np.ones(10))
        def die(f):
            f.write(b"PK" + b"\\0" * 1000)  # the start of a zip file, then the process dies
            os._exit(3)
        atomic_write(run.path / "state.npz", die)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert proc.returncode == 3, proc.stderr.decode()
    folder = tmp_path / "crash"
    stray = [p.name for p in folder.iterdir() if p.name.endswith(".tmp")]
    assert len(stray) == 1 and stray[0].startswith(".state.npz.")
    run = load_run(folder)
    assert list(run.arrays) == ["state"]  # the stray temp file is not an array file
    np.testing.assert_array_equal(run.arrays["state"]["x"], np.ones(10))  # old content intact
    assert run.status == "running"  # nobody marked it complete


def test_checkpoint_round_trip_exact(tmp_path, key):
    state = ToyState(x=jnp.linspace(0.0, 1.0, 7, dtype=jnp.float32).reshape(7, 1),
                     step=jnp.asarray(12, jnp.int32), key=jax.random.split(key, 3)[1],
                     extra={"v": np.arange(4, dtype=np.int16), "t": 0.25, "flags": (True, 3)})
    for step in (10, 20, 30):
        save_checkpoint(tmp_path, state, step, keep=2)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["ckpt_0000000020.npz", "ckpt_0000000030.npz"]
    path = latest_checkpoint(tmp_path)
    assert path.name == "ckpt_0000000030.npz"
    template = jax.tree_util.tree_map(lambda a: a, state)
    back, step = load_checkpoint(path, template)
    assert step == 30
    assert back.x.dtype == jnp.float32 and isinstance(back.x, jax.Array)
    np.testing.assert_array_equal(back.x, state.x)
    assert int(back.step) == 12
    np.testing.assert_array_equal(jax.random.key_data(back.key), jax.random.key_data(state.key))
    # the restored key draws the same numbers
    assert float(jax.random.uniform(back.key)) == float(jax.random.uniform(state.key))
    assert isinstance(back.extra["v"], np.ndarray) and back.extra["v"].dtype == np.int16
    assert back.extra["t"] == 0.25 and back.extra["flags"] == (True, 3)
    assert latest_checkpoint(tmp_path / "none") is None


def test_checkpoint_template_mismatch_is_an_error(tmp_path):
    save_checkpoint(tmp_path, {"x": np.zeros(3), "y": np.zeros(2)}, 0)
    path = latest_checkpoint(tmp_path)
    with pytest.raises(ValueError, match=r"\['x'\]: stored \(3,\) float64"):
        load_checkpoint(path, {"x": np.zeros(4), "y": np.zeros(2)})
    with pytest.raises(ValueError, match="2 leaves, the template has 1"):
        load_checkpoint(path, {"x": np.zeros(3)})
    with pytest.raises(ValueError, match="step"):
        save_checkpoint(tmp_path, {"x": 1}, -1)
