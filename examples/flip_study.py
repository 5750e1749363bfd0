"""Flipped candidates for wide gaps: can a 180-degree flip of the default's pick, scored by the
verifier, recover a box seen from its other side?

    python examples/flip_study.py --pairs 60 --angle 150,180 --out reports/flip_boxes
    python examples/flip_study.py --pairs 60 --angle 0,180 --out reports/flip_control

Pairs: the rendered ``real-reference`` protocol (real-capture sensor and bleed masks on both
views, random and resting turns) restricted to ``--angle``, on box-like and near-symmetric
objects: procedural textured boxes (validation seeds), and the YCB-Video cracker box, gelatin
box and mustard bottle meshes of data_samples/real. For every pair the default ``cvsi`` runs as
a user calls it; then, with the pair's ground truth used ONLY to score the outcome:

- oracle: does the verifier's selection score prefer the true pose over the default's pick?
  (Without that, no extra candidate can help: the selection stage would not pick it.)
- flips: each candidate of the default's selection (its ``selection_poses``, best first, the
  top ``--flip-top``) turned 180 deg about each principal axis of the object cloud the candidate
  implies (reference points and mapped query points, through their centroid), and pushed
  0 / 0.25 / 0.5 / 0.75 x the reference extent away from the reference camera (a box's back lies
  behind its front); these plus the default's pick go through the selection stage (scored,
  best 5 refined, picked) and the pick is compared with the default's.

Writes OUT/flip_study.json (per pair) and OUT/flip_study.md (rates, seconds per pair).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from time import perf_counter

import numpy as np

import regtool
from regtool.data import primitives as prim
from regtool.data.asset import MeshAsset
from regtool.data.mesh_sources import load_mesh
from regtool.data.pairs import PROTOCOLS, object_pool, render_pair
from regtool.data.symmetry import detect_symmetries
from regtool.data.textures import make_texture, texture_atlas
from regtool.eval.metrics import mssd
from regtool.geometry import invert_transform
from regtool.pipeline.selection import SelectionStage
from regtool.preprocess import prepare_pair

REPO = Path(__file__).resolve().parents[1]
YCB_MESHES = ("ycbv_000629/models/003_cracker_box.ply", "ycbv_000001/models/009_gelatin_box.ply",
              "ycbv_000629/models/006_mustard_bottle.ply")
PUSH_REL = (0.0, 0.25, 0.5, 0.75)
SUCCESS = 0.1        # MSSD < this x the diameter


def procedural_box(seed: int) -> MeshAsset:
    """A textured box of YCB-box proportions (longest side 8-25 cm), deterministic in seed."""
    rng = np.random.default_rng([seed, 31337])
    size = np.sort(rng.uniform([0.03, 0.06, 0.08], [0.07, 0.15, 0.25]))
    part = prim.box(*size)
    kind = str(rng.choice(["label", "stripes", "blobs", "checkers", "noise"]))
    uv = np.clip(part.uvs, 0.004, 0.996)
    asset = MeshAsset(obj_id=f"box_{seed:04d}", vertices=part.vertices - part.vertices.mean(0),
                      triangles=part.triangles, mode="texture", triangle_uvs=uv[part.triangles].astype(np.float32),
                      texture=texture_atlas([make_texture(rng, kind, 128)]))
    asset.symmetries_discrete, asset.symmetries_continuous = detect_symmetries(asset)
    return asset


def targets(n_boxes: int) -> list[MeshAsset]:
    real = REPO / "data_samples" / "real"
    ycb = [load_mesh(real / rel, detect_symmetry=True) for rel in YCB_MESHES if (real / rel).exists()]
    return ycb + [procedural_box(10_000 + i) for i in range(n_boxes)]


def rot180_about(axis: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(4, 4): the half turn about the line through ``centre`` along unit ``axis``."""
    T = np.eye(4)
    T[:3, :3] = 2.0 * np.outer(axis, axis) - np.eye(3)
    T[:3, 3] = centre - T[:3, :3] @ centre
    return T


def flips(T: np.ndarray, query_points: np.ndarray, ref_points: np.ndarray, extent: float) -> list[np.ndarray]:
    """The half turns of candidate T (T_ref_from_query) about the principal axes of the object
    cloud it implies, each pushed PUSH_REL x extent away from the reference camera."""
    mapped = query_points @ T[:3, :3].T + T[:3, 3]
    cloud = np.concatenate([mapped, ref_points])
    centre = cloud.mean(0)
    _, _, axes = np.linalg.svd(cloud - centre, full_matrices=False)
    away = ref_points.mean(0) / np.linalg.norm(ref_points.mean(0))    # the reference camera's ray
    out = []
    for axis in axes:
        F = rot180_about(axis, centre) @ T
        for push in PUSH_REL:
            P = F.copy()
            P[:3, 3] += push * extent * away
            out.append(P)
    return out


