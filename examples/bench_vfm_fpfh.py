"""Benchmark (not a test): vfm_fpfh against fpfh_ransac, with and without ICP, and a fusion-weight
study, on rendered view-pair and challenging pairs of VALIDATION objects.

    python examples/bench_vfm_fpfh.py --n 30 --out bench_vfm_fpfh.jsonl

Pairs come from ``regtool.data.pairs.load_pairs(protocol, n)`` when that module exists; otherwise
they are rendered here from validation procedural objects (regtool.data.objects, scene.py):
"view-pairs" draws the relative rotation uniformly in 0-90 degrees, "challenging" in 60-90
degrees with the query mask dilated (regtool.data.masks.challenging_dilation). Each view is its
own scene (camera, light, background, table). Metrics: MSSD recall averaged over thresholds
0.05..0.5 of the diameter (AR_MSSD), success rate MSSD < 0.1 d, median seconds per pair.
Results append to a JSONL file (resumable: finished (pair, method) records are skipped).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from time import perf_counter

import numpy as np
import torch
from tqdm import tqdm

import regtool
from regtool.eval.metrics import mssd

THRESHOLDS = np.arange(0.05, 0.51, 0.05)


class SimplePair:
    def __init__(self, pair_id, query, ref, T_q, T_r, model_points, diameter, symmetries, angle):
        self.pair_id, self.query, self.ref = pair_id, query, ref
        self.T_query_m2c, self.T_ref_m2c = T_q, T_r
        self.model_points, self.diameter, self.symmetries, self.rotation_deg = model_points, diameter, symmetries, angle


def render_pairs(protocol: str, n: int, seed: int = 0) -> list:
    from scipy.spatial.transform import Rotation

    from regtool.data.masks import challenging_dilation
    from regtool.data.objects import cached_procedural_object, object_seed
    from regtool.data.scene import SceneConfig, build_scene
    from regtool.data.symmetry import symmetry_transforms

    rng = np.random.default_rng(seed + (0 if protocol == "view-pairs" else 1000))
    cfg = SceneConfig(n_distractors=(0, 0))
    pairs = []
    for i in tqdm(range(n), desc=f"render {protocol}"):
        obj = cached_procedural_object(object_seed("val", i % max(1, n // 2)))
        syms = symmetry_transforms(obj.symmetries_discrete, obj.symmetries_continuous, 0.05)
        lo, hi = (0.0, 90.0) if protocol == "view-pairs" else (60.0, 90.0)
        angle = rng.uniform(lo, hi)
        axis = rng.normal(size=3)
        R_r = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
        R_q = Rotation.from_rotvec(np.deg2rad(angle) * axis / np.linalg.norm(axis)).as_matrix() @ R_r
        views = []
        for R in (R_q, R_r):
            spec = build_scene(rng, obj, R, [], cfg)
            v = spec.render()
            views.append((v, spec.objects[0].T_m2c))
        (vq, T_q), (vr, T_r) = views
        mask_q = vq.mask_visib
        if protocol == "challenging":
            mask_q = challenging_dilation(mask_q, rng)
        q = regtool.Observation(rgb=vq.rgb, depth=vq.depth_m, K=vq.K, mask=mask_q, depth_scale=1.0)
        r = regtool.Observation(rgb=vr.rgb, depth=vr.depth_m, K=vr.K, mask=vr.mask_visib, depth_scale=1.0)
        pts = obj.vertices[np.random.default_rng(i).choice(len(obj.vertices), min(1500, len(obj.vertices)), replace=False)]
        pairs.append(SimplePair(f"{protocol}-{i:04d}", q, r, T_q, T_r, pts, float(obj.diameter), syms, angle))
    return pairs


def load(protocol: str, n: int) -> tuple[list, str]:
    try:
        from regtool.data.pairs import load_pairs
    except ImportError:
        return render_pairs(protocol, n), "rendered by bench_vfm_fpfh.py (regtool.data.pairs missing)"
    return load_pairs(protocol, n), "regtool.data.pairs.load_pairs"


def run_method(pair, method: str, refine, options: dict) -> dict:
    t0 = perf_counter()
    try:
        res = regtool.register(pair.query, pair.ref, method=method, refine=refine, **options)
        T_rel, conf, failure = res.transformation, res.confidence, res.info.get("failure")
    except regtool.InputError as exc:
        T_rel, conf, failure = np.eye(4), 0.0, f"InputError: {exc}"
    seconds = perf_counter() - t0
    T_q_est = regtool.absolute_pose(T_rel, pair.T_ref_m2c)
    err = mssd(T_q_est, pair.T_query_m2c, pair.model_points, pair.symmetries) / pair.diameter
    return {"mssd_rel": err, "seconds": seconds, "confidence": conf, "failure": failure,
            "rotation_deg": float(pair.rotation_deg)}


def summarise(rows: list[dict]) -> dict:
    err = np.array([r["mssd_rel"] for r in rows])
    conf = np.array([r["confidence"] for r in rows])
    ok = err < 0.1
    out = {"n": len(rows), "AR_MSSD": float(np.mean([(err < t).mean() for t in THRESHOLDS])),
           "success@0.1d": float(ok.mean()), "median_s": float(np.median([r["seconds"] for r in rows]))}
    if ok.any() and (~ok).any():   # AUROC of confidence for success
        out["conf_auroc"] = float((conf[ok][:, None] > conf[~ok][None]).mean()
                                  + 0.5 * (conf[ok][:, None] == conf[~ok][None]).mean())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=30, help="pairs per protocol")
    ap.add_argument("--out", default="bench_vfm_fpfh.jsonl")
    ap.add_argument("--weights", default="0,0.25,0.5,0.75,1", help="fusion weights of the study")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    done = {}
    if out.exists():
        for line in out.read_text().splitlines():
            rec = json.loads(line)
            done[(rec["pair_id"], rec["config"])] = rec
    configs = {"fpfh_ransac": ("fpfh_ransac", None, {}),
               "fpfh_ransac+icp": ("fpfh_ransac", "point_to_plane", {}),
               "vfm_fpfh": ("vfm_fpfh", None, {}),
               "vfm_fpfh+icp": ("vfm_fpfh", "point_to_plane", {})}
    study = {f"vfm_fpfh w={w}": ("vfm_fpfh", None, {"fusion_weight": float(w)}) for w in args.weights.split(",")}
    summary = {}
    for protocol in ("view-pairs", "challenging"):
        pairs, source = load(protocol, args.n)
        print(f"{protocol}: {len(pairs)} pairs from {source}")
        todo = dict(configs, **(study if protocol == "view-pairs" else {}))
        with out.open("a") as fh:
            for pair in tqdm(pairs, desc=protocol):
                for name, (method, refine, options) in todo.items():
                    if (pair.pair_id, name) in done:
                        continue
                    rec = {"pair_id": pair.pair_id, "protocol": protocol, "config": name,
                           **run_method(pair, method, refine, options)}
                    done[(pair.pair_id, name)] = rec
                    fh.write(json.dumps(rec) + "\n")
                    fh.flush()
        for name in todo:
            rows = [r for (pid, c), r in done.items() if c == name and r["protocol"] == protocol]
            summary[(protocol, name)] = summarise(rows)
    print(f"\n{'protocol':12s} {'config':22s} {'n':>4s} {'AR_MSSD':>8s} {'succ@.1d':>9s} {'med s':>7s} {'conf AUROC':>10s}")
    for (protocol, name), s in summary.items():
        print(f"{protocol:12s} {name:22s} {s['n']:4d} {s['AR_MSSD']:8.3f} {s['success@0.1d']:9.3f} "
              f"{s['median_s']:7.3f} {s.get('conf_auroc', float('nan')):10.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
