"""Several references of one object (regtool.prepare_reference(refs, poses=...)): the set's
selection on hand-made per-reference results, the API's checks, and the registration of a real
query against two real references."""
from types import SimpleNamespace

import numpy as np
import pytest

import regtool
from regtool.api import add_capture
from regtool.errors import InputError
from regtool.geometry import invert_transform
from regtool.geometry.se3 import rotation_angle_deg
from regtool.pipeline.reference_set import register_with_set
from regtool.reference import ReferenceSet
from regtool.result import RegistrationResult
from tests._real_data import real_data


def _pose(angle_deg, axis=(0.0, 0.0, 1.0), t=(0.0, 0.0, 0.6)):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(angle_deg) * np.asarray(axis) / np.linalg.norm(axis)).as_matrix()
    T[:3, 3] = t
    return T


class _Stage:
    """A stand-in SelectionStage of reference j: a relative pose scores ``p`` when it maps the
    query onto this reference as the ground truth does (this reference 'sees' it), else 0.05."""

    def __init__(self, T_true_rel, p, fooled_by=None, p_fooled=0.0):
        self.T_true_rel, self.p = T_true_rel, p
        self.fooled_by, self.p_fooled = fooled_by, p_fooled      # one wrong pose it likes
        self.query_view = None
        self.ref_view = SimpleNamespace(centre=np.zeros(3))      # the set's viewing gaps need it

    def _prob(self, T):
        if self.fooled_by is not None and np.allclose(T, self.fooled_by, atol=1e-9):
            return self.p_fooled
        right = rotation_angle_deg(T[:3, :3] @ self.T_true_rel[:3, :3].T) < 1.0
        return self.p if right else 0.05

    def score(self, Ts):
        return {"probability": np.array([self._prob(T) for T in Ts])}

    def verify(self, T, consensus=None, method=None):
        return self._prob(T), {"stand_in": True}


@pytest.fixture
def no_fit(monkeypatch):
    monkeypatch.setattr("regtool.pipeline.reference_set.evaluate_fit", lambda *a: (0.5, 0.001))


def _set(poses, stop_above=None, pool_references=None, set_verifier=None, order=None, skip_pools_above=None):
    """A stand-in ReferenceSet: reference k is the index k."""
    return type("Set", (), {"poses": poses, "references": list(range(len(poses))), "stop_above": stop_above,
                            "pool_references": pool_references, "set_verifier": set_verifier, "order": order,
                            "skip_pools_above": skip_pools_above, "__len__": lambda self: len(poses)})()


def _fake_runs(results, stages, pooled_results=None):
    """(stage_for, run_on) handing out the given per-reference results and stages (``pooled_results``
    for a run with the pool, when given); run_on records which references ran in run_on.ran and
    (reference, with_pool) in run_on.calls."""
    def stage_for(k):
        return stages[k], k

    def run_on(stage, k, with_pool=True):
        run_on.ran.append(k)
        run_on.calls.append((k, with_pool))
        return (pooled_results or results)[k] if with_pool else results[k]

    run_on.ran, run_on.calls = [], []
    return stage_for, run_on


def _result(T, candidates=()):
    return RegistrationResult(transformation=T, method="m", confidence=0.3,
                              info={"fitness_threshold": 0.01, "selection_poses": [c.tolist() for c in candidates]})


def _three_references():
    """A query at T_obj_q and three references round it -> (T_obj_q, their poses, the true
    relative pose to each)."""
    T_obj_q = _pose(30)
    poses = [_pose(0), _pose(100, (0, 1, 0)), _pose(200, (1, 0, 0))]
    return T_obj_q, poses, [P @ invert_transform(T_obj_q) for P in poses]


def _agreeing_scene(probabilities):
    """_three_references; reference k returns the true relative pose, and every reference k gives
    it probabilities[k] -> (T_obj_q, poses, stages, results)."""
    T_obj_q, poses, true_rel = _three_references()
    stages = [_Stage(T, p) for T, p in zip(true_rel, probabilities)]
    return T_obj_q, poses, stages, [_result(T) for T in true_rel]


