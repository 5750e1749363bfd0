"""Recalls, AR, AUC, AUROC and reliability: hand-worked examples."""
import numpy as np
import pytest

from regtool.eval import recalls as R


def test_recall_is_strictly_below_threshold_and_inf_counts_as_wrong():
    assert np.allclose(R.recall([0.01, 0.03, 0.2, np.inf], [0.02, 0.05]), [0.25, 0.5])
    assert np.allclose(R.recall([0.02], [0.02]), [0.0])
    assert np.allclose(R.recall([np.nan], [1.0]), [0.0])


def test_ar_mssd_hand_worked():
    # MSSD / d = 0.04 (passes all 10 thresholds), 0.12 (passes 0.15..0.5: 8), 0.6 (0), inf (0).
    ar = R.ar_mssd([0.004, 0.012, 0.06, np.inf], diameters_m=0.1)
    assert ar == pytest.approx((10 + 8) / 40)


def test_ar_mspd_scales_errors_to_a_640_pixel_wide_image():
    # Scaled errors 3, 12, 15 px (the last from a 1280-wide image): passes 10, 8 and 7 thresholds.
    ar = R.ar_mspd([3.0, 12.0, 30.0], image_widths_px=[640, 640, 1280])
    assert ar == pytest.approx(25 / 30)


def test_ar_mssd_mspd_is_the_mean_of_the_two_recalls():
    # MSSD / d 0.04 and 0.12: 10 + 8 of 20 thresholds; MSPD 3 and 30 px at 640: 10 + 4 of 20.
    ar = R.ar_mssd_mspd([0.004, 0.012], [3.0, 30.0], [0.1, 0.1], [640, 640])
    assert ar == pytest.approx(0.5 * (18 / 20 + 14 / 20))


def test_ar_vsd_averages_over_taus_and_thresholds():
    # Estimate 1: 0.12 -> 8, 0.32 -> 4 thresholds passed; estimate 2: 0.6 -> 0, 0.04 -> 10.
    ar = R.ar_vsd([[0.12, 0.32], [0.6, 0.04]])
    assert ar == pytest.approx(22 / 40)


def test_ar_bop_is_the_mean_of_the_three():
    assert R.ar_bop(0.3, 0.6, 0.9) == pytest.approx(0.6)


def test_add_recall_at_a_tenth_of_the_diameter():
    assert R.add_recall([0.005, 0.02, np.inf], diameters_m=[0.1, 0.3, 0.1]) == pytest.approx(2 / 3)


def test_auc_exact_rule_is_the_mean_clipped_linear_score():
    # Errors 2 cm, 5 cm, 20 cm: (1 - 0.2) + (1 - 0.5) + 0 over three.
    assert R.auc([0.02, 0.05, 0.2], rule="exact") == pytest.approx(1.3 / 3)


def test_auc_posecnn_rule_integrates_with_right_end_points():
    # Accuracy 1/3 on [0, 2 cm], 2/3 on [2, 5] and [5, 10] cm (VOCap), divided by 10 cm:
    # (0.02 / 3 + 0.03 * 2 / 3 + 0.05 * 2 / 3) / 0.1 = 0.6.
    assert R.auc([0.2, 0.05, 0.02]) == pytest.approx(0.6)
    assert R.auc([0.0, 0.0]) == pytest.approx(1.0)
    assert R.auc([0.5, np.inf]) == 0.0


def test_auc_rules_agree_for_many_estimates():
    errors = np.random.default_rng(0).uniform(0, 0.15, 20000)
    assert R.auc(errors) == pytest.approx(R.auc(errors, rule="exact"), abs=1e-3)


def test_auroc_counts_correctly_ordered_pairs_and_ties_as_half():
    assert R.auroc([0.9, 0.8, 0.3, 0.1], [True, False, True, False]) == pytest.approx(0.75)
    assert R.auroc([0.5, 0.5], [True, False]) == pytest.approx(0.5)
    assert R.auroc([0.1, 0.9], [False, True]) == pytest.approx(1.0)
    assert np.isnan(R.auroc([0.1, 0.9], [True, True]))


def test_reliability_bins_and_expected_calibration_error():
    rel = R.reliability([0.05, 0.15, 0.95, 0.95], [False, False, True, False])
    assert rel["count"].tolist() == [1, 1, 0, 0, 0, 0, 0, 0, 0, 2]
    assert rel["success_rate"][9] == pytest.approx(0.5)
    assert np.isnan(rel["success_rate"][5])
    assert rel["ece"] == pytest.approx((0.05 + 0.15 + 2 * 0.45) / 4)
    assert R.reliability([1.0], [True])["count"][9] == 1


def test_the_ece_of_calibrated_confidences_is_zero_when_certain_and_the_binomial_spread_at_one_half():
    from regtool.eval.recalls import calibrated_ece

    certain = calibrated_ece(np.r_[np.zeros(50), np.ones(50)], draws=50)
    assert certain["mean"] == 0.0 and certain["p95"] == 0.0
    # all at 0.5, one bin: ECE = |k / N - 0.5|, k ~ Binomial(N, 0.5); E = sqrt(2 / pi) x 0.5 / sqrt(N)
    half = calibrated_ece(np.full(100, 0.5), draws=4000, seed=1)
    assert half["mean"] == pytest.approx(np.sqrt(2 / np.pi) * 0.5 / np.sqrt(100), rel=0.05)
    assert half["p95"] > half["mean"]
