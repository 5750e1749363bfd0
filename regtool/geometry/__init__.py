"""Pure geometry functions: SE(3), weighted SVD, sampling, normals, reference frames.

Re-exported here: ``se3`` and ``kabsch`` (numpy; torch only inside ``weighted_svd_torch``).
Import the others from their modules: ``sampling`` (FPS, voxel, seeded random), ``normals``
(camera-facing normals), ``frames`` (torch: GRF/LRF, k-NN, mean spacing).
"""
from regtool.geometry.kabsch import weighted_kabsch, weighted_svd_torch
from regtool.geometry.se3 import (
    check_transform,
    invert_transform,
    make_transform,
    random_rotation,
    rotation_angle_deg,
    rotation_error_deg,
    transform_points,
    translation_error,
)

__all__ = [
    "check_transform", "invert_transform", "make_transform", "random_rotation",
    "rotation_angle_deg", "rotation_error_deg", "transform_points", "translation_error",
    "weighted_kabsch", "weighted_svd_torch",
]
