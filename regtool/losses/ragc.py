"""RAGC: reference-anchored coordinates as an auxiliary regression target.

RAC space from the ORIGINAL unsampled (outlier-filtered) reference cloud in the reference camera
frame: c = its centroid, w = its maximum pairwise distance, s = 1 / (1.1 w),
T_rac(p) = s A (p - c) with A the reference's GRF axes (rows; ``ragc_targets``). Every reference
point then has |u| <= w / (1.1 w) < 0.91.
Targets: u_r = T_rac(p_r), u_q = T_rac(R* p_q + t*) with p_q in the query camera frame.
"""
from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as F


def rac_normalisation(ref_points: np.ndarray) -> tuple[np.ndarray, float]:
    """ref_points (N, 3) metres, the unsampled reference cloud -> (centre (3,), scale s = 1/(1.1 w)).
    The maximum pairwise distance w is exact: it is attained between convex-hull vertices."""
    pts = np.asarray(ref_points, dtype=np.float64)
    centre = pts.mean(axis=0)
    cand = pts
    if len(pts) > 4:
        from scipy.spatial import ConvexHull, QhullError

        try:
            cand = pts[ConvexHull(pts).vertices]
        except QhullError:   # degenerate (flat) cloud: fall back to all points, subsampled
            cand = pts[:: max(1, len(pts) // 2000)]
    diff = cand[:, None] - cand[None]
    w = float(np.sqrt((diff ** 2).sum(-1)).max())
    return centre, 1.0 / (1.1 * max(w, 1e-9))


def ragc_targets(pts_q: torch.Tensor, pts_r: torch.Tensor, T_ref_from_query: torch.Tensor,
                 centre: torch.Tensor, scale: torch.Tensor, axes: torch.Tensor | None = None):
    """pts_q (B, Nq, 3) query camera, pts_r (B, Nr, 3) reference camera (metres),
    T_ref_from_query (B, 4, 4), centre (B, 3), scale (B,), axes (B, 3, 3) rows or None ->
    (u_q (B, Nq, 3), u_r (B, Nr, 3)) = s axes (p - c) of the points in the reference camera.

    ``axes``: the reference's GRF axes (``geometry.frames.global_reference_frame`` of the coarse
    reference points, the orientation the decoder sees its points in), so the targets are
    predictable from what the network sees. None: the reference camera's axes (first release),
    which no input reveals."""
    R, t = T_ref_from_query[:, :3, :3], T_ref_from_query[:, None, :3, 3]
    s = scale[:, None, None]
    u_q = s * (pts_q @ R.transpose(1, 2) + t - centre[:, None])
    u_r = s * (pts_r - centre[:, None])
    if axes is not None:
        rot = axes.to(u_q.dtype).transpose(1, 2)
        u_q, u_r = u_q @ rot, u_r @ rot
    return u_q, u_r


def _masked_smooth_l1(pred, target, mask, beta):
    per_point = F.smooth_l1_loss(pred, target, beta=beta, reduction="none").sum(dim=-1)   # (B, N)
    mask = mask.float()
    return (per_point * mask).sum() / mask.sum().clamp_min(1.0)


def ragc_loss(pred_q, pred_r, u_q, u_r, mask_q=None, mask_r=None, beta: float = 0.05) -> torch.Tensor:
    """0.5 (mean_i rho(u^_q_i, u_q_i) + mean_j rho(u^_r_j, u_r_j)) over object points only.

    pred_*/u_* (B, N, 3) RAC coordinates; mask_* (B, N) bool object points (None: all);
    rho = SmoothL1 with ``beta`` (RAC units) summed over x, y, z. The default beta 0.05 keeps it
    L1-like for errors above 5% of the RAC box (torch's beta 1.0 would be half-MSE at |u| < 0.91)."""
    mask_q = torch.ones(pred_q.shape[:2], dtype=torch.bool, device=pred_q.device) if mask_q is None else mask_q
    mask_r = torch.ones(pred_r.shape[:2], dtype=torch.bool, device=pred_r.device) if mask_r is None else mask_r
    return 0.5 * (_masked_smooth_l1(pred_q, u_q, mask_q, beta) + _masked_smooth_l1(pred_r, u_r, mask_r, beta))
