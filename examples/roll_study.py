"""How much an in-plane roll of the query camera costs: each pair's query turned by 0, 90, 180 and
270 deg about its optical axis (the image, depth and mask by np.rot90, the intrinsics to match: an
exact rolled camera), registered against the unchanged reference.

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

# the camera frame after one quarter turn of the image counter-clockwise (np.rot90): x' = y, y' = -x
QUARTER_TURN = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def rolled(obs, quarter_turns: int):
    """An Observation turned counter-clockwise by quarter_turns x 90 deg -> (Observation, R4 (4, 4))
    with the rolled camera's points p' = R4 @ p."""
    import regtool

    K, images = obs.K.copy(), {"rgb": obs.rgb, "depth": obs.depth, "mask": obs.mask}
    R4 = np.eye(4)
    for _ in range(quarter_turns % 4):
        width = images["depth"].shape[1]
        K = np.array([[K[1, 1], 0.0, K[1, 2]], [0.0, K[0, 0], width - 1 - K[0, 2]], [0.0, 0.0, 1.0]])
        images = {k: None if v is None else np.ascontiguousarray(np.rot90(v)) for k, v in images.items()}
        R4[:3, :3] = QUARTER_TURN @ R4[:3, :3]
    return regtool.Observation(K=K, depth_scale=obs.depth_scale, **images), R4


def main(argv=None) -> int:
    import regtool
    from regtool.data.pairs import load_pairs
    from regtool.eval import recalls
    from regtool.eval.bench import pose_errors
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
            query, R4 = rolled(pair.query, k)
            res = regtool.register(query, pair.ref, method=args.method, **args.options)
            T_obj = invert_transform(res.transformation @ R4) @ pair.T_ref_m2c     # in the query as it was
            e = pose_errors(T_obj, pair)
            scores[k].append(0.5 * (recalls.ar_mssd([e["mssd"]], [pair.diameter])
                                    + recalls.ar_mspd([e["mspd"]], [pair.query.width])))
        print(pair.pair_id, [round(scores[k][-1], 2) for k in range(4)], flush=True)
    print(json.dumps({f"roll {90 * k} deg": round(100 * float(np.mean(v)), 1) for k, v in scores.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
