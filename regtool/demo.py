"""``regtool demo``: register the sample pairs with the default model and the classical
baselines, print a table and write overlay images. Offline, CPU, well under a minute.

The pairs: the checkout's ``data_samples/`` (six pairs) when regtool runs from a checkout, else
the two pairs that ship inside the package (``regtool/samples/``). ``--quick`` registers the
packaged pairs with ``cvsi`` and ``fpfh_ransac`` only (under a minute on a 2-core CPU)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from time import perf_counter

import numpy as np

DEFAULT_METHODS = ("cvsi", "vfm_fpfh", "fpfh_ransac", "ppf_icp")
QUICK_METHODS = ("cvsi", "fpfh_ransac")


def bundled_samples() -> Path:
    """The sample pairs inside the installed package (regtool/samples/: 2 pairs, BOP layout)."""
    path = Path(__file__).resolve().parent / "samples"
    if not (path / "pairs.json").exists():
        from regtool.errors import InputError

        raise InputError(f"samples: {path / 'pairs.json'} is missing; the regtool installation is incomplete "
                         "(reinstall it: the wheel ships regtool/samples/)")
    return path


def sample_dir() -> Path:
    """The checkout's data_samples/ (6 rendered pairs with ground truth) when regtool runs from
    a checkout, else the pairs inside the package (``bundled_samples()``)."""
    checkout = Path(__file__).resolve().parent.parent / "data_samples"
    if (checkout / "pairs.json").exists():
        return checkout
    return bundled_samples()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--methods", default=None,
                        help=f"comma-separated methods (default: {','.join(DEFAULT_METHODS)}; "
                             f"with --quick: {','.join(QUICK_METHODS)})")
    parser.add_argument("--refine", default=None, help="ICP variant applied after every method")
    parser.add_argument("--data", default=None,
                        help="pairs folder (default: the checkout's data_samples/, else the packaged samples)")
    parser.add_argument("--quick", action="store_true",
                        help="the packaged pairs (2) with the default model and fpfh_ransac only")
    parser.add_argument("--out", default="regtool_demo", help="folder for the overlay images")


def register_samples(data=None, methods=DEFAULT_METHODS, refine=None, out="regtool_demo") -> list[dict]:
    """Register every pair with every method; returns one row per (pair, method) and writes
    ``out/<pair>_<method>.png`` overlays (green: ground truth, magenta: estimate) and
    ``out/<pair>_<method>_matches.png`` correspondence lines (green: consistent with the pose)."""
    import regtool
    from regtool.data.pairs import load_pairs
    from regtool.eval.bench import pose_errors
    import cv2

    import matplotlib.pyplot as plt

    from regtool.viz.figures import correspondence_figure
    from regtool.viz.overlay import pose_overlay
    from regtool.eval.recalls import ar_mspd, ar_mssd
    from regtool.geometry import invert_transform

    pairs = load_pairs(data or sample_dir())
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    available = set(regtool.methods())
    rows = []
    for method in methods:
        if method not in available:
            print(f"skipping {method}: not available ({sorted(available)})")
            continue
        for pair in pairs:
            t0 = perf_counter()
            res = regtool.register(pair.query, pair.ref, method=method, refine=refine)
            wall = perf_counter() - t0
            seconds = res.timings.get("total", wall)     # the pair's time; loading is apart
            load = res.timings.get("load", 0.0)
            T_est = invert_transform(res.transformation) @ pair.T_ref_m2c
            err = pose_errors(T_est, pair)
            ar = 0.5 * (ar_mssd([err["mssd"]], [pair.diameter]) + ar_mspd([err["mspd"]], [pair.query.width]))
            img = pose_overlay(pair.query.rgb, pair.query.K, pair.model_points, T_est, pair.T_query_m2c)
            cv2.imwrite(str(out / f"{pair.pair_id}_{method}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            fig = correspondence_figure(pair.query, pair.ref, res)
            fig.savefig(out / f"{pair.pair_id}_{method}_matches.png", dpi=80)
            plt.close(fig)
            rows.append({"pair": pair.pair_id, "method": method, "re_deg": err["re_deg"],
                         "te_mm": 1000 * err["te_m"], "ar": ar, "seconds": seconds, "load_s": load,
                         "confidence": res.confidence})
    return rows


def format_table(rows: list[dict]) -> str:
    """Per-method means: rotation error (deg), translation error (mm), AR (mean of AR_MSSD and
    AR_MSPD), median seconds per pair (``res.timings["total"]``) and, apart, the one-off loading
    (imports, model weights: ``res.timings["load"]`` summed over the method's calls)."""
    lines = ["| method | pairs | rot. err (deg) | trans. err (mm) | AR (MSSD+MSPD)/2 | s/pair | load s (once) |",
             "|---|---|---|---|---|---|---|"]
    for method in dict.fromkeys(r["method"] for r in rows):
        rs = [r for r in rows if r["method"] == method]
        lines.append(f"| {method} | {len(rs)} | {np.mean([r['re_deg'] for r in rs]):.1f} | "
                     f"{np.mean([r['te_mm'] for r in rs]):.1f} | {np.mean([r['ar'] for r in rs]):.3f} | "
                     f"{np.median([r['seconds'] for r in rs]):.2f} | {sum(r.get('load_s', 0.0) for r in rs):.2f} |")
    return "\n".join(lines)


def run(args) -> int:
    methods = args.methods or ",".join(QUICK_METHODS if args.quick else DEFAULT_METHODS)
    methods = [m.strip() for m in methods.split(",") if m.strip()]
    data = args.data or (bundled_samples() if args.quick else None)
    rows = register_samples(data, methods, args.refine, args.out)
    if not rows:
        print("regtool demo: no method ran", file=sys.stderr)
        return 1
    print(format_table(rows))
    print(f"overlays (green: ground truth, magenta: estimate) in {Path(args.out).resolve()}")
    return 0
