"""Pose scorers of ``fpfh_ransac``'s candidate re-scoring: dense geometric agreement of the
voxelised clouds (the default) and the render-and-compare verifier, selectable by name; and the
point-to-plane ICP polish of its candidates (``polish_pose``).

A scorer is ``scorer(query_view, ref_view, poses (K, 4, 4) T_ref_from_query, **context) -> (K,)``
scores, higher better, deterministic, no ground truth; context: query_down, ref_down (the
voxelised clouds with normals towards their cameras), voxel (m).
"""
from __future__ import annotations

import numpy as np

from regtool._o3d import o3d
from regtool._threads import open3d_threads
from regtool.refine.icp import ICP_THREADS


class GeometricAgreement:
    """Dense agreement of candidate poses T_ref_from_query over the whole voxelised clouds.

    query_down, ref_down: Open3D PointClouds (camera frames, metres) with normals facing their
    cameras (the FPFH front end's clouds). A moved query point AGREES with the reference when
    its nearest reference point q lies within ``search_radius`` m, its point-to-plane distance
    |n_q . (p - q)| is below ``threshold`` m and the normals agree (cos >= ``normal_cos``: a
    surface seen by both cameras has its camera-facing normals agree once moved; the chance
    coincidences of a wrong pose mostly do not). For poses (K, 4, 4):
      fitness   (K,) fraction of query points that agree with the reference
      coverage  (K,) fraction of reference points that agree with the moved query
    """

    def __init__(self, query_down, ref_down, threshold: float, search_radius: float, normal_cos: float = 0.7):
        from scipy.spatial import cKDTree

        self.q_pts, self.r_pts = np.asarray(query_down.points), np.asarray(ref_down.points)
        self.q_nrm, self.r_nrm = np.asarray(query_down.normals), np.asarray(ref_down.normals)
        if len(self.q_nrm) != len(self.q_pts) or len(self.r_nrm) != len(self.r_pts):
            raise ValueError("query_down, ref_down: expected clouds with normals")
        self.q_tree, self.r_tree = cKDTree(self.q_pts), cKDTree(self.r_pts)
        self.threshold, self.search_radius = float(threshold), float(search_radius)
        self.normal_cos = float(normal_cos)

    def _agreeing(self, moved, moved_nrm, tgt_pts, tgt_nrm, tree) -> np.ndarray:
        """moved, moved_nrm (K, N, 3) -> (K,) fraction of agreeing points."""
        K, N = moved.shape[:2]
        flat, flat_nrm = moved.reshape(-1, 3), moved_nrm.reshape(-1, 3)
        dist, idx = tree.query(flat, distance_upper_bound=self.search_radius)
        hit = np.flatnonzero(dist < self.search_radius)
        ok = np.zeros(len(flat), dtype=bool)
        j = idx[hit]
        plane = np.abs(np.einsum("ij,ij->i", flat[hit] - tgt_pts[j], tgt_nrm[j]))
        cos = np.einsum("ij,ij->i", flat_nrm[hit], tgt_nrm[j])
        ok[hit] = (plane < self.threshold) & (cos >= self.normal_cos)
        return ok.reshape(K, N).mean(axis=1)

    def terms(self, Ts: np.ndarray) -> dict:
        """Ts (K, 4, 4) -> {"fitness": (K,), "coverage": (K,)}."""
        Ts = np.asarray(Ts, dtype=np.float64).reshape(-1, 4, 4)
        R, t = Ts[:, :3, :3], Ts[:, :3, 3]
        if len(self.q_pts) == 0 or len(self.r_pts) == 0:
            zero = np.zeros(len(Ts))
            return {"fitness": zero, "coverage": zero}
        q_moved = np.einsum("kij,nj->kni", R, self.q_pts) + t[:, None]
        q_nrm = np.einsum("kij,nj->kni", R, self.q_nrm)
        r_in_q = np.einsum("kni,kij->knj", self.r_pts[None] - t[:, None], R)     # R^T (p - t)
        r_nrm = np.einsum("ni,kij->knj", self.r_nrm, R)
        return {"fitness": self._agreeing(q_moved, q_nrm, self.r_pts, self.r_nrm, self.r_tree),
                "coverage": self._agreeing(r_in_q, r_nrm, self.q_pts, self.q_nrm, self.q_tree)}


