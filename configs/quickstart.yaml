# Default job of `granjax run` (no arguments): 200 grains of four non-circular
# shapes (each of area ≈ 6 m², as in §5.2) rain into a 60 m wide box and settle;
# the run folder gets φ and Z in the RVE, pictures of the packing and its force
# chains, arrays and VTK files. Thesis-size runs: configs/packing_table51.yaml.
job: packing
seeds: [0]
shapes:
  - {kind: ellipse, params: {a: 1.784, b: 1.070, n_nodes: 64}, count: 50, name: "ellipse A=0.6"}
  - {kind: rounded_polygon, params: {n_sides: 5, size: 1.2916, corner_radius: 0.35, n_nodes: 64}, count: 50, name: "rounded pentagon"}
  - {kind: capsule, params: {length: 2.08, radius: 0.87, n_nodes: 64}, count: 50, name: capsule}
  - {kind: three_disk_clump, params: {radius: 0.88, n_nodes: 64}, count: 50, name: "three-disk clump"}
setup:
  per_row: 10
  box_width: 60.0
  box_height: null
  max_steps: 40000
  checkpoint_every: 4000
measure:
  rve_diameter: 20.0
