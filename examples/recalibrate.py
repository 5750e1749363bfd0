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
cached per folder and method in ``--cache`` (resumable; ``--collect-only`` lets several processes
collect different folders). Rerun whenever what a method returns or the scorers change.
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
    """Register each pair with ``method`` and ``options`` -> [{pair_id, score, success}] of the
    returned poses (the score as ``res.confidence`` maps it; pairs with no such score are left out)."""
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
        out.append({"pair_id": pair.pair_id, "score": float(score),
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", nargs="+", required=True, help="tuning folders written by `regtool render`")
    ap.add_argument("--cache", type=Path, required=True, help="folder for the examples (resumable)")
    ap.add_argument("--methods", nargs="+", default=["cvsi", "vfm_fpfh", "ppf", "fpfh_ransac", "fpfh_fgr"])
    ap.add_argument("--verifier", type=Path, default=DEFAULT_VERIFIER, help="the verifier JSON to start from")
    ap.add_argument("--out", type=Path, default=DEFAULT_VERIFIER)
    ap.add_argument("--weights", default=None, help="cvsi checkpoint or shipped name (default: the default weights)")
    ap.add_argument("--collect-only", action="store_true")
    a = ap.parse_args(argv)

    from regtool.eval.recalls import auroc, reliability
    from regtool.verify import fit_isotonic

    data = json.loads(a.verifier.read_text())
    if "cvsi" in a.methods and "consensus" not in data:
        raise SystemExit(f"{a.verifier} has no consensus scorer to recalibrate")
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
