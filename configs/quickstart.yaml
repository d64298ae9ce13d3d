# Default job of `granjax run` (no arguments). For now it builds and pictures a
# few non-circular 2D grain shapes; the packing job replaces it once the engine
# lands (the lead switches this file).
job: shapes
density: 2650.0
shapes:
  - {kind: disk, params: {radius: 1.38, n_nodes: 120}, name: disk}
  - {kind: ellipse, params: {a: 1.95, b: 0.98, n_nodes: 120}, name: "ellipse A=0.5"}
  - {kind: rounded_polygon, params: {n_sides: 5, size: 1.2, corner_radius: 0.2, n_nodes: 120}, name: "rounded pentagon"}
  - {kind: three_disk_clump, params: {radius: 0.8, n_nodes: 120}, name: "three-disk clump"}
