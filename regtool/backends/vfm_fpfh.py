"""Backend "vfm_fpfh": training-free fusion of frozen image-backbone features with FPFH (FreeZe-style).

Algorithm (query = source, reference = target; scales are multiples of the voxel, itself a
fraction of the REFERENCE extent, exactly as in fpfh_ransac):
1. geometry: fpfh_ransac's own front end (regtool.backends.fpfh.fpfh_cloud): voxel-grid
   averaged points, normals at ``normal_radius_mult`` voxels towards the camera, Open3D FPFH at
   ``feature_radius_mult`` voxels.
2. image: the masked 224x224 crop of each view through the frozen backbone (both crops in one
   batch). Each voxel point (camera frame) is projected with K into its image, and every selected
   token map (EfficientNet-Lite0: ``stages`` among "s8", "s16", "s32", each at its own
   resolution) is bilinearly sampled there; each stage is L2-normalised, then the concatenation.
3. fusion: each descriptor is centred on the joint mean of both views (``centre_fpfh`` /
   ``centre_vfm``) and L2-normalised; the fused similarity is
   ``(1 - w) cos(fpfh) + w cos(vfm)``, w = ``fusion_weight`` (0: FPFH only, 1: image only).
4. matching: every query point's nearest neighbour of the fused similarity ("nn", the default:
   RANSAC sorts out the outliers, and it beat mutual matching on training objects), mutual
   nearest neighbours ("mutual"; fewer than ``min_mutual``: the best one-way matches) or Lowe's
   ratio test ("ratio").
5. ransac: fpfh_ransac's seeded, vectorised RANSAC (regtool.backends.fpfh.ransac_correspondences;
   Open3D's checks and stopping rule), inlier distance ``distance_mult`` voxels. Deterministic:
   same inputs + seed, same pose (Open3D's own multi-threaded RANSAC is not).
6. optional ICP inside the backend (``icp``, via regtool.refine.refine_pose); ``register(...,
   refine=...)`` does the same after any backend.

Confidence: as fpfh_ransac (regtool.backends.fpfh.fit_confidence): the fraction of voxel query
points within the inlier distance of a voxel reference point under the pose, times
min(1, inliers / 30).
"""
from __future__ import annotations

from dataclasses import dataclass
from time import perf_counter

import numpy as np

from regtool.backends.fpfh import FpfhOptions, fit_confidence, fpfh_cloud, ransac_correspondences
from regtool.backends.registry import Backend, BackendFailure, BackendOutput, register_backend
from regtool.errors import InputError
from regtool.scales import check_metric_options, resolve_lengths

MATCHING = ("mutual", "ratio", "nn")
EFFNET_STAGES = ("s8", "s16", "s32")
MIN_CORRESPONDENCES = 3


