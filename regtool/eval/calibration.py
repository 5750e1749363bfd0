"""Fitting confidence calibrations from bench records.

The calibration that inference applies (``IsotonicCalibration``, ``fit_isotonic``, the feature
list) lives beside the verifier in ``regtool.verify.calibration`` (inference never imports
``regtool.eval``); it is re-exported here for the evaluation code.
"""
from __future__ import annotations

import numpy as np

from regtool.verify.calibration import (  # noqa: F401  (re-exports)
    CALIBRATION_FEATURES,
    IsotonicCalibration,
    fit_isotonic,
    pool_adjacent_violators,
)

RECORD_FEATURES = ("confidence", "fitness")   # the raw scores a bench record holds


def fit_feature_calibration(scores: list[dict], successes) -> dict:
    """Calibration of the better-ranking raw score.

    scores: per pair a dict (e.g. a bench record) with "confidence" and "fitness" (missing or None
    counts as 0), successes (N,) bool ->
    JSON-ready {"feature": the score of higher AUROC (confidence on ties), x, y, n_pairs, "auroc",
    "auroc_by_feature", "success_rate"} (the isotonic map of that score to the success rate)."""
    from regtool.eval.recalls import auroc

    ok = np.asarray(successes, dtype=bool)
    raw = {f: [float(s.get(f) or 0.0) for s in scores] for f in RECORD_FEATURES}
    aurocs = {f: auroc(v, ok) for f, v in raw.items()}
    feature = max(aurocs, key=lambda f: -1.0 if np.isnan(aurocs[f]) else aurocs[f])
    cal = fit_isotonic(raw[feature], ok)
    return {"feature": feature, **cal.to_dict(), "auroc": aurocs[feature], "auroc_by_feature": aurocs,
            "success_rate": float(ok.mean()) if len(ok) else float("nan")}
