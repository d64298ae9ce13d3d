# The (R, C, A) cloning sweep of §5.1 / fig 5.3, REDUCED to run in ~10 min on a shared 2-core CPU:
#   granjax run configs/rca_sweep.yaml
# Reductions against the thesis (configs/rca_sweep_full.yaml): grid step 0.2 in R (5 values)
# and 0.3 in A (0.4, 0.7, 1.0), C at the thesis step 0.1 (0.7 … 1.0); 1 realisation per point
# instead of 10 (60 clones instead of 3,240); at most 100 GA generations instead of 500, so
# targets that need many generations count as failures here. Everything else is the thesis GA.
job: rca_sweep
R: [0.2, 1.0, 0.2]       # first, last, step
C: [0.7, 1.0, 0.1]
A: [0.4, 1.0, 0.3]
realisations: 1
seed: 0
batch_size: 64           # GAs in lockstep: one vectorised cost call per generation for all
ga: {max_generations: 100, population: 50, tolerance: 0.0005}   # granjax.cloning.GAParams
