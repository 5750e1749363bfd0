"""Pose error functions (BOP'19 and PoseCNN conventions), one pose pair at a time.

Every ``T_*`` is a (4, 4) object-to-camera pose in metres (model frame -> camera frame, applied as
``P_cam = P_model @ R.T + t``). ``model_points`` are (M, 3) metres in the model frame.
``symmetries`` is an (S, 4, 4) array of model-frame symmetry transforms with the identity included
(``None`` means "no symmetry"); symmetry-aware errors are the minimum over ``T_gt @ S_i``, as
bop_toolkit does. Errors are metres (MSSD, ADD, ADD-S, translation), pixels (MSPD), degrees
(rotation) or a fraction in [0, 1] (VSD).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from regtool.errors import InputError
from regtool.geometry.se3 import rotation_angle_deg, transform_points

VSD_DELTA_M = 0.015
VSD_TAUS = np.arange(0.05, 0.51, 0.05)          # misalignment tolerance, fraction of diameter


def _as_pose(T, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise InputError(f"{name}: expected a (4, 4) pose, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name}: contains NaN or inf")
    return T


def _as_points(points, name: str = "model_points") -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InputError(f"{name}: expected a non-empty (M, 3) array, got shape {points.shape}")
    return points


def as_symmetries(symmetries) -> np.ndarray:
    """(S, 4, 4) float64 model-frame symmetries; ``None`` or empty -> the identity alone."""
    if symmetries is None:
        return np.eye(4)[None]
    sym = np.asarray(symmetries, dtype=np.float64)
    if sym.ndim == 2:
        sym = sym[None]
    if sym.ndim != 3 or sym.shape[1:] != (4, 4):
        raise InputError(f"symmetries: expected an (S, 4, 4) array, got shape {sym.shape}")
    if len(sym) == 0:
        return np.eye(4)[None]
    return sym


def is_symmetric(symmetries) -> bool:
    """True when ``symmetries`` holds a transform other than the identity."""
    sym = as_symmetries(symmetries)
    return bool(np.any(np.abs(sym - np.eye(4)).reshape(len(sym), -1).max(axis=1) > 1e-9))


def _gt_poses_under_symmetries(T_gt: np.ndarray, symmetries) -> np.ndarray:
    """(S, 4, 4) poses T_gt @ S_i: the ground truth as seen through each symmetry."""
    return np.einsum("ij,sjk->sik", T_gt, as_symmetries(symmetries))


def mssd(T_est, T_gt, model_points, symmetries=None) -> float:
    """Maximum Symmetry-aware Surface Distance, metres.

    ``min_S max_p || T_est p - T_gt S p ||`` over (M, 3) model points p (metres, model frame).
    """
    T_est, T_gt = _as_pose(T_est, "T_est"), _as_pose(T_gt, "T_gt")
    pts = _as_points(model_points)
    pts_est = transform_points(T_est, pts)
    best = np.inf
    for T_gt_sym in _gt_poses_under_symmetries(T_gt, symmetries):
        best = min(best, float(np.linalg.norm(pts_est - transform_points(T_gt_sym, pts), axis=1).max()))
    return best


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame metres -> (N, 2) pixels (u = column, v = row), pinhole K (3, 3)."""
    uvw = points_cam @ np.asarray(K, dtype=np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


def mspd(T_est, T_gt, model_points, K, symmetries=None) -> float:
    """Maximum Symmetry-aware Projection Distance, pixels (not yet scaled by 640 / width).

    ``min_S max_p || proj(K, T_est p) - proj(K, T_gt S p) ||`` with K (3, 3) the camera intrinsics.
    """
    T_est, T_gt = _as_pose(T_est, "T_est"), _as_pose(T_gt, "T_gt")
    pts = _as_points(model_points)
    K = np.asarray(K, dtype=np.float64)
    uv_est = project(transform_points(T_est, pts), K)
    best = np.inf
    for T_gt_sym in _gt_poses_under_symmetries(T_gt, symmetries):
        uv_gt = project(transform_points(T_gt_sym, pts), K)
        best = min(best, float(np.linalg.norm(uv_est - uv_gt, axis=1).max()))
    return best


def add(T_est, T_gt, model_points) -> float:
    """ADD (Hinterstoisser): mean distance between corresponding model points, metres."""
    T_est, T_gt = _as_pose(T_est, "T_est"), _as_pose(T_gt, "T_gt")
    pts = _as_points(model_points)
    return float(np.linalg.norm(transform_points(T_est, pts) - transform_points(T_gt, pts), axis=1).mean())


def adds(T_est, T_gt, model_points) -> float:
    """ADD-S: mean distance from each GT-posed model point to the closest estimated one, metres
    (bop_toolkit's ``adi`` direction)."""
    T_est, T_gt = _as_pose(T_est, "T_est"), _as_pose(T_gt, "T_gt")
    pts = _as_points(model_points)
    dist, _ = cKDTree(transform_points(T_est, pts)).query(transform_points(T_gt, pts), k=1)
    return float(dist.mean())


def add_or_adds(T_est, T_gt, model_points, symmetric: bool) -> float:
    """ADD(-S): ADD-S for symmetric objects, ADD otherwise; metres."""
    return adds(T_est, T_gt, model_points) if symmetric else add(T_est, T_gt, model_points)


def rotation_error(T_est, T_gt, symmetries=None) -> float:
    """Geodesic rotation error in degrees, the minimum over ``R_gt @ R_S`` of the symmetries."""
    T_est, T_gt = _as_pose(T_est, "T_est"), _as_pose(T_gt, "T_gt")
    R_est = T_est[:3, :3]
    return min(rotation_angle_deg(R_est @ T_sym[:3, :3].T)
               for T_sym in _gt_poses_under_symmetries(T_gt, symmetries))


def translation_error(T_est, T_gt) -> float:
    """Distance between the model origins under both poses, metres."""
    T_est, T_gt = _as_pose(T_est, "T_est"), _as_pose(T_gt, "T_gt")
    return float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


# ---------------------------------------------------------------------------------------------
# VSD
# ---------------------------------------------------------------------------------------------

def depth_to_distance(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) depth along the optical axis -> (H, W) distance from the camera centre, metres.

    ``dist(u, v) = depth * sqrt(((u - cx) / fx)^2 + ((v - cy) / fy)^2 + 1)``; 0 stays 0.
    """
    depth_m = np.asarray(depth_m, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    h, w = depth_m.shape
    x = (np.arange(w) - K[0, 2]) / K[0, 0]
    y = (np.arange(h) - K[1, 2]) / K[1, 1]
    return depth_m * np.sqrt(x[None, :] ** 2 + y[:, None] ** 2 + 1.0)


def visibility_mask(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    """(H, W) bool, BOP'19: the model surface is visible where it is at most ``delta`` (metres)
    behind the test surface, or where the test depth is missing (0); only where the model renders."""
    not_occluded = (dist_model - dist_test <= delta) | (dist_test == 0)
    return not_occluded & (dist_model > 0)


def vsd_from_depths(depth_est, depth_gt, depth_test, K, diameter: float,
                    delta: float = VSD_DELTA_M, taus=VSD_TAUS) -> np.ndarray:
    """Visible Surface Discrepancy (BOP'19, step cost), one value per tau, from depth images.

    depth_est, depth_gt: (H, W) metres, the model rendered under the estimated and the GT pose
    (0 where the model does not project); depth_test: (H, W) metres, the observed depth (0, NaN or
    inf = missing, which counts as visible); K (3, 3); diameter metres; delta metres; taus are
    fractions of the diameter. Returns (len(taus),) errors in [0, 1].
    """
    depth_test = np.nan_to_num(np.asarray(depth_test, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    depth_test[depth_test < 0] = 0.0
    shapes = {np.shape(depth_est), np.shape(depth_gt), depth_test.shape}
    if len(shapes) != 1:
        raise InputError(f"vsd: depth_est, depth_gt and depth_test must have one shape, got {shapes}")
    if not diameter > 0:
        raise InputError(f"diameter: expected a positive length in metres, got {diameter}")
    dist_test = depth_to_distance(depth_test, K)
    dist_gt = depth_to_distance(depth_gt, K)
    dist_est = depth_to_distance(depth_est, K)
    visib_gt = visibility_mask(dist_test, dist_gt, delta)
    visib_est = visibility_mask(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))
    inter = visib_gt & visib_est
    union_count = int((visib_gt | visib_est).sum())
    taus = np.atleast_1d(np.asarray(taus, dtype=np.float64))
    if union_count == 0:
        return np.ones(len(taus))
    complement_count = union_count - int(inter.sum())
    dists = np.abs(dist_gt[inter] - dist_est[inter]) / diameter
    return np.array([((dists >= tau).sum() + complement_count) / union_count for tau in taus])


def vsd(T_est, T_gt, mesh, depth_test, K, diameter: float, delta: float = VSD_DELTA_M,
        taus=VSD_TAUS, depth_gt=None) -> np.ndarray:
    """Visible Surface Discrepancy (BOP'19), one value in [0, 1] per tau.

    mesh: open3d TriangleMesh in metres, model frame; depth_test: (H, W) metres observed depth of
    the test image (0 = missing); K (3, 3) of that image; diameter metres; delta = 15 mm; taus =
    0.05..0.5 (fractions of the diameter). The model is rendered under both poses with
    ``regtool.data.render.render_depth``; pass ``depth_gt`` to reuse a GT rendering.
    """
    from regtool.data.render import render_depth

    T_est, T_gt = _as_pose(T_est, "T_est"), _as_pose(T_gt, "T_gt")
    depth_test = np.asarray(depth_test, dtype=np.float64)
    h, w = depth_test.shape
    depth_est = render_depth(mesh, T_est, K, w, h)
    if depth_gt is None:
        depth_gt = render_depth(mesh, T_gt, K, w, h)
    return vsd_from_depths(depth_est, depth_gt, depth_test, K, diameter, delta, taus)


# ---------------------------------------------------------------------------------------------
# Symmetries from BOP models_info.json
# ---------------------------------------------------------------------------------------------

def symmetries_from_models_info(info: dict, max_sym_disc_step: float = 0.01,
                                length_scale: float = 0.001) -> np.ndarray:
    """(S, 4, 4) model-frame symmetries (metres, identity first) of one object from its BOP
    ``models_info.json`` entry.

    Discrete symmetries ("symmetries_discrete": flat 4x4, translation in model units) are taken as
    given; a continuous one ("symmetries_continuous": axis, offset in model units) is discretised
    into ``ceil(pi / max_sym_disc_step)`` rotations about the axis through the offset, so a point on
    the rim moves at most ``max_sym_disc_step`` x diameter per step (bop_toolkit's rule). Unlike
    bop_toolkit, the identity is always included. ``length_scale`` converts model units to metres
    (0.001 for BOP millimetres). The expansion is ``regtool.data.symmetry.symmetry_transforms``.
    """
    from regtool.data.symmetry import symmetry_transforms

    discrete = []
    for flat in info.get("symmetries_discrete", []) or []:
        S = np.asarray(flat, dtype=np.float64).reshape(4, 4).copy()
        S[:3, 3] *= length_scale
        discrete.append(S)
    continuous = [{"axis": np.asarray(c["axis"], dtype=np.float64),
                   "offset": np.asarray(c.get("offset", [0.0, 0.0, 0.0]), dtype=np.float64) * length_scale}
                  for c in info.get("symmetries_continuous", []) or []]
    return symmetry_transforms(discrete, continuous, max_step_rad=max_sym_disc_step)


def load_models_info(path) -> dict[str, dict]:
    """Read a BOP ``models_info.json``: object id (as str) -> its entry (diameter in model units)."""
    import json
    from pathlib import Path

    with open(Path(path)) as f:
        return {str(k): v for k, v in json.load(f).items()}
