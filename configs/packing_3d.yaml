# A small 3D packing, end to end (docs/quickstart_3d.md): 300 spheres of radius 1 m
# rain from a 5 × 5 gas grid (12 layers) into a 12 m wide box and settle under gravity
# (default stiffness k_n = 1e9 N/m³, μ = 0.5, restitution 0.4 / 0.5; local damping 0.3
# to settle in a few thousand steps). Measured twice: in the RVE sphere of diameter 6 m
# about the mean centroid (phi, Z; its grains must not touch a wall), and in the core
# region, the grains one mean diameter from every wall and from the free surface
# (phi_core, Z_core; granjax.packing.measure.core_region), the bulk measure of boxes
# too small for an RVE. About 4 minutes on a 2-core CPU.
job: packing
seeds: [0]
shapes:
  - {kind: sphere, params: {radius: 1.0, n_nodes: 200}, count: 300, name: sphere}
setup:
  spacing: 2.4
  per_row: 5
  box_width: 12.0
  box_height: null
  speed: 1.0
  local_damping: 0.3
  max_steps: 40000
  checkpoint_every: 5000
measure:
  rve_diameter: 6.0
