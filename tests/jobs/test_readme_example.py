"""The README's Python example, run verbatim: the public API it shows (granjax.shape,
granjax.packing.Pluviation / pluviate, Packing.measure) packs 60 grains to rest and prints
φ and Z of a dense random packing."""

import contextlib
import io
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _example() -> str:
    text = (REPO / "README.md").read_text()
    block = text.split("The same kind of packing from Python", 1)[1]
    return block.split("```python\n", 1)[1].split("```", 1)[0]


@pytest.mark.slow
def test_the_readme_example_runs_and_packs():
    code = _example()
    assert len(code.strip().splitlines()) <= 10
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md", "exec"), {})
    m = re.fullmatch(r"at rest: True after (\d+) steps; φ = (\d\.\d{3}), Z = (\d\.\d{2})\n", out.getvalue())
    assert m, out.getvalue()
    steps, phi, z = int(m[1]), float(m[2]), float(m[3])
    # at rest well before the limit; φ of a frictional (μ = 0.5) random packing of these
    # elongated grains between random loose 2D packing (≈ 0.77) and the ellipses' densest
    # random jammed values (≈ 0.88), Z between isostatic frictional (3) and frictionless (≤ 6)
    assert steps < 40_000
    assert 0.77 < phi < 0.89 and 3.0 < z < 6.0