def _fooled_scene():
    """_agreeing_scene's three references (0.7, 0.6, 0.5), but reference 0 returns a wrong pose it
    gives 0.8 (the right one among its candidates) and reference 2 a pose 90 deg off ->
    (T_obj_q, poses, true relative poses, the wrong pose, stages, results)."""
    T_obj_q, poses, true_rel = _three_references()
    wrong = _pose(170) @ true_rel[0]
    stages = [_Stage(true_rel[0], 0.7, fooled_by=wrong, p_fooled=0.8), _Stage(true_rel[1], 0.6),
              _Stage(true_rel[2], 0.5)]
    results = [_result(wrong, [true_rel[0]]), _result(true_rel[1]), _result(_pose(90) @ true_rel[2])]
    return T_obj_q, poses, true_rel, wrong, stages, results


def _only_max_verifier(picks=False):
    """A stand-in set verifier whose score is the "max" feature (the logit of the highest
    per-reference probability), mapped to a probability by (score + 10) / 20."""
    from regtool.verify.calibration import IsotonicCalibration
    from regtool.verify.set_scoring import SET_FEATURES, SetVerifier

    F = len(SET_FEATURES)
    return SetVerifier(np.zeros(F), np.ones(F), np.eye(F)[SET_FEATURES.index("max")], 0.0,
                       IsotonicCalibration(np.array([-10.0, 10.0]), np.array([0.0, 1.0])), picks=picks)


def test_a_candidate_two_references_agree_with_beats_one_that_only_its_own_reference_likes(no_fit):
    T_obj_q, poses, true_rel, wrong, stages, results = _fooled_scene()   # reference 0's own pick is wrong
    res = register_with_set(_set(poses), *_fake_runs(results, stages))
    # the right pose: 0.7 (ref 0's candidate), 0.6 (ref 1's pick), 0.5 -> noisy-or 0.94 > 0.8 + 0.05 + 0.05
    np.testing.assert_allclose(res.object_pose, T_obj_q, atol=1e-9)
    assert res.info["reference_index"] == 0 and res.confidence == pytest.approx(0.7)
    np.testing.assert_allclose(res.transformation, true_rel[0], atol=1e-9)
    np.testing.assert_allclose(res.info["reference_probabilities"], [0.7, 0.6, 0.5])
    assert res.info["set_candidates"] == 4 and [r["confidence"] for r in res.info["per_reference"]] == [0.3] * 3


def test_a_set_of_one_returns_the_single_reference_result_with_the_object_pose(no_fit):
    T = _pose(40)
    P = _pose(10, (1, 0, 0))
    single = _result(T)
    res = register_with_set(_set([P]), *_fake_runs([single], [None]))
    assert res is single and res.info["reference_index"] == 0
    np.testing.assert_allclose(res.object_pose, invert_transform(T) @ P)


def test_a_set_verifier_picks_by_its_score_where_it_picks_and_gives_the_confidence_of_its_map(no_fit):
    """The scene of the test above with a set verifier that reads only the highest per-reference
    probability: the wrong pose reference 0 likes (0.8) now beats the right one (0.7, 0.6, 0.5),
    and the confidence is the verifier's map of that pose's score, not a reference's probability."""
    from regtool.verify.set_scoring import SET_FEATURES

    T_obj_q, poses, true_rel, wrong, stages, results = _fooled_scene()
    only_max = _only_max_verifier(picks=True)
    res = register_with_set(_set(poses, set_verifier=only_max), *_fake_runs(results, stages))
    np.testing.assert_allclose(res.transformation, wrong, atol=1e-9)
    assert res.info["reference_index"] == 0
    assert res.confidence == pytest.approx((np.log(0.8 / 0.2) + 10) / 20)
    assert np.asarray(res.info["set_candidate_features"]).shape == (4, len(SET_FEATURES))
    # picks=False: the noisy-or picks (the right pose), the verifier only gives its confidence
    only_max.picks = False
    res = register_with_set(_set(poses, set_verifier=only_max), *_fake_runs(results, stages))
    np.testing.assert_allclose(res.object_pose, T_obj_q, atol=1e-9)
    assert res.confidence == pytest.approx((np.log(0.7 / 0.3) + 10) / 20)


