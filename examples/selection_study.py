"""How method cvsi should pick its pose among candidates, and how well the verifier knows a right
pose: every candidate of every pair, scored offline against the ground truth.

    python examples/selection_study.py --data DATA/vp DATA/ch --cache reports/cands [--weights W.pt]

Step 1 (``collect``, cached in ``--cache``, resumes): per pair, cvsi runs once with all four pool
backends and no early stop; its info holds every candidate (refined where cvsi refined it before
its pick): the learned hypotheses, then vfm_fpfh, ppf, fpfh_ransac and fpfh_fgr (a pool
backend's pose is what that method returns alone, unless cvsi refined it), with the fitness /
coverage at 3%. Each candidate gets its ground-truth per-pair AR
((MSSD recall + MSPD recall) / 2) and success (MSSD < 0.1 d). ``--pool-from OTHER_CACHE``: the model
runs learned-only and the (training-free) pool candidates come from another model's records of
the same pairs. Step 2: the verifier's terms of every candidate (``regtool.verify.PoseVerifier``,
cached too, with the query points and reference extent that the consensus terms need). Step 3,
the tables, per protocol:
- selection: mean AR (%) of the candidate each rule picks, learned-only and pooled (vfm_fpfh +
  ppf: cvsi's default pool less support_turns, STUDY_POOL), the share of the oracle gap each rule
  closes, and the paired bootstrap CI of (verifier - current rule); the current rule is
  ``--baseline-verifier``'s pick (without it, cvsi's first rule, fitness + coverage);
- confidence: AUROC (success = MSSD < 0.1 d) of the calibrated verifier probability of each
  method's own pose (cvsi default, cvsi learned-only, the pool backends, auto emulated from the
  candidates) and the ECE of that probability.
Choose rules on tuning pairs only: choosing on the reported pairs would overstate them.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

POOL = ["vfm_fpfh", "ppf", "fpfh_ransac", "fpfh_fgr"]
# cvsi's pool as the candidate records hold it: the default's pool (regtool.backends.cvsi.DEFAULT_POOL)
# also has support_turns, whose poses these records do not collect
STUDY_POOL = ["vfm_fpfh", "ppf"]
SUCCESS_MSSD_FRACTION = 0.1


# ----------------------------------------------------------------------------- collection
def candidates_of(pair, weights, verify: int = 32, pool_record: dict | None = None) -> dict:
    """One pair -> JSON-ready record of its cvsi candidates with ground-truth scores.
    ``pool_record``: this pair's record from another model's cache: the model then runs
    learned-only and the pool candidates (training-free, the same for every model) are taken from
    that record, with its ground-truth scores."""
    import regtool
    from regtool.eval.bench import group_of
    from regtool.eval.compare import pair_ar

    pool = None if pool_record is not None else POOL
    # stop_above=None: the pool runs on every pair (the default's early stop would skip it where the
    # learned pick looks sure, and leave those pairs without pool candidates)
    res = regtool.register(pair.query, pair.ref, method="cvsi", weights=weights, verify=verify, pool=pool,
                           stop_above=None)
    names, Ts = res.info["selection_candidates"], np.array(res.info["selection_poses"])
    sel = res.info["selection_scores"]
    record = {"diameter": float(pair.diameter), "image_width": int(pair.query.width)}
    mssd, mspd = candidate_errors(Ts, pair)
    ar = [pair_ar({**record, "errors": {"mssd": a, "mspd": b}}) for a, b in zip(mssd, mspd)]
    out = {"pair_id": pair.pair_id, "group": group_of(pair), "obj_id": str(pair.obj_id), **record,
           "names": names, "poses": Ts.tolist(), "ar": ar, "mssd": mssd,
           "fitness": sel["fitness"], "coverage": sel["coverage"],
           "cvsi_seconds": float(res.timings["total"]),
           "pool_seconds": {k: float(v) for k, v in res.timings.items() if k.startswith("pool")}}
    if pool_record is not None:
        keep = [k for k, n in enumerate(pool_record["names"]) if not n.startswith("learned_")]
        for key in ("names", "poses", "ar", "mssd", "fitness", "coverage"):
            out[key] = list(out[key]) + [pool_record[key][k] for k in keep]
        out["pool_seconds"] = pool_record["pool_seconds"]
    return out


def candidate_errors(Ts: np.ndarray, pair, n_coarse: int = 100, n_refine: int = 64) -> tuple[list, list]:
    """MSSD (m) and MSPD (px) of each candidate T_ref_from_query (K, 4, 4) against the pair's
    ground truth, as ``regtool.eval.metrics.mssd`` / ``mspd`` define them (min over symmetries of
    the max over model points). Objects with a continuous symmetry have thousands of symmetries:
    each candidate's max is first taken over ``n_coarse`` evenly spaced model points for every
    symmetry, then exactly over all points for the ``n_refine`` symmetries of smallest coarse max
    (the coarse max never exceeds the exact one, so the result is exact unless more than
    n_refine symmetries beat the best one on the subset only)."""
    from regtool.eval.metrics import as_symmetries, project
    from regtool.geometry.se3 import invert_transform, transform_points

    pts = np.asarray(pair.model_points, float)
    sub = pts[np.linspace(0, len(pts) - 1, min(n_coarse, len(pts))).round().astype(int)]
    syms = as_symmetries(pair.symmetries)
    T_gt = np.asarray(pair.T_query_m2c, float)
    K = pair.query.K
    sym_sub = (np.einsum("sij,mj->smi", syms[:, :3, :3], sub) + syms[:, None, :3, 3]).astype(np.float32)
    cam_sub = sym_sub @ T_gt[:3, :3].T.astype(np.float32) + T_gt[:3, 3].astype(np.float32)
    uv_sub = cam_sub @ K.T.astype(np.float32)
    uv_sub = uv_sub[..., :2] / uv_sub[..., 2:3]
    mssd, mspd = [], []
    for T in Ts:
        T_est = invert_transform(T) @ pair.T_ref_m2c
        A = invert_transform(T_gt) @ T_est                  # distances in the model frame
        a_sub = transform_points(A, sub).astype(np.float32)
        coarse = np.linalg.norm(a_sub[None] - sym_sub, axis=2).max(axis=1)
        best = np.argsort(coarse)[:n_refine]
        a_all = transform_points(A, pts)
        mssd.append(min(float(np.linalg.norm(a_all - transform_points(syms[i], pts), axis=1).max()) for i in best))
        uv_est_sub = project(transform_points(T_est, sub), K).astype(np.float32)
        coarse = np.linalg.norm(uv_est_sub[None] - uv_sub, axis=2).max(axis=1)
        best = np.argsort(coarse)[:n_refine]
        uv_est = project(transform_points(T_est, pts), K)
        mspd.append(min(float(np.linalg.norm(uv_est - project(transform_points(T_gt @ syms[i], pts), K), axis=1).max())
                        for i in best))
    return mssd, mspd


def collect(data: str, cache: Path, weights=None, verify: int = 32, n_pairs: int | None = None,
            pool_from: Path | None = None) -> list[dict]:
    """Records of every pair in ``data`` (a `regtool render` folder), cached in cache/NAME.jsonl,
    each with its verifier terms (``terms``); resumes where it stopped. ``pool_from``: a cache
    folder of another model whose pool candidates are reused (``candidates_of``)."""
    from tqdm import tqdm

    from regtool.data.pairs import load_pairs
    from regtool.preprocess import prepare_pair
    from regtool.verify import PoseVerifier

    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"{Path(data).name}.jsonl"
    done = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                done[r["pair_id"]] = r
    pairs = load_pairs(data, n_pairs)
    pool_records = {}
    if pool_from is not None:
        pool_records = {json.loads(line)["pair_id"]: json.loads(line)
                        for line in (Path(pool_from) / path.name).read_text().splitlines() if line.strip()}
    with path.open("a") as f:
        for pair in tqdm(pairs, desc=f"candidates {Path(data).name}"):
            if pair.pair_id in done:
                continue
            if pool_from is not None and pair.pair_id not in pool_records:
                raise SystemExit(f"{pair.pair_id}: not in {pool_from / path.name} (--pool-from)")
            rec = candidates_of(pair, weights, verify, pool_records.get(pair.pair_id))
            q, r = prepare_pair(pair.query, pair.ref)
            rec["terms"] = {k: v.tolist() for k, v in PoseVerifier(q, r).terms(np.array(rec["poses"])).items()}
            rec.update(view_geometry(q, r))
            done[pair.pair_id] = rec
            f.write(json.dumps(rec) + "\n")
            f.flush()
    return [done[p.pair_id] for p in pairs]


def view_geometry(query_view, ref_view) -> dict:
    """What the consensus terms need of a pair (``regtool.verify.consensus``): the query points
    that measure pose displacement (query camera, m) and the reference extent (m)."""
    from regtool.verify.consensus import SAMPLE_POINTS
    from regtool.geometry.sampling import even_indices

    pts = query_view.points[even_indices(len(query_view.points), SAMPLE_POINTS)]
    return {"query_points": np.round(pts, 6).tolist(), "ref_extent": float(ref_view.extent)}


def refresh_terms(data: str, cache: Path, n_pairs: int | None = None):
    """Recompute the verifier terms of every cached candidate of ``data`` (after the verifier
    changed; the candidates and their ground-truth scores stay)."""
    from regtool.data.pairs import load_pairs
    from regtool.preprocess import prepare_pair
    from regtool.verify import PoseVerifier

    path = cache / f"{Path(data).name}.jsonl"
    recs = {json.loads(line)["pair_id"]: json.loads(line) for line in path.read_text().splitlines() if line.strip()}
    lines = []
    for pair in load_pairs(data, n_pairs):
        if pair.pair_id not in recs:
            continue
        rec = recs[pair.pair_id]
        q, r = prepare_pair(pair.query, pair.ref)
        rec["terms"] = {k: v.tolist() for k, v in PoseVerifier(q, r).terms(np.array(rec["poses"])).items()}
        rec.update(view_geometry(q, r))
        lines.append(json.dumps(rec))
    path.write_text("\n".join(lines) + "\n")


def load_cache(path) -> list[dict]:
    """cache/NAME.jsonl -> its records, with numpy arrays."""
    out = []
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        r = json.loads(line)
        for k in ("ar", "mssd", "fitness", "coverage"):
            r[k] = np.asarray(r[k], float)
        r["poses"] = np.asarray(r["poses"], float)
        if "query_points" in r:
            r["query_points"] = np.asarray(r["query_points"], float).reshape(-1, 3)
        r["terms"] = {k: np.asarray(v, float) for k, v in r["terms"].items()}
        r["success"] = r["mssd"] < SUCCESS_MSSD_FRACTION * r["diameter"]
        out.append(r)
    return out


def allowed(rec: dict, pool) -> np.ndarray:
    """(K,) bool: the learned candidates and those of the pool backends ``pool``."""
    return np.array([n.startswith("learned_") or n in pool for n in rec["names"]])


# ----------------------------------------------------------------------------- rules
def legacy_total(rec):
    """cvsi's first selection score: fitness + coverage (3% of the reference extent)."""
    return rec["fitness"] + rec["coverage"]


