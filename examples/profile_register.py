"""Per-stage, per-method timing of ``regtool.register`` on rendered and real pairs, interleaved.

    python examples/profile_register.py --data view-pairs --pairs 40 --reference-once
    python examples/profile_register.py --data data_samples,data_samples/real/ycbv_000629 \\
        --pairs 10 --reference-once --before --profile 40 --json prof.json

``--data``: one or more pair sources (comma-separated or the option repeated), each read by
``regtool.data.pairs.load_pairs``: a protocol name (rendered on the fly from the validation
objects: "view-pairs", "challenging", ...), a folder written by ``regtool render`` or a real frame
folder; ``--pairs N`` pairs of each (``--protocol`` is the older name of one ``--data`` source).

Rows: every method of ``--methods`` (default: the default ``cvsi``, its learned-only
``cvsi pool=None``, the pool members and ``open3d_reference_icp``, the plain Open3D FPFH + RANSAC
+ ICP yardstick), and with ``--before`` the default with the reuse of docs/speed.md switched off
(``cvsi reuse-off``: the same poses, bit for bit, in the time they took before that reuse); a
row's word ``side-off`` switches off the side thread's work instead (``cvsi side-off``, ``cvsi
pool=None side-off``: the same poses, all on the calling thread), ``onnx`` runs the backbone
through ONNX Runtime (``regtool.models.onnx_runtime.CPU_RUNTIME``; ``cvsi onnx``). For every pair,
every row runs once on the same (query, reference) one after the other, so a machine whose load
drifts (other jobs) slows every row alike; the medians are then comparable within one run only.
The first call of each method (model loading, imports, warm-up) runs on the first pair before any
timing and is reported apart ("first call"). ``--reference-once`` also times
``register(query, prepare_reference(ref))`` with the reference's work already cached (a second
query against the same Reference), as "<row>@ref". The ratio columns divide by
``open3d_reference_icp`` of the same kind (fresh by fresh, @ref by @ref): the ratio of the
medians, and the median over pairs of the per-pair ratio (paired, the steadier one on a loaded
machine). Each timed call's peak resident memory above the pre-call level is sampled
(``regtool.eval.peak_memory``). Accuracy: (AR_MSSD + AR_MSPD) / 2 over the pairs (BOP
thresholds), from the ground truth AFTER register returns. The load average (``os.getloadavg``)
is printed before and after.

``--profile N``: after the timing, one more pass of the default call alone (fresh reference)
over every pair under cProfile, whose N top entries by cumulative time are printed (cProfile
sees the calling thread only: the pool members' own work shows as the wait for their futures;
``--profile-pool`` profiles each pool member's ``propose`` alone on the same pairs), with the
median ``res.timings`` per stage.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import statistics
import sys
from time import perf_counter

import numpy as np

BASELINE = "open3d_reference_icp"
DEFAULT_METHODS = f"cvsi,cvsi pool=None,vfm_fpfh,ppf,{BASELINE}"
BEFORE = "cvsi reuse-off"


def _ar(errors: list[dict], pairs) -> float:
    from regtool.eval.recalls import ar_mssd_mspd

    mssd = [e["mssd"] if e["mssd"] is not None else np.inf for e in errors]
    mspd = [e["mspd"] if e["mspd"] is not None else np.inf for e in errors]
    return ar_mssd_mspd(mssd, mspd, [p.diameter for p in pairs], [p.query.width for p in pairs])


def _row(spec: str, options: dict) -> tuple[str, dict]:
    """A row name -> (method, its register options): "cvsi", "cvsi reuse-off", "cvsi side-off", or a method with
    options as key=value words, each value JSON or None ("cvsi pool=None", "cvsi num_threads=2")."""
    method, *words = spec.split()
    opts = dict(options.get(method, {}))
    for word in words:
        if word in ("reuse-off", "side-off", "onnx"):
            continue
        key, eq, value = word.partition("=")
        if not eq:
            raise SystemExit(f"--methods: row {spec!r}: expected key=value words after the method")
        opts[key] = None if value == "None" else json.loads(value)
    return method, opts


@contextlib.contextmanager
def switched_off(row: str):
    """Inside the block the row's switches are off (the same poses, bit for bit): ``reuse-off``
    the reuse that docs/speed.md describes (pool threads started per call, refinement clouds and
    fit k-d trees built per call, a reference set's query prepared per reference), ``side-off``
    the side thread's work (``regtool.pipeline.run.SIDE_WORK``: all on the calling thread);
    ``onnx`` switches the backbone's CPU runtime to ONNX Runtime instead."""
    import regtool.api as api
    import regtool.models.onnx_runtime as onnx_runtime
    import regtool.pipeline.run as run
    import regtool.refine.icp as icp
    import regtool.verify.fit as fit

    words = row.split()[1:]
    flags = [(run, "SIDE_WORK")] if "side-off" in words else []
    if "reuse-off" in words:
        flags += [(run, "KEEP_POOL_THREADS"), (icp, "CACHE_LEVEL_CLOUDS"), (fit, "CACHE_VOXEL_TREES"),
                  (api, "SHARE_QUERY_VIEWS")]
    flags = [(m, f) for m, f in flags if hasattr(m, f)]
    saved = [getattr(m, f) for m, f in flags]
    runtime = onnx_runtime.CPU_RUNTIME
    for m, f in flags:
        setattr(m, f, False)
    if "onnx" in words:
        onnx_runtime.CPU_RUNTIME = "onnxruntime"
    try:
        yield
    finally:
        for (m, f), v in zip(flags, saved):
            setattr(m, f, v)
        onnx_runtime.CPU_RUNTIME = runtime


def _sources(args) -> list[str]:
    items = list(args.data or []) + ([args.protocol] if args.protocol else [])
    out = [s.strip() for item in items for s in item.split(",") if s.strip()]
    return out or ["view-pairs"]


def _load(sources, n, seed):
    from regtool.data.pairs import load_pairs

    pairs, origin = [], []
    for source in sources:
        got = load_pairs(source, n_pairs=n, seed=seed)[:n]
        pairs += got
        origin += [source] * len(got)
    return pairs, origin


def _median_stages(records: list) -> dict:
    stages = sorted({k for r in records for k in r["timings"]})
    return {k: statistics.median(r["timings"][k] for r in records if k in r["timings"]) for k in stages}


def _table(runs, records, pairs, idx, first_call, title):
    def base_of(run):
        return f"{BASELINE}@ref" if run.endswith("@ref") and f"{BASELINE}@ref" in records else BASELINE

    print(f"\n{title}, {len(idx)} pairs, rows interleaved per pair\n")
    print("| row | median s/pair | x open3d_reference_icp (of medians) | x per pair (median) "
          "| peak RSS MB (median / max) | (AR_MSSD+AR_MSPD)/2 | first call s |")
    print("|---|---|---|---|---|---|---|")
    for run in runs:
        rs = [records[run][i] for i in idx]
        med = statistics.median(r["seconds"] for r in rs)
        base = base_of(run)
        ratio = per_pair = "-"
        if base in records and run != base:
            bs = [records[base][i]["seconds"] for i in idx]
            ratio = f"{med / statistics.median(bs):.2f}"
            per_pair = f"{statistics.median(r['seconds'] / b for r, b in zip(rs, bs)):.2f}"
        peaks = [r["peak_rss_mb"] for r in rs]
        fc = first_call.get(run)
        print(f"| {run} | {med:.3f} | {ratio} | {per_pair} | {statistics.median(peaks):.0f} / {max(peaks):.0f} | "
              f"{_ar([r['errors'] for r in rs], [pairs[i] for i in idx]):.3f} | "
              f"{'' if fc is None else format(fc['seconds'], '.2f')} |")


def _profile(pairs, options, top: int, pool: bool):
    import cProfile
    import pstats

    import regtool

    profiler, timings = cProfile.Profile(), []
    for pair in pairs:
        profiler.enable()
        res = regtool.register(pair.query, pair.ref, **options)
        profiler.disable()
        timings.append(dict(res.timings))
    stream = io.StringIO()
    pstats.Stats(profiler, stream=stream).sort_stats("cumulative").print_stats(top)
    print(f"\ncProfile of the default call (fresh reference) over {len(pairs)} pairs, top {top} by cumulative time:")
    print(stream.getvalue())
    print("res.timings of those calls (median s over pairs where present; pairs):")
    stages = sorted({k for t in timings for k in t})
    print(" ".join(f"{k}={statistics.median(t[k] for t in timings if k in t):.3f} ({sum(k in t for t in timings)})"
                   for k in stages))
    if not pool:
        return
    from regtool.api import _prepare
    from regtool.backends.registry import get_backend

    for name in ("ppf", "vfm_fpfh"):
        backend = get_backend(name, {})
        profiler = cProfile.Profile()
        for pair in pairs:
            q, r = _prepare(pair.query, pair.ref, name == "vfm_fpfh", name, None)
            profiler.enable()
            with contextlib.suppress(Exception):
                backend.propose(q, r, 0)
            profiler.disable()
        stream = io.StringIO()
        pstats.Stats(profiler, stream=stream).sort_stats("cumulative").print_stats(max(10, top // 2))
        print(f"\ncProfile of pool member {name}'s propose alone over {len(pairs)} pairs:")
        print(stream.getvalue())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", action="append", default=None,
                    help="pair source(s), comma-separated or repeated (protocol name or folder); default view-pairs")
    ap.add_argument("--protocol", default=None, help="one pair source (the older name of --data)")
    ap.add_argument("--pairs", type=int, default=10, help="pairs of each source")
    ap.add_argument("--seed", type=int, default=0, help="pair seed (rendering)")
    ap.add_argument("--methods", default=DEFAULT_METHODS,
                    help=f"rows, comma-separated: method names with key=value options, e.g. 'cvsi pool=None', "
                         f"'cvsi num_threads=2' (default {DEFAULT_METHODS})")
    ap.add_argument("--before", action="store_true",
                    help=f"add the row {BEFORE!r}: the default with the reuse of docs/speed.md switched off")
    ap.add_argument("--reference-once", action="store_true",
                    help="also time each row against a prepared regtool.Reference (cache warm)")
    ap.add_argument("--options", default="{}", help='JSON {method: {option: value}}')
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="then profile the default call on every pair (cProfile, N top entries)")
    ap.add_argument("--profile-pool", action="store_true", help="with --profile: each pool member alone too")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import regtool
    from regtool.eval.bench import pose_errors
    from regtool.eval.peak_memory import peak_rss_during
    from regtool.geometry import invert_transform

    options = json.loads(args.options)
    rows = [m.strip() for m in args.methods.split(",") if m.strip()] + ([BEFORE] if args.before else [])
    row_opts = {row: _row(row, options) for row in rows}
    sources = _sources(args)
    load_before = os.getloadavg()
    t0 = perf_counter()
    pairs, origin = _load(sources, args.pairs, args.seed)
    print(f"loaded {len(pairs)} pairs from {sources} in {perf_counter() - t0:.1f} s", file=sys.stderr)

    runs = rows + ([f"{r}@ref" for r in rows] if args.reference_once else [])
    first_call = {}
    for row in rows:       # model loading, imports, warm-up: once, apart
        method, opts = row_opts[row]
        t0 = perf_counter()
        with switched_off(row):
            res = regtool.register(pairs[0].query, pairs[0].ref, method=method, **opts)
        first_call[row] = {"seconds": perf_counter() - t0, "load": res.timings.get("load")}
    records = {r: [] for r in runs}
    for i, pair in enumerate(pairs):
        prepared = {row: regtool.prepare_reference(pair.ref) for row in rows} if args.reference_once else {}
        for run in runs:
            row, at_ref = run.removesuffix("@ref"), run.endswith("@ref")
            method, opts = row_opts[row]
            with switched_off(row):
                ref = pair.ref
                if at_ref:
                    ref = prepared[row]        # one Reference per row: no row warms another's cache
                    regtool.register(pair.query, ref, method=method, **opts)   # fills the cache
                t0 = perf_counter()
                res, peak = peak_rss_during(lambda: regtool.register(pair.query, ref, method=method, **opts))
                seconds = perf_counter() - t0
            T_est = invert_transform(res.transformation) @ pair.T_ref_m2c
            records[run].append({"pair": pair.pair_id, "source": origin[i], "seconds": seconds,
                                 "timings": dict(res.timings), "peak_rss_mb": peak / 2 ** 20,
                                 "errors": pose_errors(T_est, pair), "selected": res.info.get("selected"),
                                 "confidence": res.confidence, "load1": os.getloadavg()[0]})
        print(f"pair {i + 1}/{len(pairs)} " + " ".join(f"{r}={records[r][-1]['seconds']:.3f}s" for r in runs),
              file=sys.stderr)
    load_after = os.getloadavg()

    print(f"\nseed {args.seed}; load average before {load_before[0]:.2f} {load_before[1]:.2f} {load_before[2]:.2f}, "
          f"after {load_after[0]:.2f} {load_after[1]:.2f} {load_after[2]:.2f} ({os.cpu_count()} CPUs)")
    groups = [(s, [i for i, o in enumerate(origin) if o == s]) for s in sources]
    if len(groups) > 1:
        groups.append(("all sources", list(range(len(pairs)))))
    for title, idx in groups:
        if idx:
            _table(runs, records, pairs, idx, first_call, title)
    for run in runs:
        for title, idx in groups:
            if idx:
                stages = _median_stages([records[run][i] for i in idx])
                print(f"\n{run} stages on {title} (median s over pairs where present):")
                print(" ".join(f"{k}={v:.3f}" for k, v in stages.items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"sources": sources, "seed": args.seed, "first_call": first_call, "records": records,
                       "load_before": load_before, "load_after": load_after}, f, indent=1)
    if args.profile:
        method, opts = row_opts[rows[0]]
        _profile(pairs, {"method": method, **opts}, args.profile, args.profile_pool)
    return 0


if __name__ == "__main__":
    sys.exit(main())