def right(T_rel: np.ndarray, pair) -> tuple[bool, float]:
    T_q = invert_transform(T_rel) @ pair.T_ref_m2c
    err = mssd(T_q, pair.T_query_m2c, pair.model_points, pair.symmetries) / pair.diameter
    return bool(err < SUCCESS), float(err)


def study_pair(pair, flip_top: int) -> dict:
    res = regtool.register(pair.query, pair.ref, seed=0)
    ok, err = right(res.transformation, pair)
    query_view, ref_view = prepare_pair(pair.query, pair.ref)
    stage = SelectionStage(query_view, ref_view)
    T_gt = pair.T_ref_from_query
    s = stage.score(np.stack([res.transformation, T_gt]))["verifier"]
    t0 = perf_counter()
    candidates = [np.asarray(c) for c in res.info.get("selection_poses", [])][:flip_top] or [res.transformation]
    Ts = [res.transformation] + [F for T in candidates for F in flips(T, query_view.points, ref_view.points,
                                                                       ref_view.extent)]
    selection = stage.select(np.stack(Ts), ["pick"] + [f"flip_{i}" for i in range(len(Ts) - 1)], refine_top=5)
    seconds = perf_counter() - t0
    closest = min(right(T, pair)[1] for T in Ts[1:])       # the hypotheses' best, before any refinement
    flip_ok, flip_err = right(selection.pose, pair)
    return {"pair_id": pair.pair_id, "obj_id": pair.obj_id, "rotation_deg": float(pair.rotation_deg),
            "turn": pair.meta.get("turn", "random"), "default_right": ok, "default_mssd_d": err,
            "confidence": float(res.confidence), "verifier_pick": float(s[0]), "verifier_truth": float(s[1]),
            "flip_right": flip_ok, "flip_mssd_d": flip_err, "closest_flip_mssd_d": closest,
            "flip_won": selection.index != 0,
            "flip_probability": float(selection.probability), "flip_seconds": seconds,
            "default_seconds": float(res.timings.get("total", np.nan))}


def percent(flags) -> float:
    flags = list(flags)
    return 100.0 * float(np.mean(flags)) if flags else float("nan")


def summary(rows: list[dict]) -> str:
    wrong = [r for r in rows if not r["default_right"]]
    columns = {
        "pairs": f"{len(rows)}",
        "default right (%)": f"{percent(r['default_right'] for r in rows):.1f}",
        "with flips right (%)": f"{percent(r['flip_right'] for r in rows):.1f}",
        "gained": f"{sum(r['flip_right'] and not r['default_right'] for r in rows)}",
        "lost": f"{sum(r['default_right'] and not r['flip_right'] for r in rows)}",
        "a flip picked (%)": f"{percent(r['flip_won'] for r in rows):.1f}",
        "wrong picks: the verifier scores the truth higher (%)":
            f"{percent(r['verifier_truth'] > r['verifier_pick'] for r in wrong):.1f} of {len(wrong)}",
        "wrong picks: a flip within 0.1 d (%)": f"{percent(r['closest_flip_mssd_d'] < SUCCESS for r in wrong):.1f}",
        "flip step s/pair (median)": f"{np.median([r['flip_seconds'] for r in rows]):.3f}",
        "default s/pair (median)": f"{np.median([r['default_seconds'] for r in rows]):.3f}",
    }
    return "\n".join(["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns),
                      "| " + " | ".join(columns.values()) + " |"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=60)
    parser.add_argument("--angle", default="150,180", help="lo,hi: the relative rotation range, degrees")
    parser.add_argument("--boxes", type=int, default=9, help="procedural boxes beside the YCB meshes")
    parser.add_argument("--flip-top", type=int, default=3, help="selection candidates flipped, best first")
    parser.add_argument("--seed", type=int, default=71, help="pair seed (never one a benchmark uses)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    lo, hi = (float(v) for v in args.angle.split(","))
    protocol = dataclasses.replace(PROTOCOLS["real-reference"], angle_range=(lo, hi))
    objects = targets(args.boxes)
    distractors = object_pool("val", range(10, 18), detect_symmetry=False)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "flip_study.json"
    rows = json.loads(path.read_text()) if path.exists() else []
    for i in range(len(rows), args.pairs):          # resumes
        pair = render_pair(i, protocol, objects, distractors, seed=args.seed, write_meshes=False)
        rows.append(study_pair(pair, args.flip_top))
        path.write_text(json.dumps(rows, indent=1))
        print(i, rows[-1]["obj_id"], f"{rows[-1]['rotation_deg']:.0f}", rows[-1]["default_right"], rows[-1]["flip_right"],
              flush=True)
    table = summary(rows)
    (out / "flip_study.md").write_text(f"# Flipped candidates, {lo:.0f}-{hi:.0f} deg, seed {args.seed}\n\n{table}\n")
    print(table)


if __name__ == "__main__":
    main()
