"""Tracking: ``icp`` from a start near the true pose against the default ``cvsi`` from nothing.

The start is what a tracker has, its previous frame's pose (``register(..., method="icp",
init=T)``); both run on the same pairs against cached references.

    python examples/tracking_study.py --data view-pairs --pairs 40
    python examples/tracking_study.py --data data_samples/real/ycbv_000629 --pairs 12 --deg 5,20

Each pair's start is its true T_ref_from_query moved by a rotation of ``--deg`` degrees about a
random axis through the object's centre and a shift of ``--shift`` x the object's diameter in a
random direction (what a frame-to-frame motion and the last estimate's error leave; one draw per
pair and angle, seeded): the ground truth only makes the start, as a tracker's previous output
would, and scores the result afterwards. Rows:

- ``icp track``: ``register(q, ref, method="icp", init=start, **TRACK_OPTIONS)``, two short
  generalized-ICP levels on at most 500 query points;
- ``track, cvsi below P``: the same, and where its ``res.confidence`` is below P (each of
  ``--fallback``) the default ``cvsi`` on the frame instead (a tracker that re-detects when it is
  unsure; its time is both calls' there);
- ``cvsi``: the default, no start (the detector a tracker would fall back to);
- ``open3d_reference_icp``: the plain Open3D FPFH + RANSAC + ICP script, no start (the yardstick
  of docs/speed.md).

Prints per row and angle (AR_MSSD + AR_MSPD) / 2 (%), the share right (MSSD < 0.1 d), the median
seconds per call (cached reference, after one warm-up call per pair), and the AUROC of each
row's ``res.confidence`` (right against wrong), or for the fallback rows how often it ran.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

TRACK_OPTIONS = {"refine_method": "gicp", "levels": ((0.04, 0.08), (0.02, 0.02)), "max_points": 500,
                 "max_iterations": 20}


def perturbed(T_ref_from_query: np.ndarray, centre_ref: np.ndarray, deg: float, shift_m: float,
              rng: np.random.Generator) -> np.ndarray:
    """T (4, 4) moved in the reference frame by a rotation of ``deg`` about a random axis through
    ``centre_ref`` (3,) (metres) and a shift of ``shift_m`` metres in a random direction."""
    from regtool.data.symmetry import rotation_about

    axis, direction = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
    motion = rotation_about(axis, np.radians(deg), centre_ref)
    motion[:3, 3] += shift_m * direction
    return motion @ T_ref_from_query


def _auroc(right: np.ndarray, score: np.ndarray) -> float | None:
    from regtool.eval.recalls import auroc

    return None if right.all() or not right.any() else float(auroc(score, right))


def main(argv=None) -> int:
    import regtool
    from regtool.data.pairs import load_pairs
    from regtool.eval.bench import pose_errors
    from regtool.eval.compare import pair_ar
    from regtool.geometry.se3 import invert_transform

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="view-pairs", help="a protocol name, a regtool render folder or a real frame folder")
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0, help="pair seed (rendering) and the starts' draws")
    ap.add_argument("--deg", default="2,5,10,20", help="start rotations from the truth, degrees")
    ap.add_argument("--shift", type=float, default=0.03, help="start shift, x the object's diameter")
    ap.add_argument("--fallback", default="0.05", help="confidences below which the tracker runs cvsi (one row each)")
    ap.add_argument("--json", help="write the table here")
    args = ap.parse_args(argv)
    angles = [float(a) for a in args.deg.split(",")]
    fallbacks = [float(p) for p in args.fallback.split(",")]
    rng = np.random.default_rng(args.seed)
    pairs = load_pairs(args.data, n_pairs=args.pairs, seed=args.seed)[:args.pairs]

    def call(query, ref, **options):
        regtool.register(query, ref, **options)          # warm: the reference's caches, first-call costs
        t0 = time.perf_counter()
        res = regtool.register(query, ref, **options)
        return res, time.perf_counter() - t0

    def scored(res, pair) -> tuple[float, bool]:
        errors = pose_errors(invert_transform(res.transformation) @ pair.T_ref_m2c, pair)
        return (pair_ar({"errors": errors, "diameter": pair.diameter, "image_width": pair.query.width}),
                bool(errors["mssd"] < 0.1 * pair.diameter))

    rows: dict = {}
    for pair in pairs:
        ref = regtool.prepare_reference(pair.ref)
        detected, t_detect = call(pair.query, ref)
        detect_score = scored(detected, pair)
        rows.setdefault(("cvsi", None), []).append((*detect_score, t_detect, detected.confidence))
        plain, t_plain = call(pair.query, ref, method="open3d_reference_icp")
        rows.setdefault(("open3d_reference_icp", None), []).append((*scored(plain, pair), t_plain, plain.confidence))
        centre = (pair.model_points @ pair.T_ref_m2c[:3, :3].T + pair.T_ref_m2c[:3, 3]).mean(axis=0)
        for deg in angles:
            start = perturbed(pair.T_ref_from_query, centre, deg, args.shift * pair.diameter, rng)
            tracked, t_track = call(pair.query, ref, method="icp", init=start, **TRACK_OPTIONS)
            track_score = scored(tracked, pair)
            rows.setdefault(("icp track", deg), []).append((*track_score, t_track, tracked.confidence))
            for below in fallbacks:
                fell_back = tracked.confidence < below
                loop = (*detect_score, t_track + t_detect, 1.0) if fell_back else (*track_score, t_track, 0.0)
                rows.setdefault((f"track, cvsi below {below:g}", deg), []).append(loop)
        print(pair.pair_id, f"cvsi {detect_score[0]:.2f}", flush=True)

    table = []
    print(f"\n{args.data}, {len(pairs)} pairs, start shift {args.shift:g} d, seed {args.seed}")
    print("| row | start deg | AR | right | median s | confidence AUROC / fallback share |")
    print("|---|---|---|---|---|---|")
    for (name, deg), values in sorted(rows.items(), key=lambda kv: (kv[0][0], kv[0][1] or 0)):
        v = np.array(values, dtype=float)
        extra = (_auroc(v[:, 1] > 0, v[:, 3]) if not name.startswith("track") else float(v[:, 3].mean()))
        row = {"row": name, "deg": deg, "ar": 100 * v[:, 0].mean(), "right": 100 * v[:, 1].mean(),
               "median_s": float(np.median(v[:, 2])), "auroc_or_fallback": extra}
        table.append(row)
        print(f"| {name} | {'-' if deg is None else f'{deg:g}'} | {row['ar']:.1f} | {row['right']:.0f}% | "
              f"{row['median_s']:.3f} | {'-' if extra is None else f'{extra:.2f}'} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(table, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
