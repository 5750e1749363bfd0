"""Contour overlays of poses on an RGB image (the masks come from projected points)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

GT_COLOUR = (0, 255, 0)
EST_COLOUR = (255, 0, 255)


def project_points(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """points_cam (N, 3) metres, camera frame, K (3, 3) -> (N, 2) pixels (u, v); points behind
    the camera get NaN."""
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * points_cam[:, 0] / z + K[0, 2]
        v = K[1, 1] * points_cam[:, 1] / z + K[1, 2]
    uv = np.stack([u, v], axis=1)
    uv[z <= 1e-6] = np.nan
    return uv


def splat_mask(uv: np.ndarray, shape: tuple[int, int], radius_px: int = 3) -> np.ndarray:
    """(N, 2) pixels -> (H, W) bool silhouette: points splatted, then closed with a disc."""
    import cv2

    H, W = shape
    mask = np.zeros((H, W), np.uint8)
    ok = np.all(np.isfinite(uv), axis=1)
    px = np.round(uv[ok]).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    mask[px[inside, 1], px[inside, 0]] = 1
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))
    return cv2.morphologyEx(cv2.dilate(mask, k), cv2.MORPH_CLOSE, k) > 0


def draw_contours(rgb: np.ndarray, masks: list[np.ndarray], colours: list[tuple[int, int, int]],
                  thickness: int = 2) -> np.ndarray:
    """Copy of rgb (H, W, 3) uint8 with each mask's outer contour drawn in its RGB colour."""
    import cv2

    out = np.ascontiguousarray(rgb.copy())
    for mask, colour in zip(masks, colours):
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, tuple(int(c) for c in colour), thickness)
    return out


def pose_mask(T_m2c: np.ndarray, K: np.ndarray, shape: tuple[int, int], model_points: np.ndarray,
              mesh=None) -> np.ndarray:
    """(H, W) bool silhouette of the object under the (4, 4) object-to-camera pose (metres): the
    rendered mesh when given, else the splatted (M, 3) model points (model frame)."""
    from regtool.geometry.se3 import transform_points

    if mesh is not None:
        from regtool.data.render import render_depth

        return render_depth(mesh, T_m2c, K, shape[1], shape[0]) > 0
    return splat_mask(project_points(transform_points(T_m2c, model_points), K), shape)


def pose_overlay(rgb: np.ndarray, K: np.ndarray, model_points: np.ndarray, T_est: np.ndarray,
                 T_gt: np.ndarray | None = None) -> np.ndarray:
    """Contours of model_points (M, 3) metres (model frame) under the estimated object-to-camera
    pose (magenta) and the ground truth (green) on rgb (H, W, 3) uint8."""
    shape = rgb.shape[:2]
    poses = ([(T_gt, GT_COLOUR)] if T_gt is not None else []) + [(T_est, EST_COLOUR)]
    masks = [pose_mask(T, K, shape, model_points) for T, _ in poses]
    return draw_contours(rgb, masks, [colour for _, colour in poses])


def grey_rgb(obs) -> np.ndarray:
    """The observation's RGB, or its depth as a grey image when it has none."""
    if obs.rgb is not None:
        return obs.rgb
    d = obs.depth_m
    g = np.zeros(d.shape, np.uint8)
    if d.max() > 0:
        g = (255 * (1 - d / d.max())).astype(np.uint8) * (d > 0)
    return np.repeat(g[..., None], 3, axis=2)


def transferred_mask_overlay(query, ref, T_ref_from_query: np.ndarray, path=None) -> np.ndarray:
    """The reference's masked points moved into the query camera by inv(T_ref_from_query) and
    projected: their contour (magenta) beside the query's own mask (green), on the query image.
    Writes a PNG when ``path`` is given; returns the (H, W, 3) uint8 image."""
    import cv2

    from regtool.geometry.se3 import invert_transform, transform_points

    ref_points = np.asarray(ref.to_point_cloud().points)
    pts_query = transform_points(invert_transform(T_ref_from_query), ref_points)
    shape = (query.height, query.width)
    transferred = splat_mask(project_points(pts_query, query.K), shape)
    img = draw_contours(grey_rgb(query), [query.mask, transferred], [GT_COLOUR, EST_COLOUR])
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return img
