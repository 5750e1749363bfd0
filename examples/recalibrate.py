"""Refit the verifier's maps from score to P(MSSD < 0.1 d) on what each method returns now.

    python examples/recalibrate.py --data T/tune_vp T/tune_ch T/tune_rl --cache reports/recal \
        [--methods cvsi vfm_fpfh ppf fpfh_ransac fpfh_fgr] [--verifier V.json] [--out V.json] [--weights W.pt]

For every pair of the TUNING folders (validation objects, never the reported pairs) each method
registers the query as a user calls it, and each returned pose gives one (score, success = MSSD <
0.1 d) example, the score read where ``res.confidence`` reads it:

- ``cvsi``: the two kinds of pose the default returns (its early stop returns the learned-only
  pick when that pick's probability is high enough, else the pooled one), so cvsi runs with its
  pool always on (``stop_above=None``) and learned-only (``pool=None``); the score is the pick's
  consensus score (``res.info["verification"]["consensus_score"]``), and its map becomes the
  verifier's consensus calibration;
- every other method: the returned pose's confidence score (``...["confidence_score"]``), and its
  map becomes that method's own calibration (``Verifier.method_calibrations``).

Each map is the centred isotonic regression of success on the score (``fit_isotonic(centred=True)``:
strictly increasing between the lowest and the highest block, so distinct scores keep their
order). The scorers, the selection and the shared calibration stay as they were. Examples are
cached per folder and method in ``--cache`` (resumable, for one ``--verifier``; ``--collect-only``
lets several processes collect different folders). Rerun whenever what a method returns or the
scorers change.

``--fit-consensus-on TRAIN_FOLDERS`` first refits the consensus scorer itself on cvsi's returned
picks of pairs of TRAINING objects (the scorer of ``calibrate_auto.py`` learns on offline picks of
unrefined candidates; these are the refined picks ``res.confidence`` sees), each feature set of
``calibrate_auto.CONSENSUS_FEATURE_SETS`` at L2 weights 1, 10 and 100, and keeps the one of the
highest AUROC on the tuning picks where it beats the current scorer.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from regtool.verify.scoring import DEFAULT_VERIFIER

CVSI_MODES = {"pooled": {"stop_above": None}, "learned": {"pool": None}}


def runs_of(method: str) -> dict:
    """method -> {run name: register options}: cvsi's two kinds of returned pose, else the method as is."""
    return {f"cvsi_{mode}": options for mode, options in CVSI_MODES.items()} if method == "cvsi" else {method: {}}


def examples(pairs, method: str, options: dict, verifier_path: Path, weights=None) -> list[dict]:
    """Register each pair with ``method`` and ``options`` -> [{pair_id, score, verification,
    success}] of the returned poses (the score as ``res.confidence`` maps it, and every term
    ``res.info["verification"]`` holds; pairs with no such score are left out)."""
    import regtool
    from regtool.eval.bench import pose_errors

    key = "consensus_score" if method == "cvsi" else "confidence_score"
    extra = {"weights": weights} if method == "cvsi" and weights else {}
    out = []
    for pair in pairs:
        res = regtool.register(pair.query, pair.ref, method=method, verifier=str(verifier_path), **extra, **options)
        score = res.info.get("verification", {}).get(key)
        if score is None or "failure" in res.info:
            continue
        errors = pose_errors(np.linalg.inv(res.transformation) @ np.asarray(pair.T_ref_m2c, float), pair, None, None)
        out.append({"pair_id": pair.pair_id, "score": float(score), "verification": res.info["verification"],
                    "success": bool(errors["mssd"] is not None and errors["mssd"] < 0.1 * pair.diameter)})
    return out


def collect(folder: str, run: str, method: str, options: dict, cache: Path, verifier_path: Path, weights) -> list[dict]:
    from regtool.data.pairs import load_pairs

    path = cache / f"{Path(folder).name}__{run}.jsonl"
    if path.is_file():
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    rows = examples(load_pairs(folder), method, options, verifier_path, weights)
    cache.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return rows


def row_terms(row: dict) -> dict:
    """One example's verification terms -> {name: (1,)}, what a scorer reads."""
    return {k: np.array([float(x)]) for k, x in row["verification"].items() if isinstance(x, (int, float))}


