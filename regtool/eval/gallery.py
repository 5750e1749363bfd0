"""Failure gallery images: the query image with the object's contour under the GT pose (green)
and under the estimated pose (magenta), cropped around both."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from regtool.viz.overlay import EST_COLOUR, GT_COLOUR, draw_contours, grey_rgb, pose_mask


def overlay_image(pair, T_est: np.ndarray, mesh=None, margin_px: int = 24) -> np.ndarray:
    """(h, w, 3) uint8 crop of the query image with GT (green) and estimated (magenta) contours."""
    query = pair.query
    shape = (query.height, query.width)
    gt = pose_mask(pair.T_query_m2c, query.K, shape, pair.model_points, mesh)
    est = pose_mask(T_est, query.K, shape, pair.model_points, mesh)
    img = draw_contours(grey_rgb(query), [gt, est], [GT_COLOUR, EST_COLOUR])
    rows, cols = np.nonzero(gt | est)
    if len(rows) == 0:
        return img
    y0, y1 = max(rows.min() - margin_px, 0), min(rows.max() + margin_px + 1, shape[0])
    x0, x1 = max(cols.min() - margin_px, 0), min(cols.max() + margin_px + 1, shape[1])
    return img[y0:y1, x0:x1]


def write_overlay(path, pair, T_est: np.ndarray, mesh=None) -> Path:
    """Write ``overlay_image`` as a PNG at ``path``."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(overlay_image(pair, T_est, mesh), cv2.COLOR_RGB2BGR))
    return path
