"""The quick start's numbers and pictures in the docs are those of a real run made by
`python .ci/quickstart_docs.py`: the README block is the one that script renders from
docs/img/quickstart.json, that json is of the current configs/quickstart.yaml (a changed
config fails here until the script is run again), and its pictures are there."""

import importlib.util
import json
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _tool():
    spec = importlib.util.spec_from_file_location("quickstart_docs", REPO / ".ci" / "quickstart_docs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_readme_block_is_the_recorded_run():
    tool = _tool()
    data = json.loads((REPO / "docs" / "img" / "quickstart.json").read_text())
    readme = (REPO / "README.md").read_text()
    assert tool.render_block(data) in readme
    assert data["config_sha256"] == tool.config_sha256(), \
        "configs/quickstart.yaml changed: run `python .ci/quickstart_docs.py` to regenerate the docs"
    # the block's numbers are the run's: φ, Z, steps and the status in what it printed
    summary = "\n".join(data["summary"])
    assert summary.startswith(f"packing: {data['status']} in ")
    assert f"φ = {data['phi']:.3f}, Z = {data['Z']:.2f}" in summary
    assert f"after {data['steps']:,} steps" in summary
    assert ("at rest after" in summary) == data["at_rest"]
    assert re.fullmatch(r"runs/packing-\d{8}-\d{6}", data["summary"][-1])
    for name in ("quickstart.png", "quickstart_force_chains.png"):
        assert (REPO / "docs" / "img" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_block_is_replaced_not_appended():
    tool = _tool()
    data = {"summary": ["a", "b"], "date": "2026-01-01", "machine": {"cpu": "x", "cpu_count": 2,
                                                                    "backend": "cpu"}}
    text = f"intro\n{tool.BEGIN}\nold\n{tool.END}\nrest\n"
    once = tool.replace_block(text, tool.render_block(data))
    assert once == tool.replace_block(once, tool.render_block(data))
    assert once.startswith("intro\n" + tool.BEGIN + "\n```text\na\nb\n```\n") and once.endswith(tool.END + "\nrest\n")
    assert "old" not in once
