"""Recalls and average recalls over many pose estimates (BOP'19 and PoseCNN conventions).

Inputs are per-estimate errors from ``regtool.eval.metrics`` (metres, pixels, VSD fractions). A
missing estimate (the method raised or returned nothing) is an error of ``inf`` (or NaN): it counts
as incorrect at every threshold. An estimate is correct when its error is strictly below the
threshold (bop_toolkit).
"""
from __future__ import annotations

import numpy as np

from regtool.errors import InputError

BOP_CORRECT_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # VSD error and MSSD / diameter
MSPD_THRESHOLDS_PX = np.arange(5, 51, 5)              # at a 640-pixel-wide image
MSPD_REFERENCE_WIDTH_PX = 640.0
ADD_THRESHOLD_FRACTION = 0.1                          # ADD(-S) correct below 0.1 x diameter
AUC_MAX_THRESHOLD_M = 0.10                            # PoseCNN: AUC up to 10 cm


def _errors(values) -> np.ndarray:
    """(N,) or (N, T) float errors with NaN replaced by inf (a missing estimate is wrong)."""
    values = np.asarray(values, dtype=np.float64)
    return np.where(np.isnan(values), np.inf, values)


def _per_item(values, n: int, name: str) -> np.ndarray:
    values = np.broadcast_to(np.asarray(values, dtype=np.float64), (n,))
    if np.any(~np.isfinite(values)) or np.any(values <= 0):
        raise InputError(f"{name}: expected positive finite values, one per estimate")
    return values


def recall(errors, thresholds) -> np.ndarray:
    """(T,) fraction of (N,) errors strictly below each of the (T,) thresholds (NaN/inf = wrong)."""
    errors = _errors(errors)
    thresholds = np.atleast_1d(np.asarray(thresholds, dtype=np.float64))
    if errors.size == 0:
        return np.full(len(thresholds), np.nan)
    return (errors[:, None] < thresholds[None, :]).mean(axis=0)


def ar_mssd(mssd_errors_m, diameters_m, thresholds=BOP_CORRECT_THRESHOLDS) -> float:
    """AR_MSSD: mean recall of MSSD (metres, (N,)) below 0.05..0.5 x each object's diameter."""
    errors = _errors(mssd_errors_m)
    if errors.size == 0:
        return float("nan")
    return float(recall(errors / _per_item(diameters_m, errors.size, "diameters_m"), thresholds).mean())


def ar_mspd(mspd_errors_px, image_widths_px, thresholds=MSPD_THRESHOLDS_PX) -> float:
    """AR_MSPD: mean recall of MSPD x 640 / image width below 5..50 px ((N,) errors and widths)."""
    errors = _errors(mspd_errors_px)
    if errors.size == 0:
        return float("nan")
    widths = _per_item(image_widths_px, errors.size, "image_widths_px")
    return float(recall(errors * MSPD_REFERENCE_WIDTH_PX / widths, thresholds).mean())


def ar_mssd_mspd(mssd_errors_m, mspd_errors_px, diameters_m, image_widths_px) -> float:
    """(AR_MSSD + AR_MSPD) / 2 of N poses ((N,) errors, diameters and image widths): the AR of
    pairs without a mesh to render for VSD, as the benchmarks' paired comparisons score it."""
    return 0.5 * (ar_mssd(mssd_errors_m, diameters_m) + ar_mspd(mspd_errors_px, image_widths_px))


def ar_vsd(vsd_errors, thresholds=BOP_CORRECT_THRESHOLDS) -> float:
    """AR_VSD: mean recall over every (tau, threshold) of (N, n_tau) VSD errors below 0.05..0.5."""
    errors = _errors(vsd_errors)
    if errors.size == 0:
        return float("nan")
    if errors.ndim != 2:
        raise InputError(f"vsd_errors: expected (N, n_tau), got shape {errors.shape}")
    return float(np.mean([recall(errors[:, j], thresholds) for j in range(errors.shape[1])]))


def ar_bop(ar_vsd_value: float, ar_mssd_value: float, ar_mspd_value: float) -> float:
    """AR_BOP = (AR_VSD + AR_MSSD + AR_MSPD) / 3."""
    return float(np.mean([ar_vsd_value, ar_mssd_value, ar_mspd_value]))


