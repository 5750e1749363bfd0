"""Fitness, coverage and inlier RMSE of candidate poses: nearest neighbours in 3-D, no cameras.

Used by ``regtool.register`` for ``res.fitness`` / ``res.inlier_rmse`` (Open3D's meaning) and by
the verifier as two of its terms. No ground truth.
"""
from __future__ import annotations

import numpy as np

from regtool.geometry.sampling import even_indices

FITNESS_THRESHOLD_REL = 0.02   # of the reference extent (DESIGN.md): the default inlier distance
FITNESS_VOXEL_REL = 0.01       # clouds are voxelised at this x the reference extent before scoring


class FitScorer:
    """Fitness, coverage and inlier RMSE of many candidate poses of one pair, on both clouds
    voxelised at 1% of the reference extent once (a k-d tree on each, no ground truth).

    scorer = FitScorer(query_view, ref_view, threshold)   # threshold: inlier distance, m
    fitness, rmse = scorer(T)       # T (4, 4) T_ref_from_query; fitness = inlier fraction of the
                                    # voxelised query points, rmse (m) over the inliers (0 if none)
    fitnesses = scorer.fitness_many(Ts)                   # Ts (K, 4, 4) -> (K,)
    coverages = scorer.coverage_many(Ts)                  # (K,) the same, from the reference side

    max_points: score on at most this many of the voxelised query (and, for coverage, reference)
    points (an evenly spaced, deterministic subset; None: all of them).
    """

    def __init__(self, query_view, ref_view, threshold: float, max_points: int | None = None):
        voxel = FITNESS_VOXEL_REL * ref_view.extent
        query_all, self.query_tree = voxelised_with_tree(query_view, voxel)
        ref_all, self.tree = voxelised_with_tree(ref_view, voxel)
        self.src, self.dst = even_subset(query_all, max_points), even_subset(ref_all, max_points)
        self.threshold = float(threshold)

    def fitness_many(self, Ts: np.ndarray) -> np.ndarray:
        """Ts (K, 4, 4) -> (K,) fitness of each pose, in one k-d tree query."""
        Ts = np.asarray(Ts, dtype=float)
        if len(self.src) == 0:
            return np.zeros(len(Ts))
        moved = self.src[None] @ np.transpose(Ts[:, :3, :3], (0, 2, 1)) + Ts[:, None, :3, 3]
        return self._inlier_fraction(self.tree, moved)

    def coverage_many(self, Ts: np.ndarray) -> np.ndarray:
        """Ts (K, 4, 4) -> (K,) coverage of each pose: the fraction of the voxelised reference
        points that lie within the threshold of a query point moved by the pose."""
        Ts = np.asarray(Ts, dtype=float)
        if len(self.dst) == 0 or self.query_tree.n == 0:
            return np.zeros(len(Ts))
        # reference points in the query frame: R^T (p - t), row-wise (p - t) @ R
        in_query = (self.dst[None] - Ts[:, None, :3, 3]) @ Ts[:, :3, :3]
        return self._inlier_fraction(self.query_tree, in_query)

    def _inlier_fraction(self, tree, points: np.ndarray) -> np.ndarray:
        """points (K, N, 3) -> (K,) fraction of each row's points within the threshold of ``tree``."""
        dist, _ = tree.query(points.reshape(-1, 3), distance_upper_bound=self.threshold)
        return (dist.reshape(len(points), -1) < self.threshold).mean(axis=1)

    def __call__(self, T: np.ndarray) -> tuple[float, float]:
        if len(self.src) == 0:
            return 0.0, 0.0
        moved = self.src @ T[:3, :3].T + T[:3, 3]
        dist, _ = self.tree.query(moved, distance_upper_bound=self.threshold)
        inl = dist < self.threshold
        if not inl.any():
            return 0.0, 0.0
        return float(inl.mean()), float(np.sqrt(np.mean(dist[inl] ** 2)))


# Each view keeps its voxelised cloud and k-d tree (``regtool.preprocess.view_cached``): the
# verifier's scorer and res.fitness's are built on the same clouds, and a Reference's view serves
# every query. False: built again for each FitScorer (the same values; for timing only).
CACHE_VOXEL_TREES = True


def voxelised_with_tree(view, voxel: float):
    """A view's points voxel-grid averaged at ``voxel`` m -> ((N, 3) float64 metres, its camera
    frame; their scipy cKDTree), kept on the view; read-only."""
    from scipy.spatial import cKDTree

    from regtool.geometry.sampling import voxel_downsample

    def build():
        points = np.asarray(voxel_downsample(view.point_cloud(), voxel).points)
        return points, cKDTree(points)

    if not CACHE_VOXEL_TREES:
        return build()
    from regtool.preprocess import view_cached

    return view_cached(view, ("fit_voxel_tree", float(voxel)), build)


def even_subset(points: np.ndarray, max_points: int | None) -> np.ndarray:
    """At most max_points evenly spaced rows of points (all of them for None)."""
    if max_points is None or len(points) <= max_points:
        return points
    return points[even_indices(len(points), max_points)]


def evaluate_fit(query_view, ref_view, T: np.ndarray, threshold: float) -> tuple[float, float]:
    """Fitness (inlier fraction of query points) and inlier RMSE (m) of T at ``threshold`` m,
    on both clouds voxelised at 1% of the reference extent (``FitScorer`` for many poses)."""
    return FitScorer(query_view, ref_view, threshold)(T)
