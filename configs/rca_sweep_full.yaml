# The (R, C, A) cloning sweep of §5.1 / fig 5.3 at thesis size: R 0.2–1.0, C 0.7–1.0, A 0.2–1.0,
# step 0.1, 10 realisations per point = 3,240 clones, GA of §5.1 (population 50, 500 generations,
# tolerance 0.0005). Resumable: granjax run --resume RUN_DIR continues an interrupted sweep.
#   granjax run configs/rca_sweep_full.yaml
job: rca_sweep
R: [0.2, 1.0, 0.1]
C: [0.7, 1.0, 0.1]
A: [0.2, 1.0, 0.1]
realisations: 10
seed: 0
batch_size: 64
ga: {max_generations: 500, population: 50, tolerance: 0.0005}   # granjax.cloning.GAParams (§5.1)
figure_columns: 2
