# (R, C, A) -> (phi, Z) packing sweep of §5.2–5.3 / fig 5.5, REDUCED for a shared 2-core CPU:
#   granjax run configs/rca_packing_sweep.yaml --set library=RUNS/rca_sweep-.../library.npz
# Reductions against configs/rca_packing_sweep_full.yaml (thesis: 10 distinct clones x 90 grains
# = 900 grains per packing, 5 seeds, every reached grid point): 1 clone x 30 grains per packing
# (the reduced cloning sweep has 1 realisation per point), 1 seed, at most 4 grid points, a box
# 32 m wide (5 grains per 6 m gas-state row) and an RVE of 10 m. Grains keep the thesis area 6 m^2.
job: experiments.rca_packing_sweep:RCA_PACKING_JOB
library: ""
shapes_per_packing: 1
min_shapes: 1
grains_per_shape: 30
seeds: [0]
max_points: 4
area: 6.0
n_nodes: 64
rve_diameter: 10.0
setup: {per_row: 5, box_width: 32.0, box_height: null, max_steps: 20000, checkpoint_every: 20000}
