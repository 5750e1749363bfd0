"""ICP refinement (regtool.refine.refine_pose): every variant converges from a perturbed pose,
robust kernels survive outliers, real sensor data converges, bad inputs never crash."""
import numpy as np
import pytest

import regtool
from regtool.errors import InputError
from regtool.geometry.se3 import make_transform, random_rotation, transform_points
from regtool.preprocess import prepare_view, view_from_point_cloud
from regtool.refine import REFINE_METHODS, refine_pose, refine_poses
from tests._classical_shapes import asymmetric_mesh, cloud, moved_pair, pose_errors, rotation_about, texture_colors


def _pair(rng, angle_deg=10.0, shift=0.01, outlier_frac=0.05):
    mesh = asymmetric_mesh()
    T = make_transform(random_rotation(rng, angle_deg, angle_deg), rng.normal(size=3) * shift / np.sqrt(3))
    q, r = moved_pair(mesh, T, rng, n=1500, outlier_frac=outlier_frac)
    return view_from_point_cloud(q, "query"), view_from_point_cloud(r, "ref"), T


def _colour(view, T_to_model):
    view.colors = texture_colors(transform_points(T_to_model, view.points))
    return view


# Measured over 30 pairs (rng 1000-1029): every variant ended within 1 deg and 2 mm on all 30
# (worst: icp and point_to_point 0.93 deg / 0.4 mm, point_to_plane 0.2 deg, colored_icp 0.14 deg,
# gicp 0.37 deg), fitness 0.68 at least. So 4 of 5 pairs.
def _ten_degree_pairs():
    """The 5 pairs (rng 1000-1004) of an asymmetric mesh turned by 10 deg and shifted by 1 cm:
    yields (query view, reference view, the true T_ref_from_query)."""
    mesh = asymmetric_mesh()
    for i in range(5):
        rng = np.random.default_rng(1000 + i)
        shift = rng.normal(size=3)
        T = make_transform(random_rotation(rng, 10.0, 10.0), 0.01 * shift / np.linalg.norm(shift))
        q, r = moved_pair(mesh, T, rng, n=1500)
        yield view_from_point_cloud(q, "query"), view_from_point_cloud(r, "ref"), T


@pytest.mark.parametrize("method", REFINE_METHODS)
def test_every_icp_variant_converges_from_a_10_degree_1_cm_perturbation(method):
    errors = []
    for qv, rv, T in _ten_degree_pairs():
        _colour(qv, T)
        _colour(rv, np.eye(4))
        T_est, info = refine_pose(qv, rv, np.eye(4), method=method)
        assert info["method"] == method and "note" not in info
        assert 0.5 < info["fitness"] <= 1.0
        errors.append(pose_errors(T_est, T, qv.points))
    assert sum(rot < 1.0 and disp < 0.002 for rot, disp in errors) >= 4, (method, errors)


def test_colored_icp_without_colours_falls_back_to_point_to_plane_and_says_so():
    rng = np.random.default_rng(2)
    mesh = asymmetric_mesh()
    T = make_transform(random_rotation(rng, 8.0, 8.0), [0.005, 0.0, 0.0])
    q, r = moved_pair(mesh, T, rng, n=1000)
    qv, rv = view_from_point_cloud(q, "query"), view_from_point_cloud(r, "ref")
    T_est, info = refine_pose(qv, rv, np.eye(4), method="colored_icp")
    assert "point_to_plane" in info["note"]
    assert pose_errors(T_est, T, qv.points)[0] < 1.0


@pytest.mark.parametrize("kernel", ["tukey", "huber"])
def test_robust_kernels_converge_with_30_percent_outliers(kernel):
    rng = np.random.default_rng(3)
    mesh = asymmetric_mesh()
    T = make_transform(random_rotation(rng, 10.0, 10.0), [0.0, 0.008, -0.004])
    q, r = moved_pair(mesh, T, rng, n=1500, outlier_frac=0.3)
    qv, rv = view_from_point_cloud(q, "query"), view_from_point_cloud(r, "ref")
    T_est, _ = refine_pose(qv, rv, np.eye(4), method="point_to_plane", kernel=kernel)
    rot, disp = pose_errors(T_est, T, qv.points)
    assert rot < 1.5 and disp < 0.003, (kernel, rot, disp)


def test_refinement_keeps_an_already_correct_pose():
    rng = np.random.default_rng(4)
    mesh = asymmetric_mesh()
    T = make_transform(random_rotation(rng, 60.0, 60.0), [0.02, 0.0, 0.01])
    q, r = moved_pair(mesh, T, rng, n=1500)
    qv, rv = view_from_point_cloud(q, "query"), view_from_point_cloud(r, "ref")
    T_est, _ = refine_pose(qv, rv, T, method="point_to_plane")
    rot, disp = pose_errors(T_est, T, qv.points)
    assert rot < 0.5 and disp < 0.001


