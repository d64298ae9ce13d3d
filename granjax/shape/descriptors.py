"""Morphological descriptors of grains (capabilities M1–M7): the public entry point.

2D descriptors of outlines, batched in JAX, live in `descriptors2d` (polygon
measures, convexity, aspect ratio, all three at once), `roundness2d` and
`inscribed2d`; 3D descriptors of triangle meshes, in numpy/scipy, in
`descriptors3d`. This module re-exports them. See docs/descriptors.md for what
each returns on an ellipse or ellipsoid and how roundness behaves with
resolution.
"""

from granjax.shape.descriptors2d import (
    aspect_ratio,
    convex_hull_area,
    convexity,
    descriptors_2d,
    polygon_area,
    polygon_centroid,
    polygon_second_moments,
    self_intersects,
)
from granjax.shape.descriptors3d import (
    CurvatureStatistics,
    convexity_3d,
    curvature_statistics,
    elongation_flatness,
    principal_curvatures,
    principal_extents,
    roundness_3d,
    sphericity,
    surface_area,
    vertex_weights,
    volume,
)
from granjax.shape.inscribed2d import inscribed_radius
from granjax.shape.roundness2d import DEFAULT_SMOOTHING, RoundnessDetails, roundness, roundness_details

__all__ = [
    "DEFAULT_SMOOTHING", "CurvatureStatistics", "RoundnessDetails", "aspect_ratio",
    "convex_hull_area", "convexity", "convexity_3d", "curvature_statistics",
    "descriptors_2d", "elongation_flatness", "inscribed_radius", "polygon_area",
    "polygon_centroid", "polygon_second_moments", "principal_curvatures",
    "principal_extents", "roundness", "roundness_3d", "roundness_details",
    "self_intersects", "sphericity", "surface_area", "vertex_weights", "volume",
]