def _real_pairs():
    from regtool.data.pairs import load_pairs

    return load_pairs(real_data("ycbv_pairs"))


def test_prepare_reference_checks_the_set():
    pairs = _real_pairs()
    r1, r2 = pairs[4].ref, pairs[6].ref
    P1, P2 = pairs[4].T_ref_m2c, pairs[6].T_ref_m2c
    default = regtool.prepare_reference([r1, r2], poses=[P1, P2])
    assert isinstance(default, ReferenceSet) and (default.order, default.stop_above) == ("learned", 0.6)
    assert regtool.prepare_reference([r1, r2], poses=[P1, P2], set_verifier=None).stop_above is None
    assert isinstance(regtool.prepare_reference([r1]), regtool.Reference)       # one, no poses: today's
    assert len(regtool.prepare_reference(r1, poses=[P1])) == 1
    stacked = regtool.prepare_reference([r1, r2], poses=np.stack([P1, P2]))      # a (K, 4, 4) array too
    np.testing.assert_array_equal(np.stack(stacked.poses), np.stack([P1, P2]))
    bad = P2.copy()
    bad[0, 0] = np.nan
    for kwargs, match in (({"ref": [r1, r2]}, "poses"), ({"ref": [r1, r2], "poses": [P1]}, "one pose per reference"),
                          ({"ref": [r1, r2], "poses": [P1, bad]}, r"poses\[1\]"), ({"ref": []}, "empty"),
                          ({"ref": r1, "poses": [P1, P2]}, "list of one pose"),
                          ({"ref": [r1, r2], "poses": [P1, P2], "order": "nearest"}, "order: expected one of"),
                          ({"ref": r1, "order": "learned"}, "order: an option of a reference set")):
        with pytest.raises(InputError, match=match):
            regtool.prepare_reference(**kwargs)
    with pytest.raises(InputError, match="prepare_reference"):
        regtool.register(pairs[4].query, [r1, r2])
    for kwargs in ({"pose": [P1]}, {"method": "ppf"}):      # a misspelt option, one of register's
        with pytest.raises(InputError, match=f"unknown option.*{next(iter(kwargs))}"):
            regtool.prepare_reference(r1, **kwargs)


def test_a_set_loads_the_shipped_set_verifier_unless_told_otherwise(tmp_path):
    from regtool.verify.set_scoring import SetVerifier, resolve_set_verifier

    pairs = _real_pairs()
    refs, P = [pairs[4].ref, pairs[6].ref], [pairs[4].T_ref_m2c, pairs[6].T_ref_m2c]
    assert isinstance(resolve_set_verifier(regtool.prepare_reference(refs, poses=P).set_verifier), SetVerifier)
    assert regtool.prepare_reference(refs, poses=P, set_verifier=None).set_verifier is None
    with pytest.raises(InputError, match="does not exist"):
        regtool.prepare_reference(refs, poses=P, set_verifier=str(tmp_path / "absent.json"))
    with pytest.raises(InputError, match="an option of a reference set"):
        regtool.prepare_reference(refs[0], set_verifier=str(tmp_path / "absent.json"))
    with pytest.raises(InputError, match="set_verifier"):
        regtool.prepare_reference(refs, poses=P, set_verifier=3)


def test_a_real_query_against_two_real_references_gives_a_consistent_object_pose():
    pairs = _real_pairs()
    query, P = pairs[4].query, [pairs[4].T_ref_m2c, pairs[6].T_ref_m2c]    # the mustard bottle, 48 and 146 deg away
    refs = regtool.prepare_reference([pairs[4].ref, pairs[6].ref], poses=P)
    res = regtool.register(query, refs, method="fpfh_ransac", seed=0)
    k = res.info["reference_index"]
    assert k in (0, 1) and len(res.info["reference_probabilities"]) == 2 and 0 <= res.confidence <= 1
    np.testing.assert_allclose(res.object_pose, invert_transform(res.transformation) @ P[k], atol=1e-9)
    assert res.to_dict()["object_pose"] is not None


