"""Point pair feature voting (Drost et al. 2010), vectorised in numpy; ``ppf_icp`` adds ICP.

The reference is the model, the query is the scene. Algorithm:
1. voxelise both clouds at ``voxel_rel`` x the REFERENCE extent, with normals (towards the camera);
2. model table: for every ordered model point pair (m_r, m_i) the point pair feature
   F = (|d|, angle(n_r, d), angle(n_i, d), angle(n_r, n_i)), d = m_i - m_r, quantised (distance step
   = voxel, angle step = pi / angle_bins) and hashed to one integer key, stored with m_r's index
   and the pair's angle alpha_m about the x axis once m_r sits at the origin with n_r along +x;
3. voting: every ``scene_ref_step``-th scene point s_r pairs with every scene point within the
   model's diameter; equal keys look up model pairs, each voting for (m_r, alpha_m - alpha_s) in
   s_r's accumulator; each s_r's peaks give poses T = T_m^-1 R_x(alpha) T_s;
4. pose clustering: poses closer than ``cluster_rotation_deg`` and ``cluster_translation_rel`` x
   extent join the highest-voted pose's cluster; the cluster with most votes wins, its poses
   averaged (vote-weighted).
No Python loop runs over point pairs; the greedy clustering loops over the (few hundred) poses.
"""
from __future__ import annotations

from dataclasses import dataclass
from time import perf_counter

import numpy as np
from scipy.spatial import cKDTree

from regtool.backends.registry import Backend, BackendFailure, BackendOutput, register_backend
from regtool.geometry.normals import downsample_with_normals, estimate_normals_towards_camera
from regtool.geometry.se3 import transform_points
from regtool.refine import REFINE_METHODS
from regtool.scales import check_metric_options, resolve_lengths
from regtool.verify import refine_checked

MIN_POINTS = 10
METRIC_LENGTHS = ("voxel", "normal_radius", "cluster_translation")   # each also as <name>_rel
COARSE_ICP_LEVELS = ((0.03, 0.1),)   # ppf_icp's quick ICP of each candidate (x reference extent)
FULL_CONFIDENCE_CLUSTER = 3   # winning cluster size (poses) at which size stops limiting confidence


@dataclass
class PpfOptions:
    """Scales are fractions of the REFERENCE extent (``*_rel``) unless given in metres (``voxel``,
    ``normal_radius``, ``cluster_translation``: a metric value wins); angles in bins or degrees.

    Attributes:
        voxel_rel: sampling and distance step (Drost: 0.05 x diameter)
        voxel: the same in metres
        normal_radius_rel: normals on the full cloud, radius = this x extent
        normal_radius: the same in metres
        angle_bins: feature angle step pi / 30 = 6 deg
        alpha_bins: rotation angle step 2 pi / 30 = 12 deg
        scene_ref_step: every 5th scene point is a reference point
        peaks_per_ref: accumulator peaks kept per scene reference point
        cluster_rotation_deg: poses closer than this rotation (deg) and cluster_translation_rel
            join one cluster
        cluster_translation_rel: the clustering's translation bound, x reference extent, measured
            where the poses move the query's centre
        cluster_translation: the same in metres
        fitness_distance_mult: confidence's inlier distance = this x voxel
        max_model_points: model points kept (farthest-point) if voxelising leaves more
        max_pairs_per_key: model pairs kept per feature key (frequent keys thinned)
    """

    voxel_rel: float = 0.05
    voxel: float | None = None
    normal_radius_rel: float = 0.04
    normal_radius: float | None = None
    angle_bins: int = 30
    alpha_bins: int = 30
    scene_ref_step: int = 5
    peaks_per_ref: int = 3
    cluster_rotation_deg: float = 20.0
    cluster_translation_rel: float = 0.1
    cluster_translation: float | None = None
    fitness_distance_mult: float = 1.5
    max_model_points: int = 600
    max_pairs_per_key: int = 40

    def __post_init__(self):
        for name in ("voxel_rel", "normal_radius_rel", "cluster_rotation_deg", "cluster_translation_rel",
                     "fitness_distance_mult"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        check_metric_options(self, METRIC_LENGTHS)
        for name in ("angle_bins", "alpha_bins", "scene_ref_step", "peaks_per_ref", "max_model_points",
                     "max_pairs_per_key"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: expected a positive integer, got {getattr(self, name)!r}")


# ---------------------------------------------------------------------------- features
def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in [0, pi] between (..., 3) vectors, broadcast (robust atan2 form; the cross and dot
    products spelled out per component: the arithmetic of np.cross and np.linalg.norm, faster)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    return np.arctan2(np.sqrt(c0 * c0 + c1 * c1 + c2 * c2), a0 * b0 + a1 * b1 + a2 * b2)


def point_pair_features(p_r, n_r, p_i, n_i) -> np.ndarray:
    """(..., 3) points/normals of reference and second points (broadcast) -> (..., 4) features
    (distance m, angle(n_r, d), angle(n_i, d), angle(n_r, n_i)) in radians, d = p_i - p_r."""
    d = p_i - p_r
    dist = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])
    return np.stack([dist, _angle(n_r, d), _angle(n_i, d), _angle(n_r, n_i)], axis=-1)


