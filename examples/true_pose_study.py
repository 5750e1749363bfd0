"""Would the selection pick the true pose if it were a candidate? Per pair, the selection score
(``SelectionStage.score``'s "total", what the pick maximises) and calibrated probability of the
ground-truth relative pose against those of the pose the method returns, both scored by the
verifier the call used (``--options``' verifier, score_rel, score and preprocess apply to both).

    python examples/true_pose_study.py --data data_samples/real/ycbv_pairs

Where the true pose scores below a wrong returned one, no new candidate can put it right: the
verifier is what fails there. Where it scores above, the candidates lack it. Uses the ground
truth only to score it, after ``register`` returns.
"""
from __future__ import annotations

import argparse
import json

import numpy as np


def main(argv=None) -> int:
    import regtool
    from regtool.api import VERIFICATION_OPTIONS, _prepare
    from regtool.data.pairs import load_pairs
    from regtool.eval.bench import pose_errors
    from regtool.geometry.se3 import invert_transform
    from regtool.pipeline.selection import SelectionStage, Verification

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a pair folder (regtool render, real pairs) or a protocol name")
    ap.add_argument("--pairs", type=int, default=None, help="at most this many pairs")
    ap.add_argument("--seed", type=int, default=0, help="the method's seed")
    ap.add_argument("--options", type=json.loads, default={}, help="register options, JSON")
    args = ap.parse_args(argv)
    verification = Verification(**{k: args.options[k] for k in VERIFICATION_OPTIONS if k in args.options})
    rows = []
    for pair in load_pairs(args.data, n_pairs=args.pairs)[:args.pairs]:
        res = regtool.register(pair.query, pair.ref, seed=args.seed, **args.options)
        query_view, ref_view = _prepare(pair.query, pair.ref, True, "cvsi", args.options.get("preprocess"))
        stage = SelectionStage(query_view, ref_view, verification)
        scores = stage.score(np.stack([pair.T_ref_from_query, res.transformation]))
        right = bool(pose_errors(invert_transform(res.transformation) @ pair.T_ref_m2c, pair)["mssd"]
                     < 0.1 * pair.diameter)
        row = {"pair": pair.pair_id, "rotation_deg": round(float(pair.rotation_deg), 1), "returned_right": right,
               "true_total": round(float(scores["total"][0]), 2), "returned_total": round(float(scores["total"][1]), 2),
               "true_probability": round(float(scores["probability"][0]), 2),
               "returned_probability": round(float(scores["probability"][1]), 2)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    wrong = [r for r in rows if not r["returned_right"]]
    above = sum(r["true_total"] > r["returned_total"] for r in wrong)
    print(f"wrong returns: {len(wrong)} of {len(rows)}; the true pose scores above the returned one on {above} of them")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
