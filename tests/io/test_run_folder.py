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


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_files_get_the_mode_the_umask_gives(tmp_path, umask, mode):
    """Like open(): 0o666 & ~umask (a bare temporary file would be 0600 whatever the umask)."""
    import os
    import stat

    old = os.umask(umask)
    try:
        run = create_run(tmp_path, "m", config={"a": 1})
        run.write_results({"phi": 0.8})
        run.save_arrays("x", x=np.zeros(2))
        save_checkpoint(run.checkpoint_dir, {"x": np.zeros(2)}, 0)
    finally:
        os.umask(old)
    for name in ("config.yaml", "record.json", "results.json", "x.npz", "checkpoints/ckpt_0000000000.npz"):
        assert stat.S_IMODE((run.path / name).stat().st_mode) == mode, name


def test_load_pytree_checks_every_leaf_and_names_the_file(tmp_path):
    from granjax.io.results import CheckpointMismatch, load_pytree, read_pytree_meta, save_pytree

    tree = {"a": np.arange(3, dtype=np.int32), "b": {"c": np.zeros((2, 2)), "d": 0.5}}
    path = save_pytree(tmp_path / "t.npz", tree, {"format": 7, "note": "x"})
    assert read_pytree_meta(path) == {"format": 7, "note": "x"}
    back, meta = load_pytree(path, tree)
    assert meta["format"] == 7 and back["b"]["d"] == 0.5
    np.testing.assert_array_equal(back["a"], tree["a"])
    # abstract templates (jax.ShapeDtypeStruct) give JAX arrays
    abstract = jax.tree_util.tree_map(lambda v: jax.ShapeDtypeStruct(np.shape(v), np.asarray(v).dtype), tree)
    back, _ = load_pytree(path, abstract)
    assert isinstance(back["b"]["c"], jax.Array) and back["b"]["c"].shape == (2, 2)
    for bad, fragment in [
        ({"a": np.arange(4, dtype=np.int32), "b": tree["b"]}, r"leaf \['a'\]: stored \(3,\) int32 does not match "
                                                             r"the template's \(4,\) int32"),
        ({"a": np.arange(3, dtype=np.int64), "b": tree["b"]}, r"leaf \['a'\]: stored \(3,\) int32 .* int64"),
        ({"a0": tree["a"], "b": tree["b"]}, r"leaf 0 is \['a'\], the template's is \['a0'\]"),
        ({"a": tree["a"]}, "3 leaves, the template has 1"),
    ]:
        with pytest.raises(CheckpointMismatch, match=fragment) as info:
            load_pytree(path, bad)
        assert str(path) in str(info.value) and isinstance(info.value, ValueError)
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(CheckpointMismatch, match=r"junk.npz cannot be read"):
        load_pytree(tmp_path / "junk.npz", tree)


def test_latest_checkpoint_finds_a_jobs_own_file_names(tmp_path):
    import os

    run = create_run(tmp_path, "r")
    assert run.latest_checkpoint() is None
    run.checkpoint_dir.mkdir()
    for k, name in enumerate(("seed3.npz", "seed0.npz")):
        (run.checkpoint_dir / name).write_bytes(b"x")
        os.utime(run.checkpoint_dir / name, ns=(10**18 + k, 10**18 + k))
    (run.checkpoint_dir / ".seed9.npz.abc.tmp").write_bytes(b"x")  # a write in progress is none
    assert run.latest_checkpoint().name == "seed0.npz"  # the newest
    save_checkpoint(run.checkpoint_dir, {"x": np.zeros(1)}, 4)
    assert run.latest_checkpoint().name == "ckpt_0000000004.npz"  # step-numbered ones first


def test_wall_time_is_the_sum_of_the_sessions(tmp_path):
    """A resumed run's wall_s adds up its sessions; a session whose process was killed (still
    'running') ends at the last file it wrote; the time between sessions is not counted."""
    import os
    import time

    run = create_run(tmp_path, "w")
    start = run.record["sessions"][0]["start_unix"]
    run.save_arrays("a", x=np.zeros(1))
    os.utime(run.path / "a.npz", (start + 5.0, start + 5.0))  # its last write, 5 s in
    os.utime(run.path / "record.json", (start + 1.0, start + 1.0))
    # the process died here (SIGKILL): no end recorded. A day later, a resume:
    again = type(run)(run.path)
    again.begin_session()
    first = again.record["sessions"][0]
    assert first["status"] == "killed" and first["wall_s"] == pytest.approx(5.0)
    assert again.record["status"] == "running" and len(again.record["resumes"]) == 1
    time.sleep(0.05)
    again.set_status("complete")
    s = again.record["sessions"]
    assert [x["status"] for x in s] == ["killed", "complete"] and 0.05 <= s[1]["wall_s"] < 5
    assert again.record["wall_s"] == pytest.approx(5.0 + s[1]["wall_s"])


def test_record_holds_seeds_or_seed(tmp_path):
    many = create_run(tmp_path, "s", seeds=[0, 3]).record
    assert many["seeds"] == [0, 3] and "seed" not in many
    one = create_run(tmp_path, "t", seed=5).record
    assert one["seed"] == 5 and "seeds" not in one
