"""egomono4d.geometry: camera models, rigid/similarity transforms, point-set fits, windows, flying pixels.

Torch only; every function batches over leading dims, accepts float32 and float64 and is
differentiable. Conventions (camera-to-world poses, pixel centres at i + 0.5, normalized vs pixel
intrinsics, xy order) are in docs/conventions.md and in each docstring.
"""

from .alignment import RigidFit, Sim3Fit, weighted_procrustes, weighted_umeyama
from .camera import (
    crop_intrinsics,
    denormalize_intrinsics,
    normalize_intrinsics,
    pixel_grid,
    project,
    resize_intrinsics,
    unproject,
)
from .finite import all_finite
from .flying import depth_gradient_magnitude, flying_pixel_mask
from .sampling import sample_bilinear
from .transforms import (
    axis_angle_to_rotation,
    chain_relative_poses,
    decompose_sim3,
    invert_transform,
    make_transform,
    orthonormalize_rotation,
    relative_pose,
    transform_points,
)
from .windows import plan_windows

__all__ = [
    "RigidFit",
    "Sim3Fit",
    "all_finite",
    "axis_angle_to_rotation",
    "chain_relative_poses",
    "crop_intrinsics",
    "decompose_sim3",
    "denormalize_intrinsics",
    "depth_gradient_magnitude",
    "flying_pixel_mask",
    "invert_transform",
    "make_transform",
    "normalize_intrinsics",
    "orthonormalize_rotation",
    "pixel_grid",
    "plan_windows",
    "project",
    "relative_pose",
    "resize_intrinsics",
    "sample_bilinear",
    "transform_points",
    "unproject",
    "weighted_procrustes",
    "weighted_umeyama",
]
