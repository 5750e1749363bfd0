"""Validation metrics of estimated relative poses on pairs of unseen objects (via regtool.eval).

A pair (``regtool.data.pairs.Pair`` or anything with the same attributes) gives the ground truth:
``T_query_m2c``, ``T_ref_m2c`` (4, 4) metres, ``model_points`` (M, 3) metres model frame,
``symmetries`` (S, 4, 4), ``diameter`` metres, ``query.K`` and ``query.width`` (pixels),
``protocol`` and ``rotation_deg``. An estimate ``T_ref_from_query`` (4, 4) maps query camera points
into the reference camera frame, so the estimated query object pose is
``inv(T_ref_from_query) @ T_ref_m2c``, compared with ``T_query_m2c`` in the query camera.
"""
from __future__ import annotations

import numpy as np

from regtool.eval import add_or_adds, add_recall, ar_mspd, ar_mssd, is_symmetric, mspd, mssd


def pair_errors(T_ref_from_query_est, pair) -> dict:
    """Per-pair errors: mssd (m), mspd (px), add_s (m; ADD-S for symmetric objects, else ADD).

    A missing or non-finite estimate gives infinite errors (wrong at every threshold).
    """
    row = {"protocol": str(getattr(pair, "protocol", "")), "rotation_deg": float(getattr(pair, "rotation_deg", np.nan)),
           "diameter": float(pair.diameter), "width": float(pair.query.width)}
    T = None if T_ref_from_query_est is None else np.asarray(T_ref_from_query_est, dtype=np.float64)
    if T is None or T.shape != (4, 4) or not np.all(np.isfinite(T)) or abs(np.linalg.det(T[:3, :3])) < 1e-6:
        row.update(mssd=np.inf, mspd=np.inf, add_s=np.inf)
        return row
    T_query_est = np.linalg.inv(T) @ np.asarray(pair.T_ref_m2c, dtype=np.float64)
    T_query_gt = np.asarray(pair.T_query_m2c, dtype=np.float64)
    points = np.asarray(pair.model_points, dtype=np.float64)
    symmetries = getattr(pair, "symmetries", None)
    row["mssd"] = mssd(T_query_est, T_query_gt, points, symmetries)
    row["mspd"] = mspd(T_query_est, T_query_gt, points, np.asarray(pair.query.K, dtype=np.float64), symmetries)
    row["add_s"] = add_or_adds(T_query_est, T_query_gt, points,
                               symmetric=symmetries is not None and is_symmetric(symmetries))
    return row


def summarize(rows: list[dict]) -> dict[str, float]:
    """AR_MSSD, AR_MSPD, their mean ``ar`` and ADD(-S) recall at 0.1 d: overall and per protocol."""
    metrics: dict[str, float] = {}
    if not rows:
        return metrics
    groups = {"": rows}
    for protocol in sorted({r["protocol"] for r in rows if r["protocol"]}):
        groups[f"{protocol}/"] = [r for r in rows if r["protocol"] == protocol]
    if len(groups) == 2:      # a single protocol: its numbers are the overall ones
        groups = {"": rows, **{k: v for k, v in groups.items() if k}}
    for prefix, group in groups.items():
        diameters = [r["diameter"] for r in group]
        value_mssd = ar_mssd([r["mssd"] for r in group], diameters)
        value_mspd = ar_mspd([r["mspd"] for r in group], [r["width"] for r in group])
        metrics[f"{prefix}ar_mssd"] = float(value_mssd)
        metrics[f"{prefix}ar_mspd"] = float(value_mspd)
        metrics[f"{prefix}ar"] = float(0.5 * (value_mssd + value_mspd))
        metrics[f"{prefix}add_s"] = float(add_recall([r["add_s"] for r in group], diameters))
        metrics[f"{prefix}n_pairs"] = float(len(group))
    return metrics
