"""Correspondence losses on one decoder block's output.

The matching loss sees the correlation logits BEFORE the dual softmax and BEFORE the overlap
product (the overlap scores have their own WBCE loss): the overlap head cannot hide matching
errors by driving scores to zero, and the matching gradient does not vanish where O is small.
"""
from __future__ import annotations

import torch
from torch.nn import functional as F


def infonce_matching_loss(logits: torch.Tensor, target_q: torch.Tensor, target_r: torch.Tensor,
                          reduce: bool = True) -> torch.Tensor:
    """InfoNCE / cross-entropy over the correlation with a dustbin, in both directions.

    logits (B, Nq + 1, Nr + 1) temperature-scaled similarities, background row/column last;
    target_q (B, Nq) int64 in [0, Nr] (Nr = dustbin: no counterpart); target_r (B, Nr) int64 in
    [0, Nq]. Each query row is a softmax over the Nr reference points + dustbin, each reference
    column a softmax over the Nq query points + dustbin; the loss is
    0.5 (mean_i CE_row(i) + mean_j CE_col(j)) -> scalar (or (B,) with reduce=False)."""
    Nq, Nr = target_q.shape[1], target_r.shape[1]
    row = -F.log_softmax(logits[:, :Nq, :], dim=2).gather(2, target_q[..., None])[..., 0]
    col = -F.log_softmax(logits[:, :, :Nr], dim=1).gather(1, target_r[:, None, :])[:, 0]
    per_pair = 0.5 * (row.mean(dim=1) + col.mean(dim=1))
    return per_pair.mean() if reduce else per_pair


def _wbce(logit: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """Class-balanced BCE: positives and negatives each carry half the weight of the batch."""
    label = label.float()
    n = label.numel()
    n_pos = label.sum().clamp(1.0, n - 1.0)
    w = torch.where(label > 0, 0.5 * n / n_pos, 0.5 * n / (n - n_pos))
    return F.binary_cross_entropy_with_logits(logit, label, weight=w)


def overlap_wbce_loss(overlap_logit_q: torch.Tensor, overlap_logit_r: torch.Tensor,
                      label_q: torch.Tensor, label_r: torch.Tensor) -> torch.Tensor:
    """Weighted BCE on overlap scores, averaged over both views.

    overlap_logit_* (B, N) logits; label_* (B, N) bool (True: the point has a ground-truth
    counterpart, i.e. its matching target is not the dustbin) -> scalar. Weights balance
    positives and negatives within the batch (Predator-style WBCE)."""
    return 0.5 * (_wbce(overlap_logit_q, label_q) + _wbce(overlap_logit_r, label_r))
