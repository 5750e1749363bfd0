"""Point-to-plane ICP restricted to the motions of an object resting on a plane: a turn about the
plane's normal and a shift along the plane (3 degrees of freedom; or the shift alone, 2).

For a bottle or a can standing on a table the full 6-DoF point-to-plane step is ill-conditioned
(one partial view hardly constrains a turn about its axis, and a Gauss-Newton step can throw the
pose off the table); with the tilt and the height held by the plane, the remaining unknowns are
well posed. All hypotheses run at once (one k-d tree query per iteration).

Frames: ``src`` query camera, ``dst`` and the plane reference camera; poses T_ref_from_query.
"""
from __future__ import annotations

import numpy as np

from regtool.geometry.se3 import rotations_about_axis


def plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """unit normal (3,) -> two unit vectors (3,) spanning the plane, right-handed with it."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


def support_icp(src: np.ndarray, dst_tree, dst_normals: np.ndarray, poses: np.ndarray, normal: np.ndarray,
                max_distance: float, iterations: int, turn: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """src (N, 3) query points; dst_tree a scipy cKDTree of the reference points (M, 3) with unit
    normals dst_normals (M, 3); poses (C, 4, 4) starting T_ref_from_query; normal (3,) the
    reference plane's unit normal; correspondences within ``max_distance`` m. Each iteration
    moves every pose by the least-squares turn about ``normal`` (through its matched points'
    centroid; none when ``turn`` is False) and shift along the plane.
    -> (poses (C, 4, 4), inlier fraction (C,) of src within max_distance at the end)."""
    poses = np.array(poses, dtype=np.float64, copy=True)
    C, N = len(poses), len(src)
    basis = np.stack(plane_basis(normal))                                                 # (2, 3)
    # per reference point: n_q x normal (the turn's column is (x - c) . (n_q x normal)) and n_q
    # along the plane's two directions (the shift's columns)
    ref_turn, ref_shift = np.cross(dst_normals, normal), dst_normals @ basis.T            # (M, 3), (M, 2)
    for _ in range(iterations):
        x = src @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]             # (C, N, 3)
        dist, idx = dst_tree.query(x.reshape(-1, 3), distance_upper_bound=max_distance)
        found = np.isfinite(dist).reshape(C, N)
        idx = np.where(found.ravel(), idx, 0).reshape(C, N)
        weight = found.astype(np.float64)
        residual = ((x - dst_tree.data[idx]) * dst_normals[idx]).sum(axis=-1) * weight
        centre = (weight[:, None] @ x)[:, 0] / np.maximum(weight.sum(axis=1), 1.0)[:, None]
        J = ref_shift[idx]
        if turn:
            J = np.concatenate([((x - centre[:, None]) * ref_turn[idx]).sum(axis=-1)[..., None], J], axis=-1)
        J *= weight[..., None]                                                            # (C, N, D)
        Jt = J.transpose(0, 2, 1)
        step = np.linalg.solve(Jt @ J + 1e-9 * np.eye(J.shape[-1]), -(Jt @ residual[..., None]))[..., 0]
        R = rotations_about_axis(normal, step[:, 0] if turn else np.zeros(C))              # (C, 3, 3)
        move = np.tile(np.eye(4), (C, 1, 1))
        move[:, :3, :3] = R
        move[:, :3, 3] = centre - (R @ centre[..., None])[..., 0] + step[:, -2:] @ basis
        poses = move @ poses
    x = src @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]
    dist, _ = dst_tree.query(x.reshape(-1, 3), distance_upper_bound=max_distance)
    return poses, np.isfinite(dist).reshape(C, N).mean(axis=1)
