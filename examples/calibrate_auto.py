"""Fit the pose verifier's learned scorer and its calibration (used by every method's confidence,
cvsi's selection and auto's fallback): writes regtool/weights/verifier.json.

    python examples/selection_study.py --collect-only --cache reports/cands \
        --data DATA/train_vp DATA/train_ch DATA/train_mild DATA/mild DATA/tune_ch
    python examples/calibrate_auto.py --cache reports/cands --train train_vp train_ch train_mild \
        --tune mild tune_ch --out regtool/weights/verifier.json

1. Learned scorers, on the standardised verifier terms of every candidate of the TRAINING-object
   pairs (``--train``): a listwise SELECTION scorer (per pair, the softmax of the linear score
   over its candidates fitted to the softmax of their ground-truth AR / ``--temperature``) and a
   CONFIDENCE scorer (logistic regression of success = MSSD < 0.1 d on the candidates a method
   could return: each pair's ``--hard-k`` best by the selection scorer and the pool backends'
   poses, not the many easy wrong hypotheses), both L2-regularised.
2. Choice, on the TUNING pairs of validation objects (``--tune``): the selection scorer (hand-set
   or listwise) of the higher mean AR of the pick, learned-only and pooled, over the tuning
   protocols (``--keep-selection V.json``: V's selection scorer, where a refitted one did not
   hold up on fresh pairs); the confidence scorer (hand-set, logistic) of the higher AUROC of the returned
   poses (below).
3. Calibration: the isotonic map of the chosen confidence score to success, fitted on the tuning
   pairs' returned poses of cvsi (pooled and learned-only, as the chosen selection scorer picks
   them), vfm_fpfh, ppf, fpfh_ransac and fpfh_fgr together: a protocol and method mix. The
   reported validation pairs are never used here.
4. Consensus (the confidence of a pose picked among candidates, ``regtool.verify.consensus``):
   logistic regression of success on the pick's confidence score, mode mass, margin and source
   agreement (``--consensus-features pick``: and every verifier term of the pick; ``both``: each
   tried), over cvsi's picks (pooled and learned-only) of the training-object pairs, at each
   ``--consensus-l2``; the one of the highest AUROC on the tuning pairs' cvsi picks is kept where
   it beats the pick's own confidence score, with its own centred isotonic calibration on those
   picks
   (examples/recalibrate.py refits that one, and each method's own map, on what the methods
   return now).
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from selection_study import STUDY_POOL, load_cache, method_pose_index, pick, pick_consensus, terms_of  # noqa: E402

from regtool.verify import Verifier, fit_isotonic  # noqa: E402
from regtool.verify.render_compare import DIRECTIONS, TERM_NAMES  # noqa: E402
from regtool.verify.consensus import CONSENSUS_TERMS  # noqa: E402
from regtool.verify.scoring import CONSENSUS_FEATURES, HandScorer, LinearScorer, feature_matrix  # noqa: E402

FEATURES = list(TERM_NAMES) + [f"{d}_consistent_colour" for d in DIRECTIONS]
# what the consensus scorer may read of a pick: its confidence score and how its rivals agree, or
# those and every verifier term of the pick
CONSENSUS_FEATURE_SETS = {"consensus": list(CONSENSUS_FEATURES), "pick": list(CONSENSUS_FEATURES) + FEATURES}
CALIBRATION_METHODS = ("cvsi", "cvsi_learned", "vfm_fpfh", "ppf", "fpfh_ransac", "fpfh_fgr")


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1.0, iterations: int = 50, weights=None):
    """X (N, F) standardised features, y (N,) in [0, 1] -> (weights (F,), bias): the minimiser of
    the mean cross-entropy + l2 / (2 N) |w|^2, by Newton's method (the bias is not penalised);
    weights (N,) > 0: each row's share of the mean (None: equal)."""
    N, F = X.shape
    A = np.concatenate([X, np.ones((N, 1))], axis=1)
    w = np.zeros(F + 1)
    scale = np.ones(N) if weights is None else np.asarray(weights, float) / np.mean(weights)
    penalty = np.full(F + 1, l2 / N)
    penalty[-1] = 0.0
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(A @ w, -30, 30)))
        grad = A.T @ (scale * (p - y)) / N + penalty * w
        H = (A * (scale * p * (1 - p))[:, None]).T @ A / N + np.diag(penalty + 1e-9)
        step = np.linalg.solve(H, grad)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w[:-1], float(w[-1])


def logistic_scorer(X: np.ndarray, y: np.ndarray, features, l2: float, clip: float | None = None) -> LinearScorer:
    """X (N, F) raw features named ``features``, y (N,) successes -> the LinearScorer of the
    L2-regularised logistic regression on the standardised features (its logit is the score),
    fitted and scoring with them clipped to +-clip (None: not clipped)."""
    mean, std = X.mean(axis=0), np.maximum(X.std(axis=0), 1e-6)
    z = (X - mean) / std
    w, b = fit_logistic(z if clip is None else np.clip(z, -clip, clip), np.asarray(y, float), l2)
    return LinearScorer(features, mean, std, w, b, clip)


