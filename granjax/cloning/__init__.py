"""Granular cloning: grains with target morphology by genetic algorithms (§5.1, capabilities C1–C2)."""

from granjax.cloning.ga2d import (CloneResult, GAParams, clone_2d, clone_batch, clone_stream,
                                 initial_control_points)
from granjax.cloning.library import ShapeLibrary, clone_library

__all__ = ["CloneResult", "GAParams", "ShapeLibrary", "clone_2d", "clone_batch", "clone_library", "clone_stream",
           "initial_control_points"]
