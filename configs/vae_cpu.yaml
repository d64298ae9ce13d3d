# CPU-sized grain VAE (the Tables 5.2/5.3 layout with widths ÷ 8: 8-16-32-64-128, hidden 256,
# d = 20), sized so that a shared 2-core CPU finishes it in a session:
#   granjax run configs/vae_cpu.yaml
# Data: random smooth outlines (granjax.latent.data.random_outlines) and/or GA clones: the
# successful clones of a saved shape library (data.library, e.g. the library.npz of an rca_sweep
# run), or new clones for data.n_ga random (R, C, A) targets. To train on GA clones only:
#   granjax run configs/vae_cpu.yaml --set data.library=RUN_DIR/library.npz --set data.n_fourier=0
# Images per SPEC G5, cached under data.cache_dir.
job: vae_train
seed: 0
data:
  n_fourier: 1200
  n_ga: 0
  library: ""
  ga_max_generations: 80
  holdout: 0.1
model:
  widths: [8, 16, 32, 64, 128]
  hidden: 256
  latent_dim: 20
checkpoint_every: 5       # epochs between checkpoints
optim:                   # granjax.latent.TrainConfig
  epochs: 15
  batch_size: 16
  learning_rate: 0.003
  beta: 1.0
pixel_size: 0.045        # m per pixel of decoded grains (§5.2)
n_rca: 60
physicality_directions: 24
physicality_radii: [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0]
