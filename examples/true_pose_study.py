"""Would the selection pick the true pose if it were a candidate? Per pair, the selection score
(``SelectionStage.score``'s "total", what the pick maximises) and calibrated probability of the
ground-truth relative pose against those of the pose the method returns, both scored by the
verifier the call used (``--options``' verifier, score_rel, score and preprocess apply to both).

    python examples/true_pose_study.py --data data_samples/real/ycbv_pairs
    python examples/true_pose_study.py --data DIR --truth-only      # the refined truth alone, no registration

Where the true pose scores below a wrong returned one, no new candidate can put it right: the
verifier is what fails there. Where it scores above, the candidates lack it. Uses the ground
truth only to score it, after ``register`` returns.

It also refines the true pose (``regtool.refine.icp.refine_pose``, point-to-plane at its default
levels, no verifier check) and reports, per rotation bin, how often that pose stays right (MSSD <
0.1 d): where the two views' depth does not hold the true pose in place, a method whose pose
ends in this ICP slides off it too, so the rate bounds what depth alone can get right (where the
views share no surface the ICP leaves the pose where it is, so wide gaps read high).
"""
from __future__ import annotations

import argparse
import json

import numpy as np


def study(data: str, n_pairs: int | None = None, seed: int = 0, options: dict | None = None,
          truth_only: bool = False) -> list[dict]:
    """One row per pair of ``data`` (what ``regtool.data.pairs.load_pairs`` reads): the true
    pose's selection score ("total") and calibrated probability, where point-to-plane ICP takes
    it (its MSSD / diameter, whether it stays right, its total) and, unless ``truth_only``, the
    same of the pose ``register`` returns (seed, register ``options``)."""
    import regtool
    from regtool.api import VERIFICATION_OPTIONS, _prepare
    from regtool.data.pairs import load_pairs
    from regtool.eval.bench import pose_errors
    from regtool.geometry.se3 import invert_transform
    from regtool.pipeline.selection import SelectionStage, Verification
    from regtool.refine.icp import refine_pose

    options = options or {}
    verification = Verification(**{k: options[k] for k in VERIFICATION_OPTIONS if k in options})
    rows = []
    for pair in load_pairs(data, n_pairs=n_pairs)[:n_pairs]:
        query_view, ref_view = _prepare(pair.query, pair.ref, True, "cvsi", options.get("preprocess"))
        stage = SelectionStage(query_view, ref_view, verification)
        refined_truth, _ = refine_pose(query_view, ref_view, pair.T_ref_from_query, "point_to_plane")
        poses = [pair.T_ref_from_query, refined_truth]
        if not truth_only:
            poses.append(regtool.register(pair.query, pair.ref, seed=seed, **options).transformation)
        scores = stage.score(np.stack(poses))
        mssd_d = [pose_errors(invert_transform(T) @ pair.T_ref_m2c, pair)["mssd"] / pair.diameter for T in poses]
        row = {"pair": pair.pair_id, "rotation_deg": round(float(pair.rotation_deg), 1),
               "true_total": round(float(scores["total"][0]), 2),
               "true_probability": round(float(scores["probability"][0]), 2),
               "refined_truth_mssd_d": round(float(mssd_d[1]), 3), "refined_truth_right": bool(mssd_d[1] < 0.1),
               "refined_truth_total": round(float(scores["total"][1]), 2)}
        if not truth_only:
            row.update(returned_right=bool(mssd_d[2] < 0.1), returned_total=round(float(scores["total"][2]), 2),
                       returned_probability=round(float(scores["probability"][2]), 2))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main(argv=None) -> int:
    from regtool.eval.report import records_per_gap_bin

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a pair folder (regtool render, real pairs) or a protocol name")
    ap.add_argument("--pairs", type=int, default=None, help="at most this many pairs")
    ap.add_argument("--seed", type=int, default=0, help="the method's seed")
    ap.add_argument("--options", type=json.loads, default={}, help="register options, JSON")
    ap.add_argument("--truth-only", action="store_true", help="only refine and score the true pose (no registration)")
    args = ap.parse_args(argv)
    rows = study(args.data, args.pairs, args.seed, args.options, args.truth_only)
    for lo, hi, in_bin in records_per_gap_bin(rows):
        kept = sum(r["refined_truth_right"] for r in in_bin)
        print(f"{lo:g}-{hi:g} deg: the refined truth stays right on {kept} of {len(in_bin)} pairs "
              f"({100 * kept / len(in_bin):.0f}%), median MSSD {np.median([r['refined_truth_mssd_d'] for r in in_bin]):.3f} d")
    if not args.truth_only:
        wrong = [r for r in rows if not r["returned_right"]]
        above = sum(r["true_total"] > r["returned_total"] for r in wrong)
        print(f"wrong returns: {len(wrong)} of {len(rows)}; the true pose scores above the returned one on {above} of them")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
