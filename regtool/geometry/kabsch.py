"""Weighted least-squares rigid alignment (Kabsch / weighted SVD), numpy and batched torch.

Both solve ``min_{R,t} sum_i w_i ||R p_i + t - q_i||^2`` with the reflection fixed
(det R = +1), and return T = [R | t] with ``q ~= p @ R.T + t``.
"""
from __future__ import annotations

import numpy as np


def weighted_kabsch(src: np.ndarray, tgt: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """src (N, 3), tgt (N, 3), weights (N,) >= 0 or None -> (4, 4) float64 T_tgt_from_src."""
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    w = np.clip(w, 0.0, None)
    w = w / max(w.sum(), 1e-12)
    c_src = w @ src
    c_tgt = w @ tgt
    H = (src - c_src).T @ ((tgt - c_tgt) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c_tgt - R @ c_src
    return T


def weighted_svd_torch(src, tgt, weights=None, eps: float = 1e-8):
    """Batched weighted SVD in torch.

    src (B, N, 3), tgt (B, N, 3), weights (B, N) or None -> (B, 4, 4) T with
    ``tgt ~= src @ R.T + t``. Differentiable; device and dtype follow ``src``.
    """
    import torch

    if src.dim() == 2:
        return weighted_svd_torch(src[None], tgt[None], None if weights is None else weights[None], eps)[0]
    B, N, _ = src.shape
    if weights is None:
        weights = torch.ones(B, N, dtype=src.dtype, device=src.device)
    w = weights.clamp_min(0.0)
    w = w / (w.sum(dim=1, keepdim=True) + eps)
    c_src = (w[..., None] * src).sum(dim=1, keepdim=True)
    c_tgt = (w[..., None] * tgt).sum(dim=1, keepdim=True)
    H = (src - c_src).transpose(1, 2) @ (w[..., None] * (tgt - c_tgt))
    # SVD in float64 for stability of nearly degenerate triplets, then cast back.
    U, _, Vh = torch.linalg.svd(H.double())
    V = Vh.transpose(1, 2)
    det = torch.det(V @ U.transpose(1, 2))
    D = torch.diag_embed(torch.stack([torch.ones_like(det), torch.ones_like(det),
                                      torch.where(det < 0, -torch.ones_like(det), torch.ones_like(det))], dim=-1))
    R = (V @ D @ U.transpose(1, 2)).to(src.dtype)
    t = c_tgt.transpose(1, 2) - R @ c_src.transpose(1, 2)
    T = torch.eye(4, dtype=src.dtype, device=src.device).repeat(B, 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = t[..., 0]
    return T
