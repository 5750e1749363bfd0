"""Multi-scale ICP refinement of T_ref_from_query over Open3D's ICP variants.

Query = source, reference = target (Open3D's order). Each level voxelises both clouds at
``voxel_rel`` x the REFERENCE extent and searches correspondences within ``max_distance_rel`` x
that extent; the levels go from coarse to fine. Robust kernels (Tukey, Huber) take the level's
correspondence distance as their scale. Clouds too small for a level fall back to the finer
resolution, and a pair that is still too small is returned unchanged with a note: Open3D is
never handed an empty or degenerate cloud.

Default levels: two point-to-plane passes on 4%-voxel clouds (within 8%, then 4% of
the extent: the coarse basin of plain Open3D's 1-voxel ICP) and a fine one at 2% within 2%, with
normals over 8% of the extent (2 coarse voxels). Levels at the same voxel share their clouds.
This is ICP alone: whether a refined pose replaces its initial one is the caller's rule
(``regtool.verify.keep_if_better``, which ``register(refine=...)`` applies).
Query points beyond a level's reach of the reference's bounding box are left out of that level
(REFINE_REACH_SLACK_REL), and Open3D's ICP runs on one thread, so the same call gives the same
bits (ICP_THREADS). ``refine_poses`` refines several initial poses of one pair on shared clouds.
From the same fpfh_ransac poses this is level with or above plain Open3D point-to-plane ICP
(1 voxel, 4% of the bounding-box diagonal) and the earlier 2% / 1.5% / 1% levels with 5%
normals, at about a third of the earlier time.
"""
from __future__ import annotations

import functools
import numbers
from dataclasses import dataclass

import numpy as np

from regtool._threads import map_with_helper, open3d_threads
from regtool.errors import InputError
from regtool.geometry.normals import downsample_with_normals
from regtool.geometry.sampling import even_indices
from regtool.scales import check_metric_options, is_finite_number

REFINE_METHODS = ("icp", "point_to_point", "point_to_plane", "colored_icp", "gicp")
KERNELS = ("tukey", "huber", "none")
MIN_REFINE_POINTS = 10
# Normal radius: 8% of the reference extent, 2 voxels of the coarse levels (as plain Open3D's
# tutorial); better than 5% on fpfh_ransac poses of rendered tuning pairs.
REFINE_NORMAL_RADIUS_REL = 0.08
# ICP pairs a query point only within the level's max distance of the reference; query points
# farther than that plus this slack (x the reference extent, for the pose's motion during one
# level) from the reference's bounding box are left out of the level (its fitness is then the
# fraction of the points within reach). Loose masks and clutter can make the query cloud several
# times the object (62k query points against 13k reference points on one challenging pair).
REFINE_REACH_SLACK_REL = 0.1
# Open3D threads of the ICP runs. With more, Open3D's parallel sums add in a varying order and the
# same call returns poses that differ in the last bits (up to 2e-9 measured), so the same seed
# would not give the same result; on clouds of refinement's size one thread is as fast.
ICP_THREADS = 1
# refine_poses shares its poses between the calling thread and one helper (each pose's ICP on one
# Open3D thread, so each the same as run alone; Open3D lets go of the GIL while it runs).
POSES_ON_TWO_THREADS = True


