"""Several references: accuracy against the gap to the nearest reference for K = 1, 2, 4 (from
``regtool bench --data ref-set-K`` reports), and the error of poses that ``add_capture`` gives new
captures of a rendered set.

    regtool bench --data ref-set-1 --pairs 200 --methods cvsi --out reports/sets_ref-set-1   # and 2, 4
    python examples/reference_set_study.py plot --reports reports/sets_ref-set-1,reports/sets_ref-set-2,reports/sets_ref-set-4 \\
        --out docs/figures/reference_sets.png
    python examples/reference_set_study.py chain --sets 30 --seed 500
    python examples/reference_set_study.py stop --k 4 --pairs 200 --stop-above 0.9 --baseline reports/sets_ref-set-4
    python examples/reference_set_study.py timing --pairs 12 --seed 5
    python examples/reference_set_study.py timing --pairs 16 --seed 13 --query-apart
    python examples/reference_set_study.py skip --k 2 --pairs 80 --seed 5 --skip-far-deg 120
    python examples/reference_set_study.py variant --k 2 --pairs 80 --seed 5 --set-options '{"pool_references": 1}'
    python examples/reference_set_study.py variant --k 4 --pairs 50 --seed 611 --set-options '{"stop_above": null, "order": null}'
    python examples/reference_set_study.py timing --pairs 12 --seed 5 --set-options '{"pool_references": 1}'

``chain``: per rendered 4-reference set (validation objects, ``regtool.data.reference_sets``),
reference 0 keeps its ground-truth pose; references 1, 2, 3 are added in turn with
``regtool.api.add_capture`` (``--min-confidence``); it prints the rotation (deg) and translation
(x the diameter) error of each added pose and how many were refused. ``stop``: the same pairs as
a ``regtool bench --data ref-set-K`` report, with the set's early stop, against that report.
``timing``: seconds per query with CACHED references on ref-set-2 pairs: the set of both, the
nearest reference alone as a set of one and as a plain reference (each prepared once and warmed
by one call on the query; then timed, the set twice, in one process, interleaved per pair;
``--query-apart`` adds the set with its query prepared once per reference, as it was before a
set shared one query view).
``variant``: ref-set-K pairs registered twice, interleaved, with the set as it is by default and
with ``prepare_reference(..., **set_options)``: the paired AR difference, references run,
seconds; ``skip`` is the variant ``{"skip_far_deg": ...}``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def plot(reports: list[str], out: str, method: str = "cvsi") -> Path:
    """AR (%) per viewpoint-gap bin, one line per report (its protocol names K)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for folder in reports:
        summary = json.loads((Path(folder) / "summary.json").read_text())
        bins = summary["accuracy"][method]["gap_bins"]
        x = [0.5 * (b["lo_deg"] + b["hi_deg"]) for b in bins]
        label = ",".join(summary["groups"])
        ax.plot(x, [100 * b["AR"] for b in bins], marker="o", label=f"{label} ({sum(b['n'] for b in bins)} pairs)")
        for xi, b in zip(x, bins):
            ax.annotate(str(b["n"]), (xi, 100 * b["AR"]), textcoords="offset points", xytext=(0, 5), fontsize=7,
                        ha="center")
    ax.set_xlabel("rotation to the nearest reference (deg), bin centres")
    ax.set_ylabel(f"AR_BOP of {method} (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return Path(out)


def chain(n_sets: int, seed: int, min_confidence: float, method: str = "cvsi") -> dict:
    """Build each 4-reference set from its first reference by add_capture -> errors of the added poses."""
    import regtool
    from regtool.api import add_capture
    from regtool.data.reference_sets import reference_set_pairs
    from regtool.eval import metrics

    errors, refused = [], 0
    for pair in reference_set_pairs(4, n_sets, seed=seed):
        (obs0, T0), *others = pair.meta["references"]
        refs = regtool.prepare_reference(obs0, poses=[T0])
        for obs, T_true in others:
            res = add_capture(refs, obs, min_confidence=min_confidence, method=method)
            if not res.info["added"]:
                refused += 1
                continue
            re = metrics.rotation_error(res.object_pose, T_true, pair.symmetries)
            mssd = metrics.mssd(res.object_pose, T_true, pair.model_points, pair.symmetries)
            errors.append((re, mssd / pair.diameter, res.confidence))
            print(f"{pair.pair_id}: added with confidence {res.confidence:.2f}, {re:.1f} deg, MSSD {mssd / pair.diameter:.3f} d",
                  flush=True)
    e = np.array(errors).reshape(-1, 3)
    return {"captures": 3 * n_sets, "refused": refused, "added": len(e),
            "added_right (MSSD < 0.1 d)": int((e[:, 1] < 0.1).sum()),
            "median_rotation_deg": float(np.median(e[:, 0])) if len(e) else None,
            "median_mssd_d": float(np.median(e[:, 1])) if len(e) else None}


def _pair_ar(res, pair) -> tuple[float, bool]:
    """(AR (MSSD+MSPD)/2, MSSD < 0.1 d) of a set result's object pose."""
    from regtool.eval import recalls
    from regtool.eval.bench import pose_errors

    e = pose_errors(res.object_pose, pair)
    ar = recalls.ar_mssd_mspd([e["mssd"]], [e["mspd"]], [pair.diameter], [pair.query.width])
    return float(ar), bool(e["mssd"] < 0.1 * pair.diameter)


def stop(K: int, n_pairs: int, seed: int, stop_above: float, baseline: str | None, method: str = "cvsi") -> dict:
    """ref-set-K pairs registered with ``prepare_reference(..., stop_above=stop_above)`` -> the
    share of references that ran, median seconds, AR ((MSSD+MSPD)/2) and, against a ``regtool
    bench`` report of the same pairs without the stop (``baseline``), the paired difference."""
    import regtool
    from regtool.data.reference_sets import reference_set_pairs
    from regtool.eval import recalls

    rows = []
    for pair in reference_set_pairs(K, n_pairs, seed=seed):
        refs = regtool.prepare_reference([o for o, _ in pair.meta["references"]],
                                         poses=[T for _, T in pair.meta["references"]], stop_above=stop_above)
        res = regtool.register(pair.query, refs, method=method, seed=0)
        ar, right = _pair_ar(res, pair)
        rows.append({"pair_id": pair.pair_id, "ar": ar, "run": res.info["references_run"], "s": res.timings["total"],
                     "right": right})
        print(f"{pair.pair_id}: {res.info['references_run']} of {K} references ran, AR {ar:.2f}, {res.timings['total']:.2f} s",
              flush=True)
    out = {"pairs": len(rows), "references_run_mean": float(np.mean([r["run"] for r in rows])),
           "median_s": float(np.median([r["s"] for r in rows])), "ar": float(np.mean([r["ar"] for r in rows])),
           "right": float(np.mean([r["right"] for r in rows]))}
    if baseline:
        base = {r["pair_id"]: r for r in json.loads((Path(baseline) / "per_pair_errors.json").read_text())
                if r["method"] == method}
        diff = []
        for r in rows:
            b = base[r["pair_id"]]
            e = b["errors"]
            b_ar = recalls.ar_mssd_mspd([e["mssd"]], [e["mspd"]], [b["diameter"]], [b["image_width"]])
            diff.append(r["ar"] - b_ar)
        diff = 100 * np.array(diff)
        rng = np.random.default_rng(0)
        boots = [rng.choice(diff, len(diff)).mean() for _ in range(2000)]
        out.update(paired_ar_diff=float(diff.mean()), ci95=[float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))],
                   baseline_median_s=float(np.median([base[r["pair_id"]]["seconds"] for r in rows])))
    return out


