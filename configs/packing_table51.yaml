# The thesis-size packing of §5.2 / Table 5.1: 900 grains, 10 shapes × 90, each of
# area 6 m² (to 0.3 %), box 108 × 402 m, gas state 15 per row at 6 m, speeds in
# [−20, 20] m/s, density 2650, μ = 0.5, restitution 0.4 / 0.5, 5 seeds (P4).
# Stiffness: the node-traction k_n (N/m², see granjax.packing.pluviation), not the
# thesis code's per-node spring 1e11.
job: packing
seeds: [0, 1, 2, 3, 4]
shapes:
  - {kind: disk, params: {radius: 1.382, n_nodes: 100}, count: 90, name: disk}
  - {kind: ellipse, params: {a: 1.545, b: 1.236, n_nodes: 100}, count: 90, name: "ellipse A=0.8"}
  - {kind: ellipse, params: {a: 1.784, b: 1.070, n_nodes: 100}, count: 90, name: "ellipse A=0.6"}
  - {kind: ellipse, params: {a: 2.185, b: 0.874, n_nodes: 100}, count: 90, name: "ellipse A=0.4"}
  - {kind: rounded_polygon, params: {n_sides: 3, size: 1.1112, corner_radius: 0.45, n_nodes: 100}, count: 90, name: "rounded triangle"}
  - {kind: rounded_polygon, params: {n_sides: 4, size: 1.2354, corner_radius: 0.35, n_nodes: 100}, count: 90, name: "rounded square"}
  - {kind: rounded_polygon, params: {n_sides: 5, size: 1.2916, corner_radius: 0.35, n_nodes: 100}, count: 90, name: "rounded pentagon"}
  - {kind: rounded_polygon, params: {n_sides: 6, size: 1.3193, corner_radius: 0.3, n_nodes: 100}, count: 90, name: "rounded hexagon"}
  - {kind: capsule, params: {length: 2.08, radius: 0.87, n_nodes: 100}, count: 90, name: capsule}
  - {kind: three_disk_clump, params: {radius: 0.88, n_nodes: 100}, count: 90, name: "three-disk clump"}
setup:
  spacing: 6.0
  per_row: 15
  box_width: 108.0
  box_height: 402.0
  max_steps: 400000
  checkpoint_every: 10000
  skin: 0.5
measure:
  rve_diameter: 50.0