def test_a_new_capture_joins_the_set_only_above_the_confidence_asked():
    pairs = _real_pairs()
    pair = pairs[4]                                    # query 0001_000001, reference 0002_000020
    refs = regtool.prepare_reference(pair.ref, poses=[pair.T_ref_m2c])
    refused = add_capture(refs, pair.query, min_confidence=1.0, method="fpfh_ransac")
    assert refused.info["added"] is False and len(refs) == 1
    added = add_capture(refs, pair.query, min_confidence=0.0, method="fpfh_ransac")
    assert added.info["added"] is True and len(refs) == 2
    np.testing.assert_array_equal(refs.poses[1], added.object_pose)
    with pytest.raises(InputError, match="min_confidence"):
        add_capture(refs, pair.query, min_confidence=2.0)
    with pytest.raises(InputError, match="ReferenceSet"):
        add_capture(pair.ref, pair.query)


def test_a_failed_reference_does_not_compete_and_all_failed_is_a_failure(no_fit):
    T_obj_q = _pose(30)
    poses = [_pose(0), _pose(120, (0, 1, 0))]
    true_rel = [P @ invert_transform(T_obj_q) for P in poses]
    failed = RegistrationResult(transformation=_pose(90) @ true_rel[0], method="m", confidence=0.0,
                                info={"fitness_threshold": 0.01, "failure": "no pose"})
    stages = [_Stage(true_rel[0], 0.1, fooled_by=failed.transformation, p_fooled=0.99), _Stage(true_rel[1], 0.6)]
    res = register_with_set(_set(poses), *_fake_runs([failed, _result(true_rel[1])], stages))
    np.testing.assert_allclose(res.object_pose, T_obj_q, atol=1e-9)
    assert not res.failed and res.info["reference_index"] == 1
    res = register_with_set(_set(poses), *_fake_runs([failed, failed], stages))
    assert res.failed and res.info["reference_probabilities"] == [0.0, 0.0]


def test_with_stop_above_the_references_after_a_confident_candidate_are_skipped_but_still_score(no_fit):
    T_obj_q, poses, stages, results = _agreeing_scene((0.7, 0.6, 0.5))
    stage_for, run_on = _fake_runs(results, stages)
    res = register_with_set(_set(poses, stop_above=0.8), stage_for, run_on)
    assert run_on.ran == [0] and res.info["references_run"] == 1          # 1 - 0.3 * 0.4 * 0.5 = 0.94
    assert [r.get("skipped", False) for r in res.info["per_reference"]] == [False, True, True]
    np.testing.assert_allclose(res.info["reference_probabilities"], [0.7, 0.6, 0.5])
    np.testing.assert_allclose(res.object_pose, T_obj_q, atol=1e-9)
    stage_for, run_on = _fake_runs(results, stages)
    register_with_set(_set(poses, stop_above=0.99), stage_for, run_on)
    assert run_on.ran == [0, 1, 2]


