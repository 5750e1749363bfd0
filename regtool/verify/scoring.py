"""From verifier terms to one score per pose, and from the score to a calibrated confidence.

Scorers share one interface, ``scorer(terms) -> (K,) score`` (higher = better):

- ``HandScorer``: the documented hand-set combination, per direction (q2r, r2q) averaged,

      consistent + 0.5 tight - 2 violation - 0.5 outside_mask - 0.5 out_of_image
      + 0.5 silhouette + 0.5 consistent x colour

  plus 0.25 (fitness + coverage). Free space seen through is the strongest evidence against a
  pose; occluded points are neutral; a pose that leaves the image or lands on other surfaces
  loses half as much as it would gain by agreeing.
- ``LinearScorer``: a linear function of the standardised terms, fitted on candidates of
  TRAINING-object pairs (``examples/calibrate_auto.py``) either as a logistic regression of
  success (MSSD < 0.1 d; the logit is the score: a CONFIDENCE scorer, comparable across pairs)
  or listwise, as the softmax over one pair's candidates that matches the softmax of their
  ground-truth AR (a SELECTION scorer, comparable only among one pair's candidates).

A ``Verifier`` holds a selection scorer (ranks one pair's candidates: cvsi's selection, a list
of methods, ``score_poses``), a confidence scorer and the isotonic map of the confidence score to
P(MSSD < 0.1 d), fitted on TUNING pairs of validation objects (a mix of protocols and methods),
never on reported pairs. Optionally a CONSENSUS scorer for a pose picked among candidates
(cvsi's selection): a linear function of the pose's confidence score and how much its rivals
agree with it (``regtool.verify.consensus``), with its own isotonic calibration. Optionally one
isotonic map per returned METHOD (``method_calibration``, fitted by ``examples/recalibrate.py``):
methods whose poses are right at different rates for the same score get their own map of the
confidence score; other methods use the shared one.
``regtool/weights/verifier.json`` = {"selection": {...}, "confidence": {...}, "calibration": {x, y,
n_pairs}, "method_calibration": {method: {x, y, n_pairs}}, "consensus": {"scorer": {...},
"calibration": {...}}, "early_stop": {"confidence": ..., "calibration": ..., "consensus": ...}, ...};
each scorer is {"kind": "hand"} or a linear one. ``early_stop`` (optional) is the verifier whose
probability cvsi's early stop reads (``Verifier.stop_probability``).
"""
from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from regtool.errors import InputError
from regtool.verify.calibration import IsotonicCalibration
from regtool.verify.consensus import CONSENSUS_TERMS
from regtool.verify.render_compare import DIRECTIONS, EXTENDED_TERM_NAMES, TAU_REL, TERM_NAMES, PoseVerifier

DEFAULT_VERIFIER = Path(__file__).resolve().parents[1] / "weights" / "verifier.json"
HAND_DIRECTION_WEIGHTS = {"consistent": 1.0, "tight": 0.5, "violation": -2.0, "outside_mask": -0.5,
                          "out_of_image": -0.5, "silhouette": 0.5}
HAND_COLOUR_WEIGHT = 0.5      # on consistent x colour
HAND_FIT_WEIGHT = 0.25        # on fitness + coverage


class HandScorer:
    """The hand-set combination of the module docstring; geometry-only terms: fitness + coverage."""

    kind = "hand"

    def __call__(self, terms: dict) -> np.ndarray:
        score = HAND_FIT_WEIGHT * (np.asarray(terms["fitness"]) + np.asarray(terms["coverage"]))
        if "q2r_consistent" not in terms:
            return score
        for d in DIRECTIONS:
            part = sum(w * np.asarray(terms[f"{d}_{t}"]) for t, w in HAND_DIRECTION_WEIGHTS.items())
            part = part + HAND_COLOUR_WEIGHT * np.asarray(terms[f"{d}_consistent"]) * np.asarray(terms[f"{d}_colour"])
            score = score + part / len(DIRECTIONS)
        return score

    def to_dict(self) -> dict:
        return {"kind": "hand"}