def standardise(train):
    X = np.concatenate([feature_matrix(r["terms"], FEATURES) for r in train])
    return X.mean(axis=0), np.maximum(X.std(axis=0), 1e-6)


def confidence_scorer(train, l2: float, selection, hard_k: int) -> LinearScorer:
    """Logistic regression of success on the standardised terms of the training candidates that
    a method could return: per pair the hard_k best by ``selection`` and every pool backend's pose."""
    X, y = [], []
    for r in train:
        best = set(np.argsort(-selection(r["terms"]), kind="stable")[:hard_k].tolist())
        idx = sorted(best | {i for i, n in enumerate(r["names"]) if not n.startswith("learned_")})
        X.append(feature_matrix(r["terms"], FEATURES)[idx])
        y.append(r["success"][idx])
    return logistic_scorer(np.concatenate(X), np.concatenate(y), FEATURES, l2)


def selection_scorer(train, l2: float, temperature: float) -> LinearScorer:
    """Listwise linear scorer: per pair, softmax(X w) over its candidates fitted (cross-entropy,
    + l2 / (2 P) |w|^2 over P pairs) to softmax(AR / temperature); pairs whose candidates all
    have the same AR carry no ranking and are left out."""
    from scipy.optimize import minimize

    mean, std = standardise(train)
    lists = []
    for r in train:
        if np.ptp(r["ar"]) > 1e-9:
            target = np.exp((r["ar"] - r["ar"].max()) / temperature)
            lists.append(((feature_matrix(r["terms"], FEATURES) - mean) / std, target / target.sum()))

    def loss(w):
        value, grad = 0.5 * l2 * w @ w, l2 * w
        for X, target in lists:
            s = X @ w
            p = np.exp(s - s.max())
            p /= p.sum()
            value -= target @ np.log(p + 1e-12)
            grad = grad + X.T @ (p - target)
        return value / len(lists), grad / len(lists)

    w = minimize(loss, np.zeros(len(FEATURES)), jac=True, method="L-BFGS-B").x
    return LinearScorer(FEATURES, mean, std, w, 0.0)


def selection_ar(recs, scorer) -> dict:
    """{group/pool: mean AR of the pick} for learned-only and STUDY_POOL."""
    rule = lambda r: scorer(r["terms"])  # noqa: E731
    out = {}
    for pool_name, pool in (("learned", []), ("pooled", STUDY_POOL)):
        for g in sorted({r["group"] for r in recs}):
            out[f"{g}/{pool_name}"] = float(np.mean([r["ar"][pick(r, rule, pool)] for r in recs if r["group"] == g]))
    return out


def returned_poses(recs, selection, confidence):
    """(confidence scores, successes) of every method's returned pose on ``recs``
    (CALIBRATION_METHODS; cvsi's picked by ``selection``)."""
    rule = lambda r: selection(r["terms"])  # noqa: E731
    scores, ok = [], []
    for r in recs:
        s = confidence(r["terms"])
        for m in CALIBRATION_METHODS:
            i = method_pose_index(r, m, rule)
            if i is not None:
                scores.append(float(s[i]))
                ok.append(bool(r["success"][i]))
    return np.array(scores), np.array(ok)


def cvsi_picks(recs, selection, confidence, features=CONSENSUS_FEATURES):
    """(K, len(features)) features of cvsi's picks (learned-only and pooled with STUDY_POOL)
    on ``recs``, picked by ``selection``, and their (K,) successes; the features as
    ``Verifier.pick_features`` gives them: the pick's terms, its confidence score (by
    ``confidence``) and its consensus terms."""
    rule = lambda r: selection(r["terms"])  # noqa: E731
    X, ok = [], []
    for r in recs:
        if "query_points" not in r:
            raise SystemExit(f"{r['pair_id']}: no query points in the cache; rerun selection_study.py --refresh-terms")
        conf = confidence(r["terms"])
        for pool in ([], STUDY_POOL):
            i, consensus = pick_consensus(r, rule, pool)
            row = terms_of(r, i)
            row.update(confidence_score=conf[i:i + 1], **{k: np.array([consensus[k]]) for k in CONSENSUS_TERMS})
            X.append(feature_matrix(row, features)[0])
            ok.append(bool(r["success"][i]))
    return np.array(X, float), np.array(ok)


