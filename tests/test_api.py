"""The registration API's contract, checked with a tiny exact backend registered in the test."""
from dataclasses import dataclass

import numpy as np
import pytest

import regtool
from regtool.backends.registry import Backend, BackendFailure, BackendOutput, register_backend
from regtool.errors import InputError
from regtool.geometry import invert_transform, make_transform, random_rotation, transform_points, weighted_kabsch
from tests.conftest import make_box_depth


@register_backend("_test_oracle_centroid")
class CentroidBackend(Backend):
    """Aligns robust centres (translation only): exact for pure translations."""

    @dataclass
    class Options:
        fail: bool = False

    def estimate(self, query, ref, seed):
        if self.options.fail:
            raise BackendFailure("asked to fail")
        T = np.eye(4)
        T[:3, 3] = ref.centre - query.centre
        return BackendOutput(T, query.points[:5], ref.points[:5], np.array([[0, 0]]), 0.7,
                             timings={"align": 0.0}, info={"seed": seed})


@register_backend("_test_nan")
class NaNBackend(Backend):
    def estimate(self, query, ref, seed):
        return BackendOutput(np.full((4, 4), np.nan), query.points[:0], ref.points[:0], np.zeros((0, 2)), 1.0)


def _pair(T_q, T_r):
    dq, mq, K = make_box_depth(T_q)
    dr, mr, _ = make_box_depth(T_r)
    q = regtool.Observation(depth=dq, K=K, mask=mq, depth_scale=1.0)
    r = regtool.Observation(depth=dr, K=K, mask=mr, depth_scale=1.0)
    return q, r


def _T(t):
    return make_transform(np.eye(3), t)


def test_register_returns_the_contract_fields():
    q, r = _pair(_T([0, 0, 0.6]), _T([0.02, -0.01, 0.62]))
    res = regtool.register(q, r, method="_test_oracle_centroid", seed=3)
    assert res.transformation.shape == (4, 4) and res.transformation.dtype == np.float64
    assert res.method == "_test_oracle_centroid"
    assert 0 <= res.fitness <= 1 and res.inlier_rmse >= 0
    assert res.correspondences.dtype == np.int64 and res.correspondences.shape[1] == 2
    assert res.query_points.shape[1] == 3 and res.ref_points.shape[1] == 3
    assert 0 <= res.confidence <= 1
    assert "total" in res.timings and "preprocess" in res.timings
    assert res.info["fitness_threshold"] == pytest.approx(0.02 * res.info["ref_extent"])
    assert res.info["seed"] == 3


def test_translation_is_recovered_and_maps_query_into_reference():
    """Two absolute poses -> GT relative pose T_ref @ inv(T_query); p_ref = R p_query + t."""
    T_q, T_r = _T([0, 0, 0.6]), _T([0.03, 0.01, 0.65])
    q, r = _pair(T_q, T_r)
    res = regtool.register(q, r, method="_test_oracle_centroid")
    T_gt = T_r @ invert_transform(T_q)
    assert np.allclose(res.transformation[:3, 3], T_gt[:3, 3], atol=3e-3)
    assert res.fitness > 0.9


def test_absolute_pose_inverts_the_relative_pose():
    rng = np.random.default_rng(0)
    T_q = make_transform(random_rotation(rng), [0.1, 0, 0.7])
    T_r = make_transform(random_rotation(rng), [0, 0.1, 0.8])
    T_rel = T_r @ invert_transform(T_q)
    # a model point seen in both cameras
    p_model = np.array([[0.01, 0.02, 0.03]])
    assert np.allclose(transform_points(T_rel, transform_points(T_q, p_model)), transform_points(T_r, p_model))
    assert np.allclose(regtool.absolute_pose(T_rel, T_r), T_q)


def test_absolute_pose_rejects_nan_pose():
    with pytest.raises(InputError, match="ref_pose"):
        regtool.absolute_pose(np.eye(4), np.full((4, 4), np.nan))


def test_unknown_method_and_option_are_input_errors():
    q, r = _pair(_T([0, 0, 0.6]), _T([0, 0, 0.6]))
    with pytest.raises(InputError, match="unknown method"):
        regtool.register(q, r, method="nope")
    with pytest.raises(InputError, match="unknown option"):
        regtool.register(q, r, method="_test_oracle_centroid", voxel=3)
    with pytest.raises(InputError, match="refine"):
        regtool.register(q, r, method="_test_oracle_centroid", refine="magic")
    with pytest.raises(InputError, match="seed"):
        regtool.register(q, r, method="_test_oracle_centroid", seed=-1)
    with pytest.raises(InputError, match="query"):
        regtool.register("q.png", r, method="_test_oracle_centroid")


