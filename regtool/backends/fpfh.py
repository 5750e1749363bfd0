"""FPFH features + RANSAC or FGR (Open3D), with a deterministic hypothesis loop.

Both backends voxelise query and reference at ``voxel_rel`` x the REFERENCE extent (or ``voxel`` m), estimate
normals towards the camera, compute Open3D FPFH features and match them by nearest neighbour in
feature space (optionally mutual). ``fpfh_ransac`` then runs RANSAC over those correspondences
with the same minimal sample, edge-length and distance checks and stopping rule as Open3D's
``registration_ransac_based_on_feature_matching``, but vectorised in numpy from a seeded
generator, so the same inputs and seed give the same pose (Open3D's own loop is multi-threaded
and not reproducible). ``fpfh_fgr`` hands the correspondences to Open3D's Fast Global
Registration with its random generator seeded (FGR's sampling is sequential, hence reproducible).
"""
from __future__ import annotations

from dataclasses import dataclass
from time import perf_counter

import numpy as np

from regtool._o3d import o3d
from regtool.backends.registry import Backend, BackendFailure, BackendOutput, register_backend
from regtool.geometry.normals import downsample_with_normals
from regtool.geometry.se3 import transform_points
from regtool.scales import check_metric_options, resolve_lengths

MIN_POINTS = 10            # fewer voxelised points than this: no features worth matching
MIN_CORRESPONDENCES = 6
FULL_CONFIDENCE_INLIERS = 30   # inlier correspondences at which the inlier count stops limiting confidence
RANSAC_CHUNK_ELEMENTS = 2_000_000  # hypotheses x correspondences scored per vectorised step


@dataclass
class FpfhOptions:
    """Scales are fractions of the REFERENCE extent (voxel) or multiples of the voxel."""

    voxel_rel: float = 0.04          # voxel = voxel_rel x reference extent (m)
    voxel: float | None = None       # metric voxel (m); wins over voxel_rel when given (scenes)
    normal_radius_mult: float = 2.0  # normal radius = this x voxel
    feature_radius_mult: float = 5.0  # FPFH radius = this x voxel
    feature_max_nn: int = 100
    distance_mult: float = 1.5       # inlier distance = this x voxel
    mutual_filter: bool = True

    def __post_init__(self):
        for name in ("voxel_rel", "normal_radius_mult", "feature_radius_mult", "distance_mult"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        check_metric_options(self, ("voxel",))
        if int(self.feature_max_nn) < 1:
            raise ValueError(f"feature_max_nn: expected a positive integer, got {self.feature_max_nn!r}")


def fpfh_cloud(view, voxel: float, opts: FpfhOptions):
    """PreparedView -> (voxelised PointCloud with normals towards the camera, FPFH Feature (33, M))."""
    down = downsample_with_normals(view.point_cloud(), voxel, opts.normal_radius_mult * voxel)
    if len(down.points) < MIN_POINTS:
        raise BackendFailure(f"only {len(down.points)} points after voxelising at {voxel:.4g} m "
                             f"(need {MIN_POINTS}); lower voxel_rel")
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=opts.feature_radius_mult * voxel,
                                                   max_nn=int(opts.feature_max_nn)))
    return down, feature


def match_features(feat_query, feat_ref, mutual: bool) -> tuple[np.ndarray, bool]:
    """Nearest-neighbour FPFH matches -> ((K, 2) int64 [query index, ref index], mutual used).
    Mutual matches are used only when at least MIN_CORRESPONDENCES survive (as Open3D does)."""
    reg = o3d.pipelines.registration
    corr = np.asarray(reg.correspondences_from_features(feat_query, feat_ref, False), dtype=np.int64)
    if mutual:
        corr_mutual = np.asarray(reg.correspondences_from_features(feat_query, feat_ref, True), dtype=np.int64)
        if len(corr_mutual) >= MIN_CORRESPONDENCES:
            return corr_mutual.reshape(-1, 2), True
    return corr.reshape(-1, 2), False


