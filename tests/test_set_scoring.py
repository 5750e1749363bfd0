"""The reference-set verifier's features (by hand), its score and calibration, and its file."""
import json

import numpy as np
import pytest

from regtool.errors import InputError
from regtool.verify.calibration import IsotonicCalibration
from regtool.verify.set_scoring import (
    SET_FEATURES,
    SetVerifier,
    load_set_verifier,
    set_features,
)


def logit(p):
    return np.log(p / (1 - p))


def test_set_features_by_hand():
    P = np.array([[0.9, 0.2], [0.5, 0.5]])
    gaps = np.array([[30.0, 150.0], [100.0, 95.0]])
    X = dict(zip(SET_FEATURES, set_features(P, gaps, np.array([1, 0])).T))
    # candidate 0: reference 0 sees it (30 deg) and believes it, reference 1 (150 deg) proposed it
    np.testing.assert_allclose([X[f][0] for f in SET_FEATURES],
                               [logit(0.9), logit(0.2), logit(1 - 0.1 * 0.8), logit(0.9), 30 / 180,
                                logit(0.2), 150 / 180, logit(0.9)])
    # candidate 1: no reference within 90 deg: visible_mean falls back to the nearest (95 deg)
    np.testing.assert_allclose([X[f][1] for f in SET_FEATURES],
                               [0.0, 0.0, logit(0.75), 0.0, 95 / 180, 0.0, 100 / 180, 0.0], atol=1e-12)


def test_set_features_clip_certain_probabilities_and_check_shapes():
    X = set_features(np.array([[1.0, 0.0]]), np.array([[10.0, 20.0]]), np.array([0]))
    assert np.all(np.isfinite(X)) and X[0, 0] == pytest.approx(logit(0.999))
    with pytest.raises(InputError, match="expected P and gaps"):
        set_features(np.ones((2, 2)), np.ones((2, 3)), np.zeros(2))


def _verifier(weights):
    F = len(SET_FEATURES)
    return SetVerifier(np.zeros(F), np.ones(F), weights, 0.5, IsotonicCalibration(np.array([-10.0, 10.0]), np.array([0.0, 1.0])))


def test_score_is_the_standardised_linear_function_and_probability_its_isotonic_map(tmp_path):
    w = np.arange(len(SET_FEATURES), dtype=float) / 10
    v = SetVerifier(np.full(len(SET_FEATURES), 1.0), np.full(len(SET_FEATURES), 2.0), w, 0.5,
                    IsotonicCalibration(np.array([-10.0, 10.0]), np.array([0.0, 1.0])))
    X = np.ones((1, len(SET_FEATURES))) * 3.0
    assert v.score(X)[0] == pytest.approx(0.5 + w.sum())              # (3 - 1) / 2 = 1 per feature
    assert v.probability(0.0) == pytest.approx(0.5)
    again = load_set_verifier(v.save(tmp_path / "set.json"))
    assert again.score(X)[0] == pytest.approx(v.score(X)[0]) and again.probability(2.0) == pytest.approx(0.6)


def test_bad_set_verifier_files_are_input_errors(tmp_path):
    good = _verifier(np.ones(len(SET_FEATURES))).to_dict()
    for change, match in (({"features": ["max"]}, "expected the features"), ({"std": [0.0] * len(SET_FEATURES)}, "std"),
                          ({"weights": [1.0]}, "one per feature"), ({"picks": "yes"}, "picks")):
        (tmp_path / "bad.json").write_text(json.dumps({**good, **change}))
        with pytest.raises(InputError, match=match):
            load_set_verifier(tmp_path / "bad.json")
    (tmp_path / "lacking.json").write_text(json.dumps({k: v for k, v in good.items() if k != "bias"}))
    with pytest.raises(InputError, match="missing key"):
        load_set_verifier(tmp_path / "lacking.json")
    with pytest.raises(InputError, match="does not exist"):
        load_set_verifier(tmp_path / "absent.json")