def test_keep_if_better_keeps_the_refined_pose_only_where_the_verifier_rates_it_at_least_as_high(monkeypatch):
    """refine_pose is ICP alone; regtool.verify.keep_if_better returns the initial pose when the
    verifier's selection score of the refined one is lower, and the refined one when it is at
    least as high."""
    from regtool.verify import keep_if_better, scoring

    rng = np.random.default_rng(7)
    qv, rv, T = _pair(rng)
    T_init = make_transform(random_rotation(rng, 5.0, 5.0), [0.004, 0.0, 0.0]) @ T
    T_free, info_free = refine_pose(qv, rv, T_init, method="point_to_plane")
    assert "kept" not in info_free and not np.allclose(T_free, T_init)

    def rigged(initial_score, refined_score):
        return lambda q, r, poses, verifier=None, tau_rel=None: (np.array([initial_score, refined_score]), {})

    monkeypatch.setattr(scoring, "score_poses", rigged(1.0, 0.5))
    T_kept, info = keep_if_better(qv, rv, T_init, T_free)
    np.testing.assert_array_equal(T_kept, T_init)
    assert info == {"kept": False, "verifier_scores": {"initial": 1.0, "refined": 0.5}}
    monkeypatch.setattr(scoring, "score_poses", rigged(0.5, 0.5))
    T_kept, info = keep_if_better(qv, rv, T_init, T_free)
    np.testing.assert_array_equal(T_kept, T_free)
    assert info["kept"] is True


def test_the_checked_refinement_follows_the_real_verifier():
    from regtool.pipeline import SelectionStage

    rng = np.random.default_rng(8)
    qv, rv, T = _pair(rng)
    T_init = make_transform(random_rotation(rng, 8.0, 8.0), [0.005, 0.002, 0.0]) @ T
    T_out, info = SelectionStage(qv, rv).refine_checked(T_init, "point_to_plane")
    T_free, _ = refine_pose(qv, rv, T_init, method="point_to_plane")
    scores = info["verifier_scores"]
    assert info["kept"] == (scores["refined"] >= scores["initial"])
    np.testing.assert_allclose(T_out, T_free if info["kept"] else T_init)
    assert info["kept"] and pose_errors(T_out, T, qv.points)[0] < 1.0   # from 8 degrees off: ICP wins


def test_refine_poses_gives_each_pose_what_refine_pose_gives_it():
    """Several initial poses of one pair share the level clouds: the results are refine_pose's."""
    rng = np.random.default_rng(9)
    qv, rv, T = _pair(rng)
    T_inits = np.stack([make_transform(random_rotation(rng, a, a), [0.004, -0.003, 0.002]) @ T for a in (3.0, 9.0, 40.0)])
    Ts, infos = refine_poses(qv, rv, T_inits, method="point_to_plane")
    assert Ts.shape == (3, 4, 4) and len(infos) == 3
    for T_init, T_out, info in zip(T_inits, Ts, infos):
        T_one, info_one = refine_pose(qv, rv, T_init, method="point_to_plane")
        np.testing.assert_array_equal(T_out, T_one)
        assert info == info_one
    assert pose_errors(Ts[0], T, qv.points)[0] < 1.0
    with pytest.raises(InputError, match="T_inits"):
        refine_poses(qv, rv, np.eye(4), method="point_to_plane")


def test_query_points_out_of_icp_reach_change_nothing_and_refinement_is_reproducible():
    """Clutter 1 m beside the query (far beyond every level's max distance) gives the pose of the
    clean query: ICP leaves such points out; and the same call twice gives the same bits."""
    from regtool._o3d import o3d

    rng = np.random.default_rng(10)
    mesh = asymmetric_mesh()
    T = make_transform(random_rotation(rng, 8.0, 8.0), [0.004, 0.003, -0.002])
    q, r = moved_pair(mesh, T, rng, n=1500)
    pts = np.asarray(q.points)
    clutter = pts.max(0) + 1.0 + rng.uniform(0, 0.2, size=(3000, 3))   # beyond the max: the voxel grid is unchanged
    q_clutter = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack([pts, clutter])))
    rv = view_from_point_cloud(r, "ref")
    T_clean, _ = refine_pose(view_from_point_cloud(q, "query"), rv, np.eye(4), method="point_to_plane")
    T_clutter, _ = refine_pose(view_from_point_cloud(q_clutter, "query"), rv, np.eye(4), method="point_to_plane")
    np.testing.assert_allclose(T_clutter, T_clean, atol=1e-9)
    again, _ = refine_pose(view_from_point_cloud(q_clutter, "query"), rv, np.eye(4), method="point_to_plane")
    np.testing.assert_array_equal(again, T_clutter)
    assert pose_errors(T_clean, T, pts)[0] < 1.0
    from regtool.refine.icp import _within_reach

    kept = np.asarray(_within_reach(q_clutter, r, np.eye(4), 0.05).points)
    lo, hi = np.asarray(r.points).min(0) - 0.05, np.asarray(r.points).max(0) + 0.05
    inside = np.all((np.vstack([pts, clutter]) >= lo) & (np.vstack([pts, clutter]) <= hi), axis=1)
    assert len(kept) == inside.sum() and np.all((kept >= lo) & (kept <= hi)) and len(kept) <= len(pts)


