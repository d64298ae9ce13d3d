# (R, C, A) -> (phi, Z) packing sweep of §5.2–5.3 / fig 5.5 at thesis size: for every grid point
# of a full cloning sweep (configs/rca_sweep_full.yaml) with >= 10 successful clones, 10 distinct
# clones x 90 grains = 900 grains of area 6 m^2 rain into the 108 m box of Table 5.1; 5 seeds.
#   granjax run configs/rca_packing_sweep_full.yaml --set library=RUNS/rca_sweep-.../library.npz
job: rca_packing_sweep
library: ""
shapes_per_packing: 10
min_shapes: 10
grains_per_shape: 90
seeds: [0, 1, 2, 3, 4]
area: 6.0
n_nodes: 64
rve_diameter: 50.0
