"""Plain Open3D FPFH + RANSAC (+ point-to-plane ICP): a REFERENCE BASELINE, not a regtool method.

This is the fifteen-line script a new user writes from Open3D's tutorial, kept exactly as issue
16 describes it, so every benchmark report can show regtool next to plain Open3D:

1. back-project the masked valid depth of each view (no erosion, no edge or flying-pixel
   rejection, no gates: ``PREPROCESS`` switches regtool's preprocessing off);
2. voxel = 4% of the diagonal of the REFERENCE cloud's axis-aligned bounding box;
   ``voxel_down_sample`` both clouds;
3. normals within 2 voxels (max_nn 30), Open3D's default orientation;
4. FPFH within 5 voxels (max_nn 100);
5. ``registration_ransac_based_on_feature_matching``: mutual filter off, distance 1.5 voxels,
   point-to-point estimation, 3-point samples, edge-length (0.9) and distance checkers,
   100000 iterations, confidence 0.999;
6. ``open3d_reference_icp`` only: ``registration_icp`` point-to-plane at 1 voxel on the
   downsampled clouds, Open3D's default criteria (30 iterations) and L2 loss; ``info["T_ransac"]``
   keeps the RANSAC pose it started from.

NOT deterministic: Open3D's RANSAC is multi-threaded, so even with ``o3d.utility.random.seed``
the pose can differ from run to run. Use it as a yardstick, not as a method to ship.
The same script stands alone in ``examples/open3d_reference.py``.
"""
from __future__ import annotations

from dataclasses import dataclass
from time import perf_counter

import numpy as np

from regtool._o3d import o3d
from regtool.backends.registry import Backend, BackendFailure, BackendOutput, register_backend
from regtool.geometry.sampling import check_voxel_grid
from regtool.scales import check_metric_options

# regtool's preprocessing switched off: the plain back-projection of the masked valid depth
PREPROCESS = {"erosion_px": 0, "edge_threshold_rel": 0.0, "median_gate_rel": 0.0,
              "gate_query_to_ref": False}
MIN_POINTS = 10


def bbox_diagonal(pcd) -> float:
    """Diagonal (m) of the axis-aligned bounding box of an Open3D PointCloud."""
    return float(np.linalg.norm(np.asarray(pcd.get_max_bound()) - np.asarray(pcd.get_min_bound())))


def plain_features(pcd, voxel: float, normal_mult: float = 2.0, feature_mult: float = 5.0):
    """PointCloud -> (voxel-downsampled cloud with normals, FPFH feature), the tutorial way."""
    check_voxel_grid(pcd, voxel)
    down = pcd.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_mult * voxel, max_nn=30))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=feature_mult * voxel, max_nn=100))
    return down, feature


def plain_open3d_registration(query_pcd, ref_pcd, icp: bool, seed: int = 0, voxel_rel: float = 0.04,
                              max_iterations: int = 100_000, confidence: float = 0.999,
                              voxel: float | None = None):
    """The plain script. query_pcd, ref_pcd: Open3D PointClouds (metres, camera frames).
    Returns (T_ref_from_query (4, 4), RANSAC result, ICP result or None, voxel (m),
    timings dict (s), (query_down, ref_down) the downsampled clouds). ``voxel`` (m), when given,
    replaces voxel_rel x the reference's bounding-box diagonal."""
    reg = o3d.pipelines.registration
    t0 = perf_counter()
    voxel = float(voxel) if voxel is not None else voxel_rel * bbox_diagonal(ref_pcd)
    query_down, feat_query = plain_features(query_pcd, voxel)
    ref_down, feat_ref = plain_features(ref_pcd, voxel)
    t1 = perf_counter()
    distance = 1.5 * voxel
    o3d.utility.random.seed(int(seed))
    ransac = reg.registration_ransac_based_on_feature_matching(
        query_down, ref_down, feat_query, feat_ref, False, distance,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance)],
        reg.RANSACConvergenceCriteria(int(max_iterations), float(confidence)))
    t2 = perf_counter()
    T = np.asarray(ransac.transformation, dtype=np.float64).copy()
    timings = {"features": t1 - t0, "ransac": t2 - t1}
    icp_result = None
    if icp:
        icp_result = reg.registration_icp(query_down, ref_down, voxel, T,
                                          reg.TransformationEstimationPointToPlane())
        T = np.asarray(icp_result.transformation, dtype=np.float64).copy()
        timings["icp"] = perf_counter() - t2
    return T, ransac, icp_result, voxel, timings, (query_down, ref_down)


@register_backend("open3d_reference")
class Open3dReference(Backend):
    """Plain Open3D FPFH + RANSAC (reference baseline, not deterministic)."""

    preprocess_defaults = PREPROCESS
    run_icp = False

    @dataclass
    class Options:
        """Options of ``open3d_reference`` and ``open3d_reference_icp`` (the plain Open3D script).

        Attributes:
            voxel_rel: voxel as a fraction of the reference cloud's bounding-box diagonal
            voxel: the voxel in metres (wins over voxel_rel; regtool.scales)
            max_iterations: RANSAC iterations at most (Open3D's RANSACConvergenceCriteria)
            confidence: RANSAC's stopping confidence (Open3D's RANSACConvergenceCriteria)
        """

        voxel_rel: float = 0.04
        voxel: float | None = None
        max_iterations: int = 100_000
        confidence: float = 0.999

        def __post_init__(self):
            if not (isinstance(self.voxel_rel, (int, float)) and np.isfinite(self.voxel_rel) and self.voxel_rel > 0):
                raise ValueError(f"voxel_rel: expected a positive number, got {self.voxel_rel!r}")
            check_metric_options(self, ("voxel",))
            if int(self.max_iterations) < 1:
                raise ValueError(f"max_iterations: expected a positive integer, got {self.max_iterations!r}")
            if not 0 < float(self.confidence) < 1:
                raise ValueError(f"confidence: expected a number in (0, 1), got {self.confidence!r}")

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        opts = self.options
        T, ransac, icp_result, voxel, timings, (query_down, ref_down) = plain_open3d_registration(
            query.point_cloud(), ref.point_cloud(), self.run_icp, seed, float(opts.voxel_rel),
            int(opts.max_iterations), float(opts.confidence), opts.voxel)
        if len(query_down.points) < MIN_POINTS or len(ref_down.points) < MIN_POINTS:
            raise BackendFailure(f"fewer than {MIN_POINTS} points after voxelising at {voxel:.4g} m")
        corr = np.asarray(ransac.correspondence_set, dtype=np.int64).reshape(-1, 2)
        if len(corr) < 3:
            raise BackendFailure("Open3D RANSAC found no consistent correspondences")
        final = icp_result if icp_result is not None else ransac
        info = {"voxel": voxel, "ransac_fitness": float(ransac.fitness),
                "num_inliers": int(len(corr)), "fitness_voxel": float(final.fitness),
                "deterministic": False}
        if icp_result is not None:
            info["T_ransac"] = np.asarray(ransac.transformation, dtype=np.float64).tolist()   # where ICP started
            info["icp_fitness"] = float(icp_result.fitness)
            info["icp_inlier_rmse"] = float(icp_result.inlier_rmse)
        return BackendOutput(T, np.asarray(query_down.points), np.asarray(ref_down.points), corr,
                             float(final.fitness), timings, info)


@register_backend("open3d_reference_icp")
class Open3dReferenceIcp(Open3dReference):
    """Plain Open3D FPFH + RANSAC + point-to-plane ICP at 1 voxel (reference baseline)."""

    run_icp = True
