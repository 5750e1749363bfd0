"""IVSP: intra-view structure preservation of the tokens through CVSI.

teacher A_D(i, j) = cos(X_i, X_j) of the tokens BEFORE CVSI (detached), centred by its mean over
all M^2 pairs; student A_S(i, j) = max(cos(X~_i, X~_j), 0) of the tokens AFTER CVSI;
L_v = (1 / M^2) sum_ij -A_D_centred(i, j) A_S(i, j), L = (L_q + L_r) / 2.
The loss is LINEAR in A_S (dL/dA_S = -A_D_centred / M^2): it raises student affinities where
the centred teacher is positive and pushes them to 0 where it is negative; it is not minimal at
a copy of the teacher.
"""
from __future__ import annotations

import torch
from torch.nn import functional as F


def cosine_affinity(tokens: torch.Tensor) -> torch.Tensor:
    """tokens (B, M, C) -> (B, M, M) cosine similarities."""
    x = F.normalize(tokens, dim=-1)
    return x @ x.transpose(1, 2)


def ivsp_affinity_loss(a_d: torch.Tensor, a_s: torch.Tensor) -> torch.Tensor:
    """teacher affinity a_d (B, M, M) (detached here), clipped student affinity a_s (B, M, M) ->
    scalar mean over B of (1 / M^2) sum_ij -(a_d - mean(a_d)) a_s."""
    a_d = a_d.detach()
    a_d = a_d - a_d.mean(dim=(1, 2), keepdim=True)
    return (-(a_d * a_s)).mean()


def ivsp_view_loss(teacher: torch.Tensor, student: torch.Tensor) -> torch.Tensor:
    """teacher (B, M, C) tokens before CVSI, student (B, M, D) after -> scalar (mean over B)."""
    return ivsp_affinity_loss(cosine_affinity(teacher.detach()), cosine_affinity(student).clamp_min(0.0))


def ivsp_loss(teacher_q, student_q, teacher_r, student_r) -> torch.Tensor:
    """Average of the two views' IVSP losses -> scalar."""
    return 0.5 * (ivsp_view_loss(teacher_q, student_q) + ivsp_view_loss(teacher_r, student_r))
