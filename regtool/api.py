"""The public registration API: register(), methods(), absolute_pose()."""
from __future__ import annotations

import numbers
from time import perf_counter

import numpy as np

from regtool.backends.registry import (
    BackendFailure,
    BackendOutput,
    available_backends,
    get_backend,
    get_backend_class,
)
from regtool.errors import InputError
from regtool.geometry.se3 import check_transform, invert_transform
from regtool.observation import Observation
from regtool.preprocess import PreprocessOptions, prepare_pair, view_from_point_cloud
from regtool.result import RegistrationResult

REFINE_METHODS = ("icp", "point_to_point", "point_to_plane", "colored_icp", "gicp")
FITNESS_THRESHOLD_REL = 0.02   # of the reference extent (DESIGN.md)
FITNESS_VOXEL_REL = 0.01


def methods() -> list[str]:
    """Names of the registered backends."""
    return available_backends()


def _is_point_cloud(x) -> bool:
    from regtool._o3d import o3d

    return isinstance(x, o3d.geometry.PointCloud)


def _prepare(query, ref, needs_image: bool, method: str, preprocess):
    if _is_point_cloud(query) or _is_point_cloud(ref):
        if not (_is_point_cloud(query) and _is_point_cloud(ref)):
            raise InputError("query/ref: pass two Observations or two open3d PointClouds, not a mix")
        if needs_image:
            raise InputError(f"query: method {method!r} needs RGB-D Observations, not point clouds")
        return view_from_point_cloud(query, "query"), view_from_point_cloud(ref, "ref")
    for name, obs in (("query", query), ("ref", ref)):
        if not isinstance(obs, Observation):
            raise InputError(f"{name}: expected a regtool.Observation or open3d PointCloud, got {type(obs).__name__}")
        if needs_image and obs.rgb is None:
            raise InputError(f"{name}.rgb: method {method!r} needs an RGB image (rgb is None)")
    if preprocess is None:   # a backend may bring its own defaults (open3d_reference: none at all)
        preprocess = getattr(get_backend_class(method), "preprocess_defaults", None)
    return prepare_pair(query, ref, PreprocessOptions.from_any(preprocess))


def _failure_output(query_view, ref_view, reason: str) -> BackendOutput:
    """Best guess when a backend fails: identity rotation, centres aligned; confidence 0."""
    T = np.eye(4)
    T[:3, 3] = ref_view.centre - query_view.centre
    return BackendOutput(T, query_view.points[:0], ref_view.points[:0], np.zeros((0, 2), np.int64),
                         0.0, info={"failure": reason})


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
        from scipy.spatial import cKDTree

        voxel = FITNESS_VOXEL_REL * ref_view.extent
        query_all = np.asarray(query_view.point_cloud().voxel_down_sample(voxel).points)
        ref_all = np.asarray(ref_view.point_cloud().voxel_down_sample(voxel).points)
        self.src, self.dst = _even_subset(query_all, max_points), _even_subset(ref_all, max_points)
        self.tree, self.query_tree = cKDTree(ref_all), cKDTree(query_all)
        self.threshold = float(threshold)

    def fitness_many(self, Ts: np.ndarray) -> np.ndarray:
        """Ts (K, 4, 4) -> (K,) fitness of each pose, in one k-d tree query."""
        Ts = np.asarray(Ts, dtype=float)
        if len(self.src) == 0:
            return np.zeros(len(Ts))
        moved = np.einsum("nj,kij->kni", self.src, Ts[:, :3, :3]) + Ts[:, None, :3, 3]
        return self._inlier_fraction(self.tree, moved)

    def coverage_many(self, Ts: np.ndarray) -> np.ndarray:
        """Ts (K, 4, 4) -> (K,) coverage of each pose: the fraction of the voxelised reference
        points that lie within the threshold of a query point moved by the pose."""
        Ts = np.asarray(Ts, dtype=float)
        if len(self.dst) == 0 or self.query_tree.n == 0:
            return np.zeros(len(Ts))
        # reference points in the query frame: R^T (p - t), row-wise (p - t) @ R
        in_query = np.einsum("kni,kij->knj", self.dst[None] - Ts[:, None, :3, 3], Ts[:, :3, :3])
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


def _even_subset(points: np.ndarray, max_points: int | None) -> np.ndarray:
    """At most max_points evenly spaced rows of points (all of them for None)."""
    if max_points is None or len(points) <= max_points:
        return points
    return points[np.linspace(0, len(points) - 1, max_points).round().astype(int)]


