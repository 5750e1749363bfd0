"""One reliability diagram of ``res.confidence`` over several `regtool bench` reports.

    python examples/plot_reliability.py --method cvsi --out docs/figures/reliability.png \
        "view pairs=reports/decision/vp_default_b0" "challenging=reports/decision/ch_default_b0" \
        "real-like=reports/decision/rl_default_b0"

Each argument is ``LABEL=BENCH_DIR``; per report: the success rate (MSSD < 0.1 x diameter) against
the mean confidence in 10 equal-width bins, with the AUROC and ECE in the legend, computed by
``regtool.eval.report.confidence_stats`` as the bench report computes them. Also prints, per
report, the precision and recall of the flag ``res.confidence >= t`` for t in THRESHOLDS (the
table of docs/verifier.md).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

THRESHOLDS = (0.5, 0.75, 0.9)


def method_records(bench_dir: str, method: str) -> list[dict]:
    """The records of ``method`` in one bench folder."""
    from regtool.eval.bench import load_records

    return [r for r in load_records(bench_dir)[0] if r["method"] == method]


def flag_precision_recall(records: list[dict], threshold: float) -> tuple[float, float, int]:
    """(precision, recall, number flagged) of ``confidence >= threshold`` as a success flag
    (precision NaN when nothing is flagged)."""
    from regtool.eval.records import is_success

    flagged = np.array([(r.get("confidence") or 0.0) >= threshold for r in records], bool)
    ok = np.array([is_success(r) for r in records], bool)
    precision = float(ok[flagged].mean()) if flagged.any() else float("nan")
    return precision, float((flagged & ok).sum() / max(ok.sum(), 1)), int(flagged.sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", nargs="+", metavar="LABEL=BENCH_DIR")
    ap.add_argument("--method", default="cvsi")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from regtool.eval.report import confidence_stats

    fig, ax = plt.subplots(figsize=(5, 4.6))
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    for spec in args.reports:
        label, folder = spec.split("=", 1)
        records = method_records(folder, args.method)
        stats = confidence_stats(records)   # as the bench report computes it
        cells = [f"t={t}: {100 * p:.0f}% / {100 * r:.0f}% ({n})" for t in THRESHOLDS
                 for p, r, n in [flag_precision_recall(records, t)]]
        print(f"{label}: right {100 * stats['n_success'] / max(stats['n'], 1):.0f}%; precision / recall (flagged): "
              + "; ".join(cells))
        filled = np.array(stats["bins"]["count"]) > 0
        ax.plot(np.array(stats["bins"]["mean_confidence"])[filled], np.array(stats["bins"]["success_rate"])[filled],
                marker="o", label=f"{label}, {stats['n']} pairs (AUROC {stats['auroc']:.2f}, ECE {stats['ece']:.2f})")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("res.confidence (10 bins)")
    ax.set_ylabel("success rate (MSSD < 0.1 x diameter)")
    ax.set_title(f"{args.method}: confidence reliability")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