@dataclass
class RefineOptions:
    """Options of the ICP refinement (``register(..., refine_options={...})``). Lengths are
    fractions of the reference extent unless given by their metric twins (metres,
    ``regtool.scales``), which win (scenes).

    Attributes:
        levels: (voxel_rel, max_distance_rel) pairs, coarse to fine: each level's voxel and
            correspondence distance, fractions of the reference extent
        kernel: robust kernel, "tukey" | "huber" | "none", scaled by the level's correspondence
            distance (point-to-point ICP uses none)
        max_iterations: ICP iterations per level at most
        normal_radius_rel: normal radius as a fraction of the reference extent (normals are
            estimated only where the cloud has none)
        relative_fitness: a level stops once an iteration changes its fitness by less than this
            and its inlier RMSE by less than relative_rmse (Open3D's ICPConvergenceCriteria)
        relative_rmse: the inlier RMSE change of that stopping rule (metres)
        levels_m: (voxel, max_distance) pairs in metres; replace ``levels`` when given
        normal_radius: the normal radius in metres; replaces ``normal_radius_rel`` when given
        max_source_points: a level's query points at most (evenly spaced in the voxelised
            cloud's order; None: all): ICP's time grows with them
    """

    levels: tuple = ((0.04, 0.08), (0.04, 0.04), (0.02, 0.02))
    kernel: str = "tukey"
    max_iterations: int = 30
    normal_radius_rel: float = REFINE_NORMAL_RADIUS_REL
    relative_fitness: float = 1e-6
    relative_rmse: float = 1e-6
    levels_m: tuple | None = None
    normal_radius: float | None = None
    max_source_points: int | None = None

    def __post_init__(self):
        if self.kernel not in KERNELS:
            raise InputError(f"kernel: expected one of {list(KERNELS)}, got {self.kernel!r}")
        levels = _level_pairs(self.levels)
        if levels is None:
            raise InputError(f"levels: expected (voxel_rel, max_distance_rel) pairs of positive numbers, got {self.levels!r}")
        self.levels = levels
        if self.levels_m is not None:
            levels_m = _level_pairs(self.levels_m)
            if levels_m is None:
                raise InputError(f"levels_m: expected (voxel, max_distance) pairs of positive lengths in metres, "
                                 f"got {self.levels_m!r}")
            self.levels_m = levels_m
        try:
            check_metric_options(self, ("normal_radius",))
        except ValueError as exc:
            raise InputError(str(exc)) from exc
        for name in ("max_iterations", "max_source_points"):
            value = getattr(self, name)
            if (value is not None or name == "max_iterations") and (
                    isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1):
                raise InputError(f"{name}: expected a positive integer, got {value!r}")
        for name in ("normal_radius_rel", "relative_fitness", "relative_rmse"):
            value = getattr(self, name)
            if not is_finite_number(value) or value < 0 or (value == 0 and name == "normal_radius_rel"):
                raise InputError(f"{name}: expected a {'positive' if name == 'normal_radius_rel' else 'non-negative'} "
                                 f"finite number, got {value!r}")


def _level_pairs(levels) -> tuple | None:
    """ICP levels as a tuple of (voxel, max_distance) float pairs, each positive and finite, or
    None where ``levels`` is not a non-empty sequence of such pairs."""
    try:
        pairs = tuple(tuple(float(x) for x in level) for level in levels)
    except (TypeError, ValueError):
        return None
    if not pairs or any(len(lv) != 2 or not (np.isfinite(lv).all() and lv[0] > 0 and lv[1] > 0) for lv in pairs):
        return None
    return pairs


def _kernel(name: str, scale: float):
    from regtool._o3d import o3d

    reg = o3d.pipelines.registration
    if name == "tukey":
        return reg.TukeyLoss(k=scale)
    if name == "huber":
        return reg.HuberLoss(k=scale / 3.0)
    return reg.L2Loss()


def _estimation(method: str, kernel):
    from regtool._o3d import o3d

    reg = o3d.pipelines.registration
    if method in ("icp", "point_to_point"):
        return reg.TransformationEstimationPointToPoint(False)
    if method == "point_to_plane":
        return reg.TransformationEstimationPointToPlane(kernel)
    if method == "colored_icp":
        return reg.TransformationEstimationForColoredICP(0.968, kernel)
    return reg.TransformationEstimationForGeneralizedICP(1e-3, kernel)


# Each view keeps its levels' clouds (``regtool.preprocess.view_cached``): the selection stage
# refines candidates in several calls on one pair, and a Reference's view serves every query.
# False: every call voxelises and estimates normals again (the same clouds; for timing only).
CACHE_LEVEL_CLOUDS = True


def _level_cloud(view, pcd, voxel: float, radius: float, normals: bool):
    """One view's cloud at ``voxel`` m (metres, its camera frame), with normals within ``radius`` m
    when ``normals``; at voxel / 4 where ``voxel`` leaves fewer than MIN_REFINE_POINTS; None where
    that is still too few. Built once per (view, voxel, radius, normals) and kept on the view
    (read-only: ICP never modifies it). ``pcd``: () -> the view's full Open3D cloud."""
    from regtool.geometry.sampling import voxel_downsample
    from regtool.preprocess import view_cached

    def build():
        full = pcd()
        down = downsample_with_normals(full, voxel, radius) if normals else voxel_downsample(full, voxel)
        if len(down.points) < MIN_REFINE_POINTS:
            down = downsample_with_normals(full, voxel / 4.0, radius) if normals else voxel_downsample(full, voxel / 4.0)
        return down if len(down.points) >= MIN_REFINE_POINTS else None

    if not CACHE_LEVEL_CLOUDS:
        return build()
    return view_cached(view, ("refine_level_cloud", float(voxel), float(radius), bool(normals)), build)


