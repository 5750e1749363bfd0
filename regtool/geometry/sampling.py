"""Point sampling: farthest point sampling (Open3D's), voxel grid and seeded random sampling.

FPS and random sampling take points (N, 3) float64 metres in any frame and return INDICES into
them, so colours, normals and pixels of the same points can be carried along; the voxel grid
averages an Open3D PointCloud.
"""
from __future__ import annotations

import numpy as np

from regtool.errors import InputError


def _as_points(points, name: str = "points") -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{name}: expected an (N, 3) array, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise InputError(f"{name}: contains NaN or inf")
    return points


def even_indices(n: int, max_points: int | None) -> np.ndarray:
    """(M,) int64: at most max_points evenly spaced indices into range(n), deterministic."""
    if max_points is None or n <= max_points:
        return np.arange(n)
    return np.linspace(0, n - 1, max_points).round().astype(np.int64)


def random_indices(n_points: int, n_samples: int, seed: int = 0) -> np.ndarray:
    """(min(n_samples, n_points),) int64 sorted indices drawn without replacement, seeded."""
    if n_samples >= n_points:
        return np.arange(n_points, dtype=np.int64)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_points, size=n_samples, replace=False)).astype(np.int64)


def farthest_point_indices(points, n_samples: int, seed: int = 0) -> np.ndarray:
    """(min(n_samples, N),) int64 indices of a farthest point sampling of points (N, 3).

    Open3D's ``farthest_point_down_sample`` does the work; the start point is drawn from ``seed``
    (deterministic). Each point carries its index as its colour's first channel, which Open3D
    copies with the chosen points: the indices come back exactly, without a search.
    """
    from regtool._o3d import o3d

    points = _as_points(points)
    n = len(points)
    if n_samples >= n:
        return np.arange(n, dtype=np.int64)
    if n_samples <= 0:
        raise InputError(f"n_samples: expected a positive count, got {n_samples}")
    start = int(np.random.default_rng(seed).integers(n))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    index_colour = np.zeros((n, 3))
    index_colour[:, 0] = np.arange(n)
    pcd.colors = o3d.utility.Vector3dVector(index_colour)
    sampled = pcd.farthest_point_down_sample(int(n_samples), start_index=start)
    return np.asarray(sampled.colors)[:, 0].astype(np.int64)


# Open3D's voxel grid indexes each axis with a C int: a cloud wider than this many cells is refused.
MAX_VOXEL_CELLS_PER_AXIS = 2**31 - 1


def check_voxel_grid(pcd, voxel: float) -> None:
    """InputError where Open3D cannot voxelise ``pcd`` (metres) at ``voxel`` metres: its widest
    axis spans more cells than the grid indexes (points far from the object: depth outliers)."""
    span = float(np.max(pcd.get_max_bound() - pcd.get_min_bound()))
    if span / float(voxel) >= MAX_VOXEL_CELLS_PER_AXIS:
        raise InputError(f"points: the cloud spans {span:.3g} m, more than Open3D's voxel grid holds at "
                         f"{voxel:.3g} m per cell; the depth has points far from the object (outliers): "
                         "keep the preprocessing gates on or clear such depth")


def voxel_downsample(pcd, voxel: float):
    """Open3D PointCloud (metres) -> its voxel-grid average with cell size ``voxel`` metres
    (colours and normals averaged too; normals renormalised). Open3D's ``voxel_down_sample``."""
    if not (np.isfinite(voxel) and voxel > 0):
        raise InputError(f"voxel: expected a positive size in metres, got {voxel}")
    if len(pcd.points) == 0:
        raise InputError("points: empty cloud, nothing to downsample")
    check_voxel_grid(pcd, voxel)
    down = pcd.voxel_down_sample(float(voxel))
    if down.has_normals():
        down.normalize_normals()
    return down
