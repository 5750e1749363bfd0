"""Which cvsi weights ship: a non-inferiority rule fixed before the decision pairs are scored.

    python examples/decide_weights.py --out reports/decision \
        --baseline b0=regtool/weights/cvsi_default.pt,regtool/weights/verifier.json \
        --candidate full=full.pt,training_checkpoints/full_B3_sep_l01_verifier.json \
        --data reports/decision/data/vp reports/decision/data/ch reports/decision/data/rl

(``full.pt``: ``regtool train --export-weights training_checkpoints/full_B3_sep_l01_ckpt_last.pt
full.pt``, the paper's model, which no longer ships; any NAME=WEIGHTS.pt,VERIFIER.json works.)

For every data folder (pairs of validation objects rendered with seeds used for nothing else) and
both modes (``default``: cvsi as shipped, its pool and early stop on; ``learned-only``: pool None),
``regtool bench`` runs method cvsi with each weights file and ITS OWN verifier (resumable). The
per-pair (AR_MSSD+AR_MSPD)/2 of the candidate and the baseline are compared by a paired bootstrap
(10,000 resamples, 95% percentile interval). The candidate ships when, on every folder and in both
modes, its mean difference is at least ``--min-diff`` (-1.0 point) and the interval's lower end at
least ``--min-lower`` (-3.0 points). Folders given to ``--gain-data`` as well (pairs from 0 to 180
degrees, e.g. ``regtool render --protocol real-reference``) are also compared per viewpoint-gap bin
(0-60, 60-90, 90-120, 120-180 degrees): there the candidate must also GAIN, a mean difference above
zero in every bin of the default mode. Writes OUT/decision.md and OUT/decision.json.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from regtool.eval.compare import paired_bootstrap, paired_records
from regtool.eval.report import GAP_BINS_DEG

MODES = {"default": {}, "learned-only": {"pool": None}}


def weights_spec(text: str) -> tuple[str, str, str]:
    """NAME=WEIGHTS.pt,VERIFIER.json -> (name, weights, verifier)."""
    name, files = text.split("=", 1)
    weights, verifier = files.split(",", 1)
    return name, weights, verifier


def compare(a, b, min_diff: float, min_lower: float) -> dict:
    """Per-pair scores of the baseline ``a`` and the candidate ``b`` (N,), in [0, 1] -> the paired
    bootstrap in points (mean_a, mean_b, diff, lo, hi) and ``non_inferior``: diff >= min_diff and
    lo >= min_lower (points)."""
    stats = {k: (100 * v if k in ("mean_a", "mean_b", "diff", "lo", "hi") else v)
             for k, v in paired_bootstrap(a, b).items()}
    stats["non_inferior"] = bool(stats["diff"] >= min_diff and stats["lo"] >= min_lower)
    return stats


def bench(data: Path, out: Path, weights: str, verifier: str, mode_options: dict) -> None:
    options = {"cvsi": {"weights": weights, "verifier": verifier, **mode_options}}
    cmd = [sys.executable, "-m", "regtool", "bench", "--no-progress", "--data", str(data), "--methods", "cvsi",
           "--gallery", "0", "--options", json.dumps(options), "--out", str(out)]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--baseline", type=weights_spec, required=True, metavar="NAME=W.pt,V.json")
    ap.add_argument("--candidate", type=weights_spec, required=True, metavar="NAME=W.pt,V.json")
    ap.add_argument("--data", type=Path, nargs="+", required=True)
    ap.add_argument("--gain-data", type=Path, nargs="*", default=[],
                    help="folders of --data also compared per gap bin, where the candidate must gain")
    ap.add_argument("--min-diff", type=float, default=-1.0, help="points of (AR_MSSD+AR_MSPD)/2")
    ap.add_argument("--min-lower", type=float, default=-3.0, help="points, the interval's lower end")
    args = ap.parse_args()
    rows, ships = [], True
    for data in args.data:
        for mode, mode_options in MODES.items():
            dirs = {}
            for name, weights, verifier in (args.baseline, args.candidate):
                dirs[name] = args.out / f"{data.name}_{mode}_{name}"
                bench(data, dirs[name], weights, verifier, mode_options)
            a, b = paired_records(dirs[args.baseline[0]], dirs[args.candidate[0]], "cvsi", "cvsi")
            stats = compare(a, b, args.min_diff, args.min_lower)
            ships &= stats["non_inferior"]
            rows.append({"data": data.name, "mode": mode, **stats})
            if data not in args.gain_data:
                continue
            for lo, hi in GAP_BINS_DEG:
                a, b = paired_records(dirs[args.baseline[0]], dirs[args.candidate[0]], "cvsi", "cvsi", (lo, hi))
                if len(a) == 0:
                    continue
                stats = compare(a, b, args.min_diff, args.min_lower)
                stats["gain"] = bool(stats["diff"] > 0)
                if mode == "default":
                    ships &= stats["gain"]
                rows.append({"data": f"{data.name} {lo:.0f}-{hi:.0f} deg", "mode": mode, **stats})
    base, cand = args.baseline[0], args.candidate[0]
    lines = [f"# {cand} against {base}: (AR_MSSD+AR_MSPD)/2 %, paired bootstrap 95% interval", "",
             f"Rule: {cand} ships when on every set and mode diff >= {args.min_diff} and lower end >= "
             f"{args.min_lower}" + (f"; on {', '.join(d.name for d in args.gain_data)} per gap bin also a gain "
                                      "(diff > 0) in default mode, the bins' last column" if args.gain_data else "") + ".", "",
             f"| pairs | mode | n | {base} | {cand} | {cand} - {base} [95%] | non-inferior |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['data']} | {r['mode']} | {r['n']} | {r['mean_a']:.1f} | {r['mean_b']:.1f} | "
              f"{r['diff']:+.1f} [{r['lo']:+.1f}, {r['hi']:+.1f}] | "
              + (("gain" if r["gain"] else "NO gain") if "gain" in r else ("yes" if r["non_inferior"] else "NO")) + " |"
              for r in rows]
    lines += ["", f"Decision: ship **{cand if ships else base}**."]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "decision.md").write_text("\n".join(lines) + "\n")
    (args.out / "decision.json").write_text(json.dumps({"rows": rows, "ships": cand if ships else base}, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
