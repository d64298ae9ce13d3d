"""A batch split over two processes of JAX's distributed runtime (localhost, gloo CPU
collectives) equals the single-process batch (`granjax.dem.distributed`)."""

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np

from granjax.dem.batch import run_batch
from granjax.dem.distributed import split

from .test_batch import SKIN, _members

STEPS = 300
WORKER = textwrap.dedent("""
    import os, sys
    import numpy as np, jax
    jax.config.update("jax_enable_x64", True)
    from granjax.dem import distributed
    pid, port, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    distributed.initialize(f"127.0.0.1:{port}", 2, pid)
    sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[4])))
    from test_batch import _members, SKIN
    states, tpls, prms = _members(2, 5)
    got, info = distributed.run_batch_distributed(states, tpls, prms, n_steps=%d, rest=None,
                                                  chunk=150, skin=SKIN)
    assert jax.process_count() == 2 and len(got) == 5
    np.savez(out + f"/p{pid}.npz", *[np.asarray(s.x) for s in got],
             steps=np.array([m.steps for m in info.members]))
""" % STEPS)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_split_gives_contiguous_blocks():
    blocks = split(5, 2)
    assert [list(b) for b in blocks] == [[0, 1, 2], [3, 4]]
    assert sum(len(b) for b in split(17, 4)) == 17


def test_two_processes_equal_one(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    port = str(_free_port())
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen([sys.executable, str(script), str(p), port, str(tmp_path),
                               os.path.abspath(__file__.replace("test_distributed", "test_batch"))],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for p in (0, 1)]
    for pr in procs:
        out, err = pr.communicate(timeout=900)
        assert pr.returncode == 0, err[-3000:]
    states, tpls, prms = _members(2, 5)
    # the single-process runs of each process's block, and of the whole batch
    blocks = split(5, 2)
    per_block = []
    for blk in blocks:
        o, _ = run_batch([states[i] for i in blk], [tpls[i] for i in blk],
                         [prms[i] for i in blk], n_steps=STEPS, rest=None, chunk=150, skin=SKIN)
        per_block += o
    whole, _ = run_batch(states, tpls, prms, n_steps=STEPS, rest=None, chunk=150, skin=SKIN)
    for pid in (0, 1):
        with np.load(tmp_path / f"p{pid}.npz") as z:
            assert z["steps"].tolist() == [STEPS] * 5
            for b in range(5):
                x = z[f"arr_{b}"]
                # every process holds every member, equal to the single-process block's run
                # bit for bit (the same program on the same inputs)
                np.testing.assert_array_equal(x, np.asarray(per_block[b].x))
                # and to the whole batch in one process: padding and buffer sizes differ, so
                # to round-off (1e-12 m in float64, as the sharded batch)
                np.testing.assert_allclose(x, np.asarray(whole[b].x), rtol=0, atol=1e-12)
                assert np.abs(x - np.asarray(states[b].x)).max() > 0.05  # it moved
