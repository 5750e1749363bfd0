"""How much an in-plane roll of the query camera costs: each pair's query turned by 0, 90, 180 and
270 deg about its optical axis (``regtool.data.roll``: an exactly rolled camera), registered
against the unchanged reference.

    python examples/roll_study.py --data reports/dec39/data/vp --pairs 20
    python examples/roll_study.py --data reports/dec39/data/vp --pairs 20 --options '{"pool": null}'

Prints per pair and per roll the (AR_MSSD+AR_MSPD)/2 of the pose, mapped back to the query as it
was, then the mean per roll (%). A phone held in portrait against a reference taken in landscape is
a 90 deg roll; the training pairs of the learned model turn the camera by at most 90 deg in all.
"""
from __future__ import annotations

import argparse
import json

import numpy as np


def main(argv=None) -> int:
    import regtool
    from regtool.data.pairs import load_pairs
    from regtool.data.roll import roll_observation
    from regtool.eval.bench import pose_errors
    from regtool.eval.compare import pair_ar
    from regtool.geometry.se3 import invert_transform

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a regtool render folder or a protocol name")
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--method", default="cvsi")
    ap.add_argument("--options", type=json.loads, default={}, help="register options, JSON")
    args = ap.parse_args(argv)
    scores = {k: [] for k in range(4)}
    for pair in load_pairs(args.data, n_pairs=args.pairs):
        for k in range(4):
            query, R4 = roll_observation(pair.query, k)
            res = regtool.register(query, pair.ref, method=args.method, **args.options)
            T_obj = invert_transform(res.transformation @ R4) @ pair.T_ref_m2c     # in the query as it was
            scores[k].append(pair_ar({"errors": pose_errors(T_obj, pair), "diameter": pair.diameter,
                                      "image_width": pair.query.width}))
        print(pair.pair_id, [round(scores[k][-1], 2) for k in range(4)], flush=True)
    print(json.dumps({f"roll {90 * k} deg": round(100 * float(np.mean(v)), 1) for k, v in scores.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
