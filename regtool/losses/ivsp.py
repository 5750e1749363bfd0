"""IVSP: intra-view structure preservation of the tokens through CVSI.

teacher A_D(i, j) = cos(X_i, X_j) of the tokens BEFORE CVSI (the backbone's, detached); student
A_S(i, j) = max(cos(X~_i, X~_j), 0) of the tokens AFTER CVSI. Over the token pairs P of one view
(with ``foreground``: pairs of tokens that the view's points sample; else all M^2 pairs):

    "paper": L_v = -(1 / |P|) sum_P (A_D(i, j) - mean_P A_D) A_S(i, j)
    "mse":   L_v = (1 / |P|) sum_P (A_S(i, j) - max(A_D(i, j), 0))^2

L = (L_q + L_r) / 2. The paper's form is LINEAR in A_S: it is not minimal at a copy of the
teacher but at affinities pushed to 1 or 0, which clusters the tokens (its minimum collapses
their rank). The "mse" form is minimal (0) exactly where the student keeps the teacher's
relational structure. ``teacher_copy_value`` gives each form's value at the teacher itself.
"""
from __future__ import annotations

import torch
from torch.nn import functional as F

IVSP_FORMS = ("mse", "paper")


def cosine_affinity(tokens: torch.Tensor) -> torch.Tensor:
    """tokens (B, M, C) -> (B, M, M) cosine similarities."""
    x = F.normalize(tokens, dim=-1)
    return x @ x.transpose(1, 2)


def _pair_mask(foreground: torch.Tensor) -> torch.Tensor:
    """(B, M) bool object tokens -> (B, M, M) bool: the pairs of two object tokens."""
    fg = foreground.bool()
    return fg[:, :, None] & fg[:, None, :]


def ivsp_affinity_loss(a_d: torch.Tensor, a_s: torch.Tensor, pairs: torch.Tensor | None = None,
                       form: str = "mse") -> torch.Tensor:
    """teacher affinity a_d (B, M, M) (detached here), clipped student affinity a_s (B, M, M),
    pairs (B, M, M) bool the token pairs that count (None: all) -> scalar: the per-view mean over
    its pairs (module docstring), averaged over the views that have at least one pair."""
    if form not in IVSP_FORMS:
        raise ValueError(f"ivsp form: expected one of {IVSP_FORMS}, got {form!r}")
    a_d = a_d.detach()
    pairs = torch.ones_like(a_d, dtype=torch.bool) if pairs is None else pairs.to(a_d.device)
    w = pairs.to(a_d.dtype)
    count = w.sum(dim=(1, 2))
    if form == "paper":
        mean_d = (a_d * w).sum(dim=(1, 2)) / count.clamp_min(1.0)
        per_pair = -(a_d - mean_d[:, None, None]) * a_s
    else:
        per_pair = (a_s - a_d.clamp_min(0.0)) ** 2
    per_view = (per_pair * w).sum(dim=(1, 2)) / count.clamp_min(1.0)
    has_pairs = count > 0
    if not bool(has_pairs.any()):
        return a_s.sum() * 0.0
    return per_view[has_pairs].mean()


def ivsp_view_loss(teacher: torch.Tensor, student: torch.Tensor, foreground: torch.Tensor | None = None,
                   form: str = "mse") -> torch.Tensor:
    """teacher (B, M, C) tokens before CVSI, student (B, M, D) after, foreground (B, M) bool or
    None -> scalar."""
    a_d = cosine_affinity(teacher.detach())
    a_s = cosine_affinity(student).clamp_min(0.0)
    return ivsp_affinity_loss(a_d, a_s, None if foreground is None else _pair_mask(foreground), form)


def ivsp_loss(teacher_q, student_q, teacher_r, student_r, foreground_q=None, foreground_r=None,
              form: str = "mse") -> torch.Tensor:
    """Average of the two views' IVSP losses -> scalar."""
    return 0.5 * (ivsp_view_loss(teacher_q, student_q, foreground_q, form)
                  + ivsp_view_loss(teacher_r, student_r, foreground_r, form))


def teacher_copy_value(teacher: torch.Tensor, foreground: torch.Tensor | None = None, form: str = "mse") -> torch.Tensor:
    """The loss of a student that copies the teacher's affinities (teacher (B, M, C)) -> scalar:
    0 for "mse"; for "paper", how far the collapsed minimum lies below the teacher."""
    a_d = cosine_affinity(teacher.detach())
    pairs = None if foreground is None else _pair_mask(foreground)
    return ivsp_affinity_loss(a_d, a_d.clamp_min(0.0), pairs, form)


def effective_rank(tokens: torch.Tensor, foreground: torch.Tensor | None = None) -> torch.Tensor:
    """tokens (B, M, C), foreground (B, M) bool or None -> scalar: the mean over views of
    exp(entropy of the normalised singular values) of the view's centred (foreground) tokens
    (Roy & Vetterli's effective rank: 1 for tokens on a line, C for isotropic ones)."""
    ranks = []
    for b in range(tokens.shape[0]):
        x = tokens[b].detach().float()
        if foreground is not None:
            x = x[foreground[b].bool()]
        if x.shape[0] < 2:
            continue
        s = torch.linalg.svdvals(x - x.mean(dim=0, keepdim=True))
        p = s / s.sum().clamp_min(1e-12)
        ranks.append(torch.exp(-(p * torch.log(p.clamp_min(1e-12))).sum()))
    return torch.stack(ranks).mean() if ranks else torch.tensor(float("nan"))