def _level_clouds(query_view, ref_view, query_pcd, ref_pcd, voxel: float, radius: float,
                  source_normals: bool = True):
    """Both clouds at ``voxel`` with normals (the query's only when ``source_normals``: point-to-
    point and point-to-plane ICP read the target's alone); None where a cloud has too few points
    even raw. query_pcd, ref_pcd: () -> the views' full Open3D clouds."""
    pair = []
    for view, pcd, normals in ((query_view, query_pcd, source_normals), (ref_view, ref_pcd, True)):
        down = _level_cloud(view, pcd, voxel, radius, normals)
        if down is None:
            return None
        pair.append(down)
    return pair


def _is_degenerate(points) -> bool:
    """points (N, 3) (or an Open3D PointCloud) -> True when they span less than a plane's worth of
    directions (a line or a point)."""
    pts = np.asarray(getattr(points, "points", points), dtype=np.float64)
    sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    return bool(sv[0] <= 0 or sv[1] < 1e-6 * sv[0])


def refine_pose(query_view, ref_view, T_init, method: str = "point_to_plane",
                **options) -> tuple[np.ndarray, dict]:
    """Refine T_init (4, 4) T_ref_from_query (``P_ref = P_query @ R.T + t``, metres).

    query_view, ref_view: PreparedViews (camera frames, metres). method: "icp" /
    "point_to_point", "point_to_plane", "colored_icp" (needs colours on both views; falls back to
    point-to-plane with info["note"] otherwise) or "gicp". options: RefineOptions fields.
    Returns (T (4, 4) float64, info dict with per-level and final fitness / inlier_rmse).
    """
    T_init = np.asarray(T_init, dtype=np.float64)
    if T_init.shape != (4, 4) or not np.all(np.isfinite(T_init)):
        raise InputError(f"T_init: expected a finite (4, 4) transform, got shape {T_init.shape}")
    Ts, infos = refine_poses(query_view, ref_view, T_init[None], method, **options)
    return Ts[0], infos[0]


def refine_poses(query_view, ref_view, T_inits, method: str = "point_to_plane",
                 **options) -> tuple[np.ndarray, list]:
    """``refine_pose`` of each of several initial poses T_inits (K, 4, 4) of one pair; the
    levels' voxelised clouds and normals are computed once for all of them.
    Returns ((K, 4, 4) float64, K info dicts)."""
    from regtool._o3d import o3d

    T_inits = np.asarray(T_inits, dtype=np.float64)
    if T_inits.ndim != 3 or T_inits.shape[1:] != (4, 4) or not np.all(np.isfinite(T_inits)):
        raise InputError(f"T_inits: expected finite (K, 4, 4) transforms, got shape {T_inits.shape}")
    method, opts, levels, level_clouds, base = _prepare_levels(query_view, ref_view, method, options)
    if level_clouds is None:
        info = {**base, "levels": [], "note": "clouds too small or degenerate for ICP; pose returned unchanged",
                "fitness": 0.0, "inlier_rmse": 0.0, "skipped": True}
        return T_inits.copy(), [dict(info) for _ in T_inits]
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(
        opts.relative_fitness, opts.relative_rmse, int(opts.max_iterations))
    extent = float(ref_view.extent)

    def refine_one(T_init):
        return _refine_one(method, T_init, level_clouds, levels, opts, base, criteria, extent)

    with open3d_threads(ICP_THREADS):
        if POSES_ON_TWO_THREADS:
            out = map_with_helper(refine_one, list(T_inits), "regtool-icp")
        else:
            out = [refine_one(T_init) for T_init in T_inits]
    return np.stack([T for T, _ in out]), [info for _, info in out]


def prepare_refinement(query_view, ref_view, method: str = "point_to_plane", **options) -> None:
    """Build the levels' clouds that ``refine_poses`` with these arguments reads, kept on the
    views (CACHE_LEVEL_CLOUDS), so that a later refinement finds them: work that can run on
    another thread before the poses to refine exist."""
    _prepare_levels(query_view, ref_view, method, options)


