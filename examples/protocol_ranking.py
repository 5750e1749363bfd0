"""Does a rendered protocol rank the methods as real pairs do? Rank correlation of method rows.

    python examples/protocol_ranking.py --rendered real-reference --rendered-pairs 120 --rendered-seed 700 \
        --real data_samples/real/ycbv_pairs --seeds 0,1,2 --out reports/ranking_real_reference

Runs ``regtool bench`` once per ROW (a method, its refinement and options; the rows of
docs/real_queries.md's table) on the rendered protocol (one method seed) and on the real pairs
(method seeds ``--seeds``, their mean), then gives per row AR_BOP on both and, over the rows,
Spearman's rho and Kendall's tau (scipy.stats) between the two. Benches resume: rerun the same
command. Writes OUT/ranking.md and OUT/ranking.json.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy.stats import kendalltau, spearmanr

# label -> (method, refine or None, backend options or None)
ROWS = {
    "open3d_reference (plain Open3D)": ("open3d_reference", None, None),
    "open3d_reference_icp": ("open3d_reference_icp", None, None),
    "fpfh_ransac": ("fpfh_ransac", None, None),
    "fpfh_ransac + point_to_plane": ("fpfh_ransac", "point_to_plane", None),
    "fpfh_fgr": ("fpfh_fgr", None, None),
    "fpfh_fgr + point_to_plane": ("fpfh_fgr", "point_to_plane", None),
    "vfm_fpfh": ("vfm_fpfh", None, None),
    "vfm_fpfh + point_to_plane": ("vfm_fpfh", "point_to_plane", None),
    "ppf": ("ppf", None, None),
    "ppf_icp": ("ppf_icp", None, None),
    "cvsi learned-only (pool=None)": ("cvsi", None, {"pool": None}),
    "cvsi (default)": ("cvsi", None, None),
}


def slug(label: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in label).strip("_")


def bench(data: str, row: tuple, out: Path, pairs: int | None, seed: int, seeds: str | None) -> None:
    method, refine, options = row
    cmd = [sys.executable, "-m", "regtool", "bench", "--data", data, "--methods", method, "--out", str(out),
           "--seed", str(seed), "--gallery", "0", "--no-progress"]
    if pairs:
        cmd += ["--pairs", str(pairs)]
    if seeds:
        cmd += ["--seeds", seeds]
    if refine:
        cmd += ["--refine", refine]
    if options:
        cmd += ["--options", json.dumps({method: options})]
    subprocess.run(cmd, check=True)


def ar_of(out: Path, method: str, seeds: bool) -> float:
    """AR_BOP over all pairs (the mean over method seeds with --seeds)."""
    if seeds:
        return float(json.loads((out / "seeds.json").read_text())["methods"][method]["mean"])
    return float(json.loads((out / "summary.json").read_text())["accuracy"][method]["all"]["AR"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rendered", default="real-reference", help="the rendered protocol (or a render folder)")
    parser.add_argument("--rendered-pairs", type=int, default=120)
    parser.add_argument("--rendered-seed", type=int, default=700, help="a seed no benchmark or fit uses")
    parser.add_argument("--real", default="data_samples/real/ycbv_pairs", help="the real pairs (--data of bench)")
    parser.add_argument("--seeds", default="0,1,2", help="method seeds on the real pairs")
    parser.add_argument("--rows", default=None, help="comma-separated row labels (default: all of ROWS)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    out = Path(args.out)
    labels = list(ROWS) if args.rows is None else [r.strip() for r in args.rows.split(",")]
    table = {}
    for label in labels:
        row = ROWS[label]
        rendered_dir, real_dir = out / "rendered" / slug(label), out / "real" / slug(label)
        bench(args.rendered, row, rendered_dir, args.rendered_pairs, args.rendered_seed, None)
        bench(args.real, row, real_dir, None, 0, args.seeds)
        table[label] = {"rendered": ar_of(rendered_dir, row[0], False), "real": ar_of(real_dir, row[0], True)}
    rendered = np.array([v["rendered"] for v in table.values()])
    real = np.array([v["real"] for v in table.values()])
    rho, tau = spearmanr(rendered, real).statistic, kendalltau(rendered, real).statistic
    lines = [(f"# Method ranking: {args.rendered} ({args.rendered_pairs} pairs, seed {args.rendered_seed}) against "
             f"{args.real} (method seeds {args.seeds})"), "",
             "| row | rendered AR_BOP (%) | real AR_BOP (%, seed mean) |", "|---|---|---|"]
    lines += [f"| {k} | {100 * v['rendered']:.1f} | {100 * v['real']:.1f} |" for k, v in table.items()]
    lines += ["", f"Over {len(table)} rows: Spearman {rho:.2f}, Kendall {tau:.2f}."]
    (out / "ranking.md").write_text("\n".join(lines) + "\n")
    (out / "ranking.json").write_text(json.dumps({"rows": table, "spearman": rho, "kendall": tau}, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