def evaluate_fit(query_view, ref_view, T: np.ndarray, threshold: float) -> tuple[float, float]:
    """Fitness (inlier fraction of query points) and inlier RMSE (m) of T at ``threshold`` m,
    on both clouds voxelised at 1% of the reference extent (``FitScorer`` for many poses)."""
    return FitScorer(query_view, ref_view, threshold)(T)


def register(query, ref, method: str = "cvsi", refine: str | None = None, seed: int = 0,
             threshold: float | None = None, preprocess=None, **options) -> RegistrationResult:
    """Estimate T_ref_from_query: the (4, 4) transform mapping QUERY camera points into the
    REFERENCE camera frame (``P_ref = P_query @ R.T + t``).

    query, ref: Observations (or open3d PointClouds for geometry-only methods), each with the
    object's mask. method: one of ``methods()``. refine: None or one of "icp", "point_to_plane",
    "colored_icp", "gicp" applied after the backend. seed: same inputs and seed give the same
    result. threshold: inlier distance (m) for fitness/inlier_rmse, default 0.02 x the reference
    extent. preprocess: dict of PreprocessOptions. Other keyword options go to the backend and
    are validated by it.
    """
    t_start = perf_counter()
    if not isinstance(seed, numbers.Integral) or isinstance(seed, bool) or seed < 0:
        raise InputError(f"seed: expected a non-negative integer, got {seed!r}")
    if refine is not None and refine not in REFINE_METHODS:
        raise InputError(f"refine: expected None or one of {list(REFINE_METHODS)}, got {refine!r}")
    cls = get_backend_class(method)
    backend = get_backend(method, options)
    t0 = perf_counter()
    query_view, ref_view = _prepare(query, ref, cls.needs_image, method, preprocess)
    timings = {"preprocess": perf_counter() - t0}
    if threshold is None:
        threshold = FITNESS_THRESHOLD_REL * ref_view.extent
    elif not (isinstance(threshold, numbers.Real) and np.isfinite(threshold) and threshold > 0):
        raise InputError(f"threshold: expected a positive distance in metres, got {threshold!r}")

    t0 = perf_counter()
    try:
        out = backend.estimate(query_view, ref_view, int(seed))
    except BackendFailure as exc:
        out = _failure_output(query_view, ref_view, str(exc))
    if not np.all(np.isfinite(out.transformation)):
        out = _failure_output(query_view, ref_view, "backend returned a non-finite pose")
    timings.update(out.timings)
    timings["estimate"] = perf_counter() - t0
    T = np.asarray(out.transformation, dtype=np.float64)
    info = dict(out.info)
    confidence = float(np.clip(out.confidence, 0.0, 1.0)) if "failure" not in info else 0.0

    if refine is not None:
        from regtool.refine import refine_pose

        t0 = perf_counter()
        T_refined, refine_info = refine_pose(query_view, ref_view, T, method=refine)
        if np.all(np.isfinite(T_refined)):
            T = T_refined
        info["refine"] = refine_info
        timings["refine"] = perf_counter() - t0

    fitness, rmse = evaluate_fit(query_view, ref_view, T, threshold)
    info["fitness_threshold"] = float(threshold)
    info["ref_extent"] = float(ref_view.extent)
    timings["total"] = perf_counter() - t_start
    return RegistrationResult(
        transformation=T, method=method, fitness=fitness, inlier_rmse=rmse,
        correspondences=np.asarray(out.correspondences, dtype=np.int64).reshape(-1, 2),
        query_points=np.asarray(out.query_points, dtype=np.float64).reshape(-1, 3),
        ref_points=np.asarray(out.ref_points, dtype=np.float64).reshape(-1, 3),
        confidence=confidence, timings=timings, info=info)


def absolute_pose(result, ref_pose) -> np.ndarray:
    """Query object pose from the reference's: T_q = inv(T_ref_from_query) @ T_r, both (4, 4)
    object-to-camera in metres. ``result`` is a RegistrationResult or a (4, 4) transform."""
    T_rel = result.transformation if isinstance(result, RegistrationResult) else result
    T_rel = check_transform(T_rel, "result.transformation")
    T_r = check_transform(ref_pose, "ref_pose")
    return invert_transform(T_rel) @ T_r
