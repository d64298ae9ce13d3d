# The canonical shapes of SPEC G6, built, pictured and tabulated (area, mass,
# inertia, bounding radius, and R, C, A for the 2D ones).
#   granjax run configs/shapes_demo.yaml
# Every 2D shape gets 120 nodes so the descriptors compile once. Lengths in m; every 2D shape has an area of a few m² like the 6 m² grains of Table 5.1.
job: shapes
density: 2650.0          # kg/m^d, quartz (Table 5.1)
columns: 5
shapes:
  - {kind: disk, params: {radius: 1.38, n_nodes: 120}, name: disk}
  - {kind: ellipse, params: {a: 1.95, b: 0.98, n_nodes: 120}, name: "ellipse A=0.5"}
  - {kind: rounded_polygon, params: {n_sides: 5, size: 1.2, corner_radius: 0.2, n_nodes: 120}, name: "rounded pentagon"}
  - {kind: capsule, params: {length: 2.0, radius: 0.7, n_nodes: 120}, name: capsule}
  - {kind: superellipse, params: {a: 1.4, b: 1.0, exponent: 4.0, n_nodes: 120}, name: superellipse}
  - {kind: three_disk_clump, params: {radius: 0.8, n_nodes: 120}, name: "three-disk clump"}
  - {kind: sphere, params: {radius: 1.0}, name: sphere}
  - {kind: ellipsoid, params: {a: 1.6, b: 1.1, c: 0.8}, name: ellipsoid}
