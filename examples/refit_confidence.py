"""Refit the confidence of cvsi's returned pose (the consensus scorer and its map), keeping every
returned pose as it is: the selection scorer, the shared confidence scorer and calibration and
the probability cvsi's early stop reads stay those of ``--verifier``.

    python examples/selection_study.py --collect-only --cache C --data D/train_rr D/tune_rr ...
    python examples/refit_confidence.py --cache C --train train_vp ... train_rr \
        --tune tune_vp ... tune_rr --out V.json [--verifier regtool/weights/verifier.json]

From the candidate records of ``selection_study.py`` (every candidate of cvsi with its verifier
terms, extended terms included, and its ground truth), per pair:

1. The default's returned pick is emulated as ``register(method="cvsi")`` makes it: the
   learned-only pick by the kept selection scorer; where its in-set probability under the kept
   verifier (``Verifier.stop_probability``) is at least cvsi's STOP_ABOVE, that pick and its
   consensus terms, else the pick among the learned and STUDY_POOL's candidates (no
   support_turns poses: see selection_study).
2. The consensus scorer is a logistic regression of success (MSSD < 0.1 d) on what
   ``Verifier.pick_features`` gives of a pick: its confidence score (the kept scorer), its
   consensus terms and, per ``--features``, its verifier terms (``pick``), those and the extended
   terms but the visible overlap (``no-overlap``: surface-normal agreement, depth residual,
   explained cells) or every extended term (``extended``: the visible overlap too, ``facing``
   and ``self_occluded``; ``regtool.verify.render_compare``). It learns on both picks of every
   TRAINING-object pair (learned-only and pooled) at each ``--l2``, its standardised features
   clipped to +-``--clip`` (a real depth map's holes put ``unknown`` 15 standard deviations above
   the training pairs' mean: unclipped, a small weight on it made a wrong pose sure); the feature set and L2 of
   the highest AUROC of the TUNING pairs' emulated returns are kept.
3. Its map is the centred isotonic regression of success on the chosen score over those tuning
   returns, each protocol weighted the same (``--pooled-calibration``: each return the same):
   protocols whose poses are right at different rates for the same score share one map, and the
   protocol with the most tuning pairs would otherwise set it for all. The written verifier holds the kept verifier's confidence, calibration and consensus
   as its ``early_stop`` block, so cvsi's early stop (and with it every returned pose) is
   unchanged; ``res.confidence`` of cvsi is the new consensus map's.

With ``--returns R.jsonl ...`` (``examples/collect_returns.py``) instead of ``--cache``, step 1 is
not emulated: the rows are what the default RETURNED on each pair (one per pair, every pool
member's pick as it came, ``support_turns``' unrefined turns included), ``--train`` / ``--tune``
name their sets, and the scorer learns on the training pairs' returns.

The per-protocol and per-gap AUROC of the tuning returns, old and new, are printed. The reported
validation pairs are never used here.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from calibrate_auto import FEATURES, logistic_scorer  # noqa: E402
from selection_study import STUDY_POOL, load_cache, pick_consensus, terms_of  # noqa: E402

from regtool.verify import Verifier, fit_isotonic  # noqa: E402
from regtool.verify.render_compare import EXTENDED_TERM_NAMES  # noqa: E402
from regtool.verify.scoring import CONSENSUS_FEATURES, feature_matrix, verifier_from_dict  # noqa: E402

OVERLAP_TERM_NAMES = [f"{d}_{t}" for d in ("q2r", "r2q") for t in ("facing", "self_occluded")]
_PICK = list(CONSENSUS_FEATURES) + [f for f in FEATURES if f not in EXTENDED_TERM_NAMES]
FEATURE_SETS = {"consensus": list(CONSENSUS_FEATURES), "pick": _PICK,
                "no-overlap": _PICK + [f for f in EXTENDED_TERM_NAMES if f not in OVERLAP_TERM_NAMES],
                "extended": _PICK + list(EXTENDED_TERM_NAMES)}
GAP_BINS = ((0, 60), (60, 90), (90, 120), (120, 180.01))


def stop_above() -> float:
    from regtool.backends.cvsi import STOP_ABOVE

    return STOP_ABOVE


def returned_pick(rec: dict, verifier: Verifier, threshold: float) -> tuple[int, dict]:
    """(candidate index, consensus terms) of what the default cvsi returns on this record
    (module docstring, step 1)."""
    rule = lambda r: verifier.scorer(r["terms"])  # noqa: E731
    i, consensus = pick_consensus(rec, rule, [])
    if verifier.stop_probability(terms_of(rec, i), consensus) >= threshold:
        return i, consensus
    return pick_consensus(rec, rule, STUDY_POOL)


def pick_rows(recs, verifier: Verifier, features, mode: str, threshold: float):
    """(X (P, F) features of the picks, (P,) successes, per pick its record): ``mode`` "both"
    (learned-only and pooled pick of every record) or "returned" (the emulated return)."""
    rule = lambda r: verifier.scorer(r["terms"])  # noqa: E731
    X, ok, owners = [], [], []
    for r in recs:
        picks = ([pick_consensus(r, rule, pool) for pool in ([], STUDY_POOL)] if mode == "both"
                 else [returned_pick(r, verifier, threshold)])
        for i, consensus in picks:
            row = verifier.pick_features(terms_of(r, i), consensus)
            X.append(feature_matrix(row, features)[0])
            ok.append(bool(r["success"][i]))
            owners.append(r)
    return np.array(X, float), np.array(ok), owners


def returned_rows(recs, verifier: Verifier, features):
    """(X (P, F), (P,) successes, recs) of ``examples/collect_returns.py`` records: each pair's
    returned pose as the default returned it, its features as ``verifier`` computes them."""
    X = [feature_matrix(verifier.pick_features(r["terms"], r["terms"]), features)[0] for r in recs]
    return np.array(X, float), np.array([r["mssd_d"] < 0.1 for r in recs]), list(recs)


def read_returns(paths) -> dict:
    """JSON-lines files of collect_returns.py -> {set name: its records}."""
    sets = {}
    for path in paths:
        for line in Path(path).read_text().splitlines():
            r = json.loads(line)
            sets.setdefault(r["set"], []).append(r)
    return sets


def records(path) -> list[dict]:
    """A candidate cache's records, one per pair (the first, where collectors wrote a pair twice)."""
    seen, out = set(), []
    for r in load_cache(path):
        if r["pair_id"] not in seen:
            seen.add(r["pair_id"])
            out.append(r)
    return out


