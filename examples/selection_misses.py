"""Where the pick is wrong although one of its candidates is right, and what kind of wrong.

    python examples/selection_study.py --data D1 D2 --cache CACHE --collect-only   # the candidates
    python examples/selection_misses.py --data D1 D2 --cache CACHE [--verifier V.json]

For every pair of the cached records (``selection_study.py``'s), the pick is the verifier's best
selection score among the recorded candidates. A miss: some candidate is right (MSSD < 0.1 d) and
the pick is not. Each miss is classified by the pick's rotation error (model frame, the smallest
over the object's symmetries): "slid" (< 10 deg, so the translation is what is wrong), "near miss"
(10-30 deg), "wrong pose" (30-150 deg), "flip" (> 150 deg). Printed per data set: the counts, the
pick's source, its score margin over the best right candidate, and the verifier terms on which the
wrong pick beats that right candidate. Use tuning pairs only.
"""
from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np

KINDS = ((10.0, "slid"), (30.0, "near miss"), (150.0, "wrong pose"), (180.1, "flip"))


def miss_kind(rotation_deg: float) -> str:
    """The class of a wrong pick with this rotation error (deg)."""
    return next(kind for bound, kind in KINDS if rotation_deg < bound)


def pick_rotation_error(pair, T_pick: np.ndarray) -> float:
    """Rotation error (deg) of a T_ref_from_query candidate against the pair's ground truth, in
    the model frame, the smallest over the object's symmetries."""
    from regtool.geometry.se3 import invert_transform, rotation_error_deg

    A = invert_transform(np.asarray(pair.T_query_m2c)) @ invert_transform(T_pick) @ np.asarray(pair.T_ref_m2c)
    return min(rotation_error_deg(A[:3, :3], S[:3, :3]) for S in np.asarray(pair.symmetries))


def classify_misses(records: list[dict], pairs: dict, verifier) -> tuple[list[dict], int]:
    """records (``selection_study.load_cache``), pairs {pair_id: Pair}, a Verifier -> (one dict per
    miss: pair_id, kind, source, rotation_deg, margin, favouring terms; the number of pairs whose
    candidates include a right one)."""
    misses, with_right = [], 0
    for record in records:
        right = np.asarray(record["success"], bool)
        if not right.any():
            continue
        with_right += 1
        scores = np.asarray(verifier.scorer(record["terms"]), float)
        pick = int(np.argmax(scores))
        if right[pick]:
            continue
        best_right = int(np.argmax(np.where(right, scores, -np.inf)))
        rotation = pick_rotation_error(pairs[record["pair_id"]], np.asarray(record["poses"][pick]))
        name = record["names"][pick]
        terms = record["terms"]
        misses.append({"pair_id": record["pair_id"], "kind": miss_kind(rotation),
                       "source": "learned" if name.startswith("learned_") else name, "rotation_deg": rotation,
                       "margin": float(scores[pick] - scores[best_right]),
                       "favouring": [t for t in terms if np.isfinite(terms[t][pick])
                                     and terms[t][pick] > terms[t][best_right]]})
    return misses, with_right


def main(argv=None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from selection_study import load_cache

    from regtool.data.pairs import load_pairs
    from regtool.verify import Verifier

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="+", required=True, help="the folders the cache was collected on")
    parser.add_argument("--cache", required=True)
    parser.add_argument("--verifier", default=None)
    args = parser.parse_args(argv)
    verifier = Verifier.load(args.verifier)
    for data in args.data:
        records = load_cache(Path(args.cache) / f"{Path(data).name}.jsonl")
        pairs = {p.pair_id: p for p in load_pairs(data)}
        misses, with_right = classify_misses(records, pairs, verifier)
        print(f"{Path(data).name}: {len(records)} pairs, a right candidate on {with_right}, "
              f"the pick wrong there on {len(misses)}: {dict(Counter(m['kind'] for m in misses))}")
        if misses:
            print(f"  pick's source: {dict(Counter(m['source'] for m in misses))}; margin over the best right "
                  f"candidate: median {np.median([m['margin'] for m in misses]):.3f}")
            print(f"  terms favouring the wrong pick: {Counter(t for m in misses for t in m['favouring']).most_common(6)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