@dataclass
class VfmFpfhOptions:
    """Options of vfm_fpfh. voxel = ``voxel`` (m) when given, else ``voxel_rel`` x the reference
    extent; radii and the RANSAC inlier distance are multiples of the voxel (the same defaults as
    fpfh_ransac).

    Attributes:
        backbone: the frozen image backbone (a regtool.models.backbone name)
        backbone_weights: None: the packaged ImageNet weights; a local checkpoint path, or "random"
        device: "cpu" or "cuda", where the backbone runs
        stages: EfficientNet-Lite0 token maps sampled (comma-separated)
        crop_background: "zero" | "keep"
        crop_pad_rel: crop square = mask box x (1 + pad)
        voxel_rel: voxel = voxel_rel x reference extent (m)
        voxel: metric voxel (m); wins over voxel_rel when given (scenes)
        normal_radius_mult: normal radius = this x voxel
        feature_radius_mult: FPFH radius = this x voxel
        feature_max_nn: neighbours at most within the FPFH radius
        fusion_weight: weight of the image-feature similarity (0..1), tuned on training objects
        centre_fpfh: centre FPFH on the joint mean before normalising
        centre_vfm: centre the image features on the joint mean before normalising
        matching: "nn" (tuned on training objects) | "mutual" | "ratio"
        ratio: Lowe ratio for matching="ratio"
        min_mutual: fewer mutual matches: fall back to one-way matches
        ransac_max_iterations: RANSAC hypotheses drawn at most
        ransac_confidence: adaptive stop (Open3D's rule)
        distance_mult: RANSAC inlier distance = this x voxel
        edge_length_ratio: triplet edges must agree to this ratio
        icp: None or a regtool.refine method, e.g. "point_to_plane"
        num_threads: torch intra-op threads for the backbone (None: torch's own; regtool._threads)
    """

    backbone: str = "efficientnet_lite0"
    backbone_weights: str | None = None
    device: str = "cpu"
    stages: str = "s8,s16,s32"
    crop_background: str = "zero"
    crop_pad_rel: float = 0.1
    voxel_rel: float = 0.04
    voxel: float | None = None
    normal_radius_mult: float = 2.0
    feature_radius_mult: float = 5.0
    feature_max_nn: int = 100
    fusion_weight: float = 0.65
    centre_fpfh: bool = True
    centre_vfm: bool = True
    matching: str = "nn"
    ratio: float = 0.9
    min_mutual: int = 12
    ransac_max_iterations: int = 100_000
    ransac_confidence: float = 0.999
    distance_mult: float = 1.5
    edge_length_ratio: float = 0.9
    icp: str | None = None
    num_threads: int | None = 1

    def __post_init__(self):
        if self.matching not in MATCHING:
            raise InputError(f"matching: expected one of {list(MATCHING)}, got {self.matching!r}")
        if not 0.0 <= float(self.fusion_weight) <= 1.0:
            raise InputError(f"fusion_weight: expected a weight in [0, 1], got {self.fusion_weight!r}")
        if not 0.0 < float(self.ratio) <= 1.0:
            raise InputError(f"ratio: expected a value in (0, 1], got {self.ratio!r}")
        if not 0.0 < float(self.edge_length_ratio) < 1.0:
            raise InputError(f"edge_length_ratio: expected a value in (0, 1), got {self.edge_length_ratio!r}")
        for name in ("voxel_rel", "normal_radius_mult", "feature_radius_mult", "distance_mult", "crop_pad_rel"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= (0 if name == "crop_pad_rel" else 1e-6)):
                raise InputError(f"{name}: expected a positive number, got {value!r}")
        try:
            check_metric_options(self, ("voxel",))
        except ValueError as exc:
            raise InputError(str(exc)) from exc
        for name in ("feature_max_nn", "ransac_max_iterations", "min_mutual"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"{name}: expected a positive integer, got {getattr(self, name)!r}")
        from regtool._threads import check_thread_count

        check_thread_count(self.num_threads, "num_threads")
        if self.crop_background not in ("zero", "keep"):
            raise InputError(f"crop_background: expected 'zero' or 'keep', got {self.crop_background!r}")
        from regtool.backends.cvsi import resolve_device

        resolve_device(self.device)       # "cpu" / "cuda[:N]", an InputError when CUDA is missing
        stages = self.stage_list()
        if not stages or any(s not in EFFNET_STAGES for s in stages) or len(set(stages)) != len(stages):
            raise InputError(f"stages: expected distinct comma-separated names from {list(EFFNET_STAGES)}, "
                             f"got {self.stages!r}")
        if self.icp is not None:
            from regtool.refine import REFINE_METHODS

            if self.icp not in REFINE_METHODS:
                raise InputError(f"icp: expected None or one of {list(REFINE_METHODS)}, got {self.icp!r}")

    def stage_list(self) -> list[str]:
        return [s.strip() for s in str(self.stages).split(",") if s.strip()]

    def fpfh_options(self) -> FpfhOptions:
        return FpfhOptions(voxel_rel=self.voxel_rel, normal_radius_mult=self.normal_radius_mult,
                           feature_radius_mult=self.feature_radius_mult, feature_max_nn=int(self.feature_max_nn),
                           distance_mult=self.distance_mult)


# ----------------------------------------------------------------------------- features