def quantise_features(F: np.ndarray, distance_step: float, angle_bins: int) -> np.ndarray:
    """(P, 4) features -> (P,) int64 hash keys of the quantised features."""
    f_dist = np.floor(F[:, 0] / distance_step).astype(np.int64)
    f_ang = np.minimum(np.floor(F[:, 1:] / (np.pi / angle_bins)).astype(np.int64), angle_bins - 1)
    return ((f_dist * angle_bins + f_ang[:, 0]) * angle_bins + f_ang[:, 1]) * angle_bins + f_ang[:, 2]


def local_frames(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N, 3) points and unit normals -> (N, 4, 4) T_local_from_cam moving the point to the
    origin and its normal onto +x (the rotation about n x e_x, Rodrigues)."""
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    axis = np.stack([np.zeros(len(n)), n[:, 2], -n[:, 1]], axis=1)     # n x e_x
    s, c = np.linalg.norm(axis, axis=1), n[:, 0]
    k = axis / np.maximum(s, 1e-12)[:, None]
    Kx = np.zeros((len(n), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2] = -k[:, 2], k[:, 1]
    Kx[:, 1, 0], Kx[:, 1, 2] = k[:, 2], -k[:, 0]
    Kx[:, 2, 0], Kx[:, 2, 1] = -k[:, 1], k[:, 0]
    R = np.eye(3) + s[:, None, None] * Kx + (1 - c)[:, None, None] * (Kx @ Kx)
    R[c < -1 + 1e-9] = np.diag([-1.0, -1.0, 1.0])      # normal along -x: half turn about z
    T = np.tile(np.eye(4), (len(n), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = -np.einsum("nij,nj->ni", R, points)
    return T


def rotation_x(alpha: np.ndarray) -> np.ndarray:
    """(P,) angles (rad) -> (P, 4, 4) rotations about +x."""
    c, s = np.cos(alpha), np.sin(alpha)
    T = np.tile(np.eye(4), (len(alpha), 1, 1))
    T[:, 1, 1], T[:, 1, 2], T[:, 2, 1], T[:, 2, 2] = c, -s, s, c
    return T


# ---------------------------------------------------------------------------- model and voting
@dataclass
class PpfModel:
    """Hashed model table: keys sorted (P,), and per entry the model reference point index and
    alpha_m; plus the model's points, normals, local frames and diameter (m). key_starts
    (max key + 2,): the entries of key k are keys[key_starts[k]:key_starts[k + 1]]."""

    keys: np.ndarray
    ref_index: np.ndarray
    alpha: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    frames: np.ndarray
    diameter: float
    key_starts: np.ndarray


def thin_frequent_keys(sorted_keys: np.ndarray, max_per_key: int) -> np.ndarray:
    """(P,) sorted keys -> (P,) bool keeping at most ``max_per_key`` evenly spread entries of each
    key. Very frequent features (flat regions) match everywhere and would dominate the votes."""
    starts = np.r_[0, np.nonzero(np.diff(sorted_keys))[0] + 1]
    counts = np.diff(np.r_[starts, len(sorted_keys)])
    count = np.repeat(counts, counts)
    rank = np.arange(len(sorted_keys)) - np.repeat(starts, counts)
    return (count <= max_per_key) | ((rank + 1) * max_per_key // count > rank * max_per_key // count)


def build_model(points: np.ndarray, normals: np.ndarray, distance_step: float, angle_bins: int,
                max_per_key: int) -> PpfModel:
    """Every ordered pair (r, i), r != i, of the model points (M, 3) with unit normals (M, 3);
    at most ``max_per_key`` pairs per hash key."""
    M = len(points)
    off_diagonal = ~np.eye(M, dtype=bool)
    r = np.nonzero(off_diagonal)[0]
    features = point_pair_features(points[:, None], normals[:, None], points[None], normals[None])   # (M, M, 4)
    keys = quantise_features(features[off_diagonal], distance_step, angle_bins)
    frames = local_frames(points, normals)
    alpha = alpha_grid(frames, points)[off_diagonal]
    order = np.argsort(keys, kind="stable")
    order = order[thin_frequent_keys(keys[order], max_per_key)]
    diameter = float(np.max(features[..., 0]))
    keys = keys[order]
    key_starts = np.searchsorted(keys, np.arange(int(keys[-1]) + 2)) if len(keys) else np.zeros(1, np.int64)
    return PpfModel(keys, r[order], alpha[order], points, normals, frames, diameter, key_starts)


def alpha_grid(frames: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(R, 4, 4) local frames of reference points, (N, 3) second points -> (R, N) angle alpha in
    (-pi, pi] of every second point about +x in every reference point's frame (the angle of the
    pair's second point once the reference point sits at the origin with its normal along +x)."""
    R, t = frames[:, :3, :3], frames[:, :3, 3]
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    q1 = R[:, 1, 0, None] * x + R[:, 1, 1, None] * y + R[:, 1, 2, None] * z + t[:, 1, None]
    q2 = R[:, 2, 0, None] * x + R[:, 2, 1, None] * y + R[:, 2, 2, None] * z + t[:, 2, None]
    return np.arctan2(q2, q1)


