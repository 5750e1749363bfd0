"""Turns about the supporting plane: candidate poses of an object that rests on a surface (a
table, a shelf) on the same face in both views and was turned about the surface's normal.

Algorithm: the plane each view's object stands on (``regtool.geometry.support_plane``); the
rotation taking the query's plane normal onto the reference's, followed by a turn about the
reference's normal every ``step_deg`` (24 turns at 15 deg); each turn's translation puts the
query's plane onto the reference's (its height) and the query's centre over the reference's
(along the plane); then a plane-constrained point-to-plane ICP of every turn
(``regtool.refine.support_icp``): a shift along the plane at ``coarse_distance_rel``, then turn
and shift at ``fine_distance_rel``. Candidates come best-fitting first (the share of query
points within the fine distance of the reference), one per basin the turns converged to.

Where it helps: two real captures of an object upright on a table, where one partial view of a
bottle or can leaves a free 6-DoF ICP unconstrained about its axis. Where the object rests on a
different face in the two views, or on none (held in a hand, a rendered reference), every turn
is wrong or there is no plane (BackendFailure): as a member of ``cvsi``'s pool its poses only
compete in the selection. Needs depth images (an RGB-D Observation), not point clouds.
"""
from __future__ import annotations

from dataclasses import dataclass
from time import perf_counter

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from regtool.backends.ppf import MIN_POINTS, ppf_cloud
from regtool.backends.registry import (
    Backend,
    BackendFailure,
    BackendOutput,
    Candidate,
    register_backend,
)
from regtool.geometry.sampling import random_indices, voxel_downsample
from regtool.geometry.se3 import distinct_poses, rotations_about_axis
from regtool.geometry.support_plane import estimate_support_plane
from regtool.preprocess import view_cached
from regtool.refine.support_icp import support_icp
from regtool.scales import is_finite_number

NORMAL_RADIUS_REL = 0.08     # normals of the reference cloud: x its extent (as regtool.refine's levels)
DISTINCT_TURN_DEG = 5.0      # refined turns closer than this and DISTINCT_SHIFT_REL x extent are one candidate
DISTINCT_SHIFT_REL = 0.05