def kabsch_batch(src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
    """Unweighted Kabsch for a batch: src, tgt (B, n, 3) -> (B, 4, 4) with tgt ~= src @ R.T + t
    (reflections fixed). The numpy batch form of geometry.kabsch.weighted_kabsch."""
    c_src, c_tgt = src.mean(axis=1, keepdims=True), tgt.mean(axis=1, keepdims=True)
    H = np.swapaxes(src - c_src, 1, 2) @ (tgt - c_tgt)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
    d[d == 0] = 1.0
    Vt[:, 2, :] *= d[:, None]
    R = np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)
    T = np.tile(np.eye(4), (len(src), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = c_tgt[:, 0] - np.einsum("bij,bj->bi", R, c_src[:, 0])
    return T


def _edge_lengths_agree(src3: np.ndarray, tgt3: np.ndarray, similarity: float) -> np.ndarray:
    """(B, 3, 3) sampled triplets -> (B,) bool: every edge length agrees within ``similarity``
    (Open3D's CorrespondenceCheckerBasedOnEdgeLength)."""
    ok = np.ones(len(src3), dtype=bool)
    for i, j in ((0, 1), (0, 2), (1, 2)):
        ls = np.linalg.norm(src3[:, i] - src3[:, j], axis=1)
        lt = np.linalg.norm(tgt3[:, i] - tgt3[:, j], axis=1)
        ok &= (ls >= similarity * lt) & (lt >= similarity * ls) & (ls > 0)
    return ok


def _iterations_needed(inlier_ratio: float, confidence: float, sample_size: int = 3) -> float:
    good = inlier_ratio ** sample_size
    if good <= 0:
        return np.inf
    if good >= 1:
        return 0.0
    return np.log(1.0 - confidence) / np.log(1.0 - good)


def ransac_correspondences(src: np.ndarray, tgt: np.ndarray, threshold: float, rng: np.random.Generator,
                           max_iterations: int = 100_000, confidence: float = 0.999,
                           edge_similarity: float = 0.9) -> tuple[np.ndarray, np.ndarray, int]:
    """RANSAC over matched points src[k] <-> tgt[k] (K, 3) metres, reproducible from ``rng``.

    Hypotheses are 3-point Kabsch fits of triplets passing the edge-length and distance checks,
    scored by their inlier count (residual < threshold m, ties broken by the summed truncated
    squared residual), stopping once ``confidence`` is reached as Open3D does. The best one is
    re-fitted to its inliers until the inlier set stops growing.
    Returns (T (4, 4) tgt_from_src, inlier mask (K,) bool, hypotheses drawn).
    """
    K = len(src)
    max_chunk = max(64, RANSAC_CHUNK_ELEMENTS // max(K, 1))
    chunk = 128   # grows x2 per step: cheap early stops on easy pairs, large vector steps on hard ones
    thr2 = threshold ** 2
    best_T, best_key = np.eye(4), (-1, -np.inf)
    drawn, needed = 0, float(max_iterations)
    while drawn < min(max_iterations, needed):
        m = int(min(chunk, max_iterations - drawn))
        chunk = min(2 * chunk, max_chunk)
        sample = rng.integers(K, size=(m, 3))
        drawn += m
        distinct = (sample[:, 0] != sample[:, 1]) & (sample[:, 0] != sample[:, 2]) & (sample[:, 1] != sample[:, 2])
        sample = sample[distinct]
        sample = sample[_edge_lengths_agree(src[sample], tgt[sample], edge_similarity)]
        if len(sample) == 0:
            continue
        T = kabsch_batch(src[sample], tgt[sample])
        R, t = T[:, :3, :3], T[:, :3, 3]
        sample_res = np.einsum("bij,bkj->bki", R, src[sample]) + t[:, None] - tgt[sample]
        T = T[np.all(np.sum(sample_res ** 2, axis=2) < thr2, axis=1)]
        if len(T) == 0:
            continue
        res2 = np.sum((np.einsum("bij,kj->bki", T[:, :3, :3], src) + T[:, None, :3, 3] - tgt) ** 2, axis=2)
        counts = np.sum(res2 < thr2, axis=1)
        scores = np.sum(np.clip(1.0 - res2 / thr2, 0.0, None), axis=1)
        best = np.lexsort((-scores, -counts))[0]
        if (counts[best], scores[best]) > best_key:
            best_key, best_T = (int(counts[best]), float(scores[best])), T[best]
            needed = _iterations_needed(best_key[0] / K, confidence)
    if best_key[0] < 3:
        return best_T, np.zeros(K, dtype=bool), drawn
    inliers = np.sum((transform_points(best_T, src) - tgt) ** 2, axis=1) < thr2
    for _ in range(10):
        T_fit = kabsch_batch(src[inliers][None], tgt[inliers][None])[0]
        inliers_fit = np.sum((transform_points(T_fit, src) - tgt) ** 2, axis=1) < thr2
        if inliers_fit.sum() < inliers.sum():
            break
        best_T, grown = T_fit, inliers_fit.sum() > inliers.sum()
        inliers = inliers_fit
        if not grown:
            break
    return best_T, inliers, drawn


def fit_confidence(query_down, ref_down, T: np.ndarray, threshold: float, n_inliers: int) -> tuple[float, float]:
    """(confidence, fitness): fitness = fraction of voxelised query points within ``threshold`` m
    of the reference under T; confidence = fitness x min(1, n_inliers / FULL_CONFIDENCE_INLIERS)."""
    ev = o3d.pipelines.registration.evaluate_registration(query_down, ref_down, threshold, T)
    fitness = float(ev.fitness)
    return fitness * min(1.0, n_inliers / FULL_CONFIDENCE_INLIERS), fitness


class _FpfhBackend(Backend):
    """Shared front end: voxelise, normals, FPFH, feature matching."""

    def _features(self, query, ref):
        opts = self.options
        voxel = resolve_lengths(opts, ref.extent, ("voxel",))[0]["voxel"]
        t0 = perf_counter()
        query_down, feat_query = fpfh_cloud(query, voxel, opts)
        ref_down, feat_ref = fpfh_cloud(ref, voxel, opts)
        t1 = perf_counter()
        corr, mutual_used = match_features(feat_query, feat_ref, opts.mutual_filter)
        if len(corr) < MIN_CORRESPONDENCES:
            raise BackendFailure(f"only {len(corr)} feature correspondences (need {MIN_CORRESPONDENCES})")
        timings = {"features": t1 - t0, "matching": perf_counter() - t1}
        return voxel, query_down, ref_down, corr, mutual_used, timings


@register_backend("fpfh_ransac")
class FpfhRansac(_FpfhBackend):
    """FPFH + deterministic RANSAC over feature correspondences."""

    @dataclass
    class Options(FpfhOptions):
        max_iterations: int = 100_000
        ransac_confidence: float = 0.999
        edge_similarity: float = 0.9

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        opts = self.options
        voxel, query_down, ref_down, corr, mutual_used, timings = self._features(query, ref)
        pts_query, pts_ref = np.asarray(query_down.points), np.asarray(ref_down.points)
        threshold = opts.distance_mult * voxel

        t0 = perf_counter()
        rng = np.random.default_rng(seed)
        T, inliers, drawn = ransac_correspondences(
            pts_query[corr[:, 0]], pts_ref[corr[:, 1]], threshold, rng, int(opts.max_iterations),
            float(opts.ransac_confidence), float(opts.edge_similarity))
        timings["ransac"] = perf_counter() - t0
        n_inliers = int(inliers.sum())
        if n_inliers < 3:
            raise BackendFailure(f"RANSAC found no consistent triplet among {len(corr)} correspondences")

        confidence, fitness = fit_confidence(query_down, ref_down, T, threshold, n_inliers)
        info = {"voxel": voxel, "scale": resolve_lengths(opts, ref.extent, ("voxel",))[1],
                "num_correspondences": int(len(corr)), "mutual_filter": mutual_used,
                "num_inliers": n_inliers, "inlier_ratio": n_inliers / len(corr), "hypotheses": int(drawn),
                "fitness_voxel": fitness, "distance_threshold": threshold}
        return BackendOutput(T, pts_query, pts_ref, corr[inliers], confidence, timings, info)


@register_backend("fpfh_fgr")
class FpfhFgr(_FpfhBackend):
    """FPFH + Open3D Fast Global Registration over the same correspondences."""

    @dataclass
    class Options(FpfhOptions):
        iterations: int = 64
        tuple_scale: float = 0.95
        max_tuples: int = 1000

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        opts = self.options
        voxel, query_down, ref_down, corr, mutual_used, timings = self._features(query, ref)
        threshold = opts.distance_mult * voxel

        t0 = perf_counter()
        reg = o3d.pipelines.registration
        fgr_options = reg.FastGlobalRegistrationOption(
            maximum_correspondence_distance=threshold, iteration_number=int(opts.iterations),
            tuple_scale=float(opts.tuple_scale), maximum_tuple_count=int(opts.max_tuples), tuple_test=True)
        o3d.utility.random.seed(int(seed))
        result = reg.registration_fgr_based_on_correspondence(
            query_down, ref_down, o3d.utility.Vector2iVector(corr.astype(np.int32)), fgr_options)
        T = np.asarray(result.transformation, dtype=np.float64)
        timings["fgr"] = perf_counter() - t0
        if not np.all(np.isfinite(T)):
            raise BackendFailure("FGR returned a non-finite pose")

        pts_query, pts_ref = np.asarray(query_down.points), np.asarray(ref_down.points)
        residual = np.linalg.norm(transform_points(T, pts_query[corr[:, 0]]) - pts_ref[corr[:, 1]], axis=1)
        inliers = residual < threshold
        n_inliers = int(inliers.sum())
        confidence, fitness = fit_confidence(query_down, ref_down, T, threshold, n_inliers)
        info = {"voxel": voxel, "scale": resolve_lengths(opts, ref.extent, ("voxel",))[1],
                "num_correspondences": int(len(corr)), "mutual_filter": mutual_used,
                "num_inliers": n_inliers, "inlier_ratio": n_inliers / len(corr),
                "fitness_voxel": fitness, "distance_threshold": threshold}
        return BackendOutput(T, pts_query, pts_ref, corr[inliers], confidence, timings, info)
