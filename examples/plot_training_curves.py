"""Validation AR against training steps for several runs, from their trainers' val_log.csv files.

    python examples/plot_training_curves.py --out docs/figures/training_curves.png \
        "full (B3_sep_l01)=training_checkpoints/abl_B3_sep_l01_1500_val_log.csv,training_checkpoints/full_B3_sep_l01_val_log.csv" \
        "B0=training_checkpoints/abl_B0_1500_val_log.csv" \
        "B0-9000, model's own pick=training_checkpoints/b0_9000_val_log.csv:dashed"

Each argument is ``LABEL=CSV[,CSV...][:dashed]``: the CSVs of one run in step order (a resumed
run's logs), drawn as one line of the in-training validation's (AR_MSSD+AR_MSPD)/2 (the ``ar``
column: 24 pairs of validation objects, 12 view pairs and 12 challenging). ``:dashed`` marks a
run whose validation picked its pose differently, so its level is not comparable.
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path


def read_curve(paths: list[str]) -> tuple[list[int], list[float]]:
    """CSV files of one run -> (steps, ar) sorted by step, a later file's row winning a step."""
    by_step = {}
    for path in paths:
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                if row.get("ar"):
                    by_step[int(float(row["step"]))] = float(row["ar"])
    steps = sorted(by_step)
    return steps, [by_step[s] for s in steps]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="LABEL=CSV[,CSV...][:dashed]")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.8))
    for spec in args.runs:
        label, files = spec.split("=", 1)
        dashed = files.endswith(":dashed")
        steps, ar = read_curve(files.removesuffix(":dashed").split(","))
        ax.plot(steps, [100 * a for a in ar], "--" if dashed else "-", marker="o", ms=3, label=label)
    ax.set_xlabel("training step (batch 4)")
    ax.set_ylabel("validation (AR_MSSD+AR_MSPD)/2, %")
    ax.set_title("In-training validation: 24 pairs of validation objects")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.15), fontsize=8, frameon=False)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
