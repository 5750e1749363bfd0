"""How method cvsi should pick its pose among candidates: every candidate of every pair, scored
offline against the ground truth.

    python examples/selection_study.py --data reports/val/data/mild reports/val/data/tune_ch \
        [--weights W.pt] [--verify 32]

Per pair, cvsi runs once with all four pool backends; its info holds every candidate (the learned
hypotheses, then vfm_fpfh, ppf, fpfh_ransac, fpfh_fgr) with its selection scores. Each candidate is
also scored by fitness and coverage at 1, 2 and 5% of the reference extent, and by its
ground-truth per-pair AR ((MSSD recall + MSPD recall) / 2). The table gives, per pool and rule, the
mean AR (%) of the candidate each rule picks, per protocol; "oracle" picks by the ground truth.
Use it on tuning pairs only: choosing a rule on the reported pairs would overstate it.
"""
import argparse

import numpy as np

import regtool
from regtool.api import FitScorer
from regtool.data.pairs import load_pairs
from regtool.eval.bench import group_of, pose_errors
from regtool.eval.compare import pair_ar
from regtool.geometry.se3 import invert_transform
from regtool.preprocess import prepare_pair

POOL = ["vfm_fpfh", "ppf", "fpfh_ransac", "fpfh_fgr"]
POOLS = [[], ["vfm_fpfh"], ["ppf"], ["vfm_fpfh", "ppf"], POOL]


def candidates_of(pair, weights, verify):
    """One pair -> dict of (K,) arrays (names, ar, fitness/coverage at several distances, agreement)."""
    res = regtool.register(pair.query, pair.ref, method="cvsi", weights=weights, verify=verify, pool=POOL)
    names, Ts = res.info["selection_candidates"], np.array(res.info["selection_poses"])
    scores = {k: np.array(v) for k, v in res.info["selection_scores"].items()}
    q, r = prepare_pair(pair.query, pair.ref)
    for rel in (0.01, 0.02, 0.05):
        scorer = FitScorer(q, r, rel * r.extent, max_points=1000)
        scores[f"fitness@{rel:g}"], scores[f"coverage@{rel:g}"] = scorer.fitness_many(Ts), scorer.coverage_many(Ts)
    record = {"diameter": pair.diameter, "image_width": pair.query.width}
    ar = [pair_ar({**record, "errors": pose_errors(invert_transform(T) @ pair.T_ref_m2c, pair)}) for T in Ts]
    return {"names": names, "ar": np.array(ar), "group": group_of(pair), **scores}


RULES = {
    "fitness@0.03": lambda c: c["fitness"],
    "fitness@0.01": lambda c: c["fitness@0.01"],
    "fitness@0.02": lambda c: c["fitness@0.02"],
    "fitness@0.05": lambda c: c["fitness@0.05"],
    "coverage@0.03": lambda c: c["coverage"],
    "fitness+coverage": lambda c: c["fitness"] + c["coverage"],
    "agreement": lambda c: c["agreement"],
    "fitness+agreement": lambda c: c["fitness"] + c["agreement"],
    "fitness+coverage+0.5 agreement": lambda c: c["fitness"] + c["coverage"] + 0.5 * c["agreement"],
    "fitness+coverage+agreement (cvsi)": lambda c: c["total"],
    "fitness+coverage+2 agreement": lambda c: c["fitness"] + c["coverage"] + 2 * c["agreement"],
    "fitness+coverage@0.01+agreement": lambda c: c["fitness@0.01"] + c["coverage@0.01"] + c["agreement"],
    "fitness+coverage@0.05+agreement": lambda c: c["fitness@0.05"] + c["coverage@0.05"] + c["agreement"],
}


def table(cands, pool):
    groups = sorted({c["group"] for c in cands})
    rows = []
    for rule, fn in [("oracle", lambda c: c["ar"]), *RULES.items()]:
        per = {g: [] for g in groups}
        for c in cands:
            keep = np.array([n.startswith("learned_") or n in pool for n in c["names"]])
            score = np.where(keep, fn(c), -np.inf)
            per[c["group"]].append(c["ar"][int(np.argmax(score))])
        rows.append(f"| {rule} | " + " | ".join(f"{100 * np.mean(per[g]):.1f}" for g in groups) + " |")
    head = f"pool {pool or 'none'}\n\n| rule | " + " | ".join(groups) + " |\n|---|" + "---|" * len(groups)
    return "\n".join([head, *rows])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True, help="folders written by `regtool render`")
    ap.add_argument("--weights", default=None, help="cvsi checkpoint (default: the shipped weights)")
    ap.add_argument("--verify", type=int, default=32)
    args = ap.parse_args()
    cands = []
    for data in args.data:
        for pair in load_pairs(data):
            cands.append(candidates_of(pair, args.weights, args.verify))
    for pool in POOLS:
        print(table(cands, pool), end="\n\n")


if __name__ == "__main__":
    main()