def crude_check(rec):
    """The issue's crude check: depth-consistent fraction - 2 x in front - 0.5 x leaving the image,
    both directions averaged (no colour, no silhouette)."""
    t = rec["terms"]
    return sum(t[f"{d}_consistent"] + t[f"{d}_outside_mask"] - 2 * t[f"{d}_violation"] - 0.5 * t[f"{d}_out_of_image"]
               for d in ("q2r", "r2q")) / 2


def verifier_rule(verifier):
    return lambda rec: verifier.scorer(rec["terms"])


def pick(rec, rule, pool) -> int:
    score = np.where(allowed(rec, pool), rule(rec), -np.inf)
    return int(np.argmax(score))


def method_pose_index(rec, method: str, rule=None) -> int | None:
    """Index of the candidate that ``method`` returns on its own: a pool backend's pose, or cvsi's
    pick (learned-only "cvsi_learned", default pool "cvsi") by ``rule``; None if absent."""
    if method in rec["names"]:
        return rec["names"].index(method)
    pools = {"cvsi": STUDY_POOL, "cvsi_learned": []}
    return pick(rec, rule, pools[method]) if method in pools else None


# ----------------------------------------------------------------------------- tables
def selection_table(recs, rules: dict, pool, verifier_name: str = "verifier", current: str = "current (cvsi)") -> str:
    from regtool.eval.compare import paired_bootstrap

    groups = sorted({r["group"] for r in recs})
    rows = []
    picked = {}
    for name, rule in [("oracle", lambda r: r["ar"]), *rules.items()]:
        picked[name] = {g: np.array([r["ar"][pick(r, rule, pool)] for r in recs if r["group"] == g]) for g in groups}
    for name, per in picked.items():
        cells = []
        for g in groups:
            oracle, cur = picked["oracle"][g].mean(), picked[current][g].mean()
            gap = oracle - cur
            closed = (per[g].mean() - cur) / gap if gap > 1e-9 else float("nan")
            cells.append(f"{100 * per[g].mean():.1f} ({closed:+.0%})" if name not in ("oracle", current)
                         else f"{100 * per[g].mean():.1f}")
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    ci = []
    for g in groups:
        b = paired_bootstrap(picked[current][g], picked[verifier_name][g])
        ci.append(f"{g}: {100 * b['diff']:+.1f} [{100 * b['lo']:+.1f}, {100 * b['hi']:+.1f}] (n={b['n']})")
    head = (f"pool {pool or 'none (learned only)'}: mean AR % of the pick (share of the oracle gap closed "
            f"vs {current})\n\n| rule | " + " | ".join(groups) + " |\n|---|" + "---|" * len(groups))
    return "\n".join([head, *rows, "", f"{verifier_name} - {current}, paired bootstrap 95% CI: " + "; ".join(ci)])