def test_ordered_the_references_run_best_ranked_first_and_the_stop_skips_the_rest(no_fit):
    T_obj_q, poses, stages, results = _agreeing_scene((0.5, 0.9, 0.6))
    ranks = {id(stage): r for stage, r in zip(stages, (0.1, 2.0, 0.7))}
    stage_for, run_on = _fake_runs(results, stages)
    res = register_with_set(_set(poses, order="learned"), stage_for, run_on, rank_on=lambda st: ranks[id(st)])
    assert run_on.ran == [1, 2, 0] and res.info["reference_order"] == [1, 2, 0]
    assert res.info["reference_ranks"] == [0.1, 2.0, 0.7]
    stage_for, run_on = _fake_runs(results, stages)    # 1 - 0.5 * 0.1 * 0.4 = 0.98 after reference 1 alone
    res = register_with_set(_set(poses, stop_above=0.95, order="learned"), stage_for, run_on,
                            rank_on=lambda st: ranks[id(st)])
    assert run_on.ran == [1] and res.info["references_run"] == 1
    np.testing.assert_allclose(res.object_pose, T_obj_q, atol=1e-9)
    stage_for, run_on = _fake_runs(results, stages)    # a method without learned candidates: set order
    register_with_set(_set(poses, order="learned"), stage_for, run_on, rank_on=lambda st: None)
    assert run_on.ran == [0, 1, 2]


def test_with_a_set_verifier_the_stop_reads_its_probability_of_the_best_candidate(no_fit):
    """Reference 0's right candidate: noisy-or 1 - 0.3 * 0.4 * 0.5 = 0.94, but this verifier's
    probability of it (the logit of its highest per-reference probability, 0.7, mapped by
    (x + 10) / 20) is 0.542: a stop at 0.9 waits for the others, one at 0.5 does not."""
    _, poses, stages, results = _agreeing_scene((0.7, 0.6, 0.5))
    only_max = _only_max_verifier()
    for stop, ran in ((0.9, [0, 1, 2]), (0.5, [0])):
        stage_for, run_on = _fake_runs(results, stages)
        res = register_with_set(_set(poses, stop_above=stop, set_verifier=only_max), stage_for, run_on)
        assert run_on.ran == ran
        assert res.confidence == pytest.approx((np.log(0.7 / 0.3) + 10) / 20)


def test_ordered_without_a_stop_the_real_set_returns_the_same_pose():
    """The order changes which reference runs first, not what competes: without stop_above the
    same pose and confidence, bit for bit (the model run once per reference either way)."""
    pairs = _real_pairs()
    query, P = pairs[4].query, [pairs[6].T_ref_m2c, pairs[4].T_ref_m2c]    # the farther reference first
    refs = [pairs[6].ref, pairs[4].ref]
    plain = regtool.register(query, regtool.prepare_reference(refs, poses=P, stop_above=None, order=None), seed=0)
    ordered = regtool.register(query, regtool.prepare_reference(refs, poses=P, stop_above=None), seed=0)
    np.testing.assert_array_equal(ordered.object_pose, plain.object_pose)
    assert ordered.confidence == plain.confidence and len(ordered.info["reference_ranks"]) == 2
    assert sorted(ordered.info["reference_order"]) == [0, 1]


def test_a_set_of_one_view_and_its_copy_gives_its_object_pose_which_follows_the_common_frame():
    pairs = _real_pairs()
    pair = pairs[4]
    P = pair.T_ref_m2c
    single = regtool.register(pair.query, regtool.prepare_reference([pair.ref], poses=[P]), method="fpfh_ransac", seed=0)
    twice = regtool.register(pair.query, regtool.prepare_reference([pair.ref, pair.ref], poses=[P, P]),
                             method="fpfh_ransac", seed=0)
    np.testing.assert_allclose(twice.object_pose, single.object_pose, atol=1e-9)
    np.testing.assert_allclose(twice.info["reference_probabilities"], [single.confidence] * 2, atol=1e-9)
    # the common object frame moved by M (x' = M x): every pose becomes P inv(M), the answer T inv(M)
    M = _pose(73, (1, 2, 3), t=(0.02, -0.05, 0.1))
    moved = regtool.register(pair.query, regtool.prepare_reference([pair.ref, pair.ref], poses=[P @ invert_transform(M)] * 2),
                             method="fpfh_ransac", seed=0)
    np.testing.assert_allclose(moved.object_pose, single.object_pose @ invert_transform(M), atol=1e-9)
    np.testing.assert_allclose(moved.transformation, single.transformation, atol=1e-9)


