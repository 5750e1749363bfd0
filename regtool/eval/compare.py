"""Paired comparison of two runs on the same pairs: per-pair AR and a bootstrap interval.

Per pair, AR_pair = mean of the MSSD recall over 0.05-0.5 d and the MSPD recall over 5-50 px
(x 640 / width), i.e. the pair's contribution to (AR_MSSD + AR_MSPD) / 2. The paired bootstrap
resamples pairs with replacement and reports the mean difference B - A with its percentile
interval.
"""
from __future__ import annotations

import numpy as np

from regtool.eval.recalls import BOP_CORRECT_THRESHOLDS, MSPD_THRESHOLDS_PX


def pair_ar(record: dict) -> float:
    """One bench record -> its per-pair AR in [0, 1] (0 when the run failed or was not scored)."""
    e = record.get("errors") or {}
    if e.get("mssd") is None or e.get("mspd") is None:
        return 0.0
    mssd_ok = np.mean(e["mssd"] < np.asarray(BOP_CORRECT_THRESHOLDS) * record["diameter"])
    mspd_ok = np.mean(e["mspd"] * 640.0 / record["image_width"] < np.asarray(MSPD_THRESHOLDS_PX))
    return float(0.5 * (mssd_ok + mspd_ok))


def paired_bootstrap(a: np.ndarray, b: np.ndarray, n_resamples: int = 10000, level: float = 0.95,
                     seed: int = 0) -> dict:
    """a, b (N,) per-pair scores of two runs on the same pairs -> {mean_a, mean_b, diff, lo, hi,
    p_b_better} with the percentile interval of mean(b - a)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape or a.ndim != 1 or len(a) == 0:
        from regtool.errors import InputError

        raise InputError(f"paired_bootstrap: expected two equal-length 1-D arrays, got {a.shape}, {b.shape}")
    d = b - a
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), size=(n_resamples, len(d)))].mean(axis=1)
    lo, hi = np.percentile(means, [100 * (1 - level) / 2, 100 * (1 + level) / 2])
    return {"n": int(len(d)), "mean_a": float(a.mean()), "mean_b": float(b.mean()), "diff": float(d.mean()),
            "lo": float(lo), "hi": float(hi), "p_b_better": float((means > 0).mean())}


def paired_records(dir_a, dir_b, method_a: str, method_b: str,
                   rotation_range: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair AR of method_a in bench folder dir_a and method_b in dir_b, matched by pair_id;
    with ``rotation_range`` (lo, hi) degrees only the pairs whose ``rotation_deg`` lies in [lo, hi)
    ([lo, hi] when hi >= 180)."""
    from regtool.eval.bench import load_records

    def in_range(r: dict) -> bool:
        if rotation_range is None:
            return True
        lo, hi = rotation_range
        rot = r.get("rotation_deg")
        return rot is not None and lo <= rot and (rot < hi or hi >= 180.0)

    ra = {r["pair_id"]: pair_ar(r) for r in load_records(dir_a)[0] if r["method"] == method_a and in_range(r)}
    rb = {r["pair_id"]: pair_ar(r) for r in load_records(dir_b)[0] if r["method"] == method_b and in_range(r)}
    common = sorted(set(ra) & set(rb))
    return np.array([ra[k] for k in common]), np.array([rb[k] for k in common])
