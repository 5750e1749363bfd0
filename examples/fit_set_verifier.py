"""Fit the reference-set verifier (``regtool.verify.set_scoring``) and compare it with the noisy-or pick.

    # tuning: candidates of rendered K-reference sets of validation objects 40-99 (none of them in
    # a reported set), registered with the noisy-or pick (no set verifier)
    python examples/fit_set_verifier.py collect --k 2 --pairs 150 --seed 600 --first-object 40 --objects 60 --out reports/setfit/tune_k2.jsonl
    python examples/fit_set_verifier.py collect --k 4 --pairs 100 --seed 601 --first-object 40 --objects 60 --out reports/setfit/tune_k4.jsonl
    python examples/fit_set_verifier.py fit --data reports/setfit/tune_k2.jsonl,reports/setfit/tune_k4.jsonl --out regtool/weights/verifier_set.json
    # held-out: the ref-set-K objects (validation 0-9), fresh seeds, the same candidates picked both ways
    python examples/fit_set_verifier.py collect --k 2 --pairs 120 --seed 610 --objects 10 --out reports/setfit/val_k2.jsonl
    python examples/fit_set_verifier.py compare --data reports/setfit/val_k2.jsonl --verifier regtool/weights/verifier_set.json

``collect`` registers each pair (default ``cvsi``) against its set with ``set_verifier=None`` and
writes one JSON line per pair: every competing candidate's set features, its (AR_MSSD+AR_MSPD)/2
and whether MSSD < 0.1 d, and the candidate the noisy-or picked. It appends and skips pairs already
in the file (resumable). ``fit``: the logistic regression of success on the candidates' features
(each pair's candidates weigh as much as one pair), then the centred isotonic map of the score of
the pose the set returns in each pair to its success; the score picks that pose (``picks``) only
where its picks score a higher mean AR on these pairs than the noisy-or's. ``compare``: on the
same candidates, the noisy-or pick against the set verifier's (paired bootstrap of AR), and the
AUROC and ECE of the old confidence (the pick's highest per-reference probability) against the new.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))     # calibrate_auto's logistic fit

CANDIDATE_POINTS = 300     # model points per candidate's errors (objects with many symmetries are slow)


def _candidate_scores(T_obj_q: np.ndarray, pair, n_points: int | None = None) -> tuple[float, bool]:
    """(AR_MSSD+AR_MSPD)/2 and MSSD < 0.1 d of a query object pose, on n_points evenly chosen
    model points (None: all, as regtool bench scores the returned pose)."""
    from regtool.eval import metrics
    from regtool.eval.compare import pair_ar

    pts = pair.model_points
    if n_points is not None and len(pts) > n_points:
        pts = pts[np.linspace(0, len(pts) - 1, n_points).astype(int)]
    mssd = metrics.mssd(T_obj_q, pair.T_query_m2c, pts, pair.symmetries)
    mspd = metrics.mspd(T_obj_q, pair.T_query_m2c, pts, pair.query.K, pair.symmetries)
    record = {"errors": {"mssd": mssd, "mspd": mspd}, "diameter": pair.diameter, "image_width": pair.query.width}
    return pair_ar(record), bool(mssd < 0.1 * pair.diameter)


def collect(K: int, n_pairs: int, seed: int, split: str, n_objects: int, first_object: int, out: str,
            method: str = "cvsi") -> Path:
    import regtool
    from regtool.data.reference_sets import reference_set_pairs

    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    done = {json.loads(line)["pair_id"] for line in out_path.read_text().splitlines()} if out_path.exists() else set()
    pairs = reference_set_pairs(K, n_pairs, seed=seed, split=split, n_objects=n_objects, first_object=first_object)
    for pair in pairs:
        if pair.pair_id in done:
            continue
        refs = pair.meta["references"]
        reference_set = regtool.prepare_reference([o for o, _ in refs], poses=[T for _, T in refs], set_verifier=None,
                                                  stop_above=None, order=None)    # every reference runs, as fitted
        res = regtool.register(pair.query, reference_set, method=method)
        row = {"pair_id": pair.pair_id, "K": K, "split": split, "gaps_deg": pair.meta["gaps_deg"],
               "seconds": float(res.timings.get("total", 0.0))}
        returned = _candidate_scores(res.object_pose, pair)
        row.update(returned_ar=returned[0], returned_right=returned[1],
                   returned_confidence=float(res.confidence))
        if "set_candidate_features" in res.info:
            poses = res.info["set_candidate_poses"]
            scores = [_candidate_scores(T, pair, CANDIDATE_POINTS) for T in poses]
            row.update(features=np.asarray(res.info["set_candidate_features"]).tolist(),
                       probabilities=np.asarray(res.info["set_candidate_probabilities"]).tolist(),
                       ar=[s[0] for s in scores], right=[s[1] for s in scores],
                       pick=int(np.flatnonzero(np.all(np.isclose(poses, res.object_pose), axis=(1, 2)))[0]))
        with out_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        print(f"{pair.pair_id}: returned AR {returned[0]:.2f} right {returned[1]} "
              f"({len(row.get('ar', []))} candidates) {row['seconds']:.2f} s", flush=True)
    return out_path


def read_rows(data: str) -> list[dict]:
    rows = []
    for path in data.split(","):
        rows += [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    return rows


def fit(data: str, out: str, l2: float = 1.0) -> dict:
    from calibrate_auto import fit_logistic

    from regtool.verify.calibration import fit_isotonic
    from regtool.verify.set_scoring import SetVerifier

    rows = [r for r in read_rows(data) if "features" in r]
    X = np.concatenate([np.asarray(r["features"]) for r in rows])
    y = np.concatenate([np.asarray(r["right"], float) for r in rows])
    # each pair's candidates together weigh as one pair
    weights = np.concatenate([np.full(len(r["right"]), 1.0 / len(r["right"])) for r in rows])
    mean, std = X.mean(axis=0), np.maximum(X.std(axis=0), 1e-6)
    z = (X - mean) / std
    w, b = fit_logistic(z, y, l2, weights=weights)
    pair_scores = [((np.asarray(r["features"]) - mean) / std) @ w + b for r in rows]
    own_picks = [int(np.argmax(s)) for s in pair_scores]
    ar_own = float(np.mean([r["ar"][p] for r, p in zip(rows, own_picks)]))
    ar_noisy_or = float(np.mean([r["ar"][r["pick"]] for r in rows]))
    picks_by_score = ar_own > ar_noisy_or          # the pick that scored higher on these tuning pairs
    returned = own_picks if picks_by_score else [r["pick"] for r in rows]
    calibration = fit_isotonic([float(s[p]) for s, p in zip(pair_scores, returned)],
                               [bool(r["right"][p]) for r, p in zip(rows, returned)], centred=True).compact()
    sources = sorted({r["pair_id"].rsplit("_", 1)[0] for r in rows})     # e.g. ref-set-2_600: protocol and seed
    described = ", ".join(f"{src} ({sum(r['pair_id'].startswith(src + '_') for r in rows)})" for src in sources)
    verifier = SetVerifier(mean, std, w, b, calibration, fitted_on=f"{len(rows)} pairs: {described}", picks=picks_by_score)
    verifier.save(out)
    summary = {"pairs": len(rows), "candidates": len(y), "weights": dict(zip(verifier.to_dict()["features"], w.round(3).tolist())),
               "tuning_AR_noisy_or_pick": 100 * ar_noisy_or, "tuning_AR_score_pick": 100 * ar_own, "picks": picks_by_score}
    print(json.dumps(summary, indent=1))
    return summary


def compare(data: str, verifier_path: str) -> dict:
    from regtool.eval.compare import paired_bootstrap
    from regtool.eval.recalls import auroc, calibrated_ece, reliability
    from regtool.verify.set_scoring import load_set_verifier

    verifier = load_set_verifier(verifier_path)
    rows = read_rows(data)
    old_ar, new_ar, old_conf, new_conf, old_ok, new_ok, gaps = [], [], [], [], [], [], []
    for r in rows:
        gaps.append(min(r["gaps_deg"]))
        if "features" not in r:      # one reference ran (or none worked): nothing to choose between
            for lst, v in ((old_ar, r["returned_ar"]), (new_ar, r["returned_ar"]), (old_conf, r["returned_confidence"]),
                           (new_conf, r["returned_confidence"]), (old_ok, r["returned_right"]), (new_ok, r["returned_right"])):
                lst.append(v)
            continue
        X = np.asarray(r["features"])
        score = verifier.score(X)
        pick = int(np.argmax(score)) if verifier.picks else r["pick"]
        old_ar.append(r["ar"][r["pick"]])
        new_ar.append(r["ar"][pick])
        old_conf.append(max(r["probabilities"][r["pick"]]))
        new_conf.append(float(verifier.probability(score[pick])))
        old_ok.append(r["right"][r["pick"]])
        new_ok.append(r["right"][pick])
    old_ar, new_ar = 100 * np.asarray(old_ar), 100 * np.asarray(new_ar)
    diff = paired_bootstrap(old_ar, new_ar)       # diff: set verifier minus noisy-or
    out = {"pairs": len(rows), "AR_noisy_or": float(old_ar.mean()), "AR_set_verifier": float(new_ar.mean()),
           "difference": diff}
    for name, conf, ok in (("noisy_or", old_conf, old_ok), ("set_verifier", new_conf, new_ok)):
        conf, ok = np.asarray(conf, float), np.asarray(ok, bool)
        out[f"auroc_{name}"] = auroc(conf, ok)
        out[f"ece_{name}"] = reliability(conf, ok)["ece"]
        out[f"ece_floor_{name}"] = calibrated_ece(conf, draws=500)["mean"]
        out[f"right_{name}"] = float(ok.mean())
    gaps = np.asarray(gaps)
    out["bins"] = {f"{lo}-{hi}": {"n": int(m.sum()), "noisy_or": float(old_ar[m].mean()), "set_verifier": float(new_ar[m].mean())}
                   for lo, hi in ((0, 60), (60, 90), (90, 120), (120, 180))
                   for m in [(gaps >= lo) & (gaps < hi)] if m.any()}
    print(json.dumps(out, indent=1, default=float))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--k", type=int, required=True)
    c.add_argument("--pairs", type=int, required=True)
    c.add_argument("--seed", type=int, required=True)
    c.add_argument("--split", default="val", choices=("train", "val"))
    c.add_argument("--objects", type=int, default=60)
    c.add_argument("--first-object", type=int, default=0, help="index of the first object of the split")
    c.add_argument("--method", default="cvsi")
    c.add_argument("--out", required=True)
    f = sub.add_parser("fit")
    f.add_argument("--data", required=True, help="comma-separated collect files of the tuning sets")
    f.add_argument("--out", required=True)
    f.add_argument("--l2", type=float, default=1.0)
    m = sub.add_parser("compare")
    m.add_argument("--data", required=True, help="comma-separated collect files of held-out sets")
    m.add_argument("--verifier", required=True)
    args = ap.parse_args(argv)
    if args.command == "collect":
        collect(args.k, args.pairs, args.seed, args.split, args.objects, args.first_object, args.out, args.method)
    elif args.command == "fit":
        fit(args.data, args.out, args.l2)
    else:
        compare(args.data, args.verifier)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