def test_a_bad_reference_in_a_set_is_named():
    pairs = _real_pairs()
    r, P = pairs[4].ref, pairs[4].T_ref_m2c
    from regtool._o3d import o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).normal(size=(100, 3))))
    sheared = P.copy()
    sheared[:3, :3] = sheared[:3, :3] @ np.diag([1.0, 1.2, 1.0])
    for refs, poses, match in (([r, np.zeros((4, 4))], [P, P], r"ref\[1\]: expected a regtool.Observation"),
                               ([r, cloud], [P, P], r"ref\[1\]: a reference set takes RGB-D"),
                               ([r, r], [P, sheared], r"poses\[1\]")):
        with pytest.raises(InputError, match=match):
            regtool.prepare_reference(refs, poses=poses)

    def stage_for(k):
        if k == 1:
            raise InputError("ref: only 3 points left after preprocessing (need 30)")
        return None, 0.0

    with pytest.raises(InputError, match=r"ref\[1\] of the reference set: ref: only 3 points"):
        register_with_set(_set([P, P]), stage_for, lambda stage, t: None)


def test_viewing_gap_is_the_angle_between_the_cameras_round_the_object_centre():
    from regtool.data.reference_sets import rotation_looking_from
    from regtool.pipeline.reference_set import viewing_gap_deg

    centre = np.array([0.01, -0.02, 0.03])

    def camera(direction, distance, roll):      # object-to-camera pose of a camera on that ray
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        T = np.eye(4)
        T[:3, :3] = rotation_looking_from(d, roll)
        T[:3, 3] = -T[:3, :3] @ (centre + distance * d)
        return T

    a = camera((1, 0, 0), 0.5, 0.3)
    assert viewing_gap_deg(a, camera((0, 1, 0), 0.9, 2.0), centre) == pytest.approx(90.0, abs=1e-9)
    assert viewing_gap_deg(a, camera((-1, 0, 0), 0.4, 1.0), centre) == pytest.approx(180.0, abs=1e-6)
    assert viewing_gap_deg(a, camera((1, 1, 0), 0.7, 0.0), centre) == pytest.approx(45.0, abs=1e-9)
    assert viewing_gap_deg(a, a @ _pose(30, (0, 0, 1), t=(0, 0, 0)), centre) > 0      # a turn of the object moves it


def test_with_skip_far_a_reference_the_confident_candidate_puts_on_the_far_side_does_not_run(no_fit):


    T_obj_q = _pose(0, t=(0, 0, 0.6))                     # the query camera on the object's -z side ...
    poses = [_pose(20, (0, 1, 0), t=(0, 0, 0.6)), _pose(180, (0, 1, 0), t=(0, 0, 0.6))]   # ... ref 1 on +z
    true_rel = [P @ invert_transform(T_obj_q) for P in poses]
    for p_first, expect_run in ((0.7, [0]), (0.3, [0, 1])):      # skipped only behind a trusted candidate
        stages = [_Stage(true_rel[0], p_first), _Stage(true_rel[1], 0.05)]
        stages[0].ref_view = SimpleNamespace(centre=np.array([0.0, 0.0, 0.6]))
        stage_for, run_on = _fake_runs([_result(true_rel[0]), _result(true_rel[1])], stages)
        ref_set = _set(poses)
        ref_set.skip_far_deg = 120.0
        res = register_with_set(ref_set, stage_for, run_on)
        assert run_on.ran == expect_run
        np.testing.assert_allclose(res.object_pose, T_obj_q, atol=1e-9)
        if expect_run == [0]:
            assert res.info["per_reference"][1] == {"skipped": True, "far": True}
    with pytest.raises(InputError, match="skip_far_deg"):
        regtool.prepare_reference([_real_pairs()[4].ref] * 2, poses=[poses[0]] * 2, skip_far_deg=0)
    with pytest.raises(InputError, match="skip_far_deg"):
        regtool.prepare_reference(_real_pairs()[4].ref, skip_far_deg=120)