def confidence_table(recs, verifier, methods=("cvsi", "cvsi_learned", "auto", "vfm_fpfh", "ppf", "fpfh_ransac")) -> str:
    from regtool.eval.recalls import auroc, reliability

    groups = sorted({r["group"] for r in recs})
    rule = verifier_rule(verifier)
    rows = []
    for m in methods:
        cells = []
        for g in groups:
            p, ok, ar = [], [], []
            for r in recs:
                if r["group"] != g:
                    continue
                i, prob = emulate(r, m, verifier, rule)
                if i is None:
                    continue
                p.append(prob)
                ok.append(bool(r["success"][i]))
                ar.append(r["ar"][i])
            rel = reliability(p, ok)
            cells.append(f"AR {100 * np.mean(ar):.1f}, AUROC {auroc(p, ok):.3f}, ECE {rel['ece']:.3f}, "
                         f"succ {np.mean(ok):.2f}")
        rows.append(f"| {m} | " + " | ".join(cells) + " |")
    head = "| method (own pose, verifier probability) | " + " | ".join(groups) + " |\n|---|" + "---|" * len(groups)
    return "\n".join([head, *rows])


def pick_consensus(rec, rule, pool) -> tuple[int, dict]:
    """(index of the pick by ``rule`` among the learned and ``pool`` candidates, its consensus
    terms among them, as cvsi computes them: ``regtool.verify.consensus``)."""
    from regtool.verify.consensus import consensus_terms

    idx = np.flatnonzero(allowed(rec, pool))
    scores = rule(rec)[idx]
    j = int(np.argmax(scores))
    return int(idx[j]), consensus_terms(rec["poses"][idx], scores, j, rec["query_points"], rec["ref_extent"],
                                        [rec["names"][k] for k in idx])