class LinearScorer:
    """score = bias + sum_i w_i z_i over ``features`` (names of terms), z_i = (x_i - mean_i) / std_i,
    clipped to [-clip, clip] where ``clip`` is set: a term far outside what the scorer was fitted
    on (a real depth map's holes, say) then weighs no more than one at ``clip`` standard deviations."""

    kind = "linear"

    def __init__(self, features, mean, std, weights, bias: float, clip: float | None = None):
        if clip is not None and not (isinstance(clip, (int, float)) and clip > 0):
            raise InputError(f"verifier: a scorer's clip must be a positive number or absent, got {clip!r}")
        self.clip = None if clip is None else float(clip)
        self.features = list(features)
        unknown = set(self.features) - set(TERM_NAMES) - set(_DERIVED) - set(CONSENSUS_FEATURES)
        if unknown:
            raise InputError(f"verifier: unknown scorer features {sorted(unknown)}")
        self.mean, self.std = np.asarray(mean, float), np.asarray(std, float)
        self.weights, self.bias = np.asarray(weights, float), float(bias)
        if not (len(self.features) == len(self.mean) == len(self.std) == len(self.weights)):
            raise InputError("verifier: scorer features, mean, std and weights differ in length")

    def matrix(self, terms: dict) -> np.ndarray:
        """terms {name: (K,)} -> (K, F) standardised features (clipped where ``clip`` is set)."""
        z = (feature_matrix(terms, self.features) - self.mean) / self.std
        return z if self.clip is None else np.clip(z, -self.clip, self.clip)

    def __call__(self, terms: dict) -> np.ndarray:
        if "q2r_consistent" not in terms:        # point-cloud input: the hand score of what exists
            return HandScorer()(terms)
        return self.linear(terms)

    def linear(self, terms: dict) -> np.ndarray:
        """terms {name: (K,)} holding every feature -> (K,) the linear score."""
        return self.matrix(terms) @ self.weights + self.bias

    def to_dict(self) -> dict:
        out = {"kind": "linear", "features": self.features, "mean": self.mean.tolist(),
               "std": self.std.tolist(), "weights": self.weights.tolist(), "bias": self.bias}
        if self.clip is not None:
            out["clip"] = self.clip
        return out


CONSENSUS_FEATURES = ("confidence_score",) + CONSENSUS_TERMS   # the consensus scorer's inputs
_DERIVED = {f"{d}_consistent_colour": (lambda t, d=d: np.asarray(t[f"{d}_consistent"]) * np.asarray(t[f"{d}_colour"]))
            for d in DIRECTIONS}


def feature_matrix(terms: dict, features) -> np.ndarray:
    """terms {name: (K,)} -> (K, F) raw features in the order of ``features`` (terms or derived)."""
    cols = [_DERIVED[f](terms) if f in _DERIVED else np.asarray(terms[f], float) for f in features]
    return np.stack(cols, axis=1)


def scorer_from_dict(d: dict):
    kind = d.get("kind")
    if kind == "hand":
        return HandScorer()
    if kind == "linear":
        try:
            return LinearScorer(d["features"], d["mean"], d["std"], d["weights"], d["bias"], d.get("clip"))
        except KeyError as exc:
            raise InputError(f"verifier: scorer lacks {exc}") from exc
    raise InputError(f"verifier: scorer kind must be 'hand' or 'linear', got {kind!r}")


