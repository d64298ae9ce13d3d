# %% [markdown]
# # Exploring packings with granjax
#
# A plain-text notebook (jupytext percent format: open it in Jupyter with
# jupytext, or run it as a script; the test suite executes it). It builds a few
# grain shapes, measures their morphology, rains them into a box with the LS-DEM
# engine, and looks at the packing fraction φ, the coordination number Z and the
# force chains — all with the public API.
#
# `SMALL = True` keeps it to a few dozen grains so it runs in about a minute on a
# laptop CPU; set it to False for a few hundred.

# %%
import os

import numpy as np

import granjax.shape as gs
from granjax.packing import Pluviation, pluviate
from granjax.viz import plot_force_chains, plot_packing

SMALL = os.environ.get("GRANJAX_NOTEBOOK_FULL") is None
OUT = os.environ.get("GRANJAX_NOTEBOOK_OUT", ".")

# %% [markdown]
# ## Shapes and their descriptors
# Three shapes of about equal area (≈ 2 m²): an ellipse, a rounded square and a capsule.

# %%
shapes = {
    "ellipse A=0.6": gs.ellipse(1.03, 0.618, n_nodes=48),
    "rounded square": gs.rounded_polygon(4, 0.72, 0.2, n_nodes=48),
    "capsule": gs.capsule(1.0, 0.55, n_nodes=48),
}
templates = gs.stack(list(shapes.values()))
outlines = np.stack([np.asarray(t.nodes[0]) for t in shapes.values()])
R, C, A = (np.asarray(v) for v in gs.descriptors_2d(outlines))
for (name, t), r, c, a in zip(shapes.items(), R, C, A):
    print(f"{name:15s} area {float(t.volume[0]):.3f} m²  R={r:.2f} C={c:.2f} A={a:.2f}")

# %% [markdown]
# ## Pluviation
# Grains start on a grid with random orientations and velocities and settle
# under gravity (§5.2); `pluviate` runs the engine until the packing is at rest.

# %%
n_each = 12 if SMALL else 80
setup = Pluviation(spacing=2.6, per_row=4 if SMALL else 10, box_width=11.0 if SMALL else 27.0,
                   box_height=None, speed=3.0, k_n=5e8, max_steps=30000, chunk=250)
packing = pluviate(templates, [n_each] * 3, seed=0, setup=setup)
print(f"{packing.n_grains} grains, {packing.steps} steps, at rest: {packing.reached_rest}")

# %% [markdown]
# ## φ and Z in the representative volume element

# %%
m = packing.measure(rve_diameter=8.0 if SMALL else 16.0)
print(f"φ = {m['phi']:.3f} over {m['n_phi']} grains, Z = {m['Z']:.2f} over {m['n_rve']} grains")

# %% [markdown]
# ## Pictures: grains coloured per shape, and force chains (width ∝ |F_n|)

# %%
nodes, mask = packing.world_nodes()
pairs = packing.touching_pairs()
fn = np.asarray(packing.forces.normal)[np.asarray(packing.forces.touching)]
plot_packing(os.path.join(OUT, "notebook_packing.png"), nodes, mask,
             color_index=np.asarray(packing.state.template), labels=list(shapes), box=packing.box)
plot_force_chains(os.path.join(OUT, "notebook_force_chains.png"), np.asarray(packing.state.x),
                  pairs, fn, outlines=nodes, mask=mask, box=packing.box)
print("largest normal force", float(fn.max()), "N")
