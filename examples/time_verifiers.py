"""The default call timed with two verifiers on the same pairs, interleaved pair by pair, and
whether their poses agree (a refitted confidence should not change them):

    python examples/time_verifiers.py --data DIR --pairs 30 --other V.json [--baseline B.json]

``--baseline``: default the shipped verifier. Prints the median seconds of each, the ratio of the
medians, the median per-pair ratio and how many poses were identical. Both are warmed up on the
first pair first.
"""
from __future__ import annotations

import argparse
from time import perf_counter

import numpy as np


def main(argv=None) -> int:
    import regtool
    from regtool.data.pairs import load_pairs
    from regtool.verify.scoring import DEFAULT_VERIFIER

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a folder or protocol name regtool.data.pairs.load_pairs reads")
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--other", required=True, help="the verifier JSON to time against the baseline")
    ap.add_argument("--baseline", default=str(DEFAULT_VERIFIER))
    a = ap.parse_args(argv)
    pairs = load_pairs(a.data, n_pairs=a.pairs)[:a.pairs]
    verifiers = {"baseline": a.baseline, "other": a.other}
    for v in verifiers.values():
        regtool.register(pairs[0].query, pairs[0].ref, verifier=v)
    seconds = {k: [] for k in verifiers}
    same = 0
    for pair in pairs:
        poses = {}
        for name, v in verifiers.items():
            t0 = perf_counter()
            poses[name] = regtool.register(pair.query, pair.ref, verifier=v).transformation
            seconds[name].append(perf_counter() - t0)
        same += bool(np.array_equal(poses["baseline"], poses["other"]))
    base, other = np.array(seconds["baseline"]), np.array(seconds["other"])
    print(f"median s: baseline {np.median(base):.4f}, other {np.median(other):.4f}; ratio of medians "
          f"{np.median(other) / np.median(base):.3f}, median per-pair ratio {np.median(other / base):.3f}; "
          f"identical poses {same} / {len(pairs)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
