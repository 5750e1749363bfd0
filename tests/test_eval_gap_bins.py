"""The report's viewpoint-gap bins (regtool.eval.report.gap_bins), on hand-made records."""
import numpy as np
import pytest

from regtool.eval.report import gap_bins


def _record(rotation_deg, right, confidence, diameter=0.2):
    mssd = 0.005 if right else 0.2         # 0.025 d and 1 d: below and above every MSSD threshold
    return {"rotation_deg": rotation_deg, "confidence": confidence, "diameter": diameter, "image_width": 640,
            "status": "ok", "errors": {"mssd": mssd, "mspd": 2.0 if right else 200.0}}


def test_records_fall_into_their_bins_with_180_in_the_last_one_and_empty_bins_left_out():
    records = [_record(10, True, 0.9), _record(59.9, False, 0.2), _record(60, True, 0.05),
               _record(180.0, False, 0.5), _record(150, False, 0.1), _record(130, True, 0.8)]
    bins = gap_bins(records)
    assert [(b["lo_deg"], b["n"]) for b in bins] == [(0.0, 2), (60.0, 1), (120.0, 3)]
    first, second, last = bins
    assert first["success"] == 0.5 and first["auroc"] == 1.0 and first["wrong_below"] == 1.0
    assert second["n_right_below"] == 1 and np.isnan(second["auroc"]) and np.isnan(second["wrong_below"])
    assert last["mean_confidence"] == pytest.approx(1.4 / 3)
    assert last["wrong_below"] == 0.5 and last["auroc"] == 1.0 and last["n_wrong"] == 2
    assert first["AR"] == pytest.approx(0.5)   # one right at every threshold, one wrong at every one
