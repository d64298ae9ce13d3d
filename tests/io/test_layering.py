"""granjax.io is the bottom floor: it imports nothing from the rest of granjax, and neither
importing it nor ``granjax list`` loads JAX, the engine or a job module."""

import ast
import json
import subprocess
import sys
from pathlib import Path

import granjax.io

IO = Path(granjax.io.__file__).parent
HIGHER = ("granjax.dem", "granjax.packing", "granjax.viz", "granjax.jobs", "granjax.latent",
          "granjax.cloning", "granjax.shape", "granjax.cli")


def _imports(tree: ast.AST, skip_function: str | None = None) -> list[tuple[int, str]]:
    """(line, module) of every import in the tree, inside functions too (except ``skip_function``)."""
    out = []

    def visit(node):
        if isinstance(node, ast.FunctionDef) and node.name == skip_function:
            return
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.extend([(node.lineno, node.module)]
                       + [(node.lineno, f"{node.module}.{a.name}") for a in node.names])
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return out


def test_io_imports_no_higher_floor():
    files = sorted(IO.glob("*.py"))
    assert {p.name for p in files} == {"__init__.py", "atomic.py", "checkpoints.py", "config.py",
                                       "results.py", "sources.py", "vtk.py"}
    bad = []
    for p in files:
        for line, mod in _imports(ast.parse(p.read_text())):
            if mod.startswith(HIGHER) or "import_module" in mod:
                bad.append(f"{p.name}:{line}: {mod}")
    assert not bad, bad


def test_the_checker_sees_imports_inside_functions():
    tree = ast.parse("def f():\n    from granjax.viz import plot_map\n")
    assert (2, "granjax.viz.plot_map") in _imports(tree)
    assert _imports(tree, skip_function="f") == []


def _loaded_after(code: str) -> list[str]:
    probe = code + "\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_importing_io_loads_neither_jax_nor_the_library():
    mods = _loaded_after("import granjax.io")
    assert "granjax.io.config" in mods and "granjax.io.results" in mods
    assert "jax" not in mods
    assert not [m for m in mods if m.startswith(HIGHER)]


def test_granjax_list_imports_no_job_module():
    mods = _loaded_after("from granjax.cli import main\nmain(['list'])")
    assert "granjax.jobs.registry" in mods
    assert "jax" not in mods
    assert not [m for m in mods if m.startswith("granjax.jobs.") and m.split(".")[2] not in
                ("registry", "runner")]