def vote(model: PpfModel, scene_points, scene_normals, scene_refs: np.ndarray, distance_step: float,
         angle_bins: int, alpha_bins: int, peaks_per_ref: int):
    """Hough voting of the scene reference points ``scene_refs`` (R,) over (model point, alpha).

    Returns (poses (R * peaks, 4, 4) T_model_from_scene, votes (R * peaks,) float)."""
    R, M = len(scene_refs), len(model.points)
    features = point_pair_features(scene_points[scene_refs, None], scene_normals[scene_refs, None],
                                   scene_points[None], scene_normals[None])            # (R, N, 4)
    keep = features[..., 0] <= model.diameter
    keep[np.arange(R), scene_refs] = False
    ref_local = np.nonzero(keep)[0]
    keys = quantise_features(features[keep], distance_step, angle_bins)
    frames_scene = local_frames(scene_points[scene_refs], scene_normals[scene_refs])
    alpha_s = alpha_grid(frames_scene, scene_points)[keep]

    known = keys < len(model.key_starts) - 1
    lo = np.where(known, model.key_starts[np.minimum(keys, len(model.key_starts) - 2)], 0)
    counts = np.where(known, model.key_starts[np.minimum(keys + 1, len(model.key_starts) - 1)] - lo, 0)
    entry = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts - lo, counts)

    # alpha = alpha_m - alpha_s, binned over [-pi, pi) (the angle taken modulo 2 pi)
    turns = (model.alpha[entry] - np.repeat(alpha_s, counts) + np.pi) * (alpha_bins / (2 * np.pi))
    alpha_bin = np.floor(turns).astype(np.int64) % alpha_bins
    cell = np.repeat(ref_local * (M * alpha_bins), counts) + model.ref_index[entry] * alpha_bins + alpha_bin
    acc = np.bincount(cell, minlength=R * M * alpha_bins).reshape(R, M * alpha_bins)

    k = min(peaks_per_ref, M * alpha_bins)
    peak = np.argpartition(-acc, k - 1, axis=1)[:, :k]
    votes = np.take_along_axis(acc, peak, axis=1).reshape(-1).astype(np.float64)
    model_index, peak_alpha = np.divmod(peak.reshape(-1), alpha_bins)
    alpha_value = (peak_alpha + 0.5) * (2 * np.pi / alpha_bins) - np.pi
    frames_s = np.repeat(frames_scene, k, axis=0)
    poses = np.linalg.inv(model.frames[model_index]) @ rotation_x(alpha_value) @ frames_s
    return poses[votes > 0], votes[votes > 0]


