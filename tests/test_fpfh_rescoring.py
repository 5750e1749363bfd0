"""fpfh_ransac's re-scoring: the K best distinct RANSAC hypotheses are re-scored by dense geometric
agreement (point-to-plane, normals) of the whole clouds, and a scorer plugged in by name decides."""
import numpy as np
import pytest

import regtool
from regtool.backends import fpfh
from regtool.backends.fpfh_scoring import GeometricAgreement
from regtool.geometry.se3 import distinct_poses, make_transform, random_rotation
from tests._classical_shapes import asymmetric_mesh, moved_pair


def test_distinct_poses_drops_near_duplicates_and_keeps_order():
    rng = np.random.default_rng(0)
    base = make_transform(random_rotation(rng), [0.1, 0, 0])
    near = make_transform(random_rotation(rng, 2.0, 1.0) @ base[:3, :3], [0.101, 0, 0])
    far_rot = make_transform(random_rotation(rng, 40.0, 30.0) @ base[:3, :3], [0.1, 0, 0])
    far_t = make_transform(base[:3, :3], [0.2, 0, 0])
    Ts = np.stack([base, near, far_rot, far_t])
    assert distinct_poses(Ts, 10, 5.0, 0.01).tolist() == [0, 2, 3]
    assert distinct_poses(Ts, 2, 5.0, 0.01).tolist() == [0, 2]


def test_geometric_agreement_is_one_for_identical_clouds_and_low_for_a_wrong_pose():
    from regtool.geometry.normals import downsample_with_normals

    rng = np.random.default_rng(1)
    q, _ = moved_pair(asymmetric_mesh(), np.eye(4), rng, n=2000, outlier_frac=0.0)
    down = downsample_with_normals(q, 0.006, 0.012)
    agree = GeometricAgreement(down, down, threshold=0.0015, search_radius=0.006)
    wrong = make_transform(random_rotation(rng, 60.0, 50.0), [0.0, 0.0, 0.0])
    terms = agree.terms(np.stack([np.eye(4), wrong]))
    # (a few voxel cells where both sides of a thin part average their normals to ~0 do not agree)
    assert terms["fitness"][0] > 0.97 and terms["coverage"][0] > 0.97
    assert terms["fitness"][1] < 0.5 and terms["coverage"][1] < 0.5


def test_a_registered_pose_scorer_decides_which_candidate_is_returned():
    rng = np.random.default_rng(2)
    T = make_transform(random_rotation(rng, 60.0, 30.0), [0.02, 0.0, 0.01])
    q, r = moved_pair(asymmetric_mesh(), T, rng, n=1000, noise=0.0005, outlier_frac=0.05)
    seen = {}

    def last_candidate(query_view, ref_view, poses, **context):
        seen["n"], seen["context"] = len(poses), sorted(context)
        scores = np.zeros(len(poses))
        scores[-1] = 1.0
        return scores

    fpfh.register_pose_scorer("test_last", last_candidate)
    try:
        res = regtool.register(q, r, method="fpfh_ransac", pose_scorer="test_last", local_refine_top=0)
        cand = res.info["candidates"]
        assert cand["scorer"] == "test_last" and cand["n"] == seen["n"] > 1
        assert cand["chosen"] == seen["n"] - 1
        assert {"query_down", "ref_down", "voxel"} <= set(seen["context"])
    finally:
        fpfh.POSE_SCORERS.pop("test_last")


def test_max_inlier_scorer_keeps_the_plain_ransac_pose_and_unknown_scorers_are_input_errors():
    rng = np.random.default_rng(3)
    q, r = moved_pair(asymmetric_mesh(), make_transform(random_rotation(rng, 30.0), [0.01, 0, 0]), rng, n=800)
    plain = regtool.register(q, r, method="fpfh_ransac", pose_scorer="inliers")
    one = regtool.register(q, r, method="fpfh_ransac", n_candidates=1)
    assert "candidates" not in plain.info
    np.testing.assert_array_equal(plain.transformation, one.transformation)
    with pytest.raises(regtool.InputError):
        regtool.register(q, r, method="fpfh_ransac", pose_scorer="nope")


def test_rescored_pose_is_reproducible():
    rng = np.random.default_rng(4)
    q, r = moved_pair(asymmetric_mesh(), make_transform(random_rotation(rng, 90.0), [0.02, 0, 0]), rng, n=800,
                      noise=0.001, outlier_frac=0.1)
    a = regtool.register(q, r, method="fpfh_ransac", seed=5)
    b = regtool.register(q, r, method="fpfh_ransac", seed=5)
    np.testing.assert_array_equal(a.transformation, b.transformation)


def test_the_render_and_compare_verifier_plugs_in_as_pose_scorer_verify():
    from tests._classical_shapes import object_pose, rendered_observations

    rng = np.random.default_rng(6)
    mesh = asymmetric_mesh()
    T_q = object_pose(random_rotation(rng), 0.5)
    T_r = object_pose(random_rotation(rng, 30.0, 20.0) @ T_q[:3, :3], 0.52)
    views = rendered_observations(mesh, (T_q, T_r), rng)
    res = regtool.register(views[0], views[1], method="fpfh_ransac", pose_scorer="verify")
    cand = res.info["candidates"]
    assert cand["scorer"] == "verify" and len(cand["scores"]) == cand["n"] > 1
    assert np.all(np.isfinite(cand["scores"]))