def _prepare_levels(query_view, ref_view, method: str, options: dict):
    """-> (the method ICP runs, RefineOptions, the levels in metres, {voxel: (query cloud,
    reference cloud) or None} or None where a cloud is too small or degenerate for ICP, the
    info every pose's dict starts from)."""
    if method not in REFINE_METHODS:
        raise InputError(f"refine: expected one of {list(REFINE_METHODS)}, got {method!r}")
    try:
        opts = RefineOptions(**options)
    except TypeError as exc:
        raise InputError(f"refine options: {exc}") from exc
    base = {"method": method, "kernel": opts.kernel}
    if method == "colored_icp" and (query_view.colors is None or ref_view.colors is None):
        method = "point_to_plane"
        base["note"] = "colored_icp needs colours on both views; used point_to_plane instead"
    extent = float(ref_view.extent)
    radius = opts.normal_radius if opts.normal_radius is not None else opts.normal_radius_rel * extent
    if opts.levels_m is not None:
        levels = opts.levels_m
    else:
        levels = tuple((v * extent, d * extent) for v, d in opts.levels)
    base["scale"] = {"extent": extent, "source": "metric" if opts.levels_m is not None else "relative",
                     "normal_radius": float(radius)}
    if len(query_view.points) < MIN_REFINE_POINTS or len(ref_view.points) < MIN_REFINE_POINTS \
            or _is_degenerate(query_view.points) or _is_degenerate(ref_view.points):
        return method, opts, levels, None, base
    query_pcd, ref_pcd = functools.cache(query_view.point_cloud), functools.cache(ref_view.point_cloud)   # built on demand
    level_clouds = {}    # levels at one voxel share their clouds
    for voxel, _ in levels:
        if voxel not in level_clouds:
            level_clouds[voxel] = _level_clouds(query_view, ref_view, query_pcd, ref_pcd, voxel, radius,
                                                source_normals=method in ("colored_icp", "gicp"))
    return method, opts, levels, level_clouds, base


def _refine_one(method: str, T_init: np.ndarray, level_clouds: dict, levels, opts: RefineOptions, base: dict,
                criteria, extent: float) -> tuple[np.ndarray, dict]:
    """One initial pose (4, 4) through the ICP levels -> (T, info), not yet checked by the verifier;
    info["skipped"] when no level had clouds to run on."""
    T, info = T_init.copy(), {**base, "levels": []}
    for voxel, max_dist in levels:
        if level_clouds[voxel] is None:
            continue
        src, tgt = level_clouds[voxel]
        src = _within_reach(src, tgt, T, max_dist + REFINE_REACH_SLACK_REL * extent)
        if opts.max_source_points is not None and len(src.points) > opts.max_source_points:
            src = src.select_by_index(even_indices(len(src.points), opts.max_source_points))
        if len(src.points) < MIN_REFINE_POINTS:
            continue
        result = _icp(method, src, tgt, max_dist, T, _kernel(opts.kernel, max_dist), criteria)
        level = {"voxel": voxel, "max_distance": max_dist, "fitness": 0.0, "inlier_rmse": 0.0, "correspondences": 0}
        if result is not None:
            T_level = np.asarray(result.transformation, dtype=np.float64)
            # a level that found no correspondences leaves the pose as it was
            if np.all(np.isfinite(T_level)) and len(result.correspondence_set) >= 3:
                T = T_level.copy()
            level.update(fitness=float(result.fitness), inlier_rmse=float(result.inlier_rmse),
                         correspondences=int(len(result.correspondence_set)))
        info["levels"].append(level)
    if not info["levels"]:
        info.update(note="clouds too small at every level; pose returned unchanged",
                    fitness=0.0, inlier_rmse=0.0, skipped=True)
    else:
        info["fitness"] = info["levels"][-1]["fitness"]
        info["inlier_rmse"] = info["levels"][-1]["inlier_rmse"]
    return T, info


def _within_reach(src, tgt, T: np.ndarray, reach: float):
    """The points of ``src`` (query frame) that T (4, 4) puts within ``reach`` metres of the
    axis-aligned bounding box of ``tgt`` (reference frame): every point ICP could pair under T."""
    pts = np.asarray(src.points)
    moved = pts @ T[:3, :3].T + T[:3, 3]
    box = np.asarray(tgt.points)
    lo, hi = box.min(0) - reach, box.max(0) + reach
    keep = np.flatnonzero(np.all((moved >= lo) & (moved <= hi), axis=1))
    return src if len(keep) == len(pts) else src.select_by_index(keep)


def _icp(method: str, src, tgt, max_dist: float, T: np.ndarray, kernel, criteria):
    """One Open3D ICP run of ``method`` from T (src = query, tgt = reference); None where Open3D
    gives up with an error (coloured ICP raises once an iteration finds no correspondences, as
    where the pose walks off the reference), which the level treats as no correspondences."""
    from regtool._o3d import o3d

    reg = o3d.pipelines.registration
    estimation = _estimation(method, kernel)
    try:
        if method == "colored_icp":
            return reg.registration_colored_icp(src, tgt, max_dist, T, estimation, criteria)
        if method == "gicp":
            return reg.registration_generalized_icp(src, tgt, max_dist, T, estimation, criteria)
        return reg.registration_icp(src, tgt, max_dist, T, estimation, criteria)
    except RuntimeError:
        return None
