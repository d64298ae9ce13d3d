# Held-out reconstruction quality vs latent size d (§5.1: d = 20 "the lowest value of d necessary
# for successful reconstruction"), CPU-sized model on the vae_cpu data set.
#   granjax run configs/vae_latent_dim.yaml
# On GA clones (the successful clones of an rca_sweep library):
#   granjax run configs/vae_latent_dim.yaml --set data.library=RUN_DIR/library.npz --set data.n_fourier=0
job: vae_latent_dim
seed: 0
data:
  n_fourier: 1200
  n_ga: 0
  library: ""
  holdout: 0.1
model:
  widths: [8, 16, 32, 64, 128]
  hidden: 256
  latent_dim: 20         # replaced by each entry of latent_dims
checkpoint_every: 10      # epochs between checkpoints
optim:                   # granjax.latent.TrainConfig
  epochs: 10
  batch_size: 16
  learning_rate: 0.003
latent_dims: [2, 4, 8, 12, 16, 20, 32]   # the issue's list; ≈ 2 min per d for 1,000 images on 2 cores
n_rca: 60
