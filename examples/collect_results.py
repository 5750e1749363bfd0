"""Combine several `regtool bench` reports into one Markdown table (the model card's and README's).

    python examples/collect_results.py LABEL=DIR [LABEL=DIR ...] [--bins]

Each DIR is a bench output folder; LABEL prefixes its methods (e.g. "learned-only" for a cvsi
run with pool=None). Columns per protocol: AR (BOP: VSD, MSSD, MSPD), AR_MSSD+MSPD (the mean of
AR_MSSD and AR_MSPD, the target metric of issue 7) and the median seconds per pair.
"""
import argparse
import json
from collections import defaultdict
from pathlib import Path


def rows_of(label: str, folder: Path) -> list[dict]:
    s = json.loads((folder / "summary.json").read_text())
    refine = s["spec"]["refine"]
    rows = []
    for method, acc in s["accuracy"].items():
        name = method + (f" {label}" if label else "") + (f" + {refine}" if refine else "")
        for group, g in acc["groups"].items():
            rows.append({"name": name, "group": group, "ar": g["AR"], "mm": 0.5 * (g["AR_MSSD"] + g["AR_MSPD"]),
                         "n": g["n"], "s": s["timing"].get(method, {}).get("median_s"),
                         "bins": acc.get("rotation_bins", [])})
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="LABEL=DIR (LABEL may be empty: =DIR)")
    ap.add_argument("--bins", action="store_true", help="also print AR per 10-degree rotation bin")
    args = ap.parse_args()
    rows = []
    for spec in args.runs:
        label, _, folder = spec.partition("=")
        rows += rows_of(label, Path(folder))
    groups = list(dict.fromkeys(r["group"] for r in rows))
    table = defaultdict(dict)
    for r in rows:
        table[r["name"]][r["group"]] = r
    head = "| method | " + " | ".join(f"{g}: AR | {g}: (AR_MSSD+AR_MSPD)/2 | {g}: s/pair" for g in groups) + " |"
    print(head)
    print("|---" * (1 + 3 * len(groups)) + "|")
    for name, by_group in table.items():
        cells = []
        for g in groups:
            r = by_group.get(g)
            cells += ["-", "-", "-"] if r is None else [f"{100 * r['ar']:.1f}", f"{100 * r['mm']:.1f}",
                                                        "-" if r["s"] is None else f"{r['s']:.2f}"]
        print(f"| {name} | " + " | ".join(cells) + " |")
    if args.bins:
        for g in groups:
            print(f"\nAR (%) per relative-rotation bin, {g}:\n")
            named = [(n, bg[g]) for n, bg in table.items() if g in bg]
            bins = [b for b in named[0][1]["bins"] if b["n"]]
            print("| method | " + " | ".join(f"{b['lo_deg']:.0f}-{b['hi_deg']:.0f}" for b in bins) + " |")
            print("|---" * (1 + len(bins)) + "|")
            for n, r in named:
                ar = {(b["lo_deg"], b["hi_deg"]): b["AR"] for b in r["bins"] if b["n"]}
                print(f"| {n} | " + " | ".join(f"{100 * ar.get((b['lo_deg'], b['hi_deg']), 0):.0f}" for b in bins) + " |")


if __name__ == "__main__":
    main()
