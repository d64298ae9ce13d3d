"""Grain geometry: level-set templates, canonical shapes, images, meshes, descriptors."""

from granjax.shape.descriptors import (
    aspect_ratio,
    convexity,
    convexity_3d,
    curvature_statistics,
    descriptors_2d,
    elongation_flatness,
    inscribed_radius,
    polygon_area,
    polygon_centroid,
    polygon_second_moments,
    principal_curvatures,
    principal_extents,
    roundness,
    roundness_3d,
    roundness_details,
    self_intersects,
    sphericity,
)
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
    "aspect_ratio", "convexity", "convexity_3d", "curvature_statistics", "descriptors_2d",
    "elongation_flatness", "inscribed_radius", "polygon_area", "polygon_centroid",
    "polygon_second_moments", "principal_curvatures", "principal_extents", "roundness",
    "roundness_3d", "roundness_details", "self_intersects", "sphericity",
]