def add_recall(add_errors_m, diameters_m, fraction: float = ADD_THRESHOLD_FRACTION) -> float:
    """ADD(-S) recall: fraction of (N,) ADD or ADD-S errors (metres) below 0.1 x diameter."""
    errors = _errors(add_errors_m)
    if errors.size == 0:
        return float("nan")
    return float(np.mean(errors < fraction * _per_item(diameters_m, errors.size, "diameters_m")))


def auc(errors_m, max_threshold: float = AUC_MAX_THRESHOLD_M, rule: str = "posecnn") -> float:
    """Area under the accuracy-vs-threshold curve of (N,) errors (metres), thresholds 0..10 cm,
    normalised to [0, 1].

    rule="exact": the exact area, equal to ``mean(max(0, 1 - e / max_threshold))``.
    rule="posecnn": the YCB-Video toolbox's VOCap (PoseCNN, DenseFusion, FoundationPose tables):
    the accuracy curve is integrated with right end-points, which adds ``e_max / (N x 0.1 m)``
    (e_max = the largest error below 10 cm); the difference vanishes as N grows.
    """
    errors = np.sort(_errors(errors_m))
    n = errors.size
    if n == 0:
        return float("nan")
    if rule == "exact":
        return float(np.clip(1.0 - errors / max_threshold, 0.0, 1.0).mean())
    if rule != "posecnn":
        raise InputError(f"rule: expected 'posecnn' or 'exact', got {rule!r}")
    below = errors[errors <= max_threshold]
    if below.size == 0:
        return 0.0
    accuracy = np.arange(1, below.size + 1) / n
    thresholds = np.concatenate([[0.0], below, [max_threshold]])
    accuracy = np.concatenate([[0.0], accuracy, [accuracy[-1]]])
    steps = np.nonzero(thresholds[1:] != thresholds[:-1])[0] + 1
    return float(np.sum((thresholds[steps] - thresholds[steps - 1]) * accuracy[steps]) / max_threshold)


def auroc(scores, labels) -> float:
    """Area under the ROC curve of (N,) scores for (N,) boolean labels (True = positive).

    The probability that a random positive scores above a random negative (ties count one half);
    NaN when one of the classes is empty.
    """
    scores = np.asarray(scores, dtype=np.float64)
    labels = np.asarray(labels, dtype=bool)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    scores = np.nan_to_num(scores, nan=0.0)
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(len(scores))
    sorted_scores = scores[order]
    i = 0
    while i < len(scores):
        j = i
        while j + 1 < len(scores) and sorted_scores[j + 1] == sorted_scores[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    u = ranks[labels].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def calibrated_ece(confidences, n_bins: int = 10, draws: int = 2000, seed: int = 0) -> dict:
    """The ECE that PERFECTLY calibrated confidences (N,) in [0, 1] would show on N pairs: each
    draw labels every pose right with its own probability (Bernoulli(confidence)) and measures the
    ECE of ``reliability``; over ``draws`` draws -> {"mean", "p95"}. An observed ECE near this is
    what N pairs can resolve, not a calibration error."""
    conf = np.clip(np.nan_to_num(np.asarray(confidences, dtype=np.float64), nan=0.0), 0.0, 1.0)
    rng = np.random.default_rng(seed)
    eces = np.array([reliability(conf, rng.random(conf.shape) < conf, n_bins)["ece"] for _ in range(draws)])
    return {"mean": float(eces.mean()), "p95": float(np.percentile(eces, 95))}


def reliability(confidences, successes, n_bins: int = 10) -> dict:
    """Reliability diagram data for (N,) confidences in [0, 1] vs (N,) boolean successes.

    Returns dict(edges (n_bins+1,), mean_confidence (n_bins,), success_rate (n_bins,),
    count (n_bins,), ece): empty bins hold NaN; ece = the count-weighted mean |rate - confidence|.
    """
    conf = np.clip(np.nan_to_num(np.asarray(confidences, dtype=np.float64), nan=0.0), 0.0, 1.0)
    ok = np.asarray(successes, dtype=bool)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    bin_id = np.clip(np.digitize(conf, edges[1:-1], right=False), 0, n_bins - 1)
    count = np.bincount(bin_id, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_conf = np.bincount(bin_id, weights=conf, minlength=n_bins) / count
        rate = np.bincount(bin_id, weights=ok.astype(float), minlength=n_bins) / count
    filled = count > 0
    ece = float(np.sum(count[filled] * np.abs(rate[filled] - mean_conf[filled])) / max(count.sum(), 1))
    return {"edges": edges, "mean_confidence": mean_conf, "success_rate": rate, "count": count,
            "ece": ece if count.sum() else float("nan")}
