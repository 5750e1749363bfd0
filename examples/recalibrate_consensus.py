"""Refit the isotonic calibration of the verifier's consensus score (the confidence of the pose
``cvsi`` and ``auto`` pick among candidates) on what the current ``cvsi`` returns.

    python examples/recalibrate_consensus.py --data reports/val/data/mild reports/val/data/tune_ch \
        [--verifier regtool/weights/verifier.json] [--out regtool/weights/verifier.json] [--weights W.pt]

For every pair of the TUNING folders (validation objects, never the reported pairs), ``cvsi``
with its pool always on (``stop_above=None``) and the learned-only one (``pool=None``) register
the query: the two kinds of pose the default returns (its early stop returns the learned-only
pick when that pick's calibrated probability is high enough, else the pooled one). Each returned
pose gives one (consensus score, success = MSSD < 0.1 d) example, the score computed as
``res.confidence`` computes it (``Verifier.consensus_score`` of the pick's confidence score and
consensus terms). The centred isotonic map of score to success (``fit_isotonic(centred=True)``:
it keeps the order of distinct scores, where the plain map gives a whole block one probability)
is fitted on those examples and replaces the verifier's consensus calibration; the scorers, the
selection and the other calibration stay as they were. No candidate's pose changes, but
``res.confidence`` does, and with it where the default's early stop skips the pool. Needed
whenever what cvsi returns changes, as when its candidates began to be refined before the pick
(``refine_top``): the map fitted on unrefined picks under-stated the refined picks' success.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from regtool.verify.scoring import DEFAULT_VERIFIER


def pick_examples(pairs, options: dict, verifier_path: Path, weights=None) -> tuple[list, list]:
    """Run cvsi (``weights``: a checkpoint or a shipped name; None: the default) with ``options``
    and the verifier at ``verifier_path`` on each pair ->
    (consensus scores, successes) of its picks."""
    import regtool
    from regtool.eval.bench import pose_errors
    from regtool.verify import Verifier

    verifier = Verifier.load(verifier_path)
    scores, successes = [], []
    for pair in pairs:
        res = regtool.register(pair.query, pair.ref, method="cvsi", weights=weights, verifier=str(verifier_path),
                               **options)
        if "consensus" not in res.info:
            continue
        pick = res.info["selection_candidates"].index(res.info["selected"])
        confidence_score = res.info["selection_scores"]["confidence_score"][pick]
        score = verifier.consensus_score(confidence_score, res.info["consensus"])
        T_ref = np.asarray(pair.T_ref_m2c, float)
        errors = pose_errors(np.linalg.inv(res.transformation) @ T_ref, pair, None, None)
        scores.append(score)
        successes.append(errors["mssd"] is not None and errors["mssd"] < 0.1 * pair.diameter)
    return scores, successes


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", nargs="+", required=True, help="tuning folders written by `regtool render`")
    ap.add_argument("--verifier", type=Path, default=DEFAULT_VERIFIER, help="the verifier JSON to start from")
    ap.add_argument("--out", type=Path, default=DEFAULT_VERIFIER)
    ap.add_argument("--weights", default=None, help="cvsi checkpoint or shipped name (default: the default weights)")
    a = ap.parse_args(argv)

    from regtool.data.pairs import load_pairs
    from regtool.eval.recalls import auroc, reliability
    from regtool.verify import Verifier, fit_isotonic

    data = json.loads(a.verifier.read_text())
    if "consensus" not in data:
        raise SystemExit(f"{a.verifier} has no consensus scorer to recalibrate")
    scores, successes = [], []
    for folder in a.data:
        pairs = load_pairs(folder)
        for options in ({"stop_above": None}, {"pool": None}):
            s, ok = pick_examples(pairs, options, a.verifier, a.weights)
            scores += s
            successes += ok
            print(f"{folder} {options}: {len(s)} picks, {int(np.sum(ok))} right")
    scores, successes = np.array(scores), np.array(successes, bool)
    old = Verifier.load(a.verifier).consensus_calibration
    new = fit_isotonic(scores, successes, centred=True)
    for name, cal in (("before", old), ("after", new)):
        rel = reliability(np.asarray(cal(scores), float), successes)
        note = " (in-sample: fitted on these picks)" if name == "after" else ""
        print(f"tuning picks, calibration {name}: ECE {rel['ece']:.3f}{note}")
    print(f"AUROC of the consensus score on the tuning picks: {auroc(scores, successes):.3f} ({len(scores)} picks)")
    data["consensus"]["calibration"] = new.to_dict()
    data["consensus_calibrated_on"] = [str(f) for f in a.data]
    data["consensus_calibration_picks"] = "cvsi stop_above=None and pool=None, refine_top as shipped; centred isotonic"
    a.out.write_text(json.dumps(data, indent=1))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
