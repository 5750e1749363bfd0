"""Consensus terms of a pick among candidates (regtool.verify.consensus), on hand-built sets."""
import numpy as np
import pytest

from regtool.geometry.se3 import make_transform
from regtool.verify.consensus import MARGIN_CAP, consensus_terms, pose_displacement, source_of
from tests._classical_shapes import rotation_about

POINTS = np.array([[0.05, 0, 0.5], [-0.05, 0, 0.5], [0, 0.05, 0.52], [0, -0.05, 0.48]])


def _flip():
    """180 deg about the camera's viewing axis through the points' centre (moves them ~0.05 m)."""
    return rotation_about(POINTS.mean(axis=0), np.diag([-1.0, -1.0, 1.0]))


def test_displacement_of_a_translation_is_its_length_and_zero_for_the_same_pose():
    T = make_transform(np.eye(3), [0.03, 0.04, 0])
    d = pose_displacement(np.stack([np.eye(4), T]), np.eye(4), POINTS)
    assert d == pytest.approx([0.0, 0.05])


def test_mode_mass_and_margin_of_a_pick_with_one_rival_are_hand_computed():
    poses = np.stack([np.eye(4), make_transform(np.eye(3), [0.001, 0, 0]), _flip()])
    scores = np.array([1.0, 0.0, 0.5])
    c = consensus_terms(poses, scores, 0, POINTS, extent=0.1)          # near = 0.01 m
    e = np.exp(scores - 1.0)
    assert c["mode_mass"] == pytest.approx((e[0] + e[1]) / e.sum())
    assert c["margin"] == pytest.approx(0.5)
    assert c["sources"] == pytest.approx(2 / 3)                        # each candidate its own source


def test_an_unrivalled_pick_has_all_the_mass_and_the_capped_margin():
    poses = np.stack([np.eye(4), make_transform(np.eye(3), [0.002, 0, 0])])
    c = consensus_terms(poses, np.array([0.0, 3.0]), 1, POINTS, extent=0.1)
    assert c == pytest.approx({"mode_mass": 1.0, "margin": MARGIN_CAP, "sources": 1.0})


def test_terms_do_not_change_when_every_score_moves_by_a_constant():
    poses = np.stack([np.eye(4), _flip(), make_transform(np.eye(3), [0.0, 0.0, 0.004])])
    scores = np.array([2.0, 1.0, 1.5])
    a = consensus_terms(poses, scores, 0, POINTS, 0.1)
    b = consensus_terms(poses, scores + 7.0, 0, POINTS, 0.1)
    assert a == pytest.approx(b)


def test_sources_count_the_best_candidate_of_each_source():
    # learned_0 (pick) and learned_1 agree; ppf agrees; vfm_fpfh is the flipped pose
    poses = np.stack([np.eye(4), np.eye(4), _flip(), np.eye(4)])
    names = ["learned_0", "learned_1", "vfm_fpfh", "ppf"]
    c = consensus_terms(poses, np.array([2.0, 1.0, 1.5, 0.0]), 0, POINTS, 0.1, names)
    assert c["sources"] == pytest.approx(2 / 3)
    assert source_of("learned_12") == "learned" and source_of("ppf") == "ppf"
    assert source_of("support_turns_2") == "support_turns" and source_of("vfm_fpfh") == "vfm_fpfh"


ZERO_TERMS = {"fitness": 0.0, "coverage": 0.0}     # a pick's terms: hand confidence score 0


def _consensus_verifier():
    from regtool.verify import IsotonicCalibration, Verifier
    from regtool.verify.scoring import CONSENSUS_FEATURES, HandScorer, LinearScorer

    # score = 2 * mode_mass + margin / 10 - 1.2: the pose's own confidence score does not count
    scorer = LinearScorer(CONSENSUS_FEATURES, [0, 0, 0, 0], [1, 1, 1, 1], [0.0, 2.0, 0.1, 0.0], -1.2)
    calibration = IsotonicCalibration(np.array([-1.0, 1.0]), np.array([0.1, 0.9]))
    own = IsotonicCalibration(np.array([-5.0, 5.0]), np.array([0.0, 1.0]))
    return Verifier(HandScorer(), own, None, scorer, calibration)


def test_a_pick_s_probability_comes_from_its_consensus_when_the_verifier_has_a_consensus_scorer(tmp_path):
    import json

    from regtool.verify import Verifier

    verifier = _consensus_verifier()
    alone = {"mode_mass": 0.2, "margin": 0.0, "sources": 1 / 3}
    agreed = {"mode_mass": 1.0, "margin": MARGIN_CAP, "sources": 1.0}
    # score -0.8 -> 0.1 + 0.4 x 0.2 on the calibration's line; score 1.8 -> clipped at 0.9
    assert verifier.probability_in_set(ZERO_TERMS, alone) == pytest.approx(0.1 + 0.8 * (0.2 / 2))
    assert verifier.probability_in_set(ZERO_TERMS, agreed) == pytest.approx(0.9)
    assert Verifier(verifier.scorer, verifier.calibration).probability_in_set(ZERO_TERMS, agreed) == pytest.approx(0.5)
    path = tmp_path / "verifier.json"
    path.write_text(json.dumps(verifier.to_dict()))
    back = Verifier.load(path)
    assert back.probability_in_set(ZERO_TERMS, alone) == pytest.approx(verifier.probability_in_set(ZERO_TERMS, alone))


def test_a_consensus_scorer_without_its_calibration_or_over_other_features_is_an_input_error(tmp_path):
    import json

    import regtool
    from regtool.verify import Verifier

    verifier = _consensus_verifier()
    with pytest.raises(regtool.InputError, match="calibration"):
        Verifier(verifier.scorer, verifier.calibration, None, verifier.consensus_scorer, None)
    d = verifier.to_dict()
    d["consensus"]["scorer"]["features"] = ["mode_mass", "confidence_score", "margin", "magic"]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(regtool.InputError, match="features"):
        Verifier.load(path)
    d["consensus"]["scorer"] = {"kind": "hand"}
    path.write_text(json.dumps(d))
    with pytest.raises(regtool.InputError, match="consensus scorer"):
        Verifier.load(path)


def test_a_consensus_scorer_reads_the_pick_s_own_terms_beside_its_rivals():
    """score = 4 q2r_normal + mode_mass - 3: a pick whose normals agree is surer, rivals equal."""
    from regtool.verify import IsotonicCalibration, Verifier
    from regtool.verify.scoring import HandScorer, LinearScorer

    scorer = LinearScorer(["q2r_normal", "mode_mass"], [0, 0], [1, 1], [4.0, 1.0], -3.0)
    calibration = IsotonicCalibration(np.array([-3.0, 2.0]), np.array([0.0, 1.0]))
    verifier = Verifier(HandScorer(), calibration, None, scorer, calibration)
    consensus = {"mode_mass": 1.0, "margin": 0.0, "sources": 1.0}
    tilted, aligned = {**ZERO_TERMS, "q2r_normal": 0.5}, {**ZERO_TERMS, "q2r_normal": 1.0}
    assert verifier.consensus_score(tilted, consensus) == pytest.approx(0.0)
    assert verifier.probability_in_set(tilted, consensus) == pytest.approx(0.6)
    assert verifier.probability_in_set(aligned, consensus) == pytest.approx(1.0)
