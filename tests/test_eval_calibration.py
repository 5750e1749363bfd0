import numpy as np
import pytest

from regtool.eval.calibration import (
    IsotonicCalibration,
    fit_feature_calibration,
    fit_isotonic,
    pool_adjacent_violators,
)


def test_pava_pools_a_hand_worked_violation():
    # 1, 3, 2 -> the violating pair (3, 2) pools to 2.5
    assert np.allclose(pool_adjacent_violators(np.array([1.0, 3, 2]), np.ones(3)), [1, 2.5, 2.5])


def test_isotonic_fit_is_monotone_and_matches_empirical_rates():
    rng = np.random.default_rng(0)
    conf = rng.uniform(size=2000)
    success = rng.uniform(size=2000) < conf          # true probability = confidence
    cal = fit_isotonic(conf, success)
    grid = np.linspace(0, 1, 50)
    assert np.all(np.diff(cal(grid)) >= -1e-12)
    assert abs(cal(0.25) - 0.25) < 0.1 and abs(cal(0.75) - 0.75) < 0.1


def test_centred_isotonic_passes_through_block_centres_and_keeps_the_ranking():
    """Scores 0, 1, 2, 3 with successes 0, 1, 0, 1: PAV pools (1, 0) into one block at 0.5, so the
    plain map gives scores 1 and 2 the same 0.5; the centred map goes through (0, 0), (1.5, 0.5)
    and (3, 1), hence 1/3 and 2/3 there, and it is constant beyond the outer centres."""
    plain = fit_isotonic([0, 1, 2, 3], [0, 1, 0, 1])
    assert plain(1.0) == plain(2.0) == 0.5
    centred = fit_isotonic([3, 2, 1, 0], [1, 0, 1, 0], centred=True)   # the input order does not matter
    np.testing.assert_allclose(centred.x, [0, 1.5, 3])
    np.testing.assert_allclose(centred.y, [0, 0.5, 1])
    np.testing.assert_allclose([centred(v) for v in (-1.0, 1.0, 2.0, 4.0)], [0, 1 / 3, 2 / 3, 1])
    rng = np.random.default_rng(1)
    conf = rng.uniform(size=500)
    success = rng.uniform(size=500) < conf
    grid = np.linspace(0.1, 0.9, 200)
    mapped = fit_isotonic(conf, success, centred=True)(grid)
    assert np.all(np.diff(mapped) >= -1e-12)
    assert len(np.unique(mapped)) > len(np.unique(fit_isotonic(conf, success)(grid)))


def test_a_weighted_example_counts_as_that_many_copies():
    """Scores 0, 1, 2 with successes 1, 0, 1 and weights 1, 3, 1 are the five examples 0 (right),
    1, 1, 1 (wrong), 2 (right): PAV pools the rates 1 (weight 1) and 0 (weight 3) into 0.25, in
    both fits; non-positive or missing weights are input errors."""
    from regtool.errors import InputError

    for centred in (False, True):
        weighted = fit_isotonic([0, 1, 2], [1, 0, 1], centred=centred, weights=[1, 3, 1])
        copies = fit_isotonic([0, 1, 1, 1, 2], [1, 0, 0, 0, 1], centred=centred)
        grid = np.linspace(-1, 3, 41)
        np.testing.assert_allclose(weighted(grid), copies(grid))
    assert fit_isotonic([0, 1, 2], [1, 0, 1], weights=[1, 3, 1])(0.0) == pytest.approx(0.25)
    with pytest.raises(InputError, match="weights"):
        fit_isotonic([0, 1, 2], [1, 0, 1], weights=[1, 0, 1])
    with pytest.raises(InputError, match="weights"):
        fit_isotonic([0, 1, 2], [1, 0, 1], weights=[1, 1])


def test_calibration_round_trips_through_json(tmp_path):
    cal = fit_isotonic([0.1, 0.2, 0.9, 0.95], [0, 1, 1, 1])
    path = cal.save(tmp_path / "cal.json")
    back = IsotonicCalibration.load(path)
    assert np.allclose(back(np.linspace(0, 1, 11)), cal(np.linspace(0, 1, 11)))


def test_calibration_rejects_bad_input():
    from regtool.errors import InputError

    with pytest.raises(InputError):
        fit_isotonic([0.5], [1])
    with pytest.raises(InputError):
        IsotonicCalibration.from_dict({"x": [0, 1], "y": [1, 0]})


def test_feature_calibration_takes_the_score_that_ranks_successes():
    """Fitness separates successes perfectly, confidence is anti-correlated: fitness is chosen,
    its AUROC is 1 and the isotonic map sends high fitness to 1 and low fitness to 0."""
    ok = [True, True, True, False, False, False]
    scores = [{"confidence": c, "fitness": f} for c, f in
              zip([0.1, 0.2, 0.3, 0.6, 0.7, 0.8], [0.9, 0.8, 0.7, 0.3, 0.2, None])]
    cal = fit_feature_calibration(scores, ok)
    assert cal["feature"] == "fitness" and cal["auroc"] == 1.0 and cal["auroc_by_feature"]["confidence"] == 0.0
    mapped = IsotonicCalibration.from_dict(cal)
    assert mapped(0.95) == 1.0 and mapped(0.0) == 0.0 and cal["success_rate"] == 0.5
