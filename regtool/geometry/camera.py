"""Pinhole camera geometry: image pixels with depth -> camera-frame points (metres)."""
from __future__ import annotations

import numpy as np


def backproject(depth_m: np.ndarray, K: np.ndarray, select: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-project selected pixels. depth_m (H, W) metres, K (3, 3), select (H, W) bool ->
    (points (N, 3) metres camera frame, pixels (N, 2) (u, v) of pixel centres' integer coords)."""
    v, u = np.nonzero(select)
    z = depth_m[v, u]
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1), np.stack([u, v], axis=1).astype(np.float64)
