"""open3d_reference: the plain Open3D script as a bench method. It sees the plain back-projection
of the masked valid depth (no regtool preprocessing), scales its voxel from the reference's
bounding-box diagonal and recovers known motions of a rendered shape (not deterministic, so
only success is asserted)."""
import numpy as np
import pytest

import regtool
from regtool.backends.open3d_reference import PREPROCESS, bbox_diagonal
from regtool.geometry.se3 import invert_transform, random_rotation
from regtool.preprocess import PreprocessOptions, prepare_view
from tests._classical_shapes import asymmetric_mesh, cloud, object_pose, pose_errors, rendered_observations


def _views(rng, angle_deg):
    mesh = asymmetric_mesh()
    T_q = object_pose(random_rotation(rng), 0.5)
    T_r = object_pose(random_rotation(rng, angle_deg, angle_deg - 5.0) @ T_q[:3, :3], 0.53)
    views = rendered_observations(mesh, (T_q, T_r), rng)
    return views, T_r @ invert_transform(T_q)


def test_both_reference_methods_are_listed():
    assert {"open3d_reference", "open3d_reference_icp"} <= set(regtool.methods())


def test_reference_preprocessing_is_the_plain_back_projection_of_masked_valid_depth():
    views, _ = _views(np.random.default_rng(0), 20.0)
    obs = views[0]
    view = prepare_view(obs, PreprocessOptions(**PREPROCESS), ref_extent=0.15)
    assert len(view.points) == int((obs.mask & (obs.depth_m > 0)).sum())
    # regtool's own preprocessing drops edge pixels: strictly fewer points
    assert len(prepare_view(obs, ref_extent=0.15).points) < len(view.points)


def test_bbox_diagonal_of_a_unit_cube_is_root_three():
    pts = np.array([[0, 0, 0], [1, 1, 1], [0.5, 0.2, 0.1]], dtype=float)
    assert bbox_diagonal(cloud(pts)) == pytest.approx(np.sqrt(3.0))


# raw RANSAC at a 4% voxel is coarse; its ICP variant must be accurate. Open3D's RANSAC draws
# differently per run (threads), so this is a rate: at least 4 of 6 pairs. Measured over 40 runs
# each (seeds 0-39, 1 and 2 threads), the 6 pairs succeeded at 1.0, 0.95, 0.8, 1.0, 1.0, 0.975
# (raw) and 1.0, 0.975, 0.925, 1.0, 1.0, 1.0 (ICP): 3 misses in one run come out at about 3e-4,
# where the earlier "2 of the first 3" failed about 1 run in 100 (raw).
@pytest.mark.parametrize("method,rot_deg,disp_m", [("open3d_reference", 20.0, 0.015),
                                                   ("open3d_reference_icp", 3.0, 0.003)])
def test_reference_recovers_moderate_view_changes_of_a_rendered_shape(method, rot_deg, disp_m):
    rng = np.random.default_rng(3)
    ok = 0
    for _ in range(6):
        (q, r), T_gt = _views(rng, 25.0)
        res = regtool.register(q, r, method=method)
        assert res.info["deterministic"] is False and res.info["voxel"] > 0
        rot, disp = pose_errors(res.transformation, T_gt, prepare_view(q).points)
        ok += rot < rot_deg and disp < disp_m
    assert ok >= 4, (method, ok)


# ICP must move the RANSAC pose it starts from (info["T_ransac"]) towards the ground truth. Measured
# over 120 pairs (rng 4 and 40, 20-degree view changes, 1 and 2 threads): ICP moved the pose on
# 120 (by 0.6 deg / 0.24 mm at least), came closer in both rotation and displacement on 114
# (95%), and took the median error from 5.0 deg / 3.2 mm to 0.35 deg / 0.46 mm (one pair went
# from 20 to 96 deg). So: moved on 7 of 8, closer on 5 of 8 (resampled from the 120: fails about
# 4e-4), and the medians at least halved.
def test_reference_icp_variant_moves_the_ransac_pose_and_reports_icp_fitness():
    rng = np.random.default_rng(4)
    rows = []
    for seed in range(8):
        (q, r), T_gt = _views(rng, 20.0)
        res = regtool.register(q, r, method="open3d_reference_icp", seed=seed)
        assert "icp" in res.timings and 0.0 <= res.info["icp_fitness"] <= 1.0
        T_ransac = np.array(res.info["T_ransac"])
        pts = prepare_view(q).points
        rows.append((*pose_errors(T_ransac, T_gt, pts), *pose_errors(res.transformation, T_gt, pts),
                     *pose_errors(res.transformation, T_ransac, pts)))
    ransac_rot, ransac_disp, icp_rot, icp_disp, step_rot, step_disp = np.array(rows).T
    moved = (step_rot > 0.1) | (step_disp > 1e-4)
    closer = (icp_rot < ransac_rot) & (icp_disp < ransac_disp)
    assert moved.sum() >= 7 and closer.sum() >= 5, rows
    assert np.median(icp_rot) < 0.5 * np.median(ransac_rot) and np.median(icp_disp) < 0.5 * np.median(ransac_disp), rows
    plain = regtool.register(q, r, method="open3d_reference")
    assert "T_ransac" not in plain.info and "icp" not in plain.timings