def test_open3d_threads_sets_the_limit_inside_and_restores_it():
    from regtool._o3d import o3d
    from regtool._threads import open3d_threads

    before = o3d.utility.get_max_threads()
    with open3d_threads(1):
        assert o3d.utility.get_max_threads() == 1
    assert o3d.utility.get_max_threads() == before


# A coarse backend: fpfh_ransac at twice its voxel with its own candidate polish off. Measured over
# 90 pairs (rng 100-129 and 200-259, 40 deg / 2 cm, seeds 0-59, 1 and 2 threads): alone it ends
# under 1 deg on 3 (median 4.0 deg); with refine="point_to_plane" on 85 (median 0.09 deg). Of the
# other 5, two were RANSAC flips (173 and 179 deg off) that ICP cannot mend and three kept their
# 2.5-3.7 deg pose (the verifier rated the ICP pose lower). On the 88 pairs whose coarse pose was
# under 30 deg, the refined one was never more than 0.1 deg worse. So, over 8 pairs: at least 5
# under 1 deg (binomial at 85/90: fails about 6e-4), the coarse backend alone at most 3, and all but
# one of the pairs under 30 deg no worse.
COARSE = {"method": "fpfh_ransac", "voxel_rel": 0.08, "local_refine_top": 0}


def test_register_refine_option_improves_a_coarse_backend():
    mesh = asymmetric_mesh()
    rows = []
    for i in range(8):
        rng = np.random.default_rng(100 + i)
        T = make_transform(random_rotation(rng, 40.0, 40.0), rng.normal(size=3) * 0.02 / np.sqrt(3))
        q, r = moved_pair(mesh, T, rng, n=1500)
        coarse = regtool.register(q, r, seed=i, **COARSE)
        fine = regtool.register(q, r, seed=i, refine="point_to_plane", **COARSE)
        assert fine.info["refine"]["method"] == "point_to_plane" and "refine" in fine.timings
        pts = np.asarray(q.points)
        rows.append((pose_errors(coarse.transformation, T, pts)[0], pose_errors(fine.transformation, T, pts)[0]))
    coarse_deg, fine_deg = np.array(rows).T
    assert (coarse_deg < 1.0).sum() <= 3, rows            # the backend alone is coarse here
    assert (fine_deg < 1.0).sum() >= 5, rows
    near = coarse_deg < 30.0
    assert near.sum() >= 6 and (fine_deg[near] <= coarse_deg[near] + 0.1).sum() >= near.sum() - 1, rows


def test_a_cap_on_the_query_points_still_converges_and_bounds_each_level():
    # The same pairs as the 10-degree test above, each level on at most 200 query points (of
    # about 1500): point-to-plane still lands within 1 deg and 2 mm on 4 of 5.
    errors = []
    for qv, rv, T in _ten_degree_pairs():
        T_est, info = refine_pose(qv, rv, np.eye(4), max_source_points=200)
        _, info_all = refine_pose(qv, rv, np.eye(4))
        assert all(level["correspondences"] <= 200 for level in info["levels"])
        assert max(level["correspondences"] for level in info_all["levels"]) > 200   # the cap had work to do
        errors.append(pose_errors(T_est, T, qv.points))
    assert sum(rot < 1.0 and disp < 0.002 for rot, disp in errors) >= 4, errors
    for bad in (0, -5, 2.5, True):
        with pytest.raises(InputError, match="max_source_points"):
            refine_pose(qv, rv, np.eye(4), max_source_points=bad)


def test_refine_rejects_unknown_methods_kernels_and_bad_initial_poses():
    rng = np.random.default_rng(6)
    qv, rv, _ = _pair(rng)
    with pytest.raises(InputError, match="refine"):
        refine_pose(qv, rv, np.eye(4), method="sicp")
    with pytest.raises(InputError, match="kernel"):
        refine_pose(qv, rv, np.eye(4), method="point_to_plane", kernel="cauchy2")
    with pytest.raises(InputError, match="T_init"):
        refine_pose(qv, rv, np.full((4, 4), np.nan), method="point_to_plane")
    with pytest.raises(InputError, match="levels"):
        refine_pose(qv, rv, np.eye(4), levels=((0.01, -1.0),))