class Verifier:
    """A selection scorer, a confidence scorer and the isotonic calibration of the confidence
    score (None: uncalibrated). ``scorer`` (the selection scorer) defaults to the hand-set one,
    ``confidence_scorer`` to the selection scorer. ``consensus_scorer`` (a LinearScorer over the
    pick's terms, its confidence_score and its consensus terms: ``pick_features``) with
    ``consensus_calibration``: the confidence of a pose picked among
    candidates (None: the pose's own confidence is used). ``method_calibrations`` {method name:
    IsotonicCalibration}: the map of the confidence score for a pose that method returned (a
    method not named there uses ``calibration``). ``early_stop``: the verifier whose in-set
    probability cvsi's early stop reads (``stop_probability``; None: this one): a verifier whose
    confidence was refitted keeps there the probability the stop's threshold was chosen on, so
    that it returns the same poses and only its confidence changes."""

    def __init__(self, scorer=None, calibration: IsotonicCalibration | None = None, confidence_scorer=None,
                 consensus_scorer: LinearScorer | None = None, consensus_calibration: IsotonicCalibration | None = None,
                 method_calibrations: dict | None = None, early_stop: "Verifier | None" = None):
        self.early_stop = early_stop
        self.scorer = scorer or HandScorer()
        self.confidence_scorer = confidence_scorer or self.scorer
        self.calibration = calibration
        self.method_calibrations = dict(method_calibrations or {})
        if (consensus_scorer is None) != (consensus_calibration is None):
            raise InputError("verifier: a consensus scorer needs its calibration and the reverse")
        self.consensus_scorer, self.consensus_calibration = consensus_scorer, consensus_calibration

    @classmethod
    def load(cls, path=None) -> "Verifier":
        """The verifier JSON at ``path`` (None: the shipped one; the hand scorer if none ships)."""
        if path is None:
            return _default_verifier()
        return _load(str(Path(path).expanduser()))

    @property
    def extended_per_candidate(self) -> bool:
        """Whether the selection or the confidence scorer reads one of the EXTENDED_TERM_NAMES:
        every candidate's score then needs them; else only what reads a pick (the consensus scorer,
        the early stop) and the returned pose's verification do."""
        return any(set(getattr(s, "features", ())) & set(EXTENDED_TERM_NAMES) for s in (self.scorer, self.confidence_scorer))

    @property
    def extended_terms(self) -> bool:
        """Whether a scorer of this verifier reads one of the EXTENDED_TERM_NAMES (else they need not
        be computed)."""
        scorers = (self.scorer, self.confidence_scorer, self.consensus_scorer)
        return (any(set(getattr(s, "features", ())) & set(EXTENDED_TERM_NAMES) for s in scorers)
                or (self.early_stop is not None and self.early_stop.extended_terms))

    def probability_of(self, terms: dict) -> np.ndarray:
        """terms {name: (K,)} -> (K,) calibrated P(MSSD < 0.1 d) of each pose."""
        return self.probability(self.confidence_scorer(terms))

    def probability(self, scores, method: str | None = None) -> np.ndarray:
        """(K,) CONFIDENCE scores of poses ``method`` returned (None: any pose) -> (K,) calibrated
        P(MSSD < 0.1 d), by the method's own map where there is one, else the shared map; a
        logistic squash without calibration."""
        scores = np.asarray(scores, float)
        calibration = self.method_calibrations.get(method, self.calibration)
        if calibration is not None:
            return np.asarray(calibration(scores), float).reshape(scores.shape)
        return 1.0 / (1.0 + np.exp(-np.clip(scores, -30, 30)))

    def pick_features(self, terms: dict, consensus: dict) -> dict:
        """A picked pose's verifier terms {name: (1,) or float} and its consensus terms {mode_mass,
        margin, sources} (``regtool.verify.consensus``) -> {name: (1,)}: the terms, its
        confidence_score and the consensus terms (what a consensus scorer reads)."""
        features = {k: np.atleast_1d(np.asarray(v, float)) for k, v in terms.items()
                    if k in TERM_NAMES or k in _DERIVED}
        features["confidence_score"] = np.atleast_1d(np.asarray(self.confidence_scorer(features), float))
        features.update({k: np.array([float(consensus[k])]) for k in CONSENSUS_TERMS})
        return features

    def consensus_score(self, terms: dict, consensus: dict) -> float | None:
        """A picked pose's verifier terms and consensus terms (``pick_features``) -> the consensus
        scorer's score (None without one)."""
        if self.consensus_scorer is None:
            return None
        return float(self.consensus_scorer.linear(self.pick_features(terms, consensus))[0])

    def probability_in_set(self, terms: dict, consensus: dict) -> float:
        """Calibrated P(MSSD < 0.1 d) of a pose picked among candidates (its verifier terms and
        consensus terms); the pose's own probability when this verifier has no consensus scorer."""
        score = self.consensus_score(terms, consensus)
        if score is None:
            return float(self.probability(self.pick_features(terms, consensus)["confidence_score"])[0])
        return float(np.asarray(self.consensus_calibration(np.array([score])), float).reshape(-1)[0])

    def stop_probability(self, terms: dict, consensus: dict) -> float:
        """The in-set probability (``probability_in_set``) of a pick that cvsi's early stop
        compares with its threshold: the ``early_stop`` verifier's where there is one."""
        return (self.early_stop or self).probability_in_set(terms, consensus)

    def to_dict(self) -> dict:
        out = {"selection": self.scorer.to_dict(), "confidence": self.confidence_scorer.to_dict()}
        if self.calibration is not None:
            out["calibration"] = self.calibration.to_dict()
        if self.method_calibrations:
            out["method_calibration"] = {m: c.to_dict() for m, c in self.method_calibrations.items()}
        if self.consensus_scorer is not None:
            out["consensus"] = {"scorer": self.consensus_scorer.to_dict(),
                                "calibration": self.consensus_calibration.to_dict()}
        if self.early_stop is not None:
            out["early_stop"] = {k: v for k, v in self.early_stop.to_dict().items() if k != "selection"}
        return out


