"""Real kills of a `granjax run` process (CI-sized packing, docs/reliability.md): SIGKILL at
named points (mid-simulation, while the outputs are written) and SIGKILL / SIGTERM after random
delays; each run is then resumed and must equal the uninterrupted run (results.json but for
timings, every array bit for bit, complete histories). The killed process runs in float64 like
this test session, so that its checkpoints fit the session's templates."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time

import pytest

from granjax.jobs.runner import FAULT_ENV, reset_faults

from .helpers import assert_same_run, write_config
from .test_packing_job import cli


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ref")
    cfg = write_config(tmp)
    reset_faults()
    code, _, err = cli("run", str(cfg), "--out", str(tmp / "runs"), "--name", "ref", "--quiet")
    assert code == 3, err
    return {"path": tmp / "runs" / "ref", "cfg": cfg}


def _child(cfg, out, fault: str | None = None) -> subprocess.Popen:
    env = {**os.environ, "JAX_ENABLE_X64": "1"}
    env.pop(FAULT_ENV, None)
    if fault:
        env[FAULT_ENV] = fault
    return subprocess.Popen([sys.executable, "-m", "granjax.cli", "run", str(cfg), "--out", str(out),
                             "--name", "cut", "--quiet"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)


# Random delays after the run folder appears (reproducible: Random(33)); the job itself takes
# ~3–10 s in the child, so they fall before, during and after the simulations and the writes.
_RNG = random.Random(33)
_DELAYS = [round(_RNG.uniform(0.0, 6.0), 2) for _ in range(2)]


@pytest.mark.parametrize("how", ["checkpoint@3:sigkill", "outputs@1:sigkill",
                                 f"SIGKILL after {_DELAYS[0]} s", f"SIGTERM after {_DELAYS[1]} s"])
def test_a_killed_run_resumes_to_the_uninterrupted_result(reference, tmp_path, how):
    if how.startswith("SIG"):
        sig = signal.SIGKILL if how.startswith("SIGKILL") else signal.SIGTERM
        delay = float(how.split()[2])
        proc = _child(reference["cfg"], tmp_path)
        record = tmp_path / "cut" / "record.json"
        deadline = time.time() + 300
        while not record.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.02)
        time.sleep(delay)
        proc.send_signal(sig)
    else:
        proc = _child(reference["cfg"], tmp_path, how)
        sig = signal.SIGKILL
    _, err = proc.communicate(timeout=300)
    code = proc.returncode
    rec = json.loads((tmp_path / "cut" / "record.json").read_text())
    if code == -signal.SIGKILL:  # died on the spot: the record still says running
        assert rec["status"] == "running"
    elif code == 130:  # SIGTERM: the record says interrupted and names its newest checkpoint
        assert sig == signal.SIGTERM and rec["status"] == "interrupted" and rec["error"] == "SIGTERM"
        if rec["last_checkpoint"] is not None:
            assert (tmp_path / "cut" / "checkpoints" / rec["last_checkpoint"]).is_file()
    else:  # the signal came after the run had finished
        assert code == 3 and rec["status"] == "not_at_rest", err.decode()
    reset_faults()
    code, _, err = cli("run", "--resume", str(tmp_path / "cut"), "--quiet")
    assert code == 3, err
    assert_same_run(tmp_path / "cut", reference["path"])
