"""Several references: accuracy against the gap to the nearest reference for K = 1, 2, 4 (from
``regtool bench --data ref-set-K`` reports), and the error of poses that ``add_capture`` gives new
captures of a rendered set.

    regtool bench --data ref-set-1 --pairs 200 --methods cvsi --out reports/sets_ref-set-1   # and 2, 4
    python examples/reference_set_study.py plot --reports reports/sets_ref-set-1,reports/sets_ref-set-2,reports/sets_ref-set-4 \\
        --out docs/figures/reference_sets.png
    python examples/reference_set_study.py chain --sets 30 --seed 500

``chain``: per rendered 4-reference set (validation objects, ``regtool.data.reference_sets``),
reference 0 keeps its ground-truth pose; references 1, 2, 3 are added in turn with
``regtool.api.add_capture`` (``--min-confidence``); it prints the rotation (deg) and translation
(x the diameter) error of each added pose and how many were refused.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def plot(reports: list[str], out: str, method: str = "cvsi") -> Path:
    """AR (%) per viewpoint-gap bin, one line per report (its protocol names K)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for folder in reports:
        summary = json.loads((Path(folder) / "summary.json").read_text())
        bins = summary["accuracy"][method]["gap_bins"]
        x = [0.5 * (b["lo_deg"] + b["hi_deg"]) for b in bins]
        label = ",".join(summary["groups"])
        ax.plot(x, [100 * b["AR"] for b in bins], marker="o", label=f"{label} ({sum(b['n'] for b in bins)} pairs)")
        for xi, b in zip(x, bins):
            ax.annotate(str(b["n"]), (xi, 100 * b["AR"]), textcoords="offset points", xytext=(0, 5), fontsize=7,
                        ha="center")
    ax.set_xlabel("rotation to the nearest reference (deg), bin centres")
    ax.set_ylabel(f"AR_BOP of {method} (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return Path(out)


def chain(n_sets: int, seed: int, min_confidence: float, method: str = "cvsi") -> dict:
    """Build each 4-reference set from its first reference by add_capture -> errors of the added poses."""
    import regtool
    from regtool.api import add_capture
    from regtool.data.reference_sets import reference_set_pairs
    from regtool.eval import metrics

    errors, refused = [], 0
    for pair in reference_set_pairs(4, n_sets, seed=seed):
        (obs0, T0), *others = pair.meta["references"]
        refs = regtool.prepare_reference(obs0, poses=[T0])
        for obs, T_true in others:
            res = add_capture(refs, obs, min_confidence=min_confidence, method=method)
            if not res.info["added"]:
                refused += 1
                continue
            re = metrics.rotation_error(res.object_pose, T_true, pair.symmetries)
            mssd = metrics.mssd(res.object_pose, T_true, pair.model_points, pair.symmetries)
            errors.append((re, mssd / pair.diameter, res.confidence))
            print(f"{pair.pair_id}: added with confidence {res.confidence:.2f}, {re:.1f} deg, MSSD {mssd / pair.diameter:.3f} d",
                  flush=True)
    e = np.array(errors).reshape(-1, 3)
    return {"captures": 3 * n_sets, "refused": refused, "added": len(e),
            "added_right (MSSD < 0.1 d)": int((e[:, 1] < 0.1).sum()),
            "median_rotation_deg": float(np.median(e[:, 0])) if len(e) else None,
            "median_mssd_d": float(np.median(e[:, 1])) if len(e) else None}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("plot")
    p.add_argument("--reports", required=True, help="comma-separated regtool bench report folders")
    p.add_argument("--out", required=True)
    p.add_argument("--method", default="cvsi")
    c = sub.add_parser("chain")
    c.add_argument("--sets", type=int, default=30)
    c.add_argument("--seed", type=int, default=500)
    c.add_argument("--min-confidence", type=float, default=0.5)
    c.add_argument("--method", default="cvsi")
    args = parser.parse_args(argv)
    if args.command == "plot":
        print(plot(args.reports.split(","), args.out, args.method))
    else:
        print(json.dumps(chain(args.sets, args.seed, args.min_confidence, args.method), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
