"""Surface normals of camera-frame point clouds, oriented towards the camera.

The search radius is a fraction of the REFERENCE object's extent, so query and reference use the
same scale (a dilated query mask must not change it).
"""
from __future__ import annotations

import numpy as np

from regtool.errors import InputError

NORMAL_RADIUS_REL = 0.05   # default normal radius: 5% of the reference extent
NORMAL_MAX_NN = 30


def normal_radius(ref_extent: float, radius_rel: float = NORMAL_RADIUS_REL) -> float:
    """Normal search radius in metres: ``radius_rel`` x the reference extent (metres)."""
    if not (np.isfinite(ref_extent) and ref_extent > 0):
        raise InputError(f"ref_extent: expected a positive size in metres, got {ref_extent}")
    return float(radius_rel * ref_extent)


def estimate_normals_towards_camera(pcd, radius: float, max_nn: int = NORMAL_MAX_NN,
                                    camera_location=(0.0, 0.0, 0.0)):
    """Estimate normals in place on an Open3D PointCloud (camera frame, metres) from neighbours
    within ``radius`` metres (at most ``max_nn``), flipped to face ``camera_location`` (3,) metres.
    Returns the cloud. Clouds with fewer than 3 points get no normals (InputError)."""
    from regtool._o3d import o3d

    if len(pcd.points) < 3:
        raise InputError(f"points: {len(pcd.points)} points; normals need at least 3")
    if not (np.isfinite(radius) and radius > 0):
        raise InputError(f"radius: expected a positive distance in metres, got {radius}")
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_nn)))
    pcd.orient_normals_towards_camera_location(np.asarray(camera_location, dtype=np.float64))
    return pcd


def normals_towards_camera(points, radius: float, max_nn: int = NORMAL_MAX_NN,
                           camera_location=(0.0, 0.0, 0.0)) -> np.ndarray:
    """points (N, 3) metres, camera frame -> (N, 3) unit normals facing ``camera_location``."""
    from regtool._o3d import o3d

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points: expected an (N, 3) array, got shape {points.shape}")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    estimate_normals_towards_camera(pcd, radius, max_nn, camera_location)
    return np.asarray(pcd.normals).copy()


def downsample_with_normals(pcd, voxel: float, radius: float, max_nn: int = NORMAL_MAX_NN):
    """Open3D PointCloud (camera frame, metres) -> voxel-grid average (cell ``voxel`` m) with unit
    normals: the cloud's own normals averaged when it has them, else estimated within ``radius`` m
    and oriented towards the camera at the origin. The input cloud is not modified."""
    from regtool.geometry.sampling import voxel_downsample

    down = voxel_downsample(pcd, voxel)
    if not down.has_normals() and len(down.points) >= 3:
        estimate_normals_towards_camera(down, radius, max_nn)
    return down
