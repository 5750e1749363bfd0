"""Benchmark report from per-pair records: tables (Markdown, CSV), plots (PNG), JSON.

Writes into the output directory:
  report.md            Table I style summary, per-protocol details, timings, confidence quality
  results.csv          AR (%) per protocol per method, mean over protocols, median s/pair
  details.csv          every metric per method and protocol
  summary.json         {"accuracy": ..., "timing": ..., "machines": ...}
  per_pair_errors.json one entry per (pair, method)
  rotation_bins.png    AR per 10-degree bin of the query-reference rotation
  reliability.png      success rate vs confidence per method
  gallery/METHOD.png   failure overlays (GT green, estimate magenta)
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from regtool.eval import recalls
from regtool.eval.records import CANDIDATE_DIR, gallery_candidates, is_success

ROTATION_BIN_DEG = 10.0
# The viewpoint-gap bins of the real-reference protocols (deg, [lo, hi); the last one includes 180)
GAP_BINS_DEG = ((0.0, 60.0), (60.0, 90.0), (90.0, 120.0), (120.0, 180.0))
WRONG_LOW_CONFIDENCE = 0.3     # a wrong pose below this is "flagged"
RIGHT_LOW_CONFIDENCE = 0.1     # a right pose below this is "distrusted"
PER_PAIR_FIELDS = ("pair_index", "pair_id", "method", "group", "obj_id", "rotation_deg", "diameter",
                   "image_width", "symmetric", "status", "error", "failure", "confidence", "fitness", "inlier_rmse",
                   "errors", "seconds", "timings", "T_est", "T_gt")


# ----------------------------------------------------------------------------- numbers
def _error_array(records, name: str) -> np.ndarray:
    """(N,) one error per record; a record without it (raised, no pose) is inf."""
    out = []
    for r in records:
        e = (r.get("errors") or {}).get(name)
        out.append(np.inf if e is None else float(e))
    return np.asarray(out, dtype=float)


def _vsd_array(records) -> np.ndarray | None:
    """(N, n_tau) VSD errors, 1 (all wrong) for records without one; None when a pair has no mesh."""
    if not records or not all(r.get("has_mesh") for r in records):
        return None
    n_tau = max((len((r.get("errors") or {}).get("vsd") or []) for r in records), default=0) or 10
    rows = []
    for r in records:
        v = (r.get("errors") or {}).get("vsd")
        rows.append(v if v is not None else [1.0] * n_tau)
    return np.asarray(rows, dtype=float)


def accuracy_stats(records: list[dict]) -> dict:
    """Recalls of one method on a set of records (fractions in [0, 1]; NaN when empty)."""
    n = len(records)
    if n == 0:
        return {"n": 0}
    diam = np.array([r["diameter"] for r in records])
    width = np.array([r["image_width"] for r in records])
    mssd, mspd = _error_array(records, "mssd"), _error_array(records, "mspd")
    vsd = _vsd_array(records)
    ar_mssd, ar_mspd = recalls.ar_mssd(mssd, diam), recalls.ar_mspd(mspd, width)
    ar_vsd = recalls.ar_vsd(vsd) if vsd is not None else None
    ar = recalls.ar_bop(ar_vsd, ar_mssd, ar_mspd) if ar_vsd is not None else float(np.mean([ar_mssd, ar_mspd]))
    re, te = _error_array(records, "re_deg"), _error_array(records, "te_m")
    return {
        "n": n,
        "n_error": sum(r["status"] != "ok" for r in records),
        "n_backend_failure": sum(r.get("failure") is not None for r in records),
        "AR": ar, "AR_includes_VSD": ar_vsd is not None,
        "AR_VSD": ar_vsd, "AR_MSSD": ar_mssd, "AR_MSPD": ar_mspd,
        "ADD(-S)@0.1d": recalls.add_recall(_error_array(records, "add_s"), diam),
        "AUC_ADD": recalls.auc(_error_array(records, "add")),
        "AUC_ADD-S": recalls.auc(_error_array(records, "adds")),
        "success@MSSD<0.1d": float(np.mean([is_success(r) for r in records])),
        "median_re_deg": float(np.median(re)), "median_te_m": float(np.median(te)),
    }


def confidence_stats(records: list[dict]) -> dict:
    """AUROC of the confidence for success (MSSD < 0.1 d), ECE and the reliability bins."""
    conf = np.array([r.get("confidence") or 0.0 for r in records], dtype=float)
    ok = np.array([is_success(r) for r in records], dtype=bool)
    rel = recalls.reliability(conf, ok)
    floor = recalls.calibrated_ece(conf, draws=500) if len(records) else {"mean": float("nan"), "p95": float("nan")}
    return {"auroc": recalls.auroc(conf, ok), "ece": rel["ece"], "ece_if_calibrated": floor["mean"],
            "ece_if_calibrated_p95": floor["p95"], "n": len(records), "n_success": int(ok.sum()),
            "bins": {k: np.asarray(v).tolist() for k, v in rel.items() if k != "ece"}}


def timing_stats(records: list[dict]) -> dict:
    """Median and mean seconds per pair and the median of each stage in ``res.timings``."""
    secs = np.array([r["seconds"] for r in records if r.get("seconds") is not None], dtype=float)
    stages = {}
    for r in records:
        for k, v in (r.get("timings") or {}).items():
            stages.setdefault(k, []).append(float(v))
    order = sorted(stages, key=lambda k: (k == "total", k))
    peaks = [float(r["peak_rss_mb"]) for r in records if r.get("peak_rss_mb") is not None]
    return {"n_timed": int(secs.size),
            "median_s": float(np.median(secs)) if secs.size else None,
            "mean_s": float(np.mean(secs)) if secs.size else None,
            "peak_rss_mb_max": max(peaks) if peaks else None,
            "stage_median_s": {k: float(np.median(stages[k])) for k in order}}


def rotation_bins(records: list[dict], bin_deg: float = ROTATION_BIN_DEG) -> list[dict]:
    """AR per rotation bin [lo, lo + bin_deg) of the records' ``rotation_deg``."""
    rot = np.array([np.nan if r.get("rotation_deg") is None else r["rotation_deg"] for r in records], dtype=float)
    ok = np.isfinite(rot)
    if not ok.any():
        return []
    bins = []
    for lo in np.arange(0.0, np.floor(rot[ok].max() / bin_deg) * bin_deg + bin_deg, bin_deg):
        sel = [r for r, x in zip(records, rot) if lo <= x < lo + bin_deg]
        if sel:
            stats = accuracy_stats(sel)
            bins.append({"lo_deg": float(lo), "hi_deg": float(lo + bin_deg), "n": len(sel), "AR": stats["AR"]})
    return bins


