"""FPFH features + RANSAC or FGR (Open3D), with a deterministic hypothesis loop.

Both backends voxelise query and reference at ``voxel_rel`` x the REFERENCE extent (or ``voxel`` m), estimate
normals towards the camera, compute Open3D FPFH features and match them by nearest neighbour in
feature space (optionally mutual). ``fpfh_ransac`` then runs RANSAC over those correspondences
with the same minimal sample, edge-length and distance checks and stopping rule as Open3D's
``registration_ransac_based_on_feature_matching``, but vectorised in numpy from a seeded
generator, so the same inputs and seed give the same pose (Open3D's own loop is multi-threaded
and not reproducible). Its objective is NOT the correspondence inlier count alone: on real
depth only a few percent of FPFH matches are right and the max-inlier pose is often wrong,
so the ``n_candidates`` best distinct hypotheses (the max-inlier pose first) are each
re-fitted to their inliers and re-scored by a pose scorer (``POSE_SCORERS``; default
"geometric": point-to-plane fitness + coverage of the whole voxelised clouds at 1% of the
reference extent, normals agreeing), the best score winning; ``pose_scorer="inliers"`` keeps
the max-inlier pose. The best ``local_refine_top`` of them are then polished by point-to-plane
ICP on the voxelised clouds, each kept where its score rises (RANSAC's hypotheses are coarse when
few matches are right), and the pick is settled by ICP to convergence, down to 1 voxel. A verifier plugs in through ``register_pose_scorer``. ``fpfh_fgr`` hands the correspondences to Open3D's Fast Global
Registration with its random generator seeded (FGR's sampling is sequential, hence reproducible).
"""
from __future__ import annotations

from dataclasses import dataclass
from time import perf_counter

import numpy as np

from regtool._o3d import o3d
from regtool.backends.fpfh_scoring import (POSE_SCORERS, polish_pose, register_pose_scorer,  # noqa: F401 (public here too)
                                           settle_scores)
from regtool.backends.registry import Backend, BackendFailure, BackendOutput, register_backend
from regtool.geometry.normals import downsample_with_normals
from regtool.geometry.se3 import distinct_poses, transform_points
from regtool.scales import check_metric_options, resolve_lengths

MIN_POINTS = 10            # fewer voxelised points than this: no features worth matching
MIN_CORRESPONDENCES = 6
FULL_CONFIDENCE_INLIERS = 30   # inlier correspondences at which the inlier count stops limiting confidence
RANSAC_CHUNK_ELEMENTS = 2_000_000  # hypotheses x correspondences scored per vectorised step
CANDIDATE_POOL_FACTOR = 8  # RANSAC keeps this x n_candidates best hypotheses before the distinct cut
# Above this many voxelised query points a cloud is a scene, not an object: mutual_filter="auto"
# matches mutually there (one-way matches are right about 1% of the time and RANSAC's draws miss
# them), and local_refine_top="auto" polishes SCENE_POLISH_TOP candidates instead of all of them
# (each ICP runs over tens of thousands of points).
SCENE_POINTS = 4000
SCENE_POLISH_TOP = 3
# The pick is then SETTLED: point-to-plane ICP at the RANSAC inlier distance, then at 1 voxel (plain
# Open3D ICP's), each to convergence or SETTLE_ITERATIONS (15 at 1.5 voxels left scene poses cm short
# of ICP's), kept where the agreement at half a voxel rises (fpfh_scoring.settle_scores: the pose
# scorer's 1% of a scene's extent cannot tell those poses apart).
SETTLE_ITERATIONS = 30


