"""Object masks for users without a segmenter: a mask from a 2D box and the depth.

The dominant plane (table, wall) is fitted on a ring of pixels AROUND the box, where the object
is not; box pixels on or behind that plane are dropped, depth edges cut the rest into pieces, and
the largest piece is the object. GrabCut (OpenCV) can refine the boundary with colour.
"""
from __future__ import annotations

import numpy as np

from regtool.errors import InputError
from regtool.geometry.camera import backproject
from regtool.geometry.support_plane import MAX_RING_POINTS, fit_plane_ransac, sample_points
from regtool.preprocess import depth_edge_mask

RANSAC_ITERATIONS = 300


def _check_box(box, width: int, height: int) -> tuple[int, int, int, int]:
    try:
        x0, y0, x1, y1 = (int(round(float(v))) for v in box)
    except (TypeError, ValueError) as exc:
        raise InputError(f"box: expected (x0, y0, x1, y1) pixels, got {box!r}") from exc
    x0, y0 = max(0, x0), max(0, y0)
    x1, y1 = min(width, x1), min(height, y1)
    if x1 - x0 < 4 or y1 - y0 < 4:
        raise InputError(f"box: ({x0}, {y0}, {x1}, {y1}) is empty or smaller than 4 px inside the {width}x{height} image")
    return x0, y0, x1, y1


def mask_from_box(obs, box, grabcut: bool = False, ring_rel: float = 0.15,
                  plane_threshold_rel: float = 0.01, seed: int = 0) -> np.ndarray:
    """(H, W) bool object mask from a box (x0, y0, x1, y1) in pixels and the observation's depth.

    ring_rel: width of the plane-fitting ring around the box, a fraction of the box size.
    plane_threshold_rel: plane inlier distance as a fraction of the median depth (1% of 0.8 m
    = 8 mm). grabcut: refine with OpenCV GrabCut on the RGB (needs obs.rgb).
    """
    H, W = obs.height, obs.width
    x0, y0, x1, y1 = _check_box(box, W, H)
    depth_m = obs.depth_m
    valid = depth_m > 0
    in_box = np.zeros((H, W), bool)
    in_box[y0:y1, x0:x1] = True
    if (valid & in_box).sum() < 30:
        raise InputError("box: fewer than 30 pixels with valid depth inside the box")
    z_med = float(np.median(depth_m[valid & in_box]))
    threshold = plane_threshold_rel * z_med

    mx, my = max(2, int(ring_rel * (x1 - x0))), max(2, int(ring_rel * (y1 - y0)))
    outer = np.zeros((H, W), bool)
    outer[max(0, y0 - my):min(H, y1 + my), max(0, x0 - mx):min(W, x1 + mx)] = True
    ring = outer & ~in_box & valid
    keep = valid & in_box
    if ring.sum() >= 30:
        ring_pts, _ = backproject(depth_m, obs.K, ring)
        ring_pts = sample_points(ring_pts, MAX_RING_POINTS, seed)
        normal, offset, inliers = fit_plane_ransac(ring_pts, threshold, RANSAC_ITERATIONS, seed)
        if inliers.mean() > 0.3:
            plane = np.append(normal, offset)
            if plane[3] < 0:      # orient the normal towards the camera (origin on the + side)
                plane = -plane
            box_pts, box_px = backproject(depth_m, obs.K, keep)
            signed = box_pts @ plane[:3] + plane[3]
            on_or_behind = signed < threshold
            px = box_px[on_or_behind].astype(int)
            keep[px[:, 1], px[:, 0]] = False
    keep &= ~depth_edge_mask(depth_m, 0.03)
    mask = _largest_component(keep)
    if mask.sum() < 30:
        raise InputError("box: no object found in the box above the dominant plane")
    if grabcut:
        if obs.rgb is None:
            raise InputError("rgb: grabcut needs an RGB image")
        mask = _grabcut(obs.rgb, mask, (x0, y0, x1, y1))
    return mask


def _largest_component(mask: np.ndarray) -> np.ndarray:
    import cv2

    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    out = labels == best
    # fill the holes left by edge rejection inside the object
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    return cv2.morphologyEx(out.astype(np.uint8), cv2.MORPH_CLOSE, k) > 0


def _grabcut(rgb: np.ndarray, mask: np.ndarray, box) -> np.ndarray:
    """GrabCut on a crop around the box: outside the box is background, the mask's eroded core
    foreground, the rest of the box probable foreground/background."""
    import cv2

    x0, y0, x1, y1 = box
    H, W = mask.shape
    m = max(x1 - x0, y1 - y0) // 4 + 4
    cx0, cy0, cx1, cy1 = max(0, x0 - m), max(0, y0 - m), min(W, x1 + m), min(H, y1 + m)
    sub = mask[cy0:cy1, cx0:cx1]
    gc = np.full(sub.shape, cv2.GC_BGD, np.uint8)
    gc[y0 - cy0:y1 - cy0, x0 - cx0:x1 - cx0] = cv2.GC_PR_BGD
    gc[sub] = cv2.GC_PR_FGD
    gc[cv2.erode(sub.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0] = cv2.GC_FGD
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)
    crop = np.ascontiguousarray(rgb[cy0:cy1, cx0:cx1, ::-1])
    cv2.grabCut(crop, gc, None, bgd, fgd, 3, cv2.GC_INIT_WITH_MASK)
    out = np.zeros_like(mask)
    out[cy0:cy1, cx0:cx1] = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    return out if out.sum() >= 30 else mask
