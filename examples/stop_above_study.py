"""How cvsi's early stop (``stop_above``) would change accuracy: per pair, the learned-only
selection and the selection with the pool always on.

    python examples/stop_above_study.py --protocols view-pairs,challenging --pairs 20 --seed 0

With ``stop_above`` s, cvsi first selects among the model's own (refined) candidates and runs
the pool only when that pick's calibrated probability given its rivals (the learned-only
``res.info["backend_confidence"]``) is below s; otherwise it returns that pick. So per pair the
pose under s is the learned-only one where its probability is >= s and the always-pooled one
elsewhere: the script prints (AR_MSSD + AR_MSPD) / 2 and the pool's share of pairs for several
s, from the ground truth after register returns.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--protocols", default="view-pairs,challenging")
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--thresholds", default="0.5,0.6,0.7,0.8,0.9,0.95,1.01")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import regtool
    from regtool.data.pairs import generate_pairs
    from regtool.eval.bench import pose_errors
    from regtool.eval.recalls import ar_mssd_mspd
    from regtool.geometry import invert_transform

    def ar(errs, pairs):
        mssd = [e["mssd"] if e["mssd"] is not None else np.inf for e in errs]
        mspd = [e["mspd"] if e["mspd"] is not None else np.inf for e in errs]
        return ar_mssd_mspd(mssd, mspd, [p.diameter for p in pairs], [p.query.width for p in pairs])

    out = {}
    for protocol in args.protocols.split(","):
        pairs = generate_pairs(protocol, args.pairs, seed=args.seed)
        rows = []
        for pair in pairs:
            pooled = regtool.register(pair.query, pair.ref, stop_above=None)
            learned = regtool.register(pair.query, pair.ref, pool=None)
            err = lambda T: pose_errors(invert_transform(T) @ pair.T_ref_m2c, pair)   # noqa: E731
            rows.append({"p_learned": learned.info["backend_confidence"], "selected": pooled.info.get("selected"),
                         "final": err(pooled.transformation), "learned": err(learned.transformation)})
            print(protocol, len(rows), rows[-1]["p_learned"], rows[-1]["selected"], file=sys.stderr)
        out[protocol] = rows
        print(f"\n{protocol}, {len(pairs)} pairs (seed {args.seed}): pool always on -> "
              f"{ar([r['final'] for r in rows], pairs):.3f}; learned only -> {ar([r['learned'] for r in rows], pairs):.3f}")
        print("| stop_above | (AR_MSSD+AR_MSPD)/2 | pairs running the pool |\n|---|---|---|")
        for s in map(float, args.thresholds.split(",")):
            stop = [r["p_learned"] >= s for r in rows]
            errs = [r["learned"] if st else r["final"] for r, st in zip(rows, stop)]
            print(f"| {s:g} | {ar(errs, pairs):.3f} | {len(rows) - sum(stop)}/{len(rows)} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