SCORE_THRESHOLD_REL = 0.01   # point-to-plane agreement distance, x the reference extent
SCORE_NORMAL_COS = 0.7


def geometric_scores(query_view, ref_view, poses: np.ndarray, *, query_down, ref_down, voxel: float,
                     **_context) -> np.ndarray:
    """The default pose scorer: poses (K, 4, 4) T_ref_from_query -> (K,) fitness + coverage of
    ``GeometricAgreement`` on the voxelised clouds (point-to-plane within SCORE_THRESHOLD_REL x
    the reference extent, nearest point within 1 voxel, normals agreeing). Higher is better."""
    agreement = GeometricAgreement(query_down, ref_down, SCORE_THRESHOLD_REL * ref_view.extent,
                                   search_radius=voxel, normal_cos=SCORE_NORMAL_COS)
    terms = agreement.terms(poses)
    return terms["fitness"] + terms["coverage"]


SETTLE_THRESHOLD_VOXELS = 0.5   # the settle's agreement distance, x voxel (capped at SCORE_THRESHOLD_REL)


def settle_scores(ref_view, poses: np.ndarray, *, query_down, ref_down, voxel: float) -> np.ndarray:
    """fitness + coverage of ``GeometricAgreement`` at min(SCORE_THRESHOLD_REL x the reference extent,
    SETTLE_THRESHOLD_VOXELS x voxel): what decides whether fpfh_ransac's settled pick replaces it.
    On a scene 1% of the extent is 2 voxels or more and scores a pose 1 cm off as high as the one
    ICP settles at; on objects (voxel 4% of the extent) it is the default scorer's own distance."""
    threshold = min(SCORE_THRESHOLD_REL * ref_view.extent, SETTLE_THRESHOLD_VOXELS * voxel)
    terms = GeometricAgreement(query_down, ref_down, threshold, search_radius=voxel,
                               normal_cos=SCORE_NORMAL_COS).terms(poses)
    return terms["fitness"] + terms["coverage"]


def verifier_scores(query_view, ref_view, poses: np.ndarray, **_context) -> np.ndarray:
    """Pose scorer "verify": the render-and-compare verifier's selection scores
    (``regtool.verify.score_poses``) of poses (K, 4, 4) T_ref_from_query."""
    from regtool.verify import score_poses

    return score_poses(query_view, ref_view, poses)[0]


# Pose scorers: name -> scorer(query_view, ref_view, poses (K, 4, 4) T_ref_from_query, **context)
# -> (K,) scores, higher better, deterministic, no ground truth. context: query_down, ref_down
# (the voxelised clouds with normals), voxel (m). Others plug in with register_pose_scorer.
POSE_SCORERS = {"geometric": geometric_scores, "verify": verifier_scores}


def register_pose_scorer(name: str, scorer) -> None:
    """Make ``scorer(query_view, ref_view, poses, **context) -> (K,) scores`` selectable as
    ``fpfh_ransac``'s ``pose_scorer=name``."""
    if not callable(scorer):
        raise TypeError(f"scorer: expected a callable, got {type(scorer).__name__}")
    POSE_SCORERS[str(name)] = scorer


def polish_pose(query_down, ref_down, T: np.ndarray, distances, iterations: int) -> np.ndarray:
    """Point-to-plane ICP of T (4, 4) T_ref_from_query on the voxelised clouds (normals needed):
    one stage per correspondence distance (m) in ``distances`` (a number or a sequence, in order),
    each up to ``iterations`` iterations or Open3D's convergence (fitness and RMSE changing by
    less than 1e-6), on one Open3D thread (same call, same bits). A stage that pairs fewer than
    3 points or returns a non-finite pose leaves the pose as it was."""
    reg = o3d.pipelines.registration
    T = np.asarray(T, dtype=np.float64).copy()
    with open3d_threads(ICP_THREADS):
        for distance in np.atleast_1d(np.asarray(distances, dtype=np.float64)):
            result = reg.registration_icp(query_down, ref_down, float(distance), T,
                                          reg.TransformationEstimationPointToPlane(),
                                          reg.ICPConvergenceCriteria(max_iteration=int(iterations)))
            T_new = np.asarray(result.transformation, dtype=np.float64)
            if np.all(np.isfinite(T_new)) and len(result.correspondence_set) >= 3:
                T = T_new.copy()
    return T
