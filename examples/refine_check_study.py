"""How much the verifier check on refinement (``regtool.verify.keep_if_better``) is worth: a bench run's
poses refined by ICP with and without the check, scored against the ground truth.

    regtool bench --data DATA --methods cvsi --out REPORT            # the unrefined poses
    python examples/refine_check_study.py --data DATA --report REPORT [--method cvsi]
        [--pairs N --seed S] [--refine icp point_to_plane] [--json OUT.json]

Per pair and refinement: (AR_MSSD+AR_MSPD)/2 of the bench pose, of ``refine_pose`` (ICP
unchecked) and of it through ``keep_if_better`` (kept only when the verifier rates it at least as high).
Prints the means over all pairs with the paired bootstrap of checked - unchecked. ``--data`` is
what ``regtool bench --data`` took (a render folder, or a protocol name with --pairs / --seed).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--report", required=True, type=Path, help="a `regtool bench` output folder")
    ap.add_argument("--method", default="cvsi")
    ap.add_argument("--pairs", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refine", nargs="+", default=["icp", "point_to_plane"])
    ap.add_argument("--json", type=Path, default=None, help="per-pair results")
    a = ap.parse_args(argv)

    from regtool.data.pairs import load_pairs
    from regtool.eval.bench import load_records, pose_errors
    from regtool.eval.compare import pair_ar, paired_bootstrap
    from regtool.preprocess import prepare_pair
    from regtool.refine import refine_pose
    from regtool.verify import keep_if_better

    records = {r["pair_id"]: r for r in load_records(a.report)[0] if r["method"] == a.method}
    rows = []
    for pair in load_pairs(a.data, n_pairs=a.pairs, seed=a.seed):
        record = records.get(pair.pair_id)
        if record is None or record.get("T_est") is None:
            continue
        T_ref = np.asarray(pair.T_ref_m2c, float)
        T0 = T_ref @ np.linalg.inv(np.asarray(record["T_est"], float))      # T_ref_from_query
        query_view, ref_view = prepare_pair(pair.query, pair.ref)
        row = {"pair_id": pair.pair_id, "none": pair_ar(record)}
        for method in a.refine:
            T_free, _ = refine_pose(query_view, ref_view, T0, method=method)
            for name, verify in ((method, False), (f"{method}_checked", True)):
                T, info = keep_if_better(query_view, ref_view, T0, T_free) if verify else (T_free, {})
                errors = pose_errors(np.linalg.inv(T) @ T_ref, pair, None, None)
                row[name] = pair_ar({"diameter": pair.diameter, "image_width": pair.query.width, "errors": errors})
                if verify:
                    row[f"{method}_kept"] = bool(info.get("kept", True))
        rows.append(row)
    if not rows:
        raise SystemExit(f"no {a.method} records of these pairs in {a.report}")
    print(f"{len(rows)} pairs, method {a.method}, (AR_MSSD+AR_MSPD)/2 %:")
    print(f"  none: {100 * np.mean([r['none'] for r in rows]):.1f}")
    for method in a.refine:
        unchecked = np.array([r[method] for r in rows])
        checked = np.array([r[f"{method}_checked"] for r in rows])
        ci = paired_bootstrap(unchecked, checked)
        kept = sum(r[f"{method}_kept"] for r in rows)
        print(f"  {method}: unchecked {100 * unchecked.mean():.1f}, checked {100 * checked.mean():.1f} "
              f"({100 * ci['diff']:+.1f} [{100 * ci['lo']:+.1f}, {100 * ci['hi']:+.1f}]), refined pose kept on {kept}")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