def emulate(rec, method: str, verifier, rule, fallback_below: float = 0.5):
    """(candidate index, calibrated verifier probability) of ``method``'s returned pose, emulated
    from the candidates: cvsi's pick with its consensus probability (``Verifier.probability_in_set``);
    auto = cvsi learned-only, and when that pick's own probability is below ``fallback_below`` the
    best by ``rule`` among it and the default pool's poses (vfm_fpfh, ppf); a pool backend's pose
    with that method's own calibration where the verifier has one."""
    if method in ("cvsi", "cvsi_learned", "auto"):
        probs = verifier.probability_of(rec["terms"])
        pool = [] if method in ("cvsi_learned", "auto") else STUDY_POOL
        i, consensus = pick_consensus(rec, rule, pool)
        if method == "auto" and probs[i] < fallback_below:
            i, consensus = pick_consensus(rec, rule, STUDY_POOL)
        return i, verifier.probability_in_set(terms_of(rec, i), consensus)
    i = method_pose_index(rec, method, rule)
    if i is None:
        return None, None
    return i, float(verifier.probability(verifier.confidence_scorer(terms_of(rec, i)), method)[0])


def terms_of(rec, i: int) -> dict:
    """The verifier terms {name: (1,)} of candidate i of a record."""
    return {k: v[i:i + 1] for k, v in rec["terms"].items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True, help="folders written by `regtool render`")
    ap.add_argument("--cache", required=True, help="folder for the per-pair candidate records")
    ap.add_argument("--weights", default=None, help="cvsi checkpoint (default: the shipped weights)")
    ap.add_argument("--verify", type=int, default=32)
    ap.add_argument("--verifier", default=None, help="verifier JSON (default: the shipped one)")
    ap.add_argument("--baseline-verifier", default=None,
                    help="verifier JSON whose pick is the 'current' rule (default: fitness + coverage)")
    ap.add_argument("--pairs", type=int, default=None, help="the first N pairs of each folder (default: all)")
    ap.add_argument("--collect-only", action="store_true")
    ap.add_argument("--pool-from", type=Path, default=None,
                    help="cache folder of another model: run the model learned-only and reuse its pool candidates")
    ap.add_argument("--refresh-terms", action="store_true", help="recompute the cached verifier terms first")
    args = ap.parse_args()
    for data in args.data:
        if args.refresh_terms:
            refresh_terms(data, Path(args.cache), args.pairs)
        collect(data, Path(args.cache), args.weights, args.verify, args.pairs, args.pool_from)
    if args.collect_only:
        return
    from regtool.verify import Verifier
    from regtool.verify.scoring import HandScorer

    verifier = Verifier.load(args.verifier)
    hand = Verifier(HandScorer(), None)
    recs = [r for data in args.data for r in load_cache(Path(args.cache) / f"{Path(data).name}.jsonl")[:args.pairs]]
    current = verifier_rule(Verifier.load(args.baseline_verifier)) if args.baseline_verifier else legacy_total
    rules = {"current (cvsi)": current}
    if args.baseline_verifier:
        rules["fitness + coverage"] = legacy_total
    rules.update({"crude check": crude_check, "hand verifier": verifier_rule(hand), "verifier": verifier_rule(verifier)})
    print(f"verifier: {args.verifier or 'shipped'} ({verifier.scorer.kind}); {len(recs)} pairs\n")
    for pool in ([], STUDY_POOL):
        print(selection_table(recs, rules, pool), end="\n\n")
    print(confidence_table(recs, verifier))


if __name__ == "__main__":
    main()
