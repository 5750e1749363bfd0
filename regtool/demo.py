"""``regtool demo``: register the sample pairs with the default model and the classical
baselines, print a table and write overlay images. Offline, CPU, well under a minute.

The pairs: first four REAL pairs of YCB-Video (a real query against a real reference, two captures
of a mustard bottle or a cracker box 48-180 deg apart: ``regtool/samples/real/``, shipped in the
package), then the rendered pairs: the checkout's ``data_samples/`` (six) when regtool runs from a
checkout, else the two that ship inside the package (``regtool/samples/``). Every result is shown
as it comes, wrong poses included. ``--quick`` registers the first real pair and the two packaged
rendered pairs with ``cvsi`` and ``fpfh_ransac`` only (under a minute on a 2-core CPU)."""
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


def real_samples() -> Path:
    """The real pairs inside the installed package (regtool/samples/real/: 4 real-reference pairs
    of YCB-Video frames, ``regtool.data.real_pairs`` layout)."""
    return bundled_samples() / "real"


def demo_sources(quick: bool = False) -> list:
    """What ``regtool demo`` registers without ``--data``: a list of Pairs, the packaged real pairs
    and then the rendered ones (``--quick``: the first real pair and the packaged rendered pairs)."""
    from regtool.data.pairs import load_pairs

    if quick:
        return load_pairs(real_samples(), n_pairs=1) + load_pairs(bundled_samples())
    return load_pairs(real_samples()) + load_pairs(sample_dir())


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
                        help="pairs folder (default: the packaged real pairs, then the checkout's data_samples/, "
                             "else the packaged rendered pairs)")
    parser.add_argument("--quick", action="store_true",
                        help="one real and two rendered packaged pairs, the default model and fpfh_ransac only")
    parser.add_argument("--out", default="regtool_demo", help="folder for the overlay images")
    parser.add_argument("--figure", default=None,
                        help="also write one image of every pair's query under the first method's pose (JPEG or PNG)")


def register_samples(data=None, methods=DEFAULT_METHODS, refine=None, out="regtool_demo") -> list[dict]:
    """Register every pair (``data``: a ``load_pairs`` source or a list of Pairs; default
    ``demo_sources()``) with every method; returns one row per (pair, method) and writes
    ``out/<pair>_<method>.png`` overlays (green: ground truth, magenta: estimate) and
    ``out/<pair>_<method>_matches.png`` correspondence lines (green: consistent with the pose)."""
    import regtool
    from regtool.data.pairs import load_pairs
    from regtool.eval.bench import pose_errors
    from regtool.eval.records import SUCCESS_MSSD_FRACTION
    import cv2

    import matplotlib.pyplot as plt

    from regtool.viz.figures import correspondence_figure
    from regtool.viz.overlay import pose_overlay
    from regtool.eval.recalls import ar_mspd, ar_mssd
    from regtool.geometry import invert_transform

    pairs = demo_sources() if data is None else data if isinstance(data, list) else load_pairs(data)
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
            rows.append({"pair": pair.pair_id, "method": method, "re_deg": err["re_deg"], "T_est": T_est,
                         "pair_obj": pair, "kind": _kind(pair), "gap_deg": pair.rotation_deg,
                         "right": bool(err["mssd"] < SUCCESS_MSSD_FRACTION * pair.diameter),
                         "te_mm": 1000 * err["te_m"], "ar": ar, "seconds": seconds, "load_s": load,
                         "confidence": res.confidence})
    return rows


def _kind(pair) -> str:
    from regtool.data.real_pairs import REAL_PAIRS_PROTOCOL

    return "real" if pair.protocol == REAL_PAIRS_PROTOCOL else "rendered"


def format_table(rows: list[dict]) -> str:
    """Per method and kind of pair (real or rendered): rotation error (deg) and translation error
    (mm), their means, AR (mean of AR_MSSD and AR_MSPD), median seconds per pair
    (``res.timings["total"]``) and, apart, the one-off loading (imports, model weights:
    ``res.timings["load"]`` summed over the calls)."""
    lines = ["| method | pairs of | pairs | rot. err (deg) | trans. err (mm) | AR (MSSD+MSPD)/2 | s/pair | load s (once) |",
             "|---|---|---|---|---|---|---|---|"]
    for method, kind in dict.fromkeys((r["method"], r["kind"]) for r in rows):
        rs = [r for r in rows if r["method"] == method and r["kind"] == kind]
        lines.append(f"| {method} | {kind} | {len(rs)} | {np.mean([r['re_deg'] for r in rs]):.1f} | "
                     f"{np.mean([r['te_mm'] for r in rs]):.1f} | {np.mean([r['ar'] for r in rs]):.3f} | "
                     f"{np.median([r['seconds'] for r in rs]):.2f} | {sum(r.get('load_s', 0.0) for r in rs):.2f} |")
    return "\n".join(lines)


def write_figure(rows: list[dict], path, tile_px: int = 240, per_row: int = 5) -> Path:
    """One image of the first method's rows: per pair the query crop with the object's outline
    under the ground truth (green) and the estimate (magenta), captioned with the viewpoint gap,
    right or wrong (MSSD < 0.1 d, symmetries counted), the rotation error (deg, symmetries not
    counted) and ``res.confidence``. Tiles are ``tile_px`` square, ``per_row`` a row."""
    import cv2

    from regtool.eval.gallery import overlay_image

    first = [r for r in rows if r["method"] == rows[0]["method"]]
    tiles = []
    for r in first:
        crop = overlay_image(r["pair_obj"], r["T_est"])
        scale = (tile_px - 40) / max(crop.shape[:2])
        crop = cv2.resize(crop, (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale))),
                          interpolation=cv2.INTER_AREA)
        tile = np.full((tile_px, tile_px, 3), 255, np.uint8)
        y0, x0 = (tile_px - 40 - crop.shape[0]) // 2, (tile_px - crop.shape[1]) // 2
        tile[y0:y0 + crop.shape[0], x0:x0 + crop.shape[1]] = crop
        for k, text in enumerate((f"{r['kind']}, {r['gap_deg']:.0f} deg apart",
                                  f"{'right' if r['right'] else 'wrong'}, {r['re_deg']:.0f} deg off, "
                                  f"conf {r['confidence']:.2f}")):
            cv2.putText(tile, text, (6, tile_px - 24 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                        cv2.LINE_AA)
        tiles.append(tile)
    while len(tiles) % per_row:
        tiles.append(np.full((tile_px, tile_px, 3), 255, np.uint8))
    grid = np.vstack([np.hstack(tiles[i:i + per_row]) for i in range(0, len(tiles), per_row)])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
    return path


def run(args) -> int:
    methods = args.methods or ",".join(QUICK_METHODS if args.quick else DEFAULT_METHODS)
    methods = [m.strip() for m in methods.split(",") if m.strip()]
    data = args.data or demo_sources(quick=args.quick)
    rows = register_samples(data, methods, args.refine, args.out)
    if not rows:
        print("regtool demo: no method ran", file=sys.stderr)
        return 1
    print(format_table(rows))
    print(f"overlays (green: ground truth, magenta: estimate) in {Path(args.out).resolve()}")
    if args.figure:
        print(f"figure: {write_figure(rows, args.figure)}")
    return 0