def records_per_gap_bin(records: list[dict], bins=GAP_BINS_DEG):
    """Yields (lo, hi, the records with ``rotation_deg`` in [lo, hi), the last bin closed) per bin that holds any."""
    for i, (lo, hi) in enumerate(bins):
        sel = [r for r in records if r.get("rotation_deg") is not None and lo <= r["rotation_deg"]
               and (r["rotation_deg"] < hi or (i == len(bins) - 1 and r["rotation_deg"] <= hi))]
        if sel:
            yield lo, hi, sel


def gap_bins(records: list[dict], bins=GAP_BINS_DEG) -> list[dict]:
    """Per viewpoint-gap bin of ``rotation_deg``: n, AR, the success rate (MSSD < 0.1 d), the mean
    confidence, its AUROC, the share of wrong poses below WRONG_LOW_CONFIDENCE and the number of
    right poses below RIGHT_LOW_CONFIDENCE. Bins without records are left out."""
    out = []
    for lo, hi, sel in records_per_gap_bin(records, bins):
        conf = np.array([r.get("confidence") or 0.0 for r in sel], dtype=float)
        ok = np.array([is_success(r) for r in sel], dtype=bool)
        out.append({"lo_deg": lo, "hi_deg": hi, "n": len(sel), "AR": accuracy_stats(sel)["AR"],
                    "success": float(ok.mean()), "mean_confidence": float(conf.mean()),
                    "auroc": recalls.auroc(conf, ok), "n_wrong": int((~ok).sum()),
                    "wrong_below": float(np.mean(conf[~ok] < WRONG_LOW_CONFIDENCE)) if (~ok).any() else float("nan"),
                    "n_right_below": int((conf[ok] < RIGHT_LOW_CONFIDENCE).sum())})
    return out


