# Frictionless-ellipse validation (§5.5, fig 5.8) at thesis size: 900 identical
# ellipses of area 6 m² per packing in the 108 m box, 15 per row at 6 m, A = 1.0 … 0.2.
job: ellipse_validation
aspect_ratios: [1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.25]
n_grains: 900
n_nodes: 100
seeds: [0, 1, 2, 3, 4]
rve_diameter: 50.0
setup: {mu: 0.0, spacing: 6.0, per_row: 15, box_width: 108.0, box_height: 402.0, max_steps: 400000}