@lru_cache(maxsize=8)
def _load(path: str) -> Verifier:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"verifier: {p} does not exist (fit one with examples/calibrate_auto.py)")
    try:
        data = json.loads(p.read_text())
    except (UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"verifier: cannot read {p} as a verifier JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise InputError(f"verifier: {p} holds a JSON {type(data).__name__}, not a verifier's object")
    try:
        return verifier_from_dict(data)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputError(f"verifier: {p} is not a verifier JSON: {type(exc).__name__} {exc}") from exc


def verifier_from_dict(data: dict) -> Verifier:
    """A verifier JSON's content -> its Verifier (the module docstring's format; "early_stop", where
    present, holds the confidence, calibration and consensus blocks of the verifier the early stop
    reads)."""
    early_stop = None
    if "early_stop" in data:
        if "early_stop" in data["early_stop"]:
            raise InputError("verifier: an early_stop block cannot hold another one")
        early_stop = verifier_from_dict(data["early_stop"])
    cal = data.get("calibration")
    selection = scorer_from_dict(data.get("selection", data.get("scorer", {"kind": "hand"})))
    confidence = scorer_from_dict(data["confidence"]) if "confidence" in data else None
    consensus, consensus_cal = None, None
    if "consensus" in data:
        consensus = scorer_from_dict(data["consensus"]["scorer"])
        if not isinstance(consensus, LinearScorer):
            raise InputError("verifier: the consensus scorer must be a linear one")
        consensus_cal = IsotonicCalibration.from_dict(data["consensus"]["calibration"])
    methods = {m: IsotonicCalibration.from_dict(c) for m, c in data.get("method_calibration", {}).items()}
    return Verifier(selection, IsotonicCalibration.from_dict(cal) if cal else None, confidence, consensus, consensus_cal,
                    methods, early_stop)


def _default_verifier() -> Verifier:
    return _load(str(DEFAULT_VERIFIER)) if DEFAULT_VERIFIER.is_file() else Verifier()


def score_poses(query_view, ref_view, poses, verifier: Verifier | None = None,
                tau_rel: float = TAU_REL) -> tuple[np.ndarray, dict]:
    """Render-and-compare scores of candidate poses of one pair.

    query_view, ref_view: PreparedViews (``regtool.preprocess.prepare_pair``); poses (K, 4, 4)
    T_ref_from_query (query camera -> reference camera, metres) ->
    (scores (K,) float64, the verifier's SELECTION scores: higher = better among these poses;
    terms {name: (K,)}, see ``regtool.verify.render_compare``). ``verifier``: None for the
    shipped one; ``verifier.probability_of(terms)`` gives each pose's calibrated P(MSSD < 0.1 d).
    tau_rel: the depth tolerance (and fitness / coverage distance), x the reference extent.
    """
    verifier = verifier or Verifier.load()
    terms = PoseVerifier.of_pair(query_view, ref_view, tau_rel=tau_rel, extended=verifier.extended_terms).terms(
        np.asarray(poses, float).reshape(-1, 4, 4))
    return verifier.scorer(terms), terms


def keep_if_better(query_view, ref_view, T_init: np.ndarray, T_refined: np.ndarray,
                   verifier: Verifier | None = None, tau_rel: float = TAU_REL) -> tuple[np.ndarray, dict]:
    """The refined pose (4, 4) when the verifier's selection score of it is at least the initial
    pose's, else the initial one (a copy) -> (pose, {"kept": bool, "verifier_scores": {"initial",
    "refined"}}). ICP slides partial views along each other; the verifier sees what both cameras
    observed and catches it. The one keep-if-better rule of every refinement."""
    scores, _ = score_poses(query_view, ref_view, np.stack([T_init, T_refined]), verifier, tau_rel)
    kept = bool(scores[1] >= scores[0])
    info = {"kept": kept, "verifier_scores": {"initial": float(scores[0]), "refined": float(scores[1])}}
    return (np.array(T_refined, dtype=np.float64) if kept else np.array(T_init, dtype=np.float64)), info


def refine_checked(query_view, ref_view, T_init: np.ndarray, method: str = "point_to_plane",
                   verifier: Verifier | None = None, tau_rel: float = TAU_REL, **refine_options) -> tuple[np.ndarray, dict]:
    """ICP of T_init (4, 4) (``regtool.refine.refine_pose`` with ``refine_options``), kept only
    where the verifier scores it at least as high (``keep_if_better``) -> (pose, refine info with
    "kept" and "verifier_scores"; a refinement that could not run returns T_init unchanged)."""
    from regtool.refine import refine_pose

    T_refined, info = refine_pose(query_view, ref_view, T_init, method=method, **refine_options)
    if info.get("skipped") or not np.all(np.isfinite(T_refined)):
        return np.array(T_init, dtype=np.float64), info
    T, check = keep_if_better(query_view, ref_view, T_init, T_refined, verifier, tau_rel)
    return T, {**info, **check}


def verify_pose(query_view, ref_view, T: np.ndarray, verifier: Verifier | None = None,
                consensus: dict | None = None, tau_rel: float = TAU_REL, method: str | None = None) -> tuple[float, dict]:
    """One pose (4, 4) T_ref_from_query -> (calibrated P(MSSD < 0.1 d), {term: float} with
    "score" (selection) and "confidence_score" (what the calibration maps)); ``verifier``: None
    for the shipped one; ``method``: the method that returned the pose (its own calibration, where
    the verifier has one). ``consensus``: the pose's consensus terms when it was picked among
    candidates (``regtool.verify.consensus``): with a verifier that has a consensus scorer, the
    probability is that scorer's (the terms and "consensus_score" join the dict)."""
    verifier = verifier or Verifier.load()
    scores, terms = score_poses(query_view, ref_view, np.asarray(T, float)[None], verifier, tau_rel)
    out = {k: float(v[0]) for k, v in terms.items()}
    confidence_score = float(verifier.confidence_scorer(terms)[0])
    out["score"], out["confidence_score"] = float(scores[0]), confidence_score
    probability = float(verifier.probability(np.array([confidence_score]), method)[0])
    if consensus is not None and "q2r_consistent" in terms and verifier.consensus_scorer is not None:
        out.update({k: float(consensus[k]) for k in CONSENSUS_TERMS})
        out["consensus_score"] = verifier.consensus_score(terms, consensus)
        probability = verifier.probability_in_set(terms, consensus)
    return probability, out