def summarize(records: list[dict], methods: list[str]) -> dict:
    """{"accuracy": per method {"groups": {group: stats}, "all": stats, "rotation_bins", "confidence"},
    "timing": per method timing stats, "groups": [...]}"""
    groups = sorted({r["group"] for r in records})
    accuracy, timing = {}, {}
    for m in methods:
        mine = [r for r in records if r["method"] == m]
        accuracy[m] = {"groups": {g: accuracy_stats([r for r in mine if r["group"] == g]) for g in groups},
                       "all": accuracy_stats(mine), "rotation_bins": rotation_bins(mine),
                       "gap_bins": gap_bins(mine), "confidence": confidence_stats(mine)}
        group_ars = [accuracy[m]["groups"][g].get("AR") for g in groups]
        accuracy[m]["mean_AR_over_groups"] = float(np.mean(group_ars)) if groups else None
        timing[m] = timing_stats(mine)
    return {"groups": groups, "methods": list(methods), "accuracy": accuracy, "timing": timing}


# ----------------------------------------------------------------------------- formatting
def _pct(x) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.1f}"


def _num(x, fmt="{:.3f}") -> str:
    return "n/a" if x is None or not np.isfinite(x) else fmt.format(x)


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def table_one(summary: dict) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the paper's Table I: AR (%) per protocol, mean, median seconds per pair."""
    groups = summary["groups"]
    header = ["Method"] + [f"AR {g} (%)" for g in groups] + ["Mean (%)", "Time (s, median)"]
    rows = []
    for m in summary["methods"]:
        acc = summary["accuracy"][m]
        rows.append([m] + [_pct(acc["groups"][g].get("AR")) for g in groups]
                    + [_pct(acc["mean_AR_over_groups"]), _num(summary["timing"][m]["median_s"])])
    return header, rows


DETAIL_COLUMNS = [("n", "n"), ("n_error", "raised"), ("n_backend_failure", "backend failures"),
                  ("AR", "AR"), ("AR_VSD", "AR_VSD"), ("AR_MSSD", "AR_MSSD"), ("AR_MSPD", "AR_MSPD"),
                  ("ADD(-S)@0.1d", "ADD(-S) 0.1d"), ("AUC_ADD", "AUC ADD"), ("AUC_ADD-S", "AUC ADD-S"),
                  ("median_re_deg", "median R err (deg)"), ("median_te_m", "median t err (cm)")]


def _detail_cell(stats: dict, key: str) -> str:
    v = stats.get(key)
    if key in ("n", "n_error", "n_backend_failure"):
        return str(v)
    if key == "median_re_deg":
        return _num(v, "{:.1f}")
    if key == "median_te_m":
        return _num(None if v is None else 100 * v, "{:.2f}")
    return _pct(v)


def details_table(summary: dict) -> tuple[list[str], list[list[str]]]:
    header = ["Method", "Protocol"] + [label + (" (%)" if label.startswith(("AR", "ADD", "AUC")) else "")
                                       for _, label in DETAIL_COLUMNS]
    rows = []
    for m in summary["methods"]:
        acc = summary["accuracy"][m]
        for g, stats in list(acc["groups"].items()) + [("all", acc["all"])]:
            rows.append([m, g] + [_detail_cell(stats, k) for k, _ in DETAIL_COLUMNS])
    return header, rows