def variant(K: int, n_pairs: int, seed: int, set_options: dict, method: str = "cvsi", first_object: int = 0,
            n_objects: int = 10) -> dict:
    """ref-set-K pairs, each registered with the set as it is by default and with ``set_options``
    (``prepare_reference(..., **set_options)``; fresh references both times, interleaved) -> AR,
    right, references run, median seconds of both and the paired AR difference (points) with its
    bootstrap 95% interval. first_object, n_objects: the validation objects the pairs are drawn
    from (the tuning sets: 40 and 60; the held-out ones: 0 and 10)."""
    import regtool
    from regtool.data.reference_sets import reference_set_pairs
    from regtool.eval.compare import paired_bootstrap

    rows = []
    for pair in reference_set_pairs(K, n_pairs, seed=seed, first_object=first_object, n_objects=n_objects):
        row = {"pair_id": pair.pair_id, "gap_deg": float(pair.rotation_deg)}
        for name, options in (("all", {}), ("variant", set_options)):
            refs = regtool.prepare_reference([o for o, _ in pair.meta["references"]],
                                             poses=[T for _, T in pair.meta["references"]], **options)
            res = regtool.register(pair.query, refs, method=method, seed=0)
            ar, right = _pair_ar(res, pair)
            row[name] = {"ar": ar, "right": right, "run": res.info["references_run"], "s": res.timings["total"]}
        rows.append(row)
        print(pair.pair_id, {n: row[n] for n in ("all", "variant")}, flush=True)
    stats = paired_bootstrap([r["all"]["ar"] for r in rows], [r["variant"]["ar"] for r in rows])
    out = {"pairs": len(rows), "K": K, "seed": seed, "set_options": set_options,
           "paired_ar_diff_points": 100 * stats["diff"], "ci95_points": [100 * stats["lo"], 100 * stats["hi"]]}
    for name in ("all", "variant"):
        out[name] = {"ar": 100 * float(np.mean([r[name]["ar"] for r in rows])),
                     "right": float(np.mean([r[name]["right"] for r in rows])),
                     "references_run_mean": float(np.mean([r[name]["run"] for r in rows])),
                     "median_s": float(np.median([r[name]["s"] for r in rows]))}
    return out


