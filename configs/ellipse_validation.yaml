# Frictionless-ellipse validation (§5.5, fig 5.8), reduced to run on a 2-core CPU:
# 200 grains per packing (thesis: 900), 4 aspect ratios, 2 seeds (thesis: 5).
job: ellipse_validation
aspect_ratios: [1.0, 0.7, 0.5, 0.3]
n_grains: 200
n_nodes: 64
seeds: [0, 1]
rve_diameter: 20.0
setup: {mu: 0.0, spacing: 5.6, per_row: 10, box_width: 60.0, box_height: null, max_steps: 60000}