def timing_table(summary: dict) -> tuple[list[str], list[list[str]]]:
    stages = []
    for m in summary["methods"]:
        for s in summary["timing"][m]["stage_median_s"]:
            if s not in stages:
                stages.append(s)
    stages.sort(key=lambda k: (k == "total", k))
    header = ["Method", "pairs timed", "median s/pair", "mean s/pair", "peak RSS of one call (MB, max)"] \
        + [f"{s} (median s)" for s in stages]
    rows = []
    for m in summary["methods"]:
        t = summary["timing"][m]
        rows.append([m, t["n_timed"], _num(t["median_s"]), _num(t["mean_s"]), _num(t.get("peak_rss_mb_max"))]
                    + [_num(t["stage_median_s"][s]) if s in t["stage_median_s"] else "-" for s in stages])
    return header, rows


def _write_csv(path: Path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


# ----------------------------------------------------------------------------- plots
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_rotation_bins(summary: dict, path: Path, ar_label: str):
    plt = _pyplot()
    methods = summary["methods"]
    los = sorted({b["lo_deg"] for m in methods for b in summary["accuracy"][m]["rotation_bins"]})
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(los) + 2), 4.0))
    width = 0.8 / max(len(methods), 1)
    for j, m in enumerate(methods):
        by_lo = {b["lo_deg"]: b for b in summary["accuracy"][m]["rotation_bins"]}
        xs = [i + (j - (len(methods) - 1) / 2) * width for i, lo in enumerate(los) if lo in by_lo]
        ys = [100 * by_lo[lo]["AR"] for lo in los if lo in by_lo]
        ax.bar(xs, ys, width=width, label=m)
    counts = {lo: max(b["n"] for m in methods for b in summary["accuracy"][m]["rotation_bins"] if b["lo_deg"] == lo)
              for lo in los}
    ax.set_xticks(range(len(los)))
    ax.set_xticklabels([f"{lo:.0f}-{lo + ROTATION_BIN_DEG:.0f}\n(n={counts[lo]})" for lo in los], fontsize=8)
    ax.set_xlabel("relative rotation between query and reference (degrees, 10-degree bins)")
    ax.set_ylabel(f"{ar_label} (%)")
    ax.set_ylim(0, 100)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Accuracy per viewpoint gap")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_reliability(summary: dict, path: Path):
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.0, 4.5))
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    for m in summary["methods"]:
        c = summary["accuracy"][m]["confidence"]
        mc = np.array(c["bins"]["mean_confidence"], dtype=float)
        sr = np.array(c["bins"]["success_rate"], dtype=float)
        keep = np.isfinite(mc) & np.isfinite(sr)
        ax.plot(mc[keep], sr[keep], "o-", label=f"{m} (AUROC {_num(c['auroc'], '{:.2f}')}, ECE {_num(c['ece'], '{:.2f}')})")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("confidence (res.confidence), 10 bins")
    ax.set_ylabel("success rate (MSSD < 0.1 diameter)")
    ax.set_title("Confidence reliability")
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def compose_gallery(out_dir: Path, records: list[dict], method: str, size: int) -> Path | None:
    """A grid PNG of the method's gallery candidates drawn by the shards; None when there is none."""
    import cv2

    tiles = []
    for r in gallery_candidates(records, method, size):
        p = out_dir / CANDIDATE_DIR / method / f"{r['pair_index']:06d}.png"
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is not None:
            tiles.append((r, cv2.cvtColor(img, cv2.COLOR_BGR2RGB)))
    if not tiles:
        return None
    plt = _pyplot()
    cols = min(4, len(tiles))
    rows = int(np.ceil(len(tiles) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.4 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (r, img) in zip(axes.ravel(), tiles):
        e = r.get("errors") or {}
        mssd_d = e.get("mssd", np.nan) / r["diameter"] if e.get("mssd") is not None else np.nan
        ax.imshow(img)
        ax.set_title(f"{r['pair_id']}\nMSSD {_num(mssd_d, '{:.2f}')} d, R err {_num(e.get('re_deg'), '{:.0f}')} deg",
                     fontsize=7)
    fig.suptitle(f"{method}: failures (green = ground truth, magenta = estimate)", fontsize=9)
    fig.tight_layout()
    path = out_dir / "gallery" / f"{method}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- report
def _machines(metas: list[dict]) -> list[dict]:
    seen, out = set(), []
    for m in metas:
        key = json.dumps(m.get("machine", {}), sort_keys=True)
        if key not in seen:
            seen.add(key)
            out.append(m.get("machine", {}))
    return out


def _json_safe(obj):
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def write_report(out_dir: Path, records: list[dict], metas: list[dict]) -> Path:
    """Write every report file into ``out_dir`` from the merged records; return report.md's path."""
    out_dir = Path(out_dir)
    spec = metas[0]["spec"]
    methods = spec["methods"]
    gallery_size = int(metas[0].get("gallery_size", 8))
    n_expected = metas[0]["n_pairs_total"] * len(methods)
    summary = summarize(records, methods)
    machines = _machines(metas)
    vsd_everywhere = all(r.get("has_mesh") for r in records) and bool(records)
    ar_label = "AR_BOP" if vsd_everywhere else "AR (MSSD, MSPD; VSD skipped)"

    (out_dir / "summary.json").write_text(json.dumps(_json_safe(
        {"spec": spec, "n_records": len(records), "n_expected": n_expected, "groups": summary["groups"],
         "accuracy": summary["accuracy"], "timing": summary["timing"], "machines": machines}), indent=1))
    per_pair = [{k: r.get(k) for k in PER_PAIR_FIELDS} for r in records]
    (out_dir / "per_pair_errors.json").write_text(json.dumps(_json_safe(per_pair), indent=1))

    header, rows = table_one(summary)
    _write_csv(out_dir / "results.csv", header, rows)
    d_header, d_rows = details_table(summary)
    _write_csv(out_dir / "details.csv", d_header, d_rows)
    t_header, t_rows = timing_table(summary)

    if records:
        plot_rotation_bins(summary, out_dir / "rotation_bins.png", ar_label)
        plot_reliability(summary, out_dir / "reliability.png")
    galleries = {m: compose_gallery(out_dir, records, m, gallery_size) for m in methods}

    md = [f"# regtool bench: {spec['data']}", ""]
    md.append(f"Methods: {', '.join(methods)}; refine: {spec['refine']}; seed: {spec['seed']}; "
              f"records: {len(records)} of {n_expected} expected ({len({r['pair_id'] for r in records})} pairs).")
    if len(records) < n_expected:
        md.append(f"\n**Incomplete**: {n_expected - len(records)} (pair, method) runs are missing "
                  "(a shard did not run or did not finish).")
    md += ["", f"## AR per protocol ({ar_label})", "", _md_table(header, rows), ""]
    if not vsd_everywhere:
        md.append("VSD was skipped: some pairs have no mesh (`mesh_path` is None), so AR is the mean "
                  "of AR_MSSD and AR_MSPD, not AR_BOP.")
    md.append("AR follows BOP'19 (VSD: delta 15 mm, tau 0.05-0.5 d, thresholds 0.05-0.5; MSSD: "
              "0.05-0.5 d; MSPD: error x 640 / width, 5-50 px). A run that raised counts as wrong "
              "at every threshold. Mean = mean over protocols. Time = median seconds per pair "
              "(`res.timings['total']`), warm-up run excluded.")
    md += ["", "## All metrics", "", _md_table(d_header, d_rows), "",
           "ADD(-S) uses ADD-S for symmetric objects. AUC of ADD / ADD-S up to 10 cm (PoseCNN VOCap).", ""]
    md += ["## Timing (seconds per pair)", "", _md_table(t_header, t_rows), "", "Machines:", ""]
    for mach in machines:
        md.append(f"- {mach.get('cpu')}: {mach.get('usable_cores')} usable of {mach.get('logical_cores')} "
                  f"logical cores, torch threads {mach.get('torch_threads')}, GPU {mach.get('gpu')}, "
                  f"torch {mach.get('torch')}, open3d {mach.get('open3d')}, host {mach.get('hostname')}")
    conf = {m: summary["accuracy"][m]["confidence"] for m in methods}
    md += ["", "## Confidence quality", "",
           _md_table(["Method", "AUROC (success = MSSD < 0.1 d)", "ECE", "ECE if calibrated (mean, 95%)",
                      "successes / pairs"],
                     [[m, _num(conf[m]["auroc"], "{:.3f}"), _num(conf[m]["ece"], "{:.3f}"),
                       f"{_num(conf[m].get('ece_if_calibrated'), '{:.3f}')}, {_num(conf[m].get('ece_if_calibrated_p95'), '{:.3f}')}",
                       f"{conf[m]['n_success']} / {conf[m]['n']}"]
                      for m in methods]), "",
           "ECE: 10 equal-width bins. ECE if calibrated: the ECE these confidences would show on this many "
           "pairs if each were exactly the probability of success (Bernoulli draws): a floor set by the "
           "number of pairs.", "", "![reliability](reliability.png)", ""]
    md += ["## Accuracy per rotation bin", "", "![rotation bins](rotation_bins.png)", ""]
    los = sorted({b["lo_deg"] for m in methods for b in summary["accuracy"][m]["rotation_bins"]})
    if los:
        bin_rows = []
        for m in methods:
            by_lo = {b["lo_deg"]: b for b in summary["accuracy"][m]["rotation_bins"]}
            bin_rows.append([m] + [_pct(by_lo[lo]["AR"]) if lo in by_lo else "" for lo in los])
        md += [_md_table(["Method"] + [f"{lo:.0f}-{lo + ROTATION_BIN_DEG:.0f} deg" for lo in los], bin_rows), ""]
    gap_rows = [[m, f"{b['lo_deg']:.0f}-{b['hi_deg']:.0f}", b["n"], _pct(b["AR"]), _pct(b["success"]),
                 _num(b["mean_confidence"]), _num(b["auroc"]), f"{_pct(b['wrong_below'])} of {b['n_wrong']}",
                 b["n_right_below"]]
                for m in methods for b in summary["accuracy"][m]["gap_bins"]]
    if gap_rows:
        md += ["## Accuracy and confidence per viewpoint gap", "",
               _md_table(["Method", "gap (deg)", "pairs", "AR (%)", "right (%)", "mean confidence", "AUROC",
                          f"wrong below {WRONG_LOW_CONFIDENCE} (%)", f"right below {RIGHT_LOW_CONFIDENCE}"], gap_rows),
               "", "Right: MSSD < 0.1 d. AUROC is n/a where a bin has only right or only wrong poses.", ""]
    md += ["## Failure gallery", ""]
    for m in methods:
        md.append(f"- {m}: ![{m}](gallery/{m}.png)" if galleries[m] else f"- {m}: no failures with a pose to draw")
    errors = [r for r in records if r["status"] != "ok"]
    if errors:
        md += ["", "## Runs that raised", ""]
        md += [f"- {r['pair_id']} / {r['method']}: {r['error']}" for r in errors[:50]]
        if len(errors) > 50:
            md.append(f"- ... and {len(errors) - 50} more (see per_pair_errors.json)")
    path = out_dir / "report.md"
    path.write_text("\n".join(md) + "\n")
    return path
