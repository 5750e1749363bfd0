"""Pinhole camera geometry: image pixels with depth -> camera-frame points (metres), and the
pixel box of a mask."""
from __future__ import annotations

import numpy as np


def mask_bounds(mask: np.ndarray, grow: int = 0) -> tuple[int, int, int, int] | None:
    """mask (H, W) bool -> (r0, r1, c0, c1): the rows r0..r1-1 and columns c0..c1-1 of its
    bounding box grown by ``grow`` pixels on every side and clipped to the image; None if empty.
    Row and column any() instead of the mask's nonzero pixels: a pass over the image, no index lists."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return None
    return (int(max(rows[0] - grow, 0)), int(min(rows[-1] + 1 + grow, mask.shape[0])),
            int(max(cols[0] - grow, 0)), int(min(cols[-1] + 1 + grow, mask.shape[1])))


def backproject(depth_m: np.ndarray, K: np.ndarray, select: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-project selected pixels. depth_m (H, W) metres, K (3, 3), select (H, W) bool ->
    (points (N, 3) metres camera frame, pixels (N, 2) (u, v) of pixel centres' integer coords)."""
    v, u = np.nonzero(select)
    z = depth_m[v, u]
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1), np.stack([u, v], axis=1).astype(np.float64)
