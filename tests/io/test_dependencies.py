"""The README's plain install (`pip install -e .`, no extras) has everything `granjax run` uses:
every distribution whose module a run imports is one of [project.dependencies] or a
dependency of theirs — jax's optional imports included (the compile cache's filelock: without
it JAX warns "Please install the filelock package" and recompiles every run)."""

import json
import re
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

TINY = """job: shapes
descriptors: false
shapes:
  - {kind: disk, params: {radius: 0.5, n_nodes: 16}, name: small}
"""

_PROBE = """
import json, sys
from granjax.cli import main
code = main(sys.argv[1:])
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


def _name(req: str) -> str:
    return re.split(r"[\s\[<>=!~;(]", req.strip(), maxsplit=1)[0].lower().replace("_", "-")


def _closure(roots) -> set[str]:
    """The runtime requirements of ``roots``, recursively (no extras), as installed here."""
    seen, todo = set(), [_name(r) for r in roots]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        try:
            reqs = metadata.requires(name) or []
        except metadata.PackageNotFoundError:
            continue
        for r in reqs:
            marker = r.split(";", 1)[1] if ";" in r else ""
            if "extra" in marker:
                continue
            if marker:
                from packaging.markers import Marker
                if not Marker(marker).evaluate():
                    continue
            todo.append(_name(r))
    return seen


def test_every_distribution_a_run_imports_is_a_runtime_dependency(tmp_path):
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    runtime = _closure(project["dependencies"])
    assert "filelock" in {_name(r) for r in project["dependencies"]}  # JAX's cache lock, named itself
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(TINY)
    proc = subprocess.run([sys.executable, "-c", _PROBE, "run", str(cfg), "--out", str(tmp_path / "runs")],
                          capture_output=True, text=True, timeout=600)
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["code"] == 0, proc.stderr
    assert "filelock" not in proc.stderr.lower()  # no "Please install the filelock package"
    owners = metadata.packages_distributions()
    stdlib = set(sys.stdlib_module_names)
    used = set()
    for mod in out["modules"]:
        top = mod.split(".")[0]
        if top in stdlib or top.startswith("_") or top == "granjax":
            continue
        for dist in owners.get(top, []):
            used.add(dist.lower().replace("_", "-"))
    assert "filelock" in used and "jax" in used  # the probe sees what a run imports
    missing = sorted(d for d in used if d not in runtime)
    assert not missing, f"imported by `granjax run` but not installed by `pip install -e .`: {missing}"
