"""Experiment: the ``vae_latent_dim`` job (granjax.latent.jobs), driven by a config file.

    python experiments/vae_latent_dim.py [CONFIG] [--set key=value ...] [--out DIR]

Same as ``granjax run CONFIG``; the default config is configs/vae_latent_dim.yaml.
"""

import sys

from granjax.cli import main

DEFAULT = "configs/vae_latent_dim.yaml"

if __name__ == "__main__":
    args = sys.argv[1:]
    if not args or args[0].startswith("-"):
        args = [DEFAULT, *args]
    sys.exit(main(["run", *args]))