def test_backend_failure_gives_confidence_zero_and_a_reason():
    q, r = _pair(_T([0, 0, 0.6]), _T([0, 0, 0.6]))
    res = regtool.register(q, r, method="_test_oracle_centroid", fail=True)
    assert res.confidence == 0 and res.info["failure"] == "asked to fail"
    assert np.all(np.isfinite(res.transformation))


def test_nan_pose_from_a_backend_never_reaches_the_user():
    q, r = _pair(_T([0, 0, 0.6]), _T([0, 0, 0.6]))
    res = regtool.register(q, r, method="_test_nan")
    assert np.all(np.isfinite(res.transformation)) and res.confidence == 0
    assert "non-finite" in res.info["failure"]


def test_point_cloud_inputs_are_accepted_for_geometry_methods():
    q, r = _pair(_T([0, 0, 0.6]), _T([0.01, 0, 0.6]))
    res = regtool.register(q.to_point_cloud(), r.to_point_cloud(), method="_test_oracle_centroid")
    assert np.allclose(res.transformation[:3, 3], [0.01, 0, 0], atol=3e-3)


@pytest.mark.parametrize("preprocess", [{"erode": 2}, {"median_gate_rel": float("nan")}, {"erosion_px": -1},
                                        {"erosion_px": 1.5}, {"gate_radius_rel": 0.0}, {"edge_threshold_rel": -0.1},
                                        {"gate_query_to_ref": "yes"}])
def test_preprocess_options_are_validated(preprocess):
    q, r = _pair(_T([0, 0, 0.6]), _T([0, 0, 0.6]))
    with pytest.raises(InputError, match="preprocess"):
        regtool.register(q, r, method="_test_oracle_centroid", preprocess=preprocess)


@pytest.mark.parametrize("refine_options, field", [({"levels": "x"}, "levels"), ({"levels": [(0.04, np.inf)]}, "levels"),
                                                   ({"levels_m": [("a", 0.01)]}, "levels_m"),
                                                   ({"max_iterations": float("nan")}, "max_iterations"),
                                                   ({"max_iterations": 2.5}, "max_iterations"),
                                                   ({"relative_rmse": -1.0}, "relative_rmse")])
def test_refine_options_are_validated(refine_options, field):
    q, r = _pair(_T([0, 0, 0.6]), _T([0, 0, 0.6]))
    with pytest.raises(InputError, match=field):
        regtool.register(q, r, method="_test_oracle_centroid", refine="point_to_plane", refine_options=refine_options)


@pytest.mark.parametrize("seed", [2**31, 2**70, -1, 1.0, True])
def test_a_seed_outside_open3ds_range_is_an_input_error(seed):
    q, r = _pair(_T([0, 0, 0.6]), _T([0, 0, 0.6]))
    with pytest.raises(InputError, match="seed"):
        regtool.register(q, r, method="_test_oracle_centroid", seed=seed)


def test_the_largest_seed_runs():
    q, r = _pair(_T([0, 0, 0.6]), _T([0, 0, 0.6]))
    res = regtool.register(q, r, method="_test_oracle_centroid", seed=2**31 - 1)
    assert np.all(np.isfinite(res.transformation))


@pytest.mark.parametrize("content, message", [("not json", "cannot read"), ("[1, 2]", "list"),
                                              ('{"confidence": {"kind": "linear"}}', "verifier")])
def test_a_file_that_is_not_a_verifier_is_an_input_error(tmp_path, content, message):
    q, r = _pair(_T([0, 0, 0.6]), _T([0, 0, 0.6]))
    path = tmp_path / "v.json"
    path.write_text(content)
    with pytest.raises(InputError, match=message):
        regtool.register(q, r, method="_test_oracle_centroid", verifier=str(path))


def test_far_depth_outliers_are_an_input_error_where_no_gate_removes_them():
    """Points 1e4 km off the object (a depth map's garbage inside the mask): the plain Open3D
    yardstick has no preprocessing gates, and Open3D's voxel grid cannot index such a span; regtool's
    own methods gate them away and return a finite pose."""
    T = _T([0, 0, 0.6])
    depth, mask, K = make_box_depth(T)
    ys, xs = np.nonzero(mask)
    far = depth.copy()
    far[ys[:3], xs[:3]] = 1e7
    q = regtool.Observation(depth=far, K=K, mask=mask, depth_scale=1.0)
    r = regtool.Observation(depth=depth, K=K, mask=mask, depth_scale=1.0)
    with pytest.raises(InputError, match="outliers"):
        regtool.register(q, r, method="open3d_reference")
    assert np.all(np.isfinite(regtool.register(q, r, method="icp").transformation))


