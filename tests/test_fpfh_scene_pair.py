"""fpfh_ransac on 3DMatch-style room fragments (tests/_scene_pair.py) at voxel=0.025: its pose is
at least as close to the truth as where plain Open3D point-to-plane ICP settles (1 voxel, Open3D's
default criteria, on the 2.5 cm clouds, started from the truth: where plain FPFH + RANSAC + ICP
lands whenever its RANSAC is in the basin), up to a small margin, on most seeds.

Before the pick was settled (15 polish iterations at 1.5 voxels, kept by a score at 1% of the
scene's extent) fpfh_ransac stopped short: on the small pair of seed 1, 0.50 deg / 1.2 cm against
ICP's 0.30 / 0.6 (and a 15 deg miss); on seed 3, 0.52-0.53 deg / 0.8-1.3 cm against 0.40 / 0.6.
Rates over seeds with a margin, never one seed's exact outcome (CPUs differ in the last bits).
"""
import numpy as np
import pytest

import regtool
from regtool._o3d import o3d
from regtool.backends.fpfh_scoring import polish_pose
from regtool.geometry import rotation_error_deg, translation_error
from tests._scene_pair import SMALL, overlap, room_fragment_pair

VOXEL = 0.025
MARGIN_DEG, MARGIN_M = 0.1, 0.003      # over where plain ICP settles
MAX_DEG, MAX_M = 1.0, 0.02             # absolute (the large fragments: 2 deg, 5 cm)


def _down(pcd):
    down = pcd.voxel_down_sample(VOXEL)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * VOXEL, max_nn=30))
    return down


def plain_icp_settles(query, ref, T_true) -> np.ndarray:
    """Plain Open3D point-to-plane ICP at 1 voxel (the tutorial's) from the true pose: its fixed point."""
    reg = o3d.pipelines.registration
    result = reg.registration_icp(_down(query), _down(ref), VOXEL, T_true, reg.TransformationEstimationPointToPlane())
    return np.asarray(result.transformation)


def _errors(T, T_true):
    return rotation_error_deg(T, T_true), translation_error(T, T_true)


def _close_as_icp(scene_seed: int, seeds, max_deg=MAX_DEG, max_m=MAX_M, **pair_kwargs) -> list:
    """The method seeds whose fpfh_ransac pose is within the margin of plain ICP's and the absolute bounds."""
    query, ref, T_true = room_fragment_pair(scene_seed, **pair_kwargs)
    icp_deg, icp_m = _errors(plain_icp_settles(query, ref, T_true), T_true)
    good = []
    for seed in seeds:
        res = regtool.register(query, ref, method="fpfh_ransac", voxel=VOXEL, seed=seed)
        assert isinstance(res.info["candidates"]["settled"], bool)
        rot, trans = _errors(res.transformation, T_true)
        if rot <= icp_deg + MARGIN_DEG and trans <= icp_m + MARGIN_M and rot < max_deg and trans < max_m:
            good.append(seed)
    return good


@pytest.fixture(scope="module")
def small_pair():
    return room_fragment_pair(1, **SMALL)


def test_the_fragments_are_a_deterministic_partly_overlapping_scene_pair(small_pair):
    query, ref, T_true = small_pair
    again = room_fragment_pair(1, **SMALL)
    np.testing.assert_array_equal(np.asarray(query.points), np.asarray(again[0].points))
    assert 0.3 < overlap(query, ref, T_true) < 0.8 and 0.3 < overlap(ref, query, np.linalg.inv(T_true)) < 0.8
    extent = np.linalg.norm(ref.get_max_bound() - ref.get_min_bound())
    assert extent > 3.0 and len(_down(query).points) > 4000          # a scene for fpfh_ransac
    assert rotation_error_deg(T_true, np.eye(4)) > 20.0 and np.linalg.norm(T_true[:3, 3]) > 1.0
    # the fragments are bent a little (as fused ones are): ICP settles off the truth, not on it
    icp_deg, icp_m = _errors(plain_icp_settles(query, ref, T_true), T_true)
    assert 0.05 < icp_deg < 1.0 and icp_m < 0.02


def test_the_settle_polish_runs_its_stages_and_keeps_a_pose_it_cannot_pair(small_pair):
    query, ref, T_true = small_pair
    qd, rd = _down(query), _down(ref)
    T_off = T_true.copy()
    T_off[:3, 3] += [0.02, -0.015, 0.01]
    icp_deg, icp_m = _errors(plain_icp_settles(query, ref, T_true), T_true)
    rot, trans = _errors(polish_pose(qd, rd, T_off, [1.5 * VOXEL, VOXEL], 30), T_true)
    assert rot < icp_deg + MARGIN_DEG and trans < icp_m + MARGIN_M
    far = T_true.copy()
    far[:3, 3] += 100.0                                               # nothing within reach
    np.testing.assert_array_equal(polish_pose(qd, rd, far, VOXEL, 5), far)


def test_fpfh_ransac_settles_at_least_as_close_as_plain_icp_on_room_fragments():
    assert len(_close_as_icp(1, range(3), **SMALL)) >= 2


@pytest.mark.slow
@pytest.mark.parametrize("scene_seed", [1, 2, 3, 5])
def test_fpfh_ransac_settles_as_close_as_plain_icp_over_seeds(scene_seed):
    assert len(_close_as_icp(scene_seed, range(4), **SMALL)) >= 3


@pytest.mark.slow
def test_fpfh_ransac_settles_as_close_as_plain_icp_on_large_fragments():
    """The larger fragments (two frames each, a 4 x 5 m room, about 20k points at 2.5 cm)."""
    assert len(_close_as_icp(0, range(2), max_deg=2.0, max_m=0.05)) >= 1
