"""Regenerate the quick start's numbers and pictures in the docs from a real run.

    python .ci/quickstart_docs.py

runs the README's quick-start job exactly as a user does (``granjax run``, the default
config ``configs/quickstart.yaml``) into a temporary folder, then

* copies its pictures to ``docs/img/quickstart.png`` (the packing) and
  ``docs/img/quickstart_force_chains.png``;
* writes ``docs/img/quickstart.json``: what the run printed at its end, φ, Z, steps, rest,
  times, the machine, the versions, and the SHA-256 of the config it ran;
* rewrites the README block between ``<!-- quickstart:begin -->`` and
  ``<!-- quickstart:end -->`` (what the default job prints, and where it was measured).

``tests/io/test_quickstart_docs.py`` checks that the README block is the one this script
renders from docs/img/quickstart.json and that the json is of the current quickstart config
(so a changed config fails the tests until this script is run again).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "quickstart.yaml"
IMG = REPO / "docs" / "img"
JSON = IMG / "quickstart.json"
README = REPO / "README.md"
BEGIN, END = "<!-- quickstart:begin -->", "<!-- quickstart:end -->"


def config_sha256() -> str:
    return hashlib.sha256(CONFIG.read_bytes()).hexdigest()


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def render_block(data: dict) -> str:
    """The README block (between the markers) for a quickstart.json."""
    m = data["machine"]
    return "\n".join([
        BEGIN,
        "```text",
        *data["summary"],
        "```",
        f"(`granjax run` of {data['date']}: {m['cpu']}, {m['cpu_count']} cores, {m['backend']}"
        + (f", load average {m['load_average']:.1f} at the start" if m.get("load_average") is not None else "")
        + "; regenerate with `python .ci/quickstart_docs.py`)",
        END,
    ])


def replace_block(text: str, block: str) -> str:
    pattern = re.compile(re.escape(BEGIN) + r".*?" + re.escape(END), re.S)
    if not pattern.search(text):
        raise SystemExit(f"{README}: no {BEGIN} … {END} block")
    return pattern.sub(lambda _: block, text, count=1)


def main() -> int:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    with tempfile.TemporaryDirectory() as tmp:
        env = {k: v for k, v in os.environ.items() if k != "GRANJAX_QUICKSTART"}
        proc = subprocess.run([sys.executable, "-m", "granjax.cli", "run", "--out", tmp, "--name", "quickstart"],
                              cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
        if proc.returncode not in (0, 3):
            print(proc.stdout)
            raise SystemExit(f"granjax run exited with {proc.returncode}")
        run = Path(tmp) / "quickstart"
        record = json.loads((run / "record.json").read_text())
        results = json.loads((run / "results.json").read_text())
        seed = results["per_seed"][str(min(int(s) for s in results["per_seed"]))]
        shutil.copyfile(run / "plots" / f"packing_seed{seed['seed']}.png", IMG / "quickstart.png")
        shutil.copyfile(run / "plots" / f"force_chains_seed{seed['seed']}.png", IMG / "quickstart_force_chains.png")
        stamp = dt.datetime.now(dt.timezone.utc)
        folder = f"runs/packing-{stamp:%Y%m%d-%H%M%S}"
        summary = [line.replace(str(run), folder) for line in proc.stdout.rstrip("\n").splitlines()]
        data = {
            "date": f"{stamp:%Y-%m-%d}", "command": "granjax run", "config": "configs/quickstart.yaml",
            "config_sha256": config_sha256(), "status": record["status"], "summary": summary,
            "phi": results["phi_mean"], "Z": results["Z_mean"], "steps": seed["steps"],
            "at_rest": results["all_at_rest"], "wall_s": record["wall_s"], "compile_s": record.get("compile_s"),
            "machine": {"cpu": cpu_model(), "cpu_count": os.cpu_count(), "platform": platform.platform(),
                        "backend": record["device"].get("backend"),
                        "load_average": None if load is None else round(load, 1)},
            "versions": record["versions"],
        }
    JSON.write_text(json.dumps(data, indent=2, ensure_ascii=False) + "\n")
    README.write_text(replace_block(README.read_text(), render_block(data)))
    print("\n".join(summary))
    print(f"wrote {IMG / 'quickstart.png'}, {IMG / 'quickstart_force_chains.png'}, {JSON} and the README block")
    return 0


if __name__ == "__main__":
    sys.exit(main())
