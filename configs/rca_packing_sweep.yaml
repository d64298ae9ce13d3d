# (R, C, A) -> (phi, Z) packing sweep of §5.2–5.3 / fig 5.5, REDUCED for a 2-core CPU:
#   granjax run configs/rca_packing_sweep.yaml --set library=RUNS/rca_sweep-.../library.npz
# Reductions against configs/rca_packing_sweep_full.yaml (thesis: 10 distinct clones x 90 grains
# = 900 grains per packing, 5 seeds, every reached grid point): a 3 x 3 sub-grid at C = 0.9
# (R 0.3/0.5/0.7, A 0.3/0.6/0.9), 3 clones x 15 grains = 45 grains per packing, 1 seed, a box
# 32 m wide (5 grains per 6 m gas-state row) and an RVE of 10 m. Grains keep the thesis area 6 m^2.
job: rca_packing_sweep
library: ""
shapes_per_packing: 3
min_shapes: 3
grains_per_shape: 15
seeds: [0]
points: [[0.3, 0.9, 0.3], [0.3, 0.9, 0.6], [0.3, 0.9, 0.9],
         [0.5, 0.9, 0.3], [0.5, 0.9, 0.6], [0.5, 0.9, 0.9],
         [0.7, 0.9, 0.3], [0.7, 0.9, 0.6], [0.7, 0.9, 0.9]]
area: 6.0
n_nodes: 64
rve_diameter: 10.0
setup: {per_row: 5, box_width: 32.0, box_height: null, max_steps: 30000, checkpoint_every: 30000}
