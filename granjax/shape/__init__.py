"""Grain geometry: level-set templates, canonical shapes, images, meshes, descriptors.

The capability ids in these modules (G1–G6, M1–M7) are the rows of docs/capabilities.md;
§, eq and fig numbers are the thesis's.
"""

from granjax.shape.canonical2d import (
    capsule,
    capsule_outline,
    ellipse,
    ellipse_outline,
    rounded_polygon,
    rounded_polygon_outline,
    superellipse,
    superellipse_outline,
    three_disk_clump,
    three_disk_clump_outline,
)
from granjax.shape.canonical3d import ellipsoid, rounded_box, superquadric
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
from granjax.shape.exact import ellipse_sdf, ellipsoid_sdf
from granjax.shape.images import ScanGrains, from_image, from_labels, to_image
from granjax.shape.levelset import value, value_and_grad
from granjax.shape.mesh import from_implicit, from_mesh
from granjax.shape.mesh_distance import mesh_sdf
from granjax.shape.mesh_geometry import icosphere, mesh_moments
from granjax.shape.meshing import to_mesh
from granjax.shape.outline import from_outline, outline_of, polygon_moments, polygon_sdf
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
    "ScanGrains", "from_image", "from_labels", "to_image",
    "capsule", "capsule_outline", "ellipse", "ellipse_outline", "ellipse_sdf", "ellipsoid",
    "ellipsoid_sdf", "rounded_box", "rounded_polygon", "rounded_polygon_outline",
    "superellipse", "superellipse_outline", "superquadric", "three_disk_clump",
    "three_disk_clump_outline",
    "from_implicit", "from_mesh", "icosphere", "mesh_moments", "mesh_sdf", "to_mesh",
    "from_outline", "outline_of", "polygon_moments", "polygon_sdf",
]