def test_query_gate_drops_far_background_but_keeps_the_object():
    """A dilated query mask that pulls in the background plane: the gate (scaled by the
    reference extent) removes the far points, so the centre lands on the object."""
    from regtool.preprocess import prepare_pair

    T = _T([0, 0, 0.6])
    dq, mq, K = make_box_depth(T)
    import cv2
    dilated = cv2.dilate(mq.astype(np.uint8), np.ones((17, 17), np.uint8)) > 0
    q = regtool.Observation(depth=dq, K=K, mask=dilated, depth_scale=1.0)
    r = regtool.Observation(depth=dq, K=K, mask=mq, depth_scale=1.0)
    qv, rv = prepare_pair(q, r)
    assert qv.points[:, 2].max() < 0.75           # the plane at 0.9 m is gone
    assert np.linalg.norm(qv.centre - rv.centre) < 0.01


def test_fit_scorer_agrees_with_open3d_evaluate_registration():
    """Fitness and inlier RMSE against Open3D's own evaluation of the same voxelised clouds."""
    from regtool._o3d import o3d
    from regtool.verify import FITNESS_VOXEL_REL, FitScorer
    from regtool.geometry.se3 import make_transform, random_rotation
    from regtool.preprocess import view_from_point_cloud

    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (3000, 3))
    T = make_transform(random_rotation(rng, 20, 10), [0.01, -0.02, 0.005])
    moved = pts @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.002, pts.shape)
    clouds = []
    for p in (pts[:2000], moved[1000:]):                               # partial overlap
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(p)
        clouds.append(pc)
    q, r = view_from_point_cloud(clouds[0], "query"), view_from_point_cloud(clouds[1], "ref")
    thr = 0.004
    scorer = FitScorer(q, r, thr)
    voxel = FITNESS_VOXEL_REL * r.extent
    ev = o3d.pipelines.registration.evaluate_registration(
        q.point_cloud().voxel_down_sample(voxel), r.point_cloud().voxel_down_sample(voxel), thr, T)
    fitness, rmse = scorer(T)
    assert 0.2 < fitness < 0.8
    assert fitness == pytest.approx(ev.fitness, abs=1e-3) and rmse == pytest.approx(ev.inlier_rmse, rel=1e-3)
    many = scorer.fitness_many(np.stack([T, np.eye(4), T]))
    assert many[0] == pytest.approx(fitness) and many[2] == pytest.approx(fitness) and many[1] < fitness
    reverse = o3d.pipelines.registration.evaluate_registration(          # coverage: from the reference side
        r.point_cloud().voxel_down_sample(voxel), q.point_cloud().voxel_down_sample(voxel), thr, np.linalg.inv(T))
    coverage = scorer.coverage_many(np.stack([T, np.eye(4)]))
    assert 0.2 < coverage[0] < 0.8 and coverage[0] == pytest.approx(reverse.fitness, abs=1e-3) and coverage[1] < coverage[0]


def _half_verifier(tmp_path):
    """The shipped verifier JSON with every calibration replaced by the constant 0.5."""
    import json

    from regtool.verify.scoring import DEFAULT_VERIFIER

    data = json.loads(DEFAULT_VERIFIER.read_text())
    half = {"x": [-1e9, 1e9], "y": [0.5, 0.5], "n_pairs": 1}
    data["calibration"] = half
    if "consensus" in data:
        data["consensus"]["calibration"] = half
    path = tmp_path / "half.json"
    path.write_text(json.dumps(data))
    return str(path)


@pytest.mark.parametrize("method,options", [("fpfh_ransac", {}), ("ppf_icp", {}), (["fpfh_ransac", "ppf"], {}),
                                            ("cvsi", {"pool": None}), ("cvsi", {"stop_above": None})])
def test_the_callers_verifier_gives_the_confidence_of_every_method(tmp_path, method, options):
    from regtool.data.pairs import generate_pairs

    pair = generate_pairs("view-pairs", 1, seed=3)[0]
    res = regtool.register(pair.query, pair.ref, method=method, verifier=_half_verifier(tmp_path), **options)
    assert res.confidence == 0.5
    refined = regtool.register(pair.query, pair.ref, method=method, refine="point_to_plane",
                               verifier=_half_verifier(tmp_path), **options)
    assert refined.confidence == 0.5 and "kept" in refined.info["refine"]
