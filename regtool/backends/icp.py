"""Centroid-aligned initialisation + multi-scale ICP, for small motions; or ICP from a pose the
caller knows roughly (``init``: the previous frame's pose when tracking).

1. start from ``init`` where given, else from the identity rotation with the query's robust
   centre moved onto the reference's;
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

from regtool.backends.registry import Backend, BackendFailure, BackendOutput, register_backend
from regtool.geometry.se3 import check_transform, make_transform, transform_points
from regtool.refine import REFINE_METHODS, RefineOptions
from regtool.scales import check_metric_options, resolve_lengths
from regtool.verify import refine_checked
from regtool.verify.fit import voxelised_with_tree

MIN_POINTS = 10
METRIC_LENGTHS = ("voxel", "initial_distance", "fitness_distance")   # each also as <name>_rel


@register_backend("icp")
class Icp(Backend):
    """Centroid alignment + ICP (regtool.refine)."""

    @dataclass
    class Options:
        """Options of ``icp``: the query's centre moved onto the reference's (or ``init``), then
        three ICP levels whose correspondence distance starts at ``initial_distance_rel`` and
        halves twice, and a fourth within 0.02 x the reference extent.

        Attributes:
            init: None, or the (4, 4) T_ref_from_query to start from (``P_ref = P_query @ R.T +
                t``, metres; a rigid transform, e.g. the previous frame's ``res.transformation``
                when tracking): ICP refines it instead of the centroid alignment. Stored as a
                tuple of rows of floats.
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
            levels: None (the four levels above), or (voxel_rel, max_distance_rel) pairs, coarse
                to fine, fractions of the reference extent (``regtool.refine.RefineOptions``):
                two short levels suffice from a near ``init``
            max_points: query points per ICP level at most (None: all; evenly spaced): ICP's
                time grows with them
        """

        init: tuple | None = None
        refine_method: str = "point_to_plane"
        kernel: str = "tukey"
        initial_distance_rel: float = 0.2
        initial_distance: float | None = None
        max_iterations: int = 50
        fitness_distance_rel: float = 0.02
        fitness_distance: float | None = None
        voxel_rel: float = 0.01
        voxel: float | None = None
        levels: tuple | None = None
        max_points: int | None = None

        def __post_init__(self):
            if self.refine_method not in REFINE_METHODS:
                raise ValueError(f"refine_method: expected one of {list(REFINE_METHODS)}, got {self.refine_method!r}")
            for name in ("initial_distance_rel", "fitness_distance_rel", "voxel_rel"):
                value = getattr(self, name)
                if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                    raise ValueError(f"{name}: expected a positive number, got {value!r}")
            check_metric_options(self, METRIC_LENGTHS)
            if self.init is not None:   # exact floats: backend instances are kept by the options' repr
                self.init = tuple(tuple(float(x) for x in row) for row in check_transform(self.init, "init"))
            checked = RefineOptions(**({"levels": self.levels} if self.levels is not None else {}),
                                    max_iterations=self.max_iterations, max_source_points=self.max_points)
            if self.levels is not None:
                self.levels = checked.levels

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        opts = self.options
        lengths, scale_info = resolve_lengths(opts, ref.extent, METRIC_LENGTHS)
        if opts.init is not None:
            T_init = np.array(opts.init, dtype=np.float64)
        else:
            T_init = make_transform(np.eye(3), ref.centre - query.centre)

        t0 = perf_counter()
        d0 = lengths["initial_distance"] / float(ref.extent)   # refine_pose's levels are x extent
        levels = opts.levels or ((0.03, d0), (0.02, d0 / 2), (0.015, d0 / 4), (0.01, 0.02))
        T, refine_info = refine_checked(query, ref, T_init, opts.refine_method, levels=levels,
                                        kernel=opts.kernel, max_iterations=int(opts.max_iterations),
                                        max_source_points=opts.max_points)
        timings = {"icp": perf_counter() - t0}
        if refine_info.get("skipped"):
            raise BackendFailure(f"ICP could not run: {refine_info.get('note')}")

        voxel = lengths["voxel"]
        query_pts, _ = voxelised_with_tree(query, voxel)
        ref_pts, ref_tree = voxelised_with_tree(ref, voxel)     # kept on a Reference's view
        if len(query_pts) < MIN_POINTS or len(ref_pts) < MIN_POINTS:
            raise BackendFailure(f"too few points after voxelising at {voxel:.4g} m")
        threshold = lengths["fitness_distance"]
        d, j = ref_tree.query(transform_points(T, query_pts), distance_upper_bound=threshold)
        inlier = np.isfinite(d)
        corr = np.stack([np.nonzero(inlier)[0], j[inlier]], axis=1).astype(np.int64)
        fitness = float(inlier.mean())
        info = {"initial_pose": "init" if opts.init is not None else "centroids",
                "initial_translation": T_init[:3, 3].tolist(), "fitness_voxel": fitness, "scale": scale_info,
                "distance_threshold": threshold, "refine": refine_info}
        return BackendOutput(T, query_pts.copy(), ref_pts.copy(), corr, fitness, timings, info)