def cluster_poses(poses: np.ndarray, votes: np.ndarray, rotation_deg: float, translation: float,
                  centre: np.ndarray) -> list[dict]:
    """Greedy pose clustering: in vote order, an unclustered pose gathers every unclustered pose
    within rotation_deg and ``translation`` m (translation compared at the scene ``centre`` (3,)).
    Returns clusters sorted by total votes: dicts with pose (4, 4) (vote-weighted mean), votes, size."""
    order = np.argsort(-votes, kind="stable")
    poses, votes = poses[order], votes[order]
    R = poses[:, :3, :3]
    flat = R.reshape(len(R), 9)
    cos = (flat @ flat.T - 1.0) / 2.0       # cosine of the relative rotation angle, trace(R_a^T R_b)
    close_rot = cos > np.cos(np.radians(rotation_deg))
    moved_centre = np.einsum("nij,j->ni", R, centre) + poses[:, :3, 3]
    close_trans = np.linalg.norm(moved_centre[:, None] - moved_centre[None], axis=2) < translation
    close = close_rot & close_trans
    free = np.ones(len(poses), dtype=bool)
    clusters = []
    for a in range(len(poses)):
        if not free[a]:
            continue
        members = np.nonzero(close[a] & free)[0]
        free[members] = False
        w = votes[members]
        U, _, Vt = np.linalg.svd(np.einsum("n,nij->ij", w, R[members]))
        R_mean = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt
        pose = np.eye(4)
        pose[:3, :3] = R_mean
        # mean translation keeping the mean of the moved scene centre
        pose[:3, 3] = (w @ moved_centre[members]) / w.sum() - R_mean @ centre
        clusters.append({"pose": pose, "votes": float(w.sum()), "size": int(len(members))})
    clusters.sort(key=lambda c: -c["votes"])
    return clusters


# ---------------------------------------------------------------------------- backends
def ppf_cloud(view, voxel: float, normal_radius: float):
    """PreparedView -> voxelised (points (N, 3), unit normals (N, 3)); normals estimated on the
    full cloud towards the camera (unless it has its own), then voxel-averaged."""
    pcd = view.point_cloud()
    if not pcd.has_normals():
        estimate_normals_towards_camera(pcd, normal_radius)
    down = downsample_with_normals(pcd, voxel, normal_radius)
    if len(down.points) < MIN_POINTS:
        raise BackendFailure(f"only {len(down.points)} points after voxelising at {voxel:.4g} m "
                             f"(need {MIN_POINTS}); lower voxel_rel")
    return np.asarray(down.points), np.asarray(down.normals)


def _fitness(T, query_points, ref_tree, threshold):
    d, j = ref_tree.query(transform_points(T, query_points), distance_upper_bound=threshold)
    inlier = np.isfinite(d)
    return float(inlier.mean()), np.stack([np.nonzero(inlier)[0], j[inlier]], axis=1).astype(np.int64)


