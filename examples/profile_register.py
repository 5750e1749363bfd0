"""Per-stage, per-method timing of ``regtool.register`` on rendered pairs, interleaved.

    python examples/profile_register.py --protocol view-pairs --pairs 10 \
        --methods cvsi,vfm_fpfh,ppf,open3d_reference_icp --reference-once --json prof.json

For every pair, every method runs once on the same (query, reference) one after the other, so
a machine whose load drifts (other jobs) slows every method alike; the medians are then
comparable within one run only. The first call of each method (model loading, imports,
warm-up) runs on the first pair before any timing and is reported apart ("first call").
``--reference-once`` also times ``register(query, prepare_reference(ref))`` with the
reference's work already cached (a second query against the same Reference), as
"<method>@ref". Each timed call's peak resident memory above the pre-call level is sampled
(``regtool.eval.peak_memory``). Accuracy: (AR_MSSD + AR_MSPD) / 2 over the pairs (BOP
thresholds), from the ground truth AFTER register returns.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from time import perf_counter

import numpy as np


def _ar(errors: list[dict], pairs) -> float:
    from regtool.eval.recalls import ar_mspd, ar_mssd

    mssd = [e["mssd"] if e["mssd"] is not None else np.inf for e in errors]
    mspd = [e["mspd"] if e["mspd"] is not None else np.inf for e in errors]
    return 0.5 * (ar_mssd(mssd, [p.diameter for p in pairs]) + ar_mspd(mspd, [p.query.width for p in pairs]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--protocol", default="view-pairs")
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0, help="pair seed (rendering)")
    ap.add_argument("--methods", default="cvsi,vfm_fpfh,ppf,open3d_reference_icp")
    ap.add_argument("--reference-once", action="store_true",
                    help="also time each method against a prepared regtool.Reference (cache warm)")
    ap.add_argument("--options", default="{}", help='JSON {method: {option: value}}')
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import regtool
    from regtool.data.pairs import generate_pairs
    from regtool.eval.bench import pose_errors
    from regtool.eval.peak_memory import peak_rss_during
    from regtool.geometry import invert_transform

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    options = json.loads(args.options)
    t0 = perf_counter()
    pairs = generate_pairs(args.protocol, args.pairs, seed=args.seed)
    print(f"rendered {len(pairs)} {args.protocol} pairs in {perf_counter() - t0:.1f} s", file=sys.stderr)

    runs = methods + ([f"{m}@ref" for m in methods] if args.reference_once else [])
    first_call = {}
    for m in methods:       # model loading, imports, warm-up: once, apart
        t0 = perf_counter()
        res = regtool.register(pairs[0].query, pairs[0].ref, method=m, **options.get(m, {}))
        first_call[m] = {"seconds": perf_counter() - t0, "load": res.timings.get("load")}
    records = {r: [] for r in runs}
    for i, pair in enumerate(pairs):
        prepared = regtool.prepare_reference(pair.ref) if args.reference_once else None
        for run in runs:
            m, at_ref = run.split("@")[0], run.endswith("@ref")
            ref = pair.ref
            if at_ref:
                ref = prepared
                regtool.register(pair.query, ref, method=m, **options.get(m, {}))   # fills the cache
            t0 = perf_counter()
            res, peak = peak_rss_during(lambda: regtool.register(pair.query, ref, method=m, **options.get(m, {})))
            seconds = perf_counter() - t0
            T_est = invert_transform(res.transformation) @ pair.T_ref_m2c
            records[run].append({"pair": pair.pair_id, "seconds": seconds, "timings": dict(res.timings),
                                 "peak_rss_mb": peak / 2 ** 20, "errors": pose_errors(T_est, pair),
                                 "selected": res.info.get("selected"), "confidence": res.confidence})
        print(f"pair {i + 1}/{len(pairs)} " + " ".join(f"{r}={records[r][-1]['seconds']:.3f}s" for r in runs),
              file=sys.stderr)

    baseline = "open3d_reference_icp" if "open3d_reference_icp" in methods else None
    base_median = statistics.median(r["seconds"] for r in records[baseline]) if baseline else None
    print(f"\n{args.protocol}, {len(pairs)} pairs (seed {args.seed}), methods interleaved per pair\n")
    print("| method | median s/pair | x plain Open3D | peak RSS MB (median / max) | (AR_MSSD+AR_MSPD)/2 | first call s |")
    print("|---|---|---|---|---|---|")
    for run in runs:
        rs = records[run]
        med = statistics.median(r["seconds"] for r in rs)
        ratio = f"{med / base_median:.1f}" if base_median else "-"
        peaks = [r["peak_rss_mb"] for r in rs]
        fc = first_call.get(run)
        print(f"| {run} | {med:.3f} | {ratio} | {statistics.median(peaks):.0f} / {max(peaks):.0f} | "
              f"{_ar([r['errors'] for r in rs], pairs):.3f} | {'' if fc is None else format(fc['seconds'], '.2f')} |")
    for run in runs:
        stages = sorted({k for r in records[run] for k in r["timings"]})
        print(f"\n{run} stages (median s over pairs where present):")
        print(" ".join(f"{k}={statistics.median(r['timings'][k] for r in records[run] if k in r['timings']):.3f}"
                       for k in stages))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"protocol": args.protocol, "seed": args.seed, "first_call": first_call,
                       "records": records}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
