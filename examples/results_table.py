"""The README's results table, every row from this one command on one machine:

    python examples/results_table.py --out reports/results_table \
        [--view DIR_OR_PROTOCOL] [--challenging DIR_OR_PROTOCOL] [--real FOLDER,FOLDER]
        [--real-pairs PAIR_LIST] [--seeds 0,1,2] [--pairs N]

Rows: plain Open3D (``open3d_reference`` and its ICP), each classical method raw and with
``refine="point_to_plane"``, ``vfm_fpfh``, ``cvsi`` learned-only (``pool=None``, raw and refined),
and the default ``cvsi``. Columns: (AR_MSSD+AR_MSPD)/2 and median s/pair on rendered view pairs and challenging
pairs of validation objects (method seed 0), AR on the real queries against rendered references
and AR on the real-vs-real pairs of ``--real-pairs`` (each the mean over ``--seeds`` and the
spread between seeds). Every bench resumes, so an interrupted run continues. Writes
OUT/results_table.md, stamped with the machine, the regtool version and this command.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

ROWS = [  # (row name, method, refine, backend options)
    ("plain Open3D (open3d_reference)", "open3d_reference", None, {}),
    ("plain Open3D + its ICP (open3d_reference_icp)", "open3d_reference_icp", None, {}),
    ("fpfh_ransac", "fpfh_ransac", None, {}),
    ("fpfh_ransac + point_to_plane", "fpfh_ransac", "point_to_plane", {}),
    ("fpfh_fgr + point_to_plane", "fpfh_fgr", "point_to_plane", {}),
    ("ppf", "ppf", None, {}),
    ("ppf_icp", "ppf_icp", None, {}),
    ("vfm_fpfh + point_to_plane", "vfm_fpfh", "point_to_plane", {}),
    ("cvsi learned-only (pool=None)", "cvsi", None, {"pool": None}),
    ("cvsi learned-only + point_to_plane", "cvsi", "point_to_plane", {"pool": None}),
    ("cvsi (default)", "cvsi", None, {}),
]


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_")


def _rendered_cell(out: Path, data: str, row, n_pairs: int | None) -> tuple[float, float]:
    """((AR_MSSD+AR_MSPD)/2 %, median s/pair) of one row on one rendered set."""
    from regtool.eval.bench import BenchSpec, run_bench

    name, method, refine, options = row
    spec = BenchSpec(methods=[method], data=data, n_pairs=n_pairs, refine=refine,
                     options={method: options} if options else {})
    report = run_bench(data, spec, out / _slug(name), progress=False)
    summary = json.loads((report / "summary.json").read_text())
    acc = summary["accuracy"][method]["all"]
    seconds = [r["seconds"] for r in _records(report) if r.get("seconds") is not None]
    return 50.0 * (acc["AR_MSSD"] + acc["AR_MSPD"]), statistics.median(seconds)


def _records(report: Path) -> list[dict]:
    from regtool.eval.bench import load_records

    return load_records(report)[0]


def _real_cell(out: Path, data: str, seeds: list[int], row, n_pairs: int | None) -> tuple[float, float]:
    """(AR %, spread %) of one row on real pairs (``data``: frame folders, comma-separated, or a
    real-reference pair list) over the method seeds."""
    from regtool.eval.bench import BenchSpec
    from regtool.eval.seeds import run_seeds, seed_summary

    name, method, refine, options = row
    spec = BenchSpec(methods=[method], data=data, n_pairs=n_pairs, refine=refine,
                     options={method: options} if options else {})
    folder = out / _slug(name)
    run_seeds(data, spec, folder, seeds, progress=False)
    summary = seed_summary(folder, seeds)[method]
    return 100.0 * summary["mean"], 100.0 * summary["spread"]


def main(argv=None) -> int:
    import regtool
    from regtool.eval.bench import describe_machine

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--view", default="reports/readme_pairs/vp",
                        help="rendered view pairs (default: regtool render --split val --objects 20 --pairs 40 "
                             "--protocol view-pairs --seed 100)")
    parser.add_argument("--challenging", default="reports/readme_pairs/ch", help="rendered challenging pairs (seed 200)")
    parser.add_argument("--real", default="data_samples/real/ycbv_000629,data_samples/real/ycbv_000001")
    parser.add_argument("--real-pairs", default="data_samples/real/ycbv_pairs",
                        help="a real-reference pair list: real query against real reference")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--pairs", type=int, default=None, help="the first N pairs of each set (default: all)")
    args = parser.parse_args(argv)
    out, seeds = Path(args.out), [int(s) for s in args.seeds.split(",")]
    lines = []
    for row in ROWS:
        view_ar, view_s = _rendered_cell(out / "view", args.view, row, args.pairs)
        ch_ar, ch_s = _rendered_cell(out / "challenging", args.challenging, row, args.pairs)
        real_ar, real_spread = _real_cell(out / "real", args.real, seeds, row, args.pairs)
        pairs_ar, pairs_spread = _real_cell(out / "real_pairs", args.real_pairs, seeds, row, args.pairs)
        lines.append(f"| {row[0]} | {view_ar:.1f} | {view_s:.2f} | {ch_ar:.1f} | {ch_s:.2f} | "
                     f"{real_ar:.1f} ({real_spread:.1f}) | {pairs_ar:.1f} ({pairs_spread:.1f}) |")
        print(lines[-1], flush=True)
    machine = describe_machine()
    stamp = (f"regtool {regtool.__version__}; {machine.get('cpu', 'unknown CPU')}, {machine.get('usable_cores', '?')} cores; "
             f"`python {' '.join(['examples/results_table.py'] + sys.argv[1:])}`")
    header = ("| method | view pairs: (AR_MSSD+AR_MSPD)/2 | s/pair | challenging: (AR_MSSD+AR_MSPD)/2 | s/pair | "
              "real queries: AR (spread) | real references: AR (spread) |")
    table = "\n".join([header, "|---|---|---|---|---|---|---|", *lines, "", stamp])
    (out / "results_table.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