def test_with_pool_references_the_pool_runs_only_when_unsure_and_on_the_references_that_believe_the_best(no_fit):
    T_obj_q = _pose(30)
    poses = [_pose(0), _pose(150, (0, 1, 0))]
    true_rel = [P @ invert_transform(T_obj_q) for P in poses]
    wrong = [_pose(90) @ true_rel[0], _pose(60) @ true_rel[1]]
    # learned alone: ref 0's pick wrong, its second candidate right (p 0.4); ref 1 wrong (ref 1 gives the
    # right pose 0.1) -> best set score 1 - 0.6 * 0.9 = 0.46 < 0.75: the pool runs on ref 0 (0.4 > 0.1)
    stages = [_Stage(true_rel[0], 0.4), _Stage(true_rel[1], 0.1)]
    learned = [_result(wrong[0], [true_rel[0]]), _result(wrong[1])]
    pooled = [_result(true_rel[0]), _result(true_rel[1])]
    stage_for, run_on = _fake_runs(learned, stages, pooled)
    res = register_with_set(_set(poses, pool_references=1), stage_for, run_on)
    assert run_on.calls == [(0, False), (1, False), (0, True)] and res.info["pool_run_on"] == [0]
    np.testing.assert_allclose(res.object_pose, T_obj_q, atol=1e-9)
    assert res.info["set_candidates"] == 2                  # ref 0's pooled candidates replace its learned ones
    stage_for, run_on = _fake_runs(learned, stages, pooled)
    res = register_with_set(_set(poses, pool_references=2), stage_for, run_on)
    assert run_on.calls == [(0, False), (1, False), (0, True), (1, True)] and res.info["pool_run_on"] == [0, 1]
    # sure enough without the pool (1 - 0.2 * 0.9 = 0.82): no pool run
    stages = [_Stage(true_rel[0], 0.8), _Stage(true_rel[1], 0.1)]
    stage_for, run_on = _fake_runs([_result(true_rel[0]), _result(wrong[1])], stages, pooled)
    res = register_with_set(_set(poses, pool_references=2), stage_for, run_on)
    assert run_on.calls == [(0, False), (1, False)] and res.info["pool_run_on"] == []
    np.testing.assert_allclose(res.object_pose, T_obj_q, atol=1e-9)
    with pytest.raises(InputError, match="pool_references"):
        regtool.prepare_reference(_real_pairs()[4].ref, pool_references=1)
    with pytest.raises(InputError, match="pool_references"):
        regtool.prepare_reference([_real_pairs()[4].ref] * 2, poses=poses, pool_references=0)


def test_with_skip_pools_above_the_references_after_one_sure_of_its_learned_pick_run_without_their_pool(no_fit):
    T_obj_q, poses, stages, results = _agreeing_scene([0.3, 0.3, 0.3])
    for result, p_learned in zip(results, (0.4, 0.8, 0.9)):
        result.info["p_learned"] = p_learned       # what each reference's own early stop read
    for skip_pools_above, expected in ((None, [(0, True), (1, True), (2, True)]),
                                       (0.75, [(0, True), (1, True), (2, False)]),
                                       (0.3, [(0, True), (1, False), (2, False)]),
                                       (0.95, [(0, True), (1, True), (2, True)])):
        stage_for, run_on = _fake_runs(results, stages)
        res = register_with_set(_set(poses, skip_pools_above=skip_pools_above), stage_for, run_on)
        assert run_on.calls == expected
        assert [bool(r.get("pool_skipped")) for r in res.info["per_reference"]] == [not w for _, w in expected]
        np.testing.assert_allclose(res.object_pose, T_obj_q, atol=1e-9)
    for bad in (True, 1.5, "0.5"):
        with pytest.raises(InputError, match="skip_pools_above: expected None or a probability"):
            regtool.prepare_reference([_real_pairs()[4].ref] * 2, poses=poses[:2], skip_pools_above=bad)
    with pytest.raises(InputError, match="skip_pools_above: an option of a reference set"):
        regtool.prepare_reference(_real_pairs()[4].ref, skip_pools_above=0.5)
