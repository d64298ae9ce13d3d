"""The Jupyter notebooks in notebooks/ run end to end in a kernel and show physical numbers (capabilities X5).

Each notebook is executed by nbclient in a fresh ipykernel (what "Run All" does in
Jupyter); a cell that raises fails the test. The numbers each notebook prints are
then read back from its outputs and checked against physical bounds, and the
pictures it promises must be displayed.
"""

import math
import re
from pathlib import Path

import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))


def execute(path, out, monkeypatch):
    """The executed notebook (nbformat node); pictures under ``out``."""
    import nbformat
    from nbclient import NotebookClient

    monkeypatch.setenv("GRANJAX_NOTEBOOK_OUT", str(out))  # the kernel inherits the environment
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=900, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()
    return nb


def text_of(nb) -> str:
    return "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs
                     if o.output_type == "stream" and o.get("name") == "stdout")


def n_images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)


def number(text, pattern):
    """The float captured by ``pattern`` (one group) in the printed text."""
    m = re.search(pattern, text)
    assert m, f"the notebook printed nothing matching {pattern!r}:\n{text}"
    return float(m.group(1))


def check_shapes_and_descriptors(nb, out):
    text = text_of(nb)
    # the disk is round, convex and isotropic; the ellipse's A is its axis ratio 0.775 / 1.29
    for key in "RCA":
        assert number(text, rf"disk .* {key}=([0-9.]+)") == pytest.approx(1.0, abs=0.02)
    assert number(text, r"ellipse A=0.6 .* A=([0-9.]+)") == pytest.approx(0.775 / 1.29, abs=0.01)
    assert number(text, r"three-disk clump .* C=([0-9.]+)") < 0.97  # non-convex
    assert number(text, r"ellipse A=0.6 .* R=([0-9.]+)") < number(text, r"disk .* R=([0-9.]+)")
    assert 0 < number(text, r"\nR = ([0-9.]+): ") < 1  # the star-shaped outline has corners
    # a marching-cubes sphere has sphericity ~1; the flattened shapes less
    psi_sphere = number(text, r"sphere .* Ψ=([0-9.]+)")
    assert 0.97 < psi_sphere <= 1.0
    assert number(text, r"ellipsoid .* Ψ=([0-9.]+)") < psi_sphere
    assert n_images(nb) == 2
    assert {p.name for p in out.glob("*.png")} == {"shapes_2d.png", "shapes_3d.png"}


def check_packing_2d(nb, out):
    text = text_of(nb)
    assert "at rest: True" in text
    # φ between a loose random packing of convex grains and the hexagonal maximum π/(2√3);
    # Z of frictional grains at rest between d+1 = 3 (rattlers aside) and 4.5 (measured 3.40)
    phi = number(text, r"φ = ([0-9.]+) over")
    assert 0.6 < phi < math.pi / (2 * math.sqrt(3))
    assert 3.0 <= number(text, r"Z = ([0-9.]+) over") <= 4.5
    # the largest contact force is of the order of the packing's weight, not above it
    assert 0 < number(text, r"largest normal force ([0-9.]+) kN") < number(text, r"weighs ([0-9.]+) kN")
    assert n_images(nb) == 3  # packing, force chains, the contact histogram with the RVE study
    assert {p.name for p in out.glob("*.png")} == {"packing_2d.png", "force_chains_2d.png"}


def check_packing_3d(nb, out):
    text = text_of(nb)
    assert "at rest: True" in text
    # frictional spheres and ellipsoids: set-Voronoi φ of a few closed cells between random
    # loose (≈ 0.55) and random close (≈ 0.64) packing ± the spread of single cells (measured
    # 0.54–0.55); the core box of a box 4 grains wide is layered by the walls, a little looser
    # (measured 0.50); the two agree to a few hundredths
    phi = number(text, r"φ = ([0-9.]+) over")
    assert number(text, r"over (\d+) closed cells") >= 1
    assert 0.50 < phi < 0.70
    phi_core = number(text, r"m: φ = ([0-9.]+) ±")
    assert 0.45 < phi_core < 0.70 and abs(phi_core - phi) < 0.08
    # Z between d+1 = 4 (frictional, isostatic) and 7 (measured 5.4–5.7)
    assert 4.0 <= number(text, r"Z = ([0-9.]+) over") <= 7.0
    assert n_images(nb) == 1
    assert (out / "packing_3d.png").stat().st_size > 10_000


def check_latent_space(nb, out):
    text = text_of(nb)
    assert 0.5 < number(text, r"held-out IoU = ([0-9.]+)") <= 1.0  # measured 0.77 after 12 epochs
    # the first principal latent axis orders the grains by aspect ratio (measured |r| = 0.94)
    assert abs(number(text, r"correlation of z_L,1 with A: ([+-][0-9.]+)")) > 0.6
    assert 0 <= number(text, r"grains, (\d+) % physical") <= 100
    assert n_images(nb) == 3  # reconstructions, the latent map, the decoded grid
    assert {p.name for p in out.glob("*.png")} == {"reconstructions.png", "latent_grid.png"}


CHECKS = {"shapes_and_descriptors": check_shapes_and_descriptors, "packing_2d": check_packing_2d,
          "packing_3d": check_packing_3d, "latent_space": check_latent_space}


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_and_shows_physical_numbers(path, tmp_path, monkeypatch):
    nb = execute(path, tmp_path, monkeypatch)
    CHECKS[path.stem](nb, tmp_path)


def test_every_notebook_is_checked_and_stored_without_outputs():
    import nbformat

    assert {p.stem for p in NOTEBOOKS} == set(CHECKS), "a notebook without checks, or checks without a notebook"
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code and all(not c.outputs and c.execution_count is None for c in code), \
            f"{path.name}: store notebooks without outputs (Cell → All Output → Clear) so diffs stay small"
