"""The plane an object rests on (a table, a shelf, the floor), seen around its mask in one view.

An object that rests on a surface in two captures, on the same face, turned between them, has
one direction in common: the surface normal. ``estimate_support_plane`` finds that surface in the
depth just outside the object's mask (a ring as wide as ``RING_REL`` x the mask's box), by a
seeded RANSAC plane fit, and keeps it only where the object stands on it: most of the ring on
the plane, the object's points above it, its lowest ones within ``MAX_CONTACT_REL`` x its extent
of it (an occluded bottom passes). Frames: camera, metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from regtool.geometry.camera import backproject

RING_REL = 0.5            # ring width around the mask, x the larger side of the mask's box
GAP_REL = 0.05            # pixels this close to the mask (x the box side) are left out: its edge
MAX_RING_POINTS = 4000    # ring points the fit samples (seeded), at most
RANSAC_ITERATIONS = 200
INLIER_DEPTH_REL = 0.01   # plane inlier distance, x the ring's median depth (sensor noise grows with depth)
MIN_RING_POINTS = 200
MIN_INLIER_FRACTION = 0.4     # of the ring's points, on the plane
MAX_BELOW_FRACTION = 0.1      # of the object's points, more than the inlier distance below the plane
MAX_CONTACT_REL = 1.0         # the lowest object points (5th percentile) at most this x its extent above: occluded bottoms pass


@dataclass(frozen=True)
class SupportPlane:
    """normal (3,) unit, pointing from the plane towards the object; offset (m): points x of the
    plane satisfy normal . x + offset = 0; inlier_fraction of the ring's points on it."""

    normal: np.ndarray
    offset: float
    inlier_fraction: float

    def height(self, points: np.ndarray) -> np.ndarray:
        """points (N, 3) metres -> (N,) signed distances above the plane (m)."""
        return points @ self.normal + self.offset


def _ring_points(depth_m: np.ndarray, mask: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points of valid depth in the ring around ``mask``."""
    rows, cols = np.nonzero(mask)
    side = max(int(rows.max() - rows.min()), int(cols.max() - cols.min()), 1)
    to_mask = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)     # px to the nearest mask pixel
    ring = (to_mask > max(1.0, GAP_REL * side)) & (to_mask <= RING_REL * side) & np.isfinite(depth_m) & (depth_m > 0)
    return backproject(depth_m, K, ring)[0]


def sample_points(points: np.ndarray, max_points: int, seed: int) -> np.ndarray:
    """points (N, 3) -> all of them where N <= max_points, else max_points of them drawn without
    replacement (seeded; in the order drawn)."""
    if len(points) <= max_points:
        return points
    return points[np.random.default_rng(seed).choice(len(points), max_points, replace=False)]


def fit_plane_ransac(points: np.ndarray, threshold: float, iterations: int, seed: int) -> tuple[np.ndarray, float, np.ndarray]:
    """points (N >= 3, 3) -> (unit normal (3,), offset, inlier mask (N,)) of the plane with most
    points within ``threshold`` m (seeded 3-point samples), refitted to its inliers by least squares."""
    rng = np.random.default_rng(seed)
    triples = points[rng.integers(0, len(points), size=(iterations, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    length = np.linalg.norm(normals, axis=1)
    good = length > 1e-12
    if not good.any():
        return np.array([0.0, 0.0, 1.0]), 0.0, np.zeros(len(points), bool)
    normals = normals[good] / length[good, None]
    offsets = -np.einsum("ij,ij->i", normals, triples[good, 0])
    counts = (np.abs(points @ normals.T + offsets) < threshold).sum(axis=0)
    best = int(np.argmax(counts))
    inliers = np.abs(points @ normals[best] + offsets[best]) < threshold
    centre = points[inliers].mean(axis=0)
    normal = np.linalg.svd(points[inliers] - centre, full_matrices=False)[2][-1]
    inliers = np.abs((points - centre) @ normal) < threshold
    return normal, float(-normal @ centre), inliers


def estimate_support_plane(view, seed: int = 0) -> SupportPlane | None:
    """PreparedView with depth_m (H, W) metres, mask (H, W) bool, K and points (N, 3) (the
    object's, camera frame) -> the SupportPlane the object rests on, or None (no such plane:
    point-cloud input, too little depth around the mask, no dominant plane, or the object not
    standing on it)."""
    if view.depth_m is None or view.mask is None or view.K is None or not view.mask.any():
        return None
    ring = _ring_points(view.depth_m, view.mask, view.K)
    if len(ring) < MIN_RING_POINTS:
        return None
    ring = sample_points(ring, MAX_RING_POINTS, seed)
    threshold = INLIER_DEPTH_REL * float(np.median(ring[:, 2]))
    normal, offset, inliers = fit_plane_ransac(ring, threshold, RANSAC_ITERATIONS, seed)
    fraction = float(inliers.mean())
    if fraction < MIN_INLIER_FRACTION:
        return None
    heights = view.points @ normal + offset
    if np.median(heights) < 0:
        normal, offset, heights = -normal, -offset, -heights
    if np.mean(heights < -threshold) > MAX_BELOW_FRACTION \
            or np.percentile(heights, 5) > MAX_CONTACT_REL * view.extent + threshold:
        return None
    return SupportPlane(normal=normal, offset=offset, inlier_fraction=fraction)
