"""Grain geometry: level-set templates, canonical shapes, images, meshes, descriptors."""

from granjax.shape.levelset import value, value_and_grad
from granjax.shape.templates import (
    DEFAULT_DENSITY,
    GrainTemplates,
    disk,
    grid_around,
    make_template,
    sphere,
    stack,
)

__all__ = [
    "DEFAULT_DENSITY", "GrainTemplates", "disk", "grid_around", "make_template", "sphere",
    "stack", "value", "value_and_grad",
]