def fit_consensus(a, data: dict):
    """The consensus scorer refitted on what cvsi returns: logistic regression of success on the
    returned picks of the --fit-consensus-on folders (both kinds of pick), for each feature set of
    ``calibrate_auto.CONSENSUS_FEATURE_SETS`` and each L2 weight; the one of the highest AUROC on
    the --data folders' picks, or None where the current scorer is at least as good there."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from calibrate_auto import CONSENSUS_FEATURE_SETS, logistic_scorer

    from regtool.eval.recalls import auroc
    from regtool.verify.scoring import feature_matrix

    def rows_of(folders):
        return [r for f in folders for run, options in runs_of("cvsi").items()
                for r in collect(f, run, "cvsi", options, a.cache, a.verifier, a.weights)]

    train, tune = rows_of(a.fit_consensus_on), rows_of(a.data)
    ok_train = np.array([r["success"] for r in train])
    ok_tune = np.array([r["success"] for r in tune], bool)
    best_name, best_auroc, best = "current", auroc([r["score"] for r in tune], ok_tune), None
    print(f"consensus current: AUROC of the {len(tune)} tuning picks {best_auroc:.3f}")
    for name, features in CONSENSUS_FEATURE_SETS.items():
        X = np.concatenate([feature_matrix(row_terms(r), features) for r in train])
        for l2 in (1.0, 10.0, 100.0):
            scorer = logistic_scorer(X, ok_train, features, l2)
            value = auroc([scorer.linear(row_terms(r))[0] for r in tune], ok_tune)
            print(f"consensus {name}, l2 {l2:g}, fitted on {len(train)} returned picks: AUROC of the tuning picks {value:.3f}")
            if value > best_auroc:
                best_name, best_auroc, best = f"{name}, l2 {l2:g}", value, scorer
    print(f"consensus scorer: {best_name}")
    data["consensus_fitted_on"] = {"folders": list(a.fit_consensus_on), "chosen": best_name}
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", nargs="+", required=True, help="tuning folders written by `regtool render`")
    ap.add_argument("--cache", type=Path, required=True, help="folder for the examples (resumable)")
    ap.add_argument("--methods", nargs="+", default=["cvsi", "vfm_fpfh", "ppf", "fpfh_ransac", "fpfh_fgr"])
    ap.add_argument("--verifier", type=Path, default=DEFAULT_VERIFIER, help="the verifier JSON to start from")
    ap.add_argument("--out", type=Path, default=DEFAULT_VERIFIER)
    ap.add_argument("--weights", default=None, help="cvsi checkpoint or shipped name (default: the default weights)")
    ap.add_argument("--collect-only", action="store_true")
    ap.add_argument("--fit-consensus-on", nargs="+", default=None, metavar="TRAIN_FOLDER",
                    help="first refit the consensus scorer on cvsi's returned picks of these TRAINING-object "
                         "folders (feature set and L2 chosen by AUROC on the --data picks)")
    a = ap.parse_args(argv)

    from regtool.eval.recalls import auroc, reliability
    from regtool.verify import fit_isotonic

    data = json.loads(a.verifier.read_text())
    if "cvsi" in a.methods and "consensus" not in data:
        raise SystemExit(f"{a.verifier} has no consensus scorer to recalibrate")
    consensus_fit = None
    if a.fit_consensus_on:
        consensus_fit = fit_consensus(a, data)
        if consensus_fit is not None:
            data["consensus"]["scorer"] = consensus_fit.to_dict()
            a.verifier = a.cache / "verifier_with_consensus.json"
            a.verifier.write_text(json.dumps(data, indent=1))
    maps = {}
    for method in a.methods:
        rows = []
        for folder in a.data:
            for run, options in runs_of(method).items():
                got = collect(folder, run, method, options, a.cache, a.verifier, a.weights)
                print(f"{folder} {run}: {len(got)} poses, {sum(r['success'] for r in got)} right", flush=True)
                rows += got
        if a.collect_only:
            continue
        if method == "cvsi" and consensus_fit is not None:     # the rows' scores are the old scorer's
            for r in rows:
                r["score"] = float(consensus_fit.linear(row_terms(r))[0])
        scores = np.array([r["score"] for r in rows])
        ok = np.array([r["success"] for r in rows], bool)
        maps[method] = fit_isotonic(scores, ok, centred=True)
        ece = reliability(np.asarray(maps[method](scores), float), ok)["ece"]
        print(f"{method}: {len(ok)} tuning poses, success {ok.mean():.2f}, AUROC of the score {auroc(scores, ok):.3f}, "
              f"ECE after {ece:.3f} (in-sample)")
    if a.collect_only:
        return 0
    if "cvsi" in maps:
        data["consensus"]["calibration"] = maps.pop("cvsi").to_dict()
    data["method_calibration"] = {**data.get("method_calibration", {}), **{m: c.to_dict() for m, c in maps.items()}}
    data["recalibrated_on"] = {"folders": [str(f) for f in a.data], "methods": list(a.methods),
                               "cvsi_runs": "stop_above=None and pool=None, as shipped otherwise; centred isotonic"}
    a.out.write_text(json.dumps(data, indent=1))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
