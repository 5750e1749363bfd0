"""Confidence calibration that inference uses: isotonic regression (pool-adjacent-violators) of
success on a raw score. (Fitting from bench records lives in ``regtool.eval.calibration``.)

``fit_isotonic(confidences, successes)`` returns an ``IsotonicCalibration`` mapping a backend's raw
confidence in [0, 1] to the probability that the pose is right (MSSD < 0.1 d on the pairs it was
fitted on), as a non-decreasing piecewise-linear function saved to / loaded from JSON.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from regtool.errors import InputError


@dataclass
class IsotonicCalibration:
    """Non-decreasing map: x (K,) raw confidences (sorted) -> y (K,) probabilities in [0, 1]."""

    x: np.ndarray
    y: np.ndarray
    n_pairs: int = 0

    def __call__(self, confidence) -> np.ndarray | float:
        out = np.interp(np.asarray(confidence, dtype=np.float64), self.x, self.y)
        return float(out) if np.ndim(out) == 0 else out

    def compact(self) -> "IsotonicCalibration":
        """The same function with only the first and last x of each run of equal y (the map is
        linear between consecutive points, so the interior points of a constant run are redundant)."""
        y = self.y
        same_prev = np.r_[False, y[1:] == y[:-1]]
        same_next = np.r_[y[:-1] == y[1:], False]
        keep = ~(same_prev & same_next)
        return IsotonicCalibration(self.x[keep], self.y[keep], self.n_pairs)

    def to_dict(self) -> dict:
        return {"x": self.x.tolist(), "y": self.y.tolist(), "n_pairs": int(self.n_pairs)}

    @classmethod
    def from_dict(cls, d: dict) -> "IsotonicCalibration":
        try:
            x, y = np.asarray(d["x"], float), np.asarray(d["y"], float)
        except KeyError as exc:
            raise InputError(f"calibration: missing key {exc}") from exc
        if x.shape != y.shape or x.ndim != 1 or len(x) == 0 or np.any(np.diff(x) < 0) or np.any(np.diff(y) < -1e-12):
            raise InputError("calibration: expected sorted x and non-decreasing y of equal length")
        return cls(x, y, int(d.get("n_pairs", 0)))

    def save(self, path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path

    @classmethod
    def load(cls, path) -> "IsotonicCalibration":
        return cls.from_dict(json.loads(Path(path).read_text()))


def pool_adjacent_violators(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(N,) values in the order of increasing x, (N,) positive weights -> (N,) the non-decreasing
    sequence closest to values in weighted least squares."""
    blocks: list[list[float]] = []      # [mean, weight, count]
    for v, w in zip(values, weights):
        blocks.append([float(v), float(w), 1])
        while len(blocks) > 1 and blocks[-2][0] > blocks[-1][0]:
            m2, w2, c2 = blocks.pop()
            m1, w1, c1 = blocks.pop()
            blocks.append([(m1 * w1 + m2 * w2) / (w1 + w2), w1 + w2, c1 + c2])
    return np.concatenate([np.full(c, m) for m, _, c in blocks])


def fit_isotonic(confidences, successes, centred: bool = False, weights=None) -> IsotonicCalibration:
    """confidences (N,) raw scores, successes (N,) bool -> IsotonicCalibration (needs N >= 2);
    weights (N,) positive, None: all 1 (a weight k counts as k copies of its example).

    The plain fit is constant over each block of pooled scores, so every pose in a block gets
    the same probability and their ranking is lost. ``centred`` (centred isotonic regression)
    instead puts one point at each block's mean score with the block's success rate: the map is
    then strictly increasing from the lowest block's centre to the highest's, constant only
    beyond them."""
    c = np.asarray(confidences, dtype=np.float64).reshape(-1)
    s = np.asarray(successes, dtype=np.float64).reshape(-1)
    if len(c) != len(s) or len(c) < 2:
        raise InputError(f"calibration: need >= 2 (confidence, success) pairs of equal length, got {len(c)}, {len(s)}")
    if not np.all(np.isfinite(c)):
        raise InputError("calibration: confidences contain NaN or inf")
    w = np.ones(len(c)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if len(w) != len(c) or not np.all(w > 0):
        raise InputError(f"calibration: need {len(c)} positive weights, got {len(w)}")
    order = np.argsort(c, kind="stable")
    c, s, w = c[order], s[order], w[order]
    # ties share one x: average them first so the fitted map is a function
    xs, inverse = np.unique(c, return_inverse=True)
    counts = np.bincount(inverse, weights=w)
    means = np.bincount(inverse, weights=s * w) / counts
    fitted = pool_adjacent_violators(means, counts)
    if centred:
        starts = np.r_[0, np.flatnonzero(np.diff(fitted) != 0) + 1]
        centres = np.add.reduceat(xs * counts, starts) / np.add.reduceat(counts, starts)
        return IsotonicCalibration(centres, np.clip(fitted[starts], 0.0, 1.0), n_pairs=len(c))
    return IsotonicCalibration(xs, np.clip(fitted, 0.0, 1.0), n_pairs=len(c))


CALIBRATION_FEATURES = ("confidence", "fitness", "verification")   # raw scores a calibration may map