def timing(n_pairs: int, seed: int, method: str = "cvsi", set_options: dict | None = None,
           query_apart: bool = False) -> dict:
    """Per ref-set-2 pair: seconds of one call with cached references for the set of two (built
    with ``prepare_reference(..., **set_options)``), the nearest reference as a set of one, and as
    a plain Reference -> medians and the median per-pair ratio of the set of two (the faster of
    its two calls) to the plain reference. ``query_apart``: also the set of two with the query
    prepared per reference (``regtool.api.SHARE_QUERY_VIEWS`` off; the same poses), twice."""
    from time import perf_counter

    import regtool
    import regtool.api
    from regtool.data.reference_sets import reference_set_pairs

    names = ["set of 2", "set of 1", "reference", "set of 2 again"]
    if query_apart:
        names += ["set of 2 query apart", "set of 2 query apart again"]
    rows = []
    for pair in reference_set_pairs(2, n_pairs, seed=seed):
        refs, k = pair.meta["references"], pair.meta["nearest_reference"]
        kinds = {"set of 2": regtool.prepare_reference([o for o, _ in refs], poses=[T for _, T in refs],
                                                       **(set_options or {})),
                 "set of 1": regtool.prepare_reference([refs[k][0]], poses=[refs[k][1]]),
                 "reference": regtool.prepare_reference(refs[k][0])}
        for reference in kinds.values():
            regtool.register(pair.query, reference, method=method, seed=0)        # fills the caches
        row = {}
        for name in names:
            kind = name.removesuffix(" again").removesuffix(" query apart")
            regtool.api.SHARE_QUERY_VIEWS = "query apart" not in name
            t0 = perf_counter()
            regtool.register(pair.query, kinds[kind], method=method, seed=0)
            row[name] = perf_counter() - t0
        regtool.api.SHARE_QUERY_VIEWS = True
        rows.append(row)
        print(pair.pair_id, {n: round(v, 3) for n, v in row.items()}, flush=True)
    out = {"pairs": len(rows), "median_s": {n: float(np.median([r[n] for r in rows])) for n in rows[0]}}
    for label in ("set of 2",) + (("set of 2 query apart",) if query_apart else ()):
        out[f"median_ratio_{label.replace(' ', '_')}_to_reference"] = float(np.median(
            [min(r[label], r[f"{label} again"]) / r["reference"] for r in rows]))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("plot")
    p.add_argument("--reports", required=True, help="comma-separated regtool bench report folders")
    p.add_argument("--out", required=True)
    p.add_argument("--method", default="cvsi")
    c = sub.add_parser("chain")
    c.add_argument("--sets", type=int, default=30)
    c.add_argument("--seed", type=int, default=500)
    c.add_argument("--min-confidence", type=float, default=0.5)
    c.add_argument("--method", default="cvsi")
    t = sub.add_parser("stop")
    t.add_argument("--k", type=int, default=4)
    t.add_argument("--pairs", type=int, default=200)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--stop-above", type=float, default=0.9)
    t.add_argument("--baseline", default=None, help="the regtool bench report of the same pairs without the stop")
    t.add_argument("--method", default="cvsi")
    f = sub.add_parser("skip")
    f.add_argument("--k", type=int, default=2)
    f.add_argument("--pairs", type=int, default=80)
    f.add_argument("--seed", type=int, default=5)
    f.add_argument("--skip-far-deg", type=float, default=120.0)
    f.add_argument("--method", default="cvsi")
    v = sub.add_parser("variant")
    v.add_argument("--k", type=int, default=2)
    v.add_argument("--pairs", type=int, default=80)
    v.add_argument("--seed", type=int, default=5)
    v.add_argument("--set-options", type=json.loads, required=True, help='e.g. \'{"pool_references": 1}\'')
    v.add_argument("--method", default="cvsi")
    v.add_argument("--first-object", type=int, default=0, help="40 with --objects 60: the tuning sets' objects")
    v.add_argument("--objects", type=int, default=10)
    m = sub.add_parser("timing")
    m.add_argument("--pairs", type=int, default=12)
    m.add_argument("--seed", type=int, default=5)
    m.add_argument("--method", default="cvsi")
    m.add_argument("--set-options", type=json.loads, default=None, help="prepare_reference options of the set of 2")
    m.add_argument("--query-apart", action="store_true", help="also the set of 2 with the query prepared per reference")
    args = parser.parse_args(argv)
    if args.command == "plot":
        print(plot(args.reports.split(","), args.out, args.method))
    elif args.command == "skip":
        print(json.dumps(variant(args.k, args.pairs, args.seed, {"skip_far_deg": args.skip_far_deg}, args.method), indent=1))
    elif args.command == "variant":
        print(json.dumps(variant(args.k, args.pairs, args.seed, args.set_options, args.method, args.first_object,
                                 args.objects), indent=1))
    elif args.command == "timing":
        print(json.dumps(timing(args.pairs, args.seed, args.method, args.set_options, args.query_apart), indent=1))
    elif args.command == "stop":
        print(json.dumps(stop(args.k, args.pairs, args.seed, args.stop_above, args.baseline, args.method), indent=1))
    else:
        print(json.dumps(chain(args.sets, args.seed, args.min_confidence, args.method), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
