"""Time the pose verifier: milliseconds per candidate pose and per pair set-up.

    python examples/bench_verifier.py --data DATA/vp --pairs 10 --candidates 34

Per pair: prepare both views as ``regtool.register`` does, build a ``PoseVerifier`` (set-up: the
observed-depth windows, masks, colour normalisation and the k-d trees of fitness / coverage), then
score ``--candidates`` poses (the ground truth perturbed; the cost does not depend on the poses'
quality) ``--repeats`` times. Prints the median set-up time and the median time per candidate.
"""
import argparse
import time

import numpy as np

from regtool.data.pairs import load_pairs
from regtool.preprocess import prepare_pair
from regtool.verify import PoseVerifier, Verifier


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a folder written by `regtool render`")
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--candidates", type=int, default=34)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    verifier = Verifier.load()
    rng = np.random.default_rng(0)
    setup, per_candidate, n_points = [], [], []
    for pair in load_pairs(args.data, args.pairs):
        q, r = prepare_pair(pair.query, pair.ref)
        Ts = np.repeat(pair.T_ref_from_query[None], args.candidates, axis=0)
        Ts[:, :3, 3] += rng.normal(0, 0.05 * r.extent, (args.candidates, 3))
        t0 = time.perf_counter()
        pv = PoseVerifier(q, r)
        setup.append(time.perf_counter() - t0)
        n_points.append((len(pv.query.points), len(pv.ref.points)))
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            verifier.scorer(pv.terms(Ts))
            per_candidate.append((time.perf_counter() - t0) / args.candidates)
    print(f"{len(setup)} pairs, {args.candidates} candidates x {args.repeats} repeats, points per view "
          f"(median) {np.median([a for a, _ in n_points]):.0f} / {np.median([b for _, b in n_points]):.0f}: "
          f"set-up {1000 * np.median(setup):.1f} ms per pair, scoring {1000 * np.median(per_candidate):.2f} ms "
          f"per candidate (median; p90 {1000 * np.percentile(per_candidate, 90):.2f} ms)")


if __name__ == "__main__":
    main()
