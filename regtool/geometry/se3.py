"""SE(3) helpers on (4, 4) float64 homogeneous matrices.

Convention everywhere in regtool: points are (N, 3) row vectors and a transform T = [R | t]
acts as ``P_out = P_in @ R.T + t`` (one point: ``p_out = R @ p_in + t``).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from regtool.errors import InputError


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) float64 transform."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform, computed as [R^T | -R^T t]."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply (4, 4) T to (N, 3) points: ``points @ R.T + t``."""
    T = np.asarray(T, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def rotation_angle_deg(R: np.ndarray) -> float:
    """Geodesic angle of a (3, 3) rotation, degrees in [0, 180]."""
    cos = (np.trace(np.asarray(R)[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic distance between two (3, 3) rotations (or (4, 4) transforms), degrees."""
    R_est = np.asarray(R_est)[:3, :3]
    R_gt = np.asarray(R_gt)[:3, :3]
    return rotation_angle_deg(R_est @ R_gt.T)


def translation_error(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Euclidean distance between the translations of two (4, 4) transforms (their units)."""
    return float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_gt)[:3, 3]))


def rotations_about_axis(axis: np.ndarray, angles_rad) -> np.ndarray:
    """unit axis (3,), angles (C,) radians -> (C, 3, 3) right-handed rotations about the axis."""
    angles = np.atleast_1d(np.asarray(angles_rad, dtype=np.float64))
    return Rotation.from_rotvec(angles[:, None] * np.asarray(axis, dtype=np.float64)[None]).as_matrix()


def random_rotation(rng: np.random.Generator, max_angle_deg: float | None = None,
                    min_angle_deg: float = 0.0) -> np.ndarray:
    """(3, 3) rotation: uniform on SO(3), or a uniform axis with angle uniform in [min, max] deg."""
    if max_angle_deg is None:
        return Rotation.random(random_state=rng.integers(2**31)).as_matrix()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(min_angle_deg, max_angle_deg))
    return Rotation.from_rotvec(axis * angle).as_matrix()


def orthonormality_error(R: np.ndarray) -> float:
    """max |R R^T - I| of a (3, 3) matrix (or the rotation block of a (4, 4) transform)."""
    R = np.asarray(R, dtype=np.float64)[:3, :3]
    return float(np.abs(R @ R.T - np.eye(3)).max())


def project_to_rotation(T: np.ndarray) -> tuple[np.ndarray, float]:
    """Nearest rigid transform to a (4, 4) (or (3, 3)) matrix read from a file: its 3x3 block
    replaced by the nearest rotation in the Frobenius norm (SVD, U diag(1, 1, det) V^T), the rest
    kept, last row [0, 0, 0, 1]. Returns (the same shape, float64; deviation = max |R R^T - I| of
    the input). For ground truth at the boundary, once (BOP's cam_R_m2c deviate by up to 2e-3);
    poses users hand in keep the strict ``check_transform``."""
    M = np.asarray(T, dtype=np.float64)
    if M.shape not in ((4, 4), (3, 3)) or not np.all(np.isfinite(M)):
        raise InputError(f"pose: expected a finite (4, 4) or (3, 3) matrix, got shape {M.shape}")
    U, _, Vt = np.linalg.svd(M[:3, :3])
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ np.diag([1.0, 1.0, d]) @ Vt
    deviation = orthonormality_error(M)
    if M.shape == (3, 3):
        return R, deviation
    out = M.copy()
    out[:3, :3] = R
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out, deviation


def check_transform(T, name: str = "transformation") -> np.ndarray:
    """Validate a user-given rigid transform; return it as (4, 4) float64 or raise InputError."""
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected a (4, 4) numeric array, got {type(T).__name__}") from exc
    if T.shape != (4, 4):
        raise InputError(f"{name}: expected shape (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name}: contains NaN or inf")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise InputError(f"{name}: the upper-left 3x3 block is not a rotation matrix")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise InputError(f"{name}: the last row must be [0, 0, 0, 1]")
    return T


def distinct_poses(Ts: np.ndarray, n: int, min_rotation_deg: float, min_translation_m: float) -> np.ndarray:
    """Indices of up to ``n`` poses of Ts (M, 4, 4), taken in order (best first), each differing
    from every pose kept before it by more than ``min_rotation_deg`` (geodesic angle) OR by at
    least ``min_translation_m`` metres (translation distance). The one rule every selection of
    distinct candidates uses; callers choose the thresholds."""
    Ts = np.asarray(Ts, dtype=np.float64).reshape(-1, 4, 4)
    cos_min = np.cos(np.radians(float(min_rotation_deg)))
    kept: list[int] = []
    for i in range(len(Ts)):
        if len(kept) >= n:
            break
        if kept:
            K = Ts[kept]
            cos = (np.einsum("ij,kij->k", Ts[i, :3, :3], K[:, :3, :3]) - 1.0) / 2.0    # (trace(R K^T) - 1) / 2
            near = (cos > cos_min) & (np.linalg.norm(K[:, :3, 3] - Ts[i, :3, 3], axis=1) < min_translation_m)
            if near.any():
                continue
        kept.append(i)
    return np.asarray(kept, dtype=np.int64)

