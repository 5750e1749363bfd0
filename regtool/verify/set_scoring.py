"""The reference-set verifier: one score per candidate pose from what every reference says of it.

A candidate's evidence in a ReferenceSet (``regtool.pipeline.reference_set``) is its calibrated
probability under each reference's own verifier, p (K,), and where each reference's camera is
relative to the query camera the candidate implies, the viewing gap (K,) in degrees
(``viewing_gap_deg``): a reference round the back of the object cannot confirm a pose, and a high
probability from it is weaker evidence than one from a reference that sees the query's side.
``set_features`` turns them into features that do not depend on K:

    max, second       logit of the highest and second-highest p
    noisy_or          logit of 1 - prod_j (1 - p_j)
    nearest           logit of p under the reference nearest the query camera; nearest_gap its gap / 180
    origin            logit of p under the reference that proposed the candidate; origin_gap its gap / 180
    visible_mean      logit of the mean p over references less than 90 deg away (the nearest's if none)

``SetVerifier`` is a logistic regression of success (MSSD < 0.1 d) on the standardised features,
fitted on candidates of tuning reference sets (``examples/fit_set_verifier.py``); an isotonic map
of its logit, fitted on the poses the set returns there, gives the set's confidence. ``picks``
says whether its logit also picks the set's pose (True) or the noisy-or does (False): the fit
keeps whichever pick scored higher on the tuning sets. ``regtool/weights/verifier_set.json`` is
the shipped one.
"""
from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from regtool.errors import InputError
from regtool.verify.calibration import IsotonicCalibration

DEFAULT_SET_VERIFIER = Path(__file__).resolve().parents[1] / "weights" / "verifier_set.json"
SET_FEATURES = ("max", "second", "noisy_or", "nearest", "nearest_gap", "origin", "origin_gap", "visible_mean")
VISIBLE_DEG = 90.0
_P_CLIP = 1e-3


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, dtype=np.float64), _P_CLIP, 1.0 - _P_CLIP)
    return np.log(p / (1.0 - p))


def set_features(P: np.ndarray, gaps_deg: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """P (C, K) per-reference probabilities, gaps_deg (C, K) viewing gaps (deg), origin (C,) the
    index of the reference each candidate came from -> (C, len(SET_FEATURES)) features."""
    P = np.clip(np.asarray(P, dtype=np.float64), 0.0, 1.0)
    gaps = np.asarray(gaps_deg, dtype=np.float64)
    origin = np.asarray(origin, dtype=int)
    if P.ndim != 2 or gaps.shape != P.shape or origin.shape != (len(P),):
        raise InputError(f"set_features: expected P and gaps (C, K) and origin (C,), got {P.shape}, "
                         f"{gaps.shape}, {origin.shape}")
    rows = np.arange(len(P))
    ranked = -np.sort(-P, axis=1)
    second = ranked[:, 1] if P.shape[1] > 1 else np.zeros(len(P))
    nearest = np.argmin(gaps, axis=1)
    visible = gaps < VISIBLE_DEG
    n_visible = visible.sum(axis=1)
    visible_mean = np.where(n_visible > 0, (P * visible).sum(axis=1) / np.maximum(n_visible, 1), P[rows, nearest])
    columns = {
        "max": _logit(ranked[:, 0]), "second": _logit(second),
        "noisy_or": _logit(1.0 - np.prod(1.0 - P, axis=1)),
        "nearest": _logit(P[rows, nearest]), "nearest_gap": gaps[rows, nearest] / 180.0,
        "origin": _logit(P[rows, origin]), "origin_gap": gaps[rows, origin] / 180.0,
        "visible_mean": _logit(visible_mean),
    }
    return np.stack([columns[name] for name in SET_FEATURES], axis=1)


class SetVerifier:
    """score(X) = bias + w . (X - mean) / std over ``SET_FEATURES`` (X from ``set_features``);
    probability(score): the isotonic map to P(MSSD < 0.1 d) of a set's returned pose; picks:
    whether the score picks the set's pose (else the noisy-or does)."""

    def __init__(self, mean, std, weights, bias: float, calibration: IsotonicCalibration, features=SET_FEATURES,
                 fitted_on: str = "", picks: bool = False):
        if tuple(features) != SET_FEATURES:
            raise InputError(f"set verifier: expected the features {list(SET_FEATURES)}, got {list(features)}")
        self.mean, self.std = np.asarray(mean, float), np.asarray(std, float)
        self.weights, self.bias = np.asarray(weights, float), float(bias)
        if not (self.mean.shape == self.std.shape == self.weights.shape == (len(SET_FEATURES),)) \
                or np.any(self.std <= 0) or not np.all(np.isfinite(np.r_[self.mean, self.std, self.weights, self.bias])):
            raise InputError("set verifier: mean, std (> 0) and weights must be finite, one per feature")
        if not isinstance(picks, bool):
            raise InputError(f"set verifier: picks must be true or false, got {picks!r}")
        self.calibration = calibration
        self.fitted_on = str(fitted_on)
        self.picks = picks

    def score(self, X: np.ndarray) -> np.ndarray:
        """(C, F) features -> (C,) logits (higher: more likely right)."""
        return ((np.asarray(X, float) - self.mean) / self.std) @ self.weights + self.bias

    def probability(self, score) -> np.ndarray | float:
        return self.calibration(score)

    def to_dict(self) -> dict:
        return {"features": list(SET_FEATURES), "mean": self.mean.tolist(), "std": self.std.tolist(),
                "weights": self.weights.tolist(), "bias": self.bias, "calibration": self.calibration.to_dict(),
                "picks": self.picks, "fitted_on": self.fitted_on}

    @classmethod
    def from_dict(cls, d: dict) -> SetVerifier:
        try:
            return cls(d["mean"], d["std"], d["weights"], d["bias"], IsotonicCalibration.from_dict(d["calibration"]),
                       d.get("features", SET_FEATURES), d.get("fitted_on", ""), d.get("picks", False))
        except KeyError as exc:
            raise InputError(f"set verifier: missing key {exc}") from exc

    def save(self, path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path


def resolve_set_verifier(choice) -> SetVerifier | None:
    """A ReferenceSet's ``set_verifier`` (None, "default", a JSON path or a SetVerifier) -> the
    SetVerifier (files read once per path) or None."""
    if choice is None or isinstance(choice, SetVerifier):
        return choice
    return _cached_set_verifier(str(DEFAULT_SET_VERIFIER if choice == "default" else Path(choice).expanduser().resolve()))


@lru_cache(maxsize=8)
def _cached_set_verifier(path: str) -> SetVerifier:
    return load_set_verifier(path)


def load_set_verifier(path=None) -> SetVerifier:
    """A SetVerifier from a JSON file (None: the shipped ``regtool/weights/verifier_set.json``)."""
    path = Path(DEFAULT_SET_VERIFIER if path is None else path).expanduser()
    if not path.is_file():
        raise InputError(f"set_verifier: {str(path)!r} does not exist")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"set_verifier: cannot read {str(path)!r} as JSON: {exc}") from exc
    return SetVerifier.from_dict(data)