def project_points(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """points (N, 3) metres camera frame (z > 0), K (3, 3) -> (N, 2) float64 pixels (u = column,
    v = row; pixel centres at integer coordinates, as PreparedView.pixels)."""
    z = np.maximum(points[:, 2], 1e-9)
    return np.stack([K[0, 0] * points[:, 0] / z + K[0, 2], K[1, 1] * points[:, 1] / z + K[1, 2]], axis=1)


def centred_unit(feat_q: np.ndarray, feat_r: np.ndarray, centre: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(Nq, D), (Nr, D) -> both centred on their joint mean (if ``centre``) and L2-normalised per row."""
    mean = np.concatenate([feat_q, feat_r]).mean(axis=0) if centre else 0.0

    def unit(f):
        f = f - mean
        return f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)

    return unit(feat_q), unit(feat_r)


def fused_similarity(fpfh_q, fpfh_r, vfm_q, vfm_r, weight: float, centre_fpfh: bool = True,
                     centre_vfm: bool = True) -> np.ndarray:
    """FPFH (Nq, 33), (Nr, 33) and image features (Nq, C), (Nr, C) (None when weight is 0) ->
    (Nq, Nr) similarity (1 - weight) cos(fpfh) + weight cos(vfm), in [-1, 1]."""
    similarity = np.zeros((len(fpfh_q), len(fpfh_r)))
    if weight < 1:
        fq, fr = centred_unit(fpfh_q, fpfh_r, centre_fpfh)
        similarity += (1 - weight) * (fq @ fr.T)
    if weight > 0:
        vq, vr = centred_unit(vfm_q, vfm_r, centre_vfm)
        similarity += weight * (vq @ vr.T)
    return similarity


# ----------------------------------------------------------------------------- matching

def match_similarity(similarity: np.ndarray, mode: str = "mutual", ratio: float = 0.9,
                     min_mutual: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """similarity (Nq, Nr) (larger = more alike) -> (correspondences (K, 2) int64 [query, ref],
    scores (K,)) sorted by decreasing score (ties by query index)."""
    nn_r = similarity.argmax(axis=1)
    best = similarity[np.arange(len(similarity)), nn_r]
    q = np.arange(len(similarity))
    if mode == "mutual":
        keep = similarity.argmax(axis=0)[nn_r] == q
        if keep.sum() < min_mutual:
            keep = np.zeros(len(q), bool)
            keep[np.argsort(-best, kind="stable")[: max(min_mutual, 3 * int(keep.sum()))]] = True
    elif mode == "ratio":
        if similarity.shape[1] < 2:
            keep = np.ones(len(q), bool)
        else:
            second = np.partition(similarity, -2, axis=1)[:, -2]
            # ratio test on distances of unit vectors: d^2 = 2 - 2 s
            d1 = np.sqrt(np.maximum(2 - 2 * best, 0))
            d2 = np.sqrt(np.maximum(2 - 2 * second, 0))
            keep = d1 < ratio * d2
            if keep.sum() < min_mutual:
                keep = np.zeros(len(q), bool)
                keep[np.argsort(d1 / np.maximum(d2, 1e-12), kind="stable")[:min_mutual]] = True
    else:
        keep = np.ones(len(q), bool)
    corr = np.stack([q[keep], nn_r[keep]], axis=1).astype(np.int64)
    scores = best[keep]
    order = np.argsort(-scores, kind="stable")
    return corr[order], scores[order]


# ----------------------------------------------------------------------------- backend

@register_backend("vfm_fpfh")
class VfmFpfhBackend(Backend):
    """Frozen image-backbone features + fpfh_ransac's FPFH, fused matching, deterministic RANSAC (+ ICP)."""

    needs_image = True
    Options = VfmFpfhOptions

    def __init__(self, options: VfmFpfhOptions):
        super().__init__(options)
        self._backbone = None
        if options.fusion_weight > 0:
            self.backbone   # load now: a bad backbone name or weights path fails at once (InputError)

    @property
    def backbone(self):
        if self._backbone is None:
            from regtool.models.backbone import build_backbone

            self._backbone = build_backbone(self.options.backbone, self.options.backbone_weights)
            self._backbone.to(self.options.device)
        return self._backbone

    def token_maps(self, views: list) -> tuple[list, list]:
        """PreparedViews -> (crops (ViewCrop per view), token maps: list of (B, C_s, h_s, w_s) tensors,
        one per selected stage, batch index = view index). Each view's backbone maps are computed
        once and kept on the view (``regtool.models.backbone.view_stage_maps``): cvsi, whose pool
        this backend joins, runs the same backbone on the same crop."""
        import torch

        from regtool.models.backbone import EfficientNetLite0Tokens, view_stage_maps
        from regtool.models.crops import cached_crop

        opts = self.options
        crops = [cached_crop(v, pad_rel=opts.crop_pad_rel, background=opts.crop_background) for v in views]
        per_view = [view_stage_maps(v, self.backbone, opts.backbone_weights, pad_rel=opts.crop_pad_rel,
                                    background=opts.crop_background, device=opts.device) for v in views]
        maps = [torch.cat(stage) for stage in zip(*per_view)]
        if isinstance(self.backbone, EfficientNetLite0Tokens):
            maps = [dict(zip(EFFNET_STAGES, maps))[s] for s in opts.stage_list()]
        return crops, maps

    def image_features(self, views: list, points: list) -> list[np.ndarray]:
        """PreparedViews and per view (N_i, 3) camera-frame points -> per view (N_i, C) float64 image
        features: every token map sampled at the points' projections, each stage L2-normalised,
        concatenated and L2-normalised again."""
        import torch
        import torch.nn.functional as F

        from regtool.models.crops import sample_point_features

        crops, maps = self.token_maps(views)
        feats = []
        with torch.inference_mode():
            for i, (view, crop, pts) in enumerate(zip(views, crops, points)):
                uv = torch.from_numpy(crop.to_crop(project_points(pts, view.K))).float()[None]
                per_stage = [F.normalize(sample_point_features(m[i:i + 1], uv, crop.size)[0], dim=1) for m in maps]
                feats.append(F.normalize(torch.cat(per_stage, dim=1), dim=1).double().cpu().numpy())
        return feats

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        opts = self.options
        timings = {}
        fpfh_opts = opts.fpfh_options()
        lengths, scale_info = resolve_lengths(opts, float(ref.extent), ("voxel",))
        voxel = lengths["voxel"]

        t0 = perf_counter()
        query_down, fpfh_query = fpfh_cloud(query, voxel, fpfh_opts)
        ref_down, fpfh_ref = fpfh_cloud(ref, voxel, fpfh_opts)
        pts_q, pts_r = np.asarray(query_down.points), np.asarray(ref_down.points)
        timings["features"] = perf_counter() - t0

        t0 = perf_counter()
        vfm_q = vfm_r = None
        if opts.fusion_weight > 0:    # one view per backbone batch: a Reference's features are reused bit for bit
            from regtool._threads import torch_threads
            from regtool.reference import reference_cached

            key = ("vfm_features", opts.backbone, opts.backbone_weights, opts.device, opts.stages, opts.crop_background,
                   float(opts.crop_pad_rel), opts.num_threads, voxel, float(opts.normal_radius_mult),
                   float(opts.feature_radius_mult), int(opts.feature_max_nn))
            with torch_threads(opts.num_threads):
                vfm_r = reference_cached(ref, key, lambda: self.image_features([ref], [pts_r])[0])
                vfm_q = self.image_features([query], [pts_q])[0]
        timings["backbone"] = perf_counter() - t0

        t0 = perf_counter()
        similarity = fused_similarity(np.asarray(fpfh_query.data).T, np.asarray(fpfh_ref.data).T, vfm_q, vfm_r,
                                      float(opts.fusion_weight), opts.centre_fpfh, opts.centre_vfm)
        corr, _ = match_similarity(similarity, opts.matching, opts.ratio, opts.min_mutual)
        timings["matching"] = perf_counter() - t0
        if len(corr) < MIN_CORRESPONDENCES:
            raise BackendFailure(f"only {len(corr)} correspondences (need {MIN_CORRESPONDENCES})")

        t0 = perf_counter()
        threshold = opts.distance_mult * voxel
        T, inliers, drawn = ransac_correspondences(
            pts_q[corr[:, 0]], pts_r[corr[:, 1]], threshold, np.random.default_rng(seed),
            int(opts.ransac_max_iterations), float(opts.ransac_confidence), float(opts.edge_length_ratio))
        timings["ransac"] = perf_counter() - t0
        n_inliers = int(inliers.sum())
        if n_inliers < 3:
            raise BackendFailure(f"RANSAC found no consistent triplet among {len(corr)} correspondences")

        info = {"voxel": voxel, "scale": scale_info, "n_query_points": len(pts_q), "n_ref_points": len(pts_r),
                "n_correspondences": len(corr), "n_inliers": n_inliers, "inlier_ratio": n_inliers / len(corr),
                "ransac_threshold": threshold, "hypotheses": int(drawn), "fusion_weight": float(opts.fusion_weight)}
        if opts.icp is not None:
            from regtool.refine import refine_pose

            t0 = perf_counter()
            T_icp, info["icp"] = refine_pose(query, ref, T, method=opts.icp)
            if np.all(np.isfinite(T_icp)):
                T = T_icp
            timings["icp"] = perf_counter() - t0

        confidence, info["fitness_voxel"] = fit_confidence(query_down, ref_down, T, threshold, n_inliers)
        return BackendOutput(transformation=T, query_points=pts_q, ref_points=pts_r,
                             correspondences=corr[inliers], confidence=confidence, timings=timings, info=info)
