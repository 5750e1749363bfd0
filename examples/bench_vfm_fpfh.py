"""Benchmark (not a test): vfm_fpfh against fpfh_ransac, with and without ICP, and a fusion-weight
study, on rendered view-pair and challenging pairs of VALIDATION objects.

    python examples/bench_vfm_fpfh.py --n 48 --out bench_vfm_fpfh.jsonl
    python examples/bench_vfm_fpfh.py --split train --n 30 --out tune.jsonl   # tuning set

Pairs come from ``regtool.data.pairs.load_pairs(protocol, n)`` (VALIDATION objects, the default)
or, with ``--split train``, from ``generate_pairs(..., split="train")`` over 20 training objects:
the set the defaults of vfm_fpfh were tuned on. Metrics: MSSD recall averaged over thresholds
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
TRAIN_OBJECTS = 20


def load(protocol: str, n: int, split: str) -> tuple[list, str]:
    """Pairs of a protocol: validation objects via load_pairs, or training objects (for tuning)."""
    from regtool.data.pairs import generate_pairs, load_pairs

    if split == "val":
        return load_pairs(protocol, n), "regtool.data.pairs.load_pairs (validation objects)"
    return (generate_pairs(protocol, n, seed=0, split="train", n_objects=TRAIN_OBJECTS),
            f"generate_pairs(split='train', n_objects={TRAIN_OBJECTS}) (training objects, for tuning)")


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
    ap.add_argument("--split", default="val", choices=("val", "train"), help="objects of the pairs")
    ap.add_argument("--weights", default="0,0.25,0.5,0.65,0.8,1", help="fusion weights of the study")
    ap.add_argument("--study-protocols", default="view-pairs,challenging",
                    help="protocols that also run the fusion-weight study")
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
        pairs, source = load(protocol, args.n, args.split)
        print(f"{protocol}: {len(pairs)} pairs from {source}")
        todo = dict(configs, **(study if protocol in args.study_protocols.split(",") else {}))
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
