"""Params, GFLOPs and CPU latency per pair of the CVSI model (like the paper's Table VIII).

    python examples/bench_model_speed.py --configs default paper --threads 2 --repeats 10

Latency is end to end through ``regtool.register(..., method="cvsi")`` (preprocessing, crops,
sampling, backbone, CVSI, decoders, hypotheses, fine stage, fitness), with a randomly
initialised checkpoint of each config on a rendered pair; also the batched path (one reference
encoding, several queries). GFLOPs come from torch.utils.flop_counter on one model forward
(backbone included). Peak memory is the process' max RSS.
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import tempfile
import time
from pathlib import Path

import torch


def count_flops(model, batch) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(batch)
    return counter.get_total_flops() / 1e9


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=["default", "paper"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--batch", type=int, default=4, help="queries per batch for the batched path")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", default=None, help="write the numbers to this file")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    import regtool
    from regtool.backends.cvsi import CVSIRegistrar
    from regtool.pipeline import register_encoded
    from regtool.data.pairs import generate_pairs
    from regtool.models.inputs import collate, pair_inputs, to_device, view_inputs
    from regtool.models.model import build_model, save_checkpoint
    from regtool.preprocess import prepare_pair

    pair = generate_pairs("view-pairs", 1, seed=0)[0]
    rows = []
    for name in args.configs:
        torch.manual_seed(0)
        model = build_model(name)
        n_params = sum(p.numel() for p in model.parameters())
        n_backbone = sum(p.numel() for p in model.backbone.parameters())
        path = save_checkpoint(Path(tempfile.mkdtemp()) / f"{name}.pt", model)
        q_view, r_view = prepare_pair(pair.query, pair.ref)
        batch = to_device(collate([pair_inputs(view_inputs(q_view, model.config), view_inputs(r_view, model.config))]),
                          args.device)
        batch = {k: v for k, v in batch.items() if not k.startswith("idx")}
        model.to(args.device).eval()
        gflops = count_flops(model, batch)
        gflops_backbone = count_flops(model.backbone, batch["crop_q"]) * 2

        kwargs = dict(method="cvsi", weights=str(path), device=args.device)
        regtool.register(pair.query, pair.ref, **kwargs)        # warm-up (loads the model once)
        lat, stages = [], []
        for i in range(args.repeats):
            t0 = time.perf_counter()
            res = regtool.register(pair.query, pair.ref, seed=i, **kwargs)
            lat.append(time.perf_counter() - t0)
            stages.append(res.timings)
        reg = CVSIRegistrar(str(path), args.device)
        t0 = time.perf_counter()
        ref_enc = reg.encode_reference(pair.ref)
        register_encoded(reg, [pair.query] * args.batch, ref_enc, batch_size=args.batch)
        batched = (time.perf_counter() - t0) / args.batch
        keys = ("preprocess", "inputs", "backbone", "cvsi", "decoder", "hypotheses", "fine")
        row = {"config": name, "params_M": n_params / 1e6, "backbone_params_M": n_backbone / 1e6,
               "gflops_pair": gflops, "gflops_backbone": gflops_backbone,
               "latency_median_s": statistics.median(lat), "latency_min_s": min(lat),
               "batched_per_pair_s": batched,
               "stages_median_s": {k: statistics.median(s.get(k, 0.0) for s in stages) for k in keys},
               "peak_rss_GB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}
        rows.append(row)
        print(json.dumps(row, indent=1))
    print(f"\n{'config':<9}{'params M':>10}{'GFLOPs':>9}{'median s':>10}{'batched s':>11}{'peak GB':>9}")
    for r in rows:
        print(f"{r['config']:<9}{r['params_M']:>10.2f}{r['gflops_pair']:>9.2f}{r['latency_median_s']:>10.3f}"
              f"{r['batched_per_pair_s']:>11.3f}{r['peak_rss_GB']:>9.2f}")
    print(f"(threads={args.threads}, device={args.device}; params exclude the frozen backbone)")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