@dataclass
class SupportTurnsOptions:
    """Lengths are fractions of the REFERENCE extent.

    Attributes:
        step_deg: turn step about the plane normal (360 / step_deg candidates)
        voxel_rel: both clouds voxelised at this x extent for the ICP
        coarse_distance_rel: the shift-only ICP's correspondence distance, x extent
        fine_distance_rel: the turn-and-shift ICP's correspondence distance, x extent
        iterations: ICP iterations of each of the two steps
        max_query_points: query points the ICP matches (a seeded sample of the voxelised cloud)
    """

    step_deg: float = 15.0
    voxel_rel: float = 0.02
    coarse_distance_rel: float = 0.08
    fine_distance_rel: float = 0.04
    iterations: int = 6
    max_query_points: int = 200

    def __post_init__(self):
        for name in ("step_deg", "voxel_rel", "coarse_distance_rel", "fine_distance_rel"):
            value = getattr(self, name)
            if not is_finite_number(value) or value <= 0:
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        if self.step_deg > 180:
            raise ValueError(f"step_deg: expected at most 180, got {self.step_deg!r}")
        for name in ("iterations", "max_query_points"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")


def _plane(view, seed: int):
    plane = view_cached(view, ("support_plane", int(seed)), lambda: estimate_support_plane(view, seed))
    if plane is None:
        raise BackendFailure("no supporting plane found around the object's mask (needs the depth "
                             "around it: an RGB-D Observation of an object standing on a surface)")
    return plane


def _reference_cloud(view, voxel: float):
    """The reference's voxelised points (M, 3), unit normals (M, 3) and their cKDTree (kept on the view)."""
    def build():
        points, normals = ppf_cloud(view, voxel, NORMAL_RADIUS_REL * view.extent)
        return points, normals, cKDTree(points)

    return view_cached(view, ("support_turns_cloud", float(voxel)), build)


def initial_turns(plane_q, plane_r, centre_q: np.ndarray, centre_r: np.ndarray, step_deg: float) -> np.ndarray:
    """(C, 4, 4) T_ref_from_query: the query plane's normal onto the reference's, then turns of
    0, step, 2 step, ... deg about it; each translated so that the planes coincide and the query's
    centre lands over the reference's along the plane."""
    align, _ = Rotation.align_vectors(plane_r.normal[None], plane_q.normal[None])
    angles = np.radians(np.arange(0.0, 360.0 - 1e-9, step_deg))
    R = rotations_about_axis(plane_r.normal, angles) @ align.as_matrix()
    t = centre_r - np.einsum("cij,j->ci", R, centre_q)
    n = plane_r.normal
    t = t - np.outer(t @ n, n) + (plane_q.offset - plane_r.offset) * n   # n . t = d_q - d_r: heights agree
    poses = np.tile(np.eye(4), (len(angles), 1, 1))
    poses[:, :3, :3] = R
    poses[:, :3, 3] = t
    return poses


@register_backend("support_turns")
class SupportTurns(Backend):
    Options = SupportTurnsOptions
    pool_candidates = True       # every turn competes in cvsi's selection
    refined_candidates = True    # refined on the plane; a free 6-DoF ICP would tilt them off it

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        """The best-fitting turn (on symmetric geometry any of several: colour is the selection's)."""
        return self.propose(query, ref, seed)[0].output

    def propose(self, query, ref, seed: int) -> list[Candidate]:
        """PreparedViews query, ref (with depth images) -> one Candidate per basin the turns ended
        in, T_ref_from_query, best fit first, named "support_turns_0", ...; each output's
        confidence is its fit (share of the sampled query points within fine_distance_rel x
        extent), its info the planes' inlier shares and ``turn_deg``, the turn it started from
        (deg about the reference's plane normal, after the normals were aligned); no
        correspondences. BackendFailure where either view has no supporting plane."""
        opts = self.options
        t0 = perf_counter()
        plane_q, plane_r = _plane(query, seed), _plane(ref, seed)
        voxel = opts.voxel_rel * ref.extent
        dst, dst_normals, tree = _reference_cloud(ref, voxel)
        src = np.asarray(voxel_downsample(query.point_cloud(), voxel).points)
        src = src[random_indices(len(src), int(opts.max_query_points), seed)]
        if len(src) < MIN_POINTS:
            raise BackendFailure(f"only {len(src)} query points after voxelising at {voxel:.4g} m")
        t1 = perf_counter()
        poses = initial_turns(plane_q, plane_r, query.centre, ref.centre, opts.step_deg)
        poses, _ = support_icp(src, tree, dst_normals, poses, plane_r.normal,
                               opts.coarse_distance_rel * ref.extent, opts.iterations, turn=False)
        poses, fit = support_icp(src, tree, dst_normals, poses, plane_r.normal,
                                 opts.fine_distance_rel * ref.extent, opts.iterations, turn=True)
        timings = {"planes": t1 - t0, "icp": perf_counter() - t1}
        info = {"query_plane_inliers": plane_q.inlier_fraction, "ref_plane_inliers": plane_r.inlier_fraction}
        order = np.argsort(-fit, kind="stable")
        # turns that converged into one basin: the best-fitting one of each stands for them
        order = order[distinct_poses(poses[order], len(order), DISTINCT_TURN_DEG, DISTINCT_SHIFT_REL * ref.extent)]
        empty = np.zeros((0, 2), np.int64)
        return [Candidate(poses[i], f"{self.name}_{rank}",
                          BackendOutput(poses[i].copy(), src, dst, empty, float(fit[i]), dict(timings),
                                        {**info, "turn_deg": float(i * opts.step_deg)}))
                for rank, i in enumerate(order)]
