"""Centroid-aligned initialisation + multi-scale ICP, for small motions.

1. start from the identity rotation with the query's robust centre moved onto the reference's;
2. refine with regtool.refine (point-to-plane by default, Tukey kernel), its first level
   searching correspondences within ``initial_distance_rel`` x the REFERENCE extent (or
   ``initial_distance`` metres; every ``*_rel`` length has such a metric twin that wins when given),
   kept where the verifier scores it at least as high as the start (``regtool.verify.refine_checked``);
3. confidence = the fraction of voxelised query points within ``fitness_distance_rel`` x extent
   of the reference under the final pose (ICP always converges somewhere: this says how well).
"""
from __future__ import annotations

from dataclasses import dataclass
from time import perf_counter

import numpy as np
from scipy.spatial import cKDTree

from regtool.backends.registry import Backend, BackendFailure, BackendOutput, register_backend
from regtool.geometry.sampling import voxel_downsample
from regtool.geometry.se3 import make_transform, transform_points
from regtool.refine import REFINE_METHODS
from regtool.scales import check_metric_options, resolve_lengths
from regtool.verify import refine_checked

MIN_POINTS = 10
METRIC_LENGTHS = ("voxel", "initial_distance", "fitness_distance")   # each also as <name>_rel


@register_backend("icp")
class Icp(Backend):
    """Centroid alignment + ICP (regtool.refine)."""

    @dataclass
    class Options:
        """Options of ``icp``: the query's centre moved onto the reference's, then three ICP
        levels whose correspondence distance starts at ``initial_distance_rel`` and halves twice,
        and a fourth within 0.02 x the reference extent.

        Attributes:
            refine_method: any regtool.refine method (REFINE_METHODS)
            kernel: robust kernel of the ICP levels, "tukey" | "huber" | "none"
            initial_distance_rel: first level's correspondence distance (x reference extent)
            initial_distance: the same in metres (wins when given)
            max_iterations: ICP iterations per level
            fitness_distance_rel: distance (x reference extent) within which a query point counts
                as matched for the returned fitness, confidence and correspondences
            fitness_distance: the same in metres (wins when given)
            voxel_rel: voxel (x reference extent) of the points reported and scored
            voxel: the same in metres (wins when given)
        """

        refine_method: str = "point_to_plane"
        kernel: str = "tukey"
        initial_distance_rel: float = 0.2
        initial_distance: float | None = None
        max_iterations: int = 50
        fitness_distance_rel: float = 0.02
        fitness_distance: float | None = None
        voxel_rel: float = 0.01
        voxel: float | None = None

        def __post_init__(self):
            if self.refine_method not in REFINE_METHODS:
                raise ValueError(f"refine_method: expected one of {list(REFINE_METHODS)}, got {self.refine_method!r}")
            for name in ("initial_distance_rel", "fitness_distance_rel", "voxel_rel"):
                value = getattr(self, name)
                if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                    raise ValueError(f"{name}: expected a positive number, got {value!r}")
            check_metric_options(self, METRIC_LENGTHS)

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        opts = self.options
        lengths, scale_info = resolve_lengths(opts, ref.extent, METRIC_LENGTHS)
        T_init = make_transform(np.eye(3), ref.centre - query.centre)

        t0 = perf_counter()
        d0 = lengths["initial_distance"] / float(ref.extent)   # refine_pose's levels are x extent
        levels = ((0.03, d0), (0.02, d0 / 2), (0.015, d0 / 4), (0.01, 0.02))
        T, refine_info = refine_checked(query, ref, T_init, opts.refine_method, levels=levels,
                                        kernel=opts.kernel, max_iterations=int(opts.max_iterations))
        timings = {"icp": perf_counter() - t0}
        if refine_info.get("skipped"):
            raise BackendFailure(f"ICP could not run: {refine_info.get('note')}")

        voxel = lengths["voxel"]
        query_pts = np.asarray(voxel_downsample(query.point_cloud(), voxel).points)
        ref_pts = np.asarray(voxel_downsample(ref.point_cloud(), voxel).points)
        if len(query_pts) < MIN_POINTS or len(ref_pts) < MIN_POINTS:
            raise BackendFailure(f"too few points after voxelising at {voxel:.4g} m")
        threshold = lengths["fitness_distance"]
        d, j = cKDTree(ref_pts).query(transform_points(T, query_pts), distance_upper_bound=threshold)
        inlier = np.isfinite(d)
        corr = np.stack([np.nonzero(inlier)[0], j[inlier]], axis=1).astype(np.int64)
        fitness = float(inlier.mean())
        info = {"initial_translation": T_init[:3, 3].tolist(), "fitness_voxel": fitness, "scale": scale_info,
                "distance_threshold": threshold, "refine": refine_info}
        return BackendOutput(T, query_pts, ref_pts, corr, fitness, timings, info)