@pytest.mark.parametrize("method", REFINE_METHODS)
def test_degenerate_clouds_return_the_initial_pose_with_a_note_instead_of_crashing(method):
    t = np.linspace(0.0, 0.1, 100)
    line = np.stack([t, 0.5 * t, np.full_like(t, 0.5)], axis=1)
    line_view = view_from_point_cloud(cloud(line), "query")
    T0 = make_transform(np.eye(3), [0.001, 0.0, 0.0])
    T_est, info = refine_pose(line_view, line_view, T0, method=method)
    assert np.array_equal(T_est, T0) and info.get("skipped") and "degenerate" in info["note"]


def test_tiny_voxelised_clouds_fall_back_to_finer_levels_without_crashing():
    rng = np.random.default_rng(7)
    # 40 points in two tight clumps: coarse voxels would leave 2 points
    pts = np.vstack([rng.normal(scale=1e-4, size=(20, 3)), rng.normal(scale=1e-4, size=(20, 3)) + [0.05, 0.01, 0]])
    pts += [0.0, 0.0, 0.5]
    view = view_from_point_cloud(cloud(pts), "query")
    T_est, info = refine_pose(view, view, np.eye(4), method="point_to_plane")
    assert np.all(np.isfinite(T_est))


def test_real_frame_gt_model_projects_into_the_label_and_icp_from_a_perturbed_gt_converges(real_frame):
    """Query = the object's back-projected depth; reference = the GT-posed visible model points in
    the same camera, so the true T_ref_from_query is the identity. Start 8 deg / 1.5 cm off; end
    within 4 mm mean model-point distance (sensor noise and GT error are a few mm)."""
    f = real_frame
    rng = np.random.default_rng(8)
    K = f["K"]
    for obj in f["objects"]:
        mask = f["label"] == obj["label_id"]
        T_m2c = np.array(obj["T_model_to_camera"])
        model_cam = transform_points(T_m2c, f["model_points"][obj["name"]])
        uv = model_cam[:, :2] / model_cam[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        px = np.round(uv).astype(int)
        assert mask[px[:, 1].clip(0, 479), px[:, 0].clip(0, 639)].mean() > 0.6, obj["name"]

        obs = regtool.Observation(rgb=f["rgb"], depth=f["depth"], K=K, mask=mask, depth_scale=f["depth_scale"])
        query = prepare_view(obs)
        # the reference: the GT-posed model points the camera sees (inside the label, not behind the depth)
        z_seen = f["depth"][px[:, 1].clip(0, 479), px[:, 0].clip(0, 639)] * f["depth_scale"]
        visible = mask[px[:, 1].clip(0, 479), px[:, 0].clip(0, 639)] & (model_cam[:, 2] < z_seen + 0.01)
        ref = view_from_point_cloud(cloud(model_cam[visible]), "ref")
        T_init = rotation_about(query.centre, random_rotation(rng, 8.0, 8.0), rng.normal(size=3) * 0.015 / np.sqrt(3))
        before = np.linalg.norm(transform_points(T_init, model_cam) - model_cam, axis=1).mean()
        T_est, info = refine_pose(query, ref, T_init, method="point_to_plane")
        after = np.linalg.norm(transform_points(T_est, model_cam) - model_cam, axis=1).mean()
        assert after < 0.004 and after < 0.4 * before, (obj["name"], before, after)


@pytest.mark.parametrize("method", REFINE_METHODS)
def test_a_level_without_correspondences_leaves_the_pose_as_it_was_for_every_method(method):
    """A query patch in the hole of a square ring of reference points: within reach of the ring's
    bounding box, but farther than every level's correspondence distance from any ring point.
    Open3D's coloured ICP raises there ("No correspondences found"); every method must return the
    initial pose, finite, with each level's correspondence count 0."""
    from regtool._o3d import o3d

    rng = np.random.default_rng(3)
    side, width = 0.2, 0.01
    xy = rng.uniform(-side / 2, side / 2, size=(20000, 2))
    ring = xy[np.abs(xy).max(axis=1) > side / 2 - width]
    ref_pts = np.column_stack([ring, np.full(len(ring), 0.5)])
    patch = np.column_stack([rng.uniform(-0.01, 0.01, size=(400, 2)), np.full(400, 0.5)])
    views = []
    for pts, name in ((patch, "query"), (ref_pts, "ref")):
        pcd = cloud(pts)
        pcd.colors = o3d.utility.Vector3dVector(rng.uniform(0, 1, size=(len(pts), 3)))
        views.append(view_from_point_cloud(pcd, name))
    T0 = make_transform(np.eye(3), [0.001, 0.0, 0.0])
    T_est, info = refine_pose(views[0], views[1], T0, method=method)
    np.testing.assert_array_equal(T_est, T0)
    assert info["levels"] and all(level["correspondences"] == 0 for level in info["levels"])