def main():
    from regtool.eval.recalls import auroc

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True, help="folder of selection_study.py candidate records")
    ap.add_argument("--train", nargs="+", required=True, help="record sets of TRAINING-object pairs")
    ap.add_argument("--tune", nargs="+", required=True, help="record sets of tuning pairs (validation objects)")
    ap.add_argument("--l2", type=float, default=1.0, help="L2 weight of both learned scorers")
    ap.add_argument("--temperature", type=float, default=0.05, help="of the listwise AR targets")
    ap.add_argument("--hard-k", type=int, default=8, help="best candidates per pair the confidence scorer learns on")
    ap.add_argument("--consensus-features", choices=[*CONSENSUS_FEATURE_SETS, "both"], default="consensus",
                    help="what the consensus scorer reads: the pick's confidence score and consensus terms, those "
                         "and every verifier term of the pick, or both tried (chosen on the tuning picks)")
    ap.add_argument("--consensus-l2", type=float, nargs="+", default=None,
                    help="L2 weights tried for the consensus scorer, chosen on the tuning picks (default: --l2)")
    ap.add_argument("--out", default="regtool/weights/verifier.json")
    ap.add_argument("--keep-selection", default=None, metavar="VERIFIER.json",
                    help="take the selection scorer from this verifier instead of choosing one (the rest is fitted with it)")
    args = ap.parse_args()
    cache = Path(args.cache)
    train = [r for name in args.train for r in load_cache(cache / f"{name}.jsonl")]
    tune = [r for name in args.tune for r in load_cache(cache / f"{name}.jsonl")]
    if args.keep_selection:
        selections = {"kept": Verifier.load(args.keep_selection).scorer}
    else:
        selections = {"hand": HandScorer(), "listwise": selection_scorer(train, args.l2, args.temperature)}
    summary = {"selection": {}, "confidence": {}}
    for name, scorer in selections.items():
        sel = selection_ar(tune, scorer)
        summary["selection"][name] = {"ar": sel, "mean_ar": float(np.mean(list(sel.values())))}
        print(f"selection {name}: tuning AR of the pick {json.dumps({k: round(100 * v, 1) for k, v in sel.items()})}, "
              f"mean {100 * summary['selection'][name]['mean_ar']:.1f}")
    chosen_sel = max(selections, key=lambda n: summary["selection"][n]["mean_ar"])
    selection = selections[chosen_sel]
    confidences = {"hand": HandScorer(), "logistic": confidence_scorer(train, args.l2, selection, args.hard_k)}
    for name, scorer in confidences.items():
        s, ok = returned_poses(tune, selection, scorer)
        summary["confidence"][name] = {"auroc_returned_poses": auroc(s, ok)}
        print(f"confidence {name}: AUROC of the tuning pairs' returned poses {auroc(s, ok):.3f} ({len(s)} poses)")
    chosen_conf = max(confidences, key=lambda n: summary["confidence"][n]["auroc_returned_poses"])
    s, ok = returned_poses(tune, selection, confidences[chosen_conf])
    calibration = fit_isotonic(s, ok).compact()
    conf = confidences[chosen_conf]
    own_scores, ok_tune = cvsi_picks(tune, selection, conf, ["confidence_score"])
    summary["consensus"] = {"own confidence": {"auroc_cvsi_picks": auroc(own_scores[:, 0], ok_tune)}}
    fitted = {}
    feature_sets = {n: f for n, f in CONSENSUS_FEATURE_SETS.items() if args.consensus_features in ("both", n)}
    for features_name, features in feature_sets.items():
        X_train, ok_train = cvsi_picks(train, selection, conf, features)
        X_tune, _ = cvsi_picks(tune, selection, conf, features)
        for l2 in args.consensus_l2 or [args.l2]:
            scorer = logistic_scorer(X_train, ok_train, features, l2)
            score = scorer.linear({f: X_tune[:, k] for k, f in enumerate(features)})
            name = f"{features_name}, l2 {l2:g}"
            fitted[name] = (scorer, score)
            summary["consensus"][name] = {"auroc_cvsi_picks": auroc(score, ok_tune)}
    for name, row in summary["consensus"].items():
        print(f"consensus {name}: AUROC of the tuning pairs' {len(ok_tune)} cvsi picks {row['auroc_cvsi_picks']:.3f}")
    chosen_consensus = max(summary["consensus"], key=lambda n: summary["consensus"][n]["auroc_cvsi_picks"])
    consensus, consensus_tune = fitted.get(chosen_consensus, (None, None))
    verifier = Verifier(selection, calibration, conf, consensus,
                        None if consensus is None else fit_isotonic(consensus_tune, ok_tune, centred=True))
    out = {"success": "MSSD < 0.1 x diameter",
           **verifier.to_dict(),
           "chosen": {"selection": chosen_sel, "confidence": chosen_conf, "consensus": chosen_consensus},
           "trained_on": [str(cache / f"{n}.jsonl") for n in args.train],
           "calibrated_on": [str(cache / f"{n}.jsonl") for n in args.tune],
           "calibration_methods": list(CALIBRATION_METHODS),
           "n_train_pairs": len(train), "n_train_candidates": int(sum(len(r["ar"]) for r in train)),
           "l2": args.l2, "temperature": args.temperature, "hard_k": args.hard_k, "tuning": summary}
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"chose selection {chosen_sel}, confidence {chosen_conf}; calibration on {len(s)} returned poses "
          f"(success {ok.mean():.2f}); wrote {args.out}")


if __name__ == "__main__":
    main()
