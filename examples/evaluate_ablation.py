"""Evaluate the ablation runs of examples/train_ablation.sh on the README's validation protocols
and compare each with B0 by a paired bootstrap (Table VI style).

    python examples/evaluate_ablation.py --runs runs/ablation --out reports/ablation [--pairs 40]
        [--variants B0,B1,B2,B3] [--checkpoint ckpt_last.pt] [--weights shipped=regtool/weights/cvsi_default.pt]

For each variant: its checkpoint is exported to inference weights, then `regtool bench` runs
method cvsi learned-only (pool None), without and with ICP, on 40 view pairs (seed 100) and 40
challenging pairs (seed 200) of 20 validation objects, rendered once into OUT/data (the pairs of
examples/evaluate_weights.sh). Writes OUT/ablation.md: (AR_MSSD + AR_MSPD) / 2 in % per protocol
and the difference to B0 with its 95 % paired-bootstrap interval. ``--weights NAME=PATH`` adds rows
for inference weights outside the ablation (e.g. the shipped model). Every step resumes.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from regtool.eval.compare import paired_bootstrap, paired_records

PROTOCOLS = {"view-pairs": ("vp", 100), "challenging": ("ch", 200)}


def run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=Path("runs/ablation"))
    parser.add_argument("--out", type=Path, default=Path("reports/ablation"))
    parser.add_argument("--pairs", type=int, default=40)
    parser.add_argument("--variants", default="B0,B1,B2,B3")
    parser.add_argument("--checkpoint", default="ckpt_last.pt")
    parser.add_argument("--weights", action="append", default=[], metavar="NAME=PATH",
                        help="extra inference weights to bench beside the variants (repeatable)")
    args = parser.parse_args()
    variants = [v for v in args.variants.split(",") if v]
    extra = dict(item.split("=", 1) for item in args.weights)
    regtool = [sys.executable, "-m", "regtool"]
    for protocol, (short, seed) in PROTOCOLS.items():
        data = args.out / "data" / short
        if not (data / "pairs.json").is_file():
            run(regtool + ["render", "--out", str(data), "--pairs", str(args.pairs), "--protocol", protocol,
                           "--split", "val", "--objects", "20", "--seed", str(seed)])
    rows = []
    for variant in variants + list(extra):
        weights = Path(extra[variant]) if variant in extra else args.out / "weights" / f"{variant}.pt"
        if not weights.is_file():
            run(regtool + ["train", "--export-weights", str(args.runs / variant / args.checkpoint), str(weights)])
        options = json.dumps({"cvsi": {"weights": str(weights), "pool": None}})
        for short, _ in PROTOCOLS.values():
            for refine in ("none", "icp"):
                out = args.out / f"{variant}_{short}_{refine}"
                refine_args = ["--refine", "icp"] if refine == "icp" else []
                run(regtool + ["bench", "--no-progress", "--data", str(args.out / "data" / short), "--methods", "cvsi",
                               "--options", options, "--out", str(out), "--gallery", "0", *refine_args])
    lines = ["| variant | " + " | ".join(f"{p} {r}" for p in PROTOCOLS for r in ("learned", "+ icp")) + " |",
             "|---|" + "---|" * 4]
    for variant in variants + list(extra):
        cells = []
        for short, _ in PROTOCOLS.values():
            for refine in ("none", "icp"):
                base, this = paired_records(args.out / f"B0_{short}_{refine}", args.out / f"{variant}_{short}_{refine}",
                                            "cvsi", "cvsi")
                if variant == "B0" or len(base) == 0:
                    cells.append(f"{100 * np.mean(this):.1f}")
                    continue
                ci = paired_bootstrap(base, this)
                cells.append(f"{100 * ci['mean_b']:.1f} ({100 * ci['diff']:+.1f} [{100 * ci['lo']:+.1f}, {100 * ci['hi']:+.1f}])")
        rows.append(f"| {variant} | " + " | ".join(cells) + " |")
    table = "\n".join(lines + rows)
    (args.out / "ablation.md").write_text(
        "(AR_MSSD+AR_MSPD)/2 in %, cvsi learned-only; in brackets: difference to B0 and its 95% paired-bootstrap "
        f"interval over {args.pairs} pairs per protocol\n\n" + table + "\n")
    print(table)


if __name__ == "__main__":
    main()
