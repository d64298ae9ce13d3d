# Thesis-sized grain VAE (Tables 5.2/5.3 exactly: widths 64…1024, hidden 2048, d = 20) on 10,000
# GA clones spread over (R, C, A) (§5.1). A GPU job: on a 2-core CPU one epoch of 10,000 images
# takes tens of minutes (benchmarks/bench_vae.py) and the GA library alone takes many hours.
#   granjax run configs/vae_thesis.yaml
job: vae_train
seed: 0
data:
  n_fourier: 0
  n_ga: 16000            # GA targets; about 60 % of them converge → ≈ 10,000 grains
  ga_max_generations: 500
  holdout: 0.1
model:
  widths: [64, 128, 256, 512, 1024]
  hidden: 2048
  latent_dim: 20
checkpoint_every: 5       # epochs between checkpoints
optim:                   # granjax.latent.TrainConfig
  epochs: 100
  batch_size: 64
  learning_rate: 0.001
  beta: 1.0
pixel_size: 0.045
n_rca: 500
physicality_directions: 256
physicality_radii: [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