def read_gaps(data_dirs) -> dict:
    """pair_id -> rotation_deg from the pairs.json of each `regtool render` folder."""
    out = {}
    for d in data_dirs:
        for p in json.loads((Path(d) / "pairs.json").read_text())["pairs"]:
            out[p["pair_id"]] = float(p["rotation_deg"])
    return out


def breakdown(owners, scores, ok, gaps: dict) -> str:
    """AUROC per protocol group and, where gaps are known, per gap bin."""
    from regtool.eval.recalls import auroc

    cells = []
    groups = sorted({r["group"] for r in owners})
    for g in groups:
        m = np.array([r["group"] == g for r in owners])
        cells.append(f"{g} {auroc(scores[m], ok[m]):.3f} ({ok[m].sum()}/{m.sum()})")
    for lo, hi in GAP_BINS:
        m = np.array([gaps.get(r["pair_id"]) is not None and lo <= gaps[r["pair_id"]] < hi
                      and r["group"] == "real-reference" for r in owners])
        if m.any():
            cells.append(f"real-reference {lo}-{int(hi)} deg {auroc(scores[m], ok[m]):.3f} ({ok[m].sum()}/{m.sum()})")
    return "; ".join(cells)


def main(argv=None) -> int:
    from regtool.eval.recalls import auroc

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = ap.add_mutually_exclusive_group(required=True)
    source.add_argument("--cache", help="folder of selection_study.py candidate records (returns emulated)")
    source.add_argument("--returns", nargs="+", help="collect_returns.py records (the default's returns)")
    ap.add_argument("--train", nargs="+", required=True, help="record sets of TRAINING-object pairs")
    ap.add_argument("--tune", nargs="+", required=True, help="record sets of tuning pairs (validation objects)")
    ap.add_argument("--data-root", default=None, help="folder holding the rendered sets (their gaps for the breakdown)")
    ap.add_argument("--verifier", default="regtool/weights/verifier.json", help="the verifier whose poses are kept")
    ap.add_argument("--features", nargs="+", choices=list(FEATURE_SETS), default=list(FEATURE_SETS))
    ap.add_argument("--l2", type=float, nargs="+", default=[1.0, 10.0, 100.0])
    ap.add_argument("--clip", type=float, default=3.0,
                    help="standardised features clipped to +-this in the fit and at inference (0: not)")
    ap.add_argument("--pooled-calibration", action="store_true",
                    help="fit the map on the tuning returns as they come (default: each protocol weighted the same)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    a.clip = a.clip or None
    data = json.loads(Path(a.verifier).read_text())
    kept = verifier_from_dict(data)
    threshold = stop_above()
    if a.returns:
        sets = read_returns(a.returns)
        train = [r for n in a.train for r in sets[n]]
        tune = [r for n in a.tune for r in sets[n]]
        gaps = {r["pair_id"]: r["rotation_deg"] for r in train + tune}
        train_rows = lambda features: returned_rows(train, kept, features)  # noqa: E731
        tune_rows = lambda features: returned_rows(tune, kept, features)  # noqa: E731
        old = np.array([kept.probability_in_set(r["terms"], r["terms"]) for r in tune])
    else:
        cache = Path(a.cache)
        train = [r for n in a.train for r in records(cache / f"{n}.jsonl")]
        tune = [r for n in a.tune for r in records(cache / f"{n}.jsonl")]
        gaps = read_gaps([Path(a.data_root) / n for n in a.train + a.tune]) if a.data_root else {}
        train_rows = lambda features: pick_rows(train, kept, features, "both", threshold)  # noqa: E731
        tune_rows = lambda features: pick_rows(tune, kept, features, "returned", threshold)  # noqa: E731
        old = np.array([kept.probability_in_set(terms_of(r, i), c)
                        for r in tune for i, c in [returned_pick(r, kept, threshold)]])
    missing = sorted(set(EXTENDED_TERM_NAMES) - set(train[0]["terms"]))
    if "extended" in a.features and missing:
        raise SystemExit(f"the records lack {missing}: collect them again (selection_study.py --refresh-terms "
                         "--collect-only; collect_returns.py records every term)")
    # the kept verifier's own confidence of the tuning returns
    _, ok_tune, owners = tune_rows(["confidence_score"])
    summary = {"kept": {"auroc": auroc(old, ok_tune)}}
    print(f"kept verifier: AUROC of the {len(ok_tune)} tuning returns {auroc(old, ok_tune):.3f}: "
          + breakdown(owners, old, ok_tune, gaps))
    best = None
    for name in a.features:
        features = FEATURE_SETS[name]
        X, ok, _ = train_rows(features)
        X_tune, _, _ = tune_rows(features)
        for l2 in a.l2:
            scorer = logistic_scorer(X, ok, features, l2, a.clip)
            score = scorer.linear({f: X_tune[:, k] for k, f in enumerate(features)})
            value = auroc(score, ok_tune)
            summary[f"{name}, l2 {l2:g}"] = {"auroc": value}
            print(f"{name}, l2 {l2:g} ({len(ok)} training picks): tuning AUROC {value:.3f}: "
                  + breakdown(owners, score, ok_tune, gaps))
            if best is None or value > best[0]:
                best = (value, f"{name}, l2 {l2:g}", scorer, score)
    value, chosen, scorer, score = best
    groups = np.array([r["group"] for r in owners])
    weights = None
    if not a.pooled_calibration:        # each protocol counts the same, whatever its number of pairs
        weights = np.array([1.0 / np.mean(groups == g) for g in groups])
    calibration = fit_isotonic(score, ok_tune, centred=True, weights=weights)
    out = dict(data)
    out["early_stop"] = data.get("early_stop") or {k: data[k] for k in ("confidence", "calibration", "consensus")
                                                   if k in data}
    out["consensus"] = {"scorer": scorer.to_dict(), "calibration": calibration.to_dict()}
    out["consensus_refit"] = {"chosen": chosen, "clip": a.clip, "rows": "returned" if a.returns else "emulated returns",
                              "trained_on": list(a.train), "calibrated_on": list(a.tune),
                              "calibration_weights": "pooled" if a.pooled_calibration else "each protocol the same",
                              "n_tuning_returns": int(len(ok_tune)), "tuning": summary,
                              "early_stop": "the kept verifier's confidence, calibration and consensus: same poses"}
    verifier_from_dict(out)          # loads
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(f"chose {chosen} (tuning AUROC {value:.3f} against {summary['kept']['auroc']:.3f}); wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