@register_backend("ppf")
class Ppf(Backend):
    """Drost et al. 2010 point pair feature voting; the reference is the model."""

    Options = PpfOptions
    refine_candidates = 0   # ppf_icp refines this many best clusters

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        opts = self.options
        lengths, scale_info = resolve_lengths(opts, ref.extent, METRIC_LENGTHS)
        voxel, normal_radius = lengths["voxel"], lengths["normal_radius"]
        t0 = perf_counter()
        from regtool.reference import reference_cached

        key = ("ppf_model", voxel, normal_radius, int(opts.max_model_points), int(seed), int(opts.angle_bins),
               int(opts.max_pairs_per_key))
        ref_pts, ref_nrm, model, ref_tree = reference_cached(ref, key, lambda: self._model(ref, voxel, normal_radius, seed))
        query_pts, query_nrm = ppf_cloud(query, voxel, normal_radius)
        t1 = perf_counter()

        scene_refs = np.arange(0, len(query_pts), int(opts.scene_ref_step))
        poses, votes = vote(model, query_pts, query_nrm, scene_refs, voxel, int(opts.angle_bins),
                            int(opts.alpha_bins), int(opts.peaks_per_ref))
        if len(poses) == 0:
            raise BackendFailure("no model pair matched any scene pair feature")
        t2 = perf_counter()
        clusters = cluster_poses(poses, votes, opts.cluster_rotation_deg, lengths["cluster_translation"],
                                 query_pts.mean(axis=0))
        timings = {"model": t1 - t0, "voting": t2 - t1, "clustering": perf_counter() - t2}

        threshold = opts.fitness_distance_mult * voxel
        best = self._choose(clusters, query, ref, query_pts, ref_tree, threshold, timings)
        T, fitness, corr = best["pose"], best["fitness"], best["corr"]
        confidence = fitness * min(1.0, best["size"] / FULL_CONFIDENCE_CLUSTER)
        info = {"voxel": voxel, "scale": scale_info, "model_points": int(len(ref_pts)), "model_pairs": int(len(model.keys)),
                "scene_points": int(len(query_pts)), "scene_reference_points": int(len(scene_refs)),
                "votes": best["votes"], "cluster_size": best["size"], "num_clusters": len(clusters),
                "second_votes": clusters[1]["votes"] if len(clusters) > 1 else 0.0,
                "fitness_voxel": fitness, "distance_threshold": threshold}
        if "refine" in best:
            info["refine"] = best["refine"]
        return BackendOutput(T, query_pts, ref_pts, corr, confidence, timings, info)

    def _model(self, ref, voxel: float, normal_radius: float, seed: int):
        """The reference side, once per Reference: (model points (M, 3), normals (M, 3), PpfModel,
        k-d tree of the model points)."""
        opts = self.options
        ref_pts, ref_nrm = ppf_cloud(ref, voxel, normal_radius)
        if len(ref_pts) > opts.max_model_points:
            from regtool.geometry.sampling import farthest_point_indices

            keep = farthest_point_indices(ref_pts, int(opts.max_model_points), seed)
            ref_pts, ref_nrm = ref_pts[keep], ref_nrm[keep]
        model = build_model(ref_pts, ref_nrm, voxel, int(opts.angle_bins), int(opts.max_pairs_per_key))
        return ref_pts, ref_nrm, model, cKDTree(ref_pts)

    def _choose(self, clusters, query, ref, query_pts, ref_tree, threshold, timings):
        best = dict(clusters[0])
        best["fitness"], best["corr"] = _fitness(best["pose"], query_pts, ref_tree, threshold)
        return best


@register_backend("ppf_icp")
class PpfIcp(Ppf):
    """PPF voting, then a coarse ICP from each of the best clusters; the best fit is refined fully."""

    @dataclass
    class Options(PpfOptions):
        """Options of ``ppf_icp``: PpfOptions' fields and the ICP after the voting.

        Attributes:
            refine_candidates: best clusters given a coarse ICP; the best fit among them is then
                refined fully
            refine_method: the regtool.refine method of both ICP runs (REFINE_METHODS)
        """

        refine_candidates: int = 3
        refine_method: str = "point_to_plane"

        def __post_init__(self):
            super().__post_init__()
            if self.refine_method not in REFINE_METHODS:
                raise ValueError(f"refine_method: expected one of {list(REFINE_METHODS)}, got {self.refine_method!r}")
            if int(self.refine_candidates) < 1:
                raise ValueError(f"refine_candidates: expected a positive integer, got {self.refine_candidates!r}")

    def _choose(self, clusters, query, ref, query_pts, ref_tree, threshold, timings):
        t0 = perf_counter()
        method = self.options.refine_method
        candidates = []
        for cluster in clusters[: int(self.options.refine_candidates)]:
            T, _ = refine_checked(query, ref, cluster["pose"], method, levels=COARSE_ICP_LEVELS)
            fitness, _ = _fitness(T, query_pts, ref_tree, threshold)
            candidates.append(dict(cluster, pose=T, fitness=fitness))
        # the best coarse fit (earlier, more voted clusters win ties) gets the full refinement
        best = max(candidates, key=lambda c: c["fitness"])
        best["pose"], best["refine"] = refine_checked(query, ref, best["pose"], method)
        best["fitness"], best["corr"] = _fitness(best["pose"], query_pts, ref_tree, threshold)
        timings["refine"] = perf_counter() - t0
        return best