@dataclass
class FpfhOptions:
    """Scales are fractions of the REFERENCE extent (voxel) or multiples of the voxel.

    Attributes:
        voxel_rel: voxel = voxel_rel x reference extent (m)
        voxel: metric voxel (m); wins over voxel_rel when given (scenes)
        normal_radius_mult: normal radius = this x voxel
        feature_radius_mult: FPFH radius = this x voxel
        feature_max_nn: neighbours at most within the FPFH radius
        distance_mult: inlier distance = this x voxel
        mutual_filter: True, False or "auto" (mutual above SCENE_POINTS query points)
    """

    voxel_rel: float = 0.04
    voxel: float | None = None
    normal_radius_mult: float = 2.0
    feature_radius_mult: float = 5.0
    feature_max_nn: int = 100
    distance_mult: float = 1.5
    mutual_filter: bool | str = True

    def __post_init__(self):
        for name in ("voxel_rel", "normal_radius_mult", "feature_radius_mult", "distance_mult"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        check_metric_options(self, ("voxel",))
        if not (isinstance(self.mutual_filter, bool) or self.mutual_filter == "auto"):
            raise ValueError(f"mutual_filter: expected True, False or 'auto', got {self.mutual_filter!r}")
        if int(self.feature_max_nn) < 1:
            raise ValueError(f"feature_max_nn: expected a positive integer, got {self.feature_max_nn!r}")


def fpfh_cloud(view, voxel: float, opts: FpfhOptions):
    """PreparedView -> (voxelised PointCloud with normals towards the camera, FPFH Feature (33, M)).
    A regtool.Reference's view computes them once per (voxel, radii) (regtool.reference; read-only)."""
    from regtool.reference import reference_cached

    key = ("fpfh_cloud", float(voxel), float(opts.normal_radius_mult), float(opts.feature_radius_mult),
           int(opts.feature_max_nn))
    return reference_cached(view, key, lambda: _fpfh_cloud(view, voxel, opts))


def _fpfh_cloud(view, voxel: float, opts: FpfhOptions):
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


def _pool_merge(pool, T, counts, scores, size: int):
    """Keep the ``size`` best (count, score) hypotheses of the pool and a new batch."""
    if pool is not None:
        T = np.concatenate([pool[0], T])
        counts = np.concatenate([pool[1], counts])
        scores = np.concatenate([pool[2], scores])
    order = np.lexsort((-scores, -counts))[:size]
    return T[order], counts[order], scores[order]


def refit_to_inliers(T: np.ndarray, src: np.ndarray, tgt: np.ndarray, thr2: float,
                     max_rounds: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Re-fit T (4, 4) by Kabsch to the correspondences within sqrt(thr2) m of it, until the
    inlier set stops growing (never accepting a fit with fewer inliers). -> (T, inliers (K,))."""
    inliers = np.sum((transform_points(T, src) - tgt) ** 2, axis=1) < thr2
    for _ in range(max_rounds):
        if inliers.sum() < 3:
            break
        T_fit = kabsch_batch(src[inliers][None], tgt[inliers][None])[0]
        inliers_fit = np.sum((transform_points(T_fit, src) - tgt) ** 2, axis=1) < thr2
        if inliers_fit.sum() < inliers.sum():
            break
        T, grown = T_fit, inliers_fit.sum() > inliers.sum()
        inliers = inliers_fit
        if not grown:
            break
    return T, inliers


def ransac_hypotheses(src: np.ndarray, tgt: np.ndarray, threshold: float, rng: np.random.Generator,
                      max_iterations: int = 100_000, confidence: float = 0.999,
                      edge_similarity: float = 0.9, pool_size: int = 0):
    """RANSAC over matched points src[k] <-> tgt[k] (K, 3) metres, reproducible from ``rng``.

    Hypotheses are 3-point Kabsch fits of triplets passing the edge-length and distance checks,
    scored by their inlier count (residual < threshold m, ties broken by the summed truncated
    squared residual), stopping once ``confidence`` is reached as Open3D does. The best one is
    re-fitted to its inliers until the inlier set stops growing. pool_size > 0 also keeps the
    ``pool_size`` best hypotheses seen (by the same key, not re-fitted), for re-scoring.
    Returns (T (4, 4) tgt_from_src, inlier mask (K,) bool, hypotheses drawn,
    pool (M, 4, 4) best first or None, pool inlier counts (M,) or None).
    """
    K = len(src)
    max_chunk = max(64, RANSAC_CHUNK_ELEMENTS // max(K, 1))
    chunk = 128   # grows x2 per step: cheap early stops on easy pairs, large vector steps on hard ones
    thr2 = threshold ** 2
    best_T, best_key = np.eye(4), (-1, -np.inf)
    pool = None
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
        if pool_size > 0:
            pool = _pool_merge(pool, T, counts, scores, pool_size)
        best = np.lexsort((-scores, -counts))[0]
        if (counts[best], scores[best]) > best_key:
            best_key, best_T = (int(counts[best]), float(scores[best])), T[best]
            needed = _iterations_needed(best_key[0] / K, confidence)
    pool_T = None if pool is None else pool[0]
    pool_counts = None if pool is None else pool[1]
    if best_key[0] < 3:
        return best_T, np.zeros(K, dtype=bool), drawn, pool_T, pool_counts
    best_T, inliers = refit_to_inliers(best_T, src, tgt, thr2)
    return best_T, inliers, drawn, pool_T, pool_counts


def ransac_correspondences(src: np.ndarray, tgt: np.ndarray, threshold: float, rng: np.random.Generator,
                           max_iterations: int = 100_000, confidence: float = 0.999,
                           edge_similarity: float = 0.9) -> tuple[np.ndarray, np.ndarray, int]:
    """The max-inlier pose of ``ransac_hypotheses``: (T (4, 4) tgt_from_src, inlier mask (K,),
    hypotheses drawn)."""
    T, inliers, drawn, _, _ = ransac_hypotheses(src, tgt, threshold, rng, max_iterations, confidence,
                                                edge_similarity)
    return T, inliers, drawn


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
        mutual = opts.mutual_filter
        if mutual == "auto":
            mutual = len(query_down.points) > SCENE_POINTS
        corr, mutual_used = match_features(feat_query, feat_ref, mutual)
        if len(corr) < MIN_CORRESPONDENCES:
            raise BackendFailure(f"only {len(corr)} feature correspondences (need {MIN_CORRESPONDENCES})")
        timings = {"features": t1 - t0, "matching": perf_counter() - t1}
        return voxel, query_down, ref_down, corr, mutual_used, timings


@register_backend("fpfh_ransac")
class FpfhRansac(_FpfhBackend):
    """FPFH + deterministic RANSAC; the K best distinct hypotheses re-scored on the dense clouds."""

    @dataclass
    class Options(FpfhOptions):
        """Options of ``fpfh_ransac``: FpfhOptions' fields, two of them with other defaults, and
        the RANSAC, re-scoring and polish options.

        Attributes:
            mutual_filter: "auto": one-way on objects (mutual drops true matches), mutual on scenes
            feature_max_nn: FPFH neighbours, 50 here (100 in FpfhOptions): sharper on partial views
            max_iterations: RANSAC hypotheses drawn at most
            ransac_confidence: RANSAC stops at this confidence of an all-inlier draw (Open3D's rule)
            edge_similarity: a triplet's edge lengths must agree to this ratio (Open3D's edge check)
            n_candidates: distinct RANSAC hypotheses re-scored (1: the max-inlier pose)
            pose_scorer: a POSE_SCORERS name; "inliers": most correspondence inliers
            distinct_rotation_deg: hypotheses closer than this AND 1 voxel are one
            local_refine_top: best-scored candidates polished by ICP before the pick ("auto": every
                re-scored candidate on objects, SCENE_POLISH_TOP on scenes; 0: off)
            local_refine_iterations: point-to-plane iterations of that polish
        """

        max_iterations: int = 100_000
        ransac_confidence: float = 0.999
        edge_similarity: float = 0.9
        mutual_filter: bool | str = "auto"
        feature_max_nn: int = 50
        n_candidates: int = 16
        pose_scorer: str = "geometric"
        distinct_rotation_deg: float = 5.0
        local_refine_top: int | str = "auto"
        local_refine_iterations: int = 15

        def __post_init__(self):
            super().__post_init__()
            if int(self.n_candidates) < 1:
                raise ValueError(f"n_candidates: expected a positive integer, got {self.n_candidates!r}")
            if self.local_refine_top != "auto" and not (isinstance(self.local_refine_top, int)
                                                        and self.local_refine_top >= 0):
                raise ValueError(f"local_refine_top: expected 'auto' or an integer >= 0, got {self.local_refine_top!r}")
            if int(self.local_refine_iterations) < 0:
                raise ValueError(f"local_refine_iterations: expected an integer >= 0, got {self.local_refine_iterations!r}")
            if self.pose_scorer != "inliers" and self.pose_scorer not in POSE_SCORERS:
                raise ValueError(f"pose_scorer: expected 'inliers' or one of {sorted(POSE_SCORERS)}, "
                                 f"got {self.pose_scorer!r}")

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        opts = self.options
        voxel, query_down, ref_down, corr, mutual_used, timings = self._features(query, ref)
        pts_query, pts_ref = np.asarray(query_down.points), np.asarray(ref_down.points)
        src, tgt = pts_query[corr[:, 0]], pts_ref[corr[:, 1]]
        threshold = opts.distance_mult * voxel

        t0 = perf_counter()
        rng = np.random.default_rng(seed)
        rescore = int(opts.n_candidates) > 1 and opts.pose_scorer != "inliers"
        T, inliers, drawn, pool, _ = ransac_hypotheses(
            src, tgt, threshold, rng, int(opts.max_iterations), float(opts.ransac_confidence),
            float(opts.edge_similarity), pool_size=CANDIDATE_POOL_FACTOR * int(opts.n_candidates) if rescore else 0)
        timings["ransac"] = perf_counter() - t0
        if int(inliers.sum()) < 3:
            raise BackendFailure(f"RANSAC found no consistent triplet among {len(corr)} correspondences")
        info = {"voxel": voxel, "scale": resolve_lengths(opts, ref.extent, ("voxel",))[1],
                "num_correspondences": int(len(corr)), "mutual_filter": mutual_used,
                "hypotheses": int(drawn), "distance_threshold": threshold}
        if rescore and pool is not None:
            t0 = perf_counter()
            T, inliers, info["candidates"] = self._rescore(query, ref, query_down, ref_down, T, pool, src, tgt,
                                                             threshold, voxel)
            timings["rescore"] = perf_counter() - t0
        n_inliers = int(inliers.sum())
        confidence, fitness = fit_confidence(query_down, ref_down, T, threshold, n_inliers)
        info.update(num_inliers=n_inliers, inlier_ratio=n_inliers / len(corr), fitness_voxel=fitness)
        return BackendOutput(T, pts_query, pts_ref, corr[inliers], confidence, timings, info)

    def _rescore(self, query, ref, query_down, ref_down, T_best, pool, src, tgt, threshold, voxel):
        """The max-inlier pose and the pool's best distinct hypotheses, each re-fitted to its
        correspondence inliers, scored by the pose scorer; the best score wins (ties: more
        inliers). -> (T, inliers (K,) bool, info dict)."""
        opts = self.options
        thr2 = threshold ** 2
        candidates = np.concatenate([T_best[None], pool])
        keep = distinct_poses(candidates, int(opts.n_candidates), float(opts.distinct_rotation_deg), voxel)
        fitted, inlier_sets = [], []
        for i in keep:   # keep[0] == 0: the max-inlier pose, already re-fitted
            if i == 0:
                T_fit, inl = T_best, np.sum((transform_points(T_best, src) - tgt) ** 2, axis=1) < thr2
            else:
                T_fit, inl = refit_to_inliers(candidates[i], src, tgt, thr2)
            fitted.append(T_fit)
            inlier_sets.append(inl)
        fitted = np.stack(fitted)

        def score(poses):
            return np.asarray(POSE_SCORERS[opts.pose_scorer](query, ref, poses, query_down=query_down,
                                                             ref_down=ref_down, voxel=voxel), dtype=np.float64)

        scores = score(fitted)
        polished = []
        n_polish = opts.local_refine_top
        if n_polish == "auto":
            n_polish = SCENE_POLISH_TOP if len(query_down.points) > SCENE_POINTS else len(fitted)
        if int(n_polish) > 0 and int(opts.local_refine_iterations) > 0:
            top = np.argsort(-np.round(scores, 12), kind="stable")[:int(n_polish)]
            refined = np.stack([polish_pose(query_down, ref_down, fitted[i], threshold,
                                            int(opts.local_refine_iterations)) for i in top])
            refined_scores = score(refined)
            for i, T_new, s_new in zip(top, refined, refined_scores):
                if s_new > scores[i]:
                    fitted[i], scores[i] = T_new, s_new
                    inlier_sets[i] = np.sum((transform_points(T_new, src) - tgt) ** 2, axis=1) < thr2
                    polished.append(int(i))
        counts = np.array([inl.sum() for inl in inlier_sets])
        best = int(np.lexsort((-counts, -np.round(scores, 12)))[0])
        info = {"n": int(len(fitted)), "chosen": best, "scorer": opts.pose_scorer,
                "scores": scores.tolist(), "inliers": counts.tolist(), "polished": polished, "settled": False}
        if int(n_polish) > 0 and int(opts.local_refine_iterations) > 0:
            T_set = polish_pose(query_down, ref_down, fitted[best], sorted({threshold, voxel}, reverse=True),
                                SETTLE_ITERATIONS)
            fine = settle_scores(ref, np.stack([fitted[best], T_set]), query_down=query_down, ref_down=ref_down,
                                 voxel=voxel)
            if fine[1] > fine[0]:
                fitted[best], info["settled"] = T_set, True
                inlier_sets[best] = np.sum((transform_points(T_set, src) - tgt) ** 2, axis=1) < thr2
        return fitted[best], inlier_sets[best], info


@register_backend("fpfh_fgr")
class FpfhFgr(_FpfhBackend):
    """FPFH + Open3D Fast Global Registration over the same correspondences."""

    @dataclass
    class Options(FpfhOptions):
        """Options of ``fpfh_fgr``: FpfhOptions' fields and Open3D's FastGlobalRegistrationOption,
        with the correspondence distance ``distance_mult`` x voxel.

        Attributes:
            iterations: FGR iterations (iteration_number)
            tuple_scale: edge-length similarity a tuple must reach between the clouds (tuple test)
            max_tuples: tuples kept at most (maximum_tuple_count)
        """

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
