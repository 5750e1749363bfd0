"""Correspondences and poses from the correlation: dual softmax, coarse hypotheses, fine SVD.

All poses are (B, 4, 4) T_ref_from_query with ``p_ref = p_query @ R.T + t`` (metres).
"""
from __future__ import annotations

import numpy as np
import torch

from regtool.geometry.kabsch import weighted_svd_torch


def transform(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """T (..., 4, 4), points (..., N, 3) -> points @ R.T + t."""
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def dual_softmax_scores(logits: torch.Tensor, overlap_q: torch.Tensor | None = None,
                        overlap_r: torch.Tensor | None = None) -> torch.Tensor:
    """Overlap-aware correlation A.

    logits (B, Nq + 1, Nr + 1) with background row/column last; overlap_q (B, Nq), overlap_r
    (B, Nr) probabilities or None -> A (B, Nq, Nr) = softmax_rows * softmax_cols (each over the
    real points AND the background), restricted to real points, times O_q[i] O_r[j]."""
    scores = logits.softmax(dim=2) * logits.softmax(dim=1)
    scores = scores[:, :-1, :-1]
    if overlap_q is not None:
        scores = scores * overlap_q[:, :, None] * overlap_r[:, None, :]
    return scores


def best_matches(scores: torch.Tensor):
    """scores (B, Nq, Nr) -> (match_idx (B, Nq) int64 argmax over the reference, weight (B, Nq))."""
    weight, idx = scores.max(dim=2)
    return idx, weight


def gather_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, 3), idx (B, ...) -> (B, ..., 3)."""
    B = points.shape[0]
    flat = idx.reshape(B, -1)
    out = torch.gather(points, 1, flat[..., None].expand(-1, -1, 3))
    return out.reshape(*idx.shape, 3)


def sample_triplet_hypotheses(scores: torch.Tensor, pts_q: torch.Tensor, pts_r: torch.Tensor,
                              n_triplets: int, seed: int = 0):
    """Draw ``n_triplets`` correspondence triplets with probability proportional to A and solve
    each by SVD. Every pair of the batch draws from its own generator seeded with ``seed``, so a
    pair's hypotheses do not depend on the other pairs in the batch.

    scores (B, Nq, Nr), pts_q (B, Nq, 3), pts_r (B, Nr, 3) metres ->
      T (B, H, 4, 4) hypotheses, residual (B, H) mean triplet residual in metres (inf for
      degenerate triplets: repeated or collinear query points)."""
    B, Nq, Nr = scores.shape
    prob = scores.reshape(B, -1).float().clamp_min(0) + 1e-12
    flat = torch.stack([torch.multinomial(prob[b:b + 1], 3 * n_triplets, replacement=True,
                                          generator=torch.Generator(device=prob.device).manual_seed(int(seed)))[0]
                        for b in range(B)])
    flat = flat.to(pts_q.device).view(B, n_triplets, 3)
    qi, rj = flat // Nr, flat % Nr
    src = gather_points(pts_q, qi)                     # (B, H, 3, 3)
    tgt = gather_points(pts_r, rj)
    T = weighted_svd_torch(src.reshape(-1, 3, 3), tgt.reshape(-1, 3, 3)).view(B, n_triplets, 4, 4)
    residual = (transform(T, src) - tgt).norm(dim=-1).mean(dim=-1)
    area = torch.linalg.cross(src[:, :, 1] - src[:, :, 0], src[:, :, 2] - src[:, :, 0]).norm(dim=-1)
    scale = (src - src.mean(dim=2, keepdim=True)).norm(dim=-1).amax(dim=-1)
    degenerate = area <= 1e-3 * scale ** 2 + 1e-12
    return T, residual.masked_fill(degenerate, float("inf"))


def score_hypotheses(T: torch.Tensor, pts_q: torch.Tensor, matched_r: torch.Tensor,
                     weight: torch.Tensor, threshold: torch.Tensor):
    """Inlier score of each hypothesis against the one-to-one best matches.

    T (B, H, 4, 4), pts_q (B, N, 3), matched_r (B, N, 3) = ref point matched to each query point,
    weight (B, N) >= 0, threshold (B,) metres -> (score (B, H) in [0, 1] = weighted inlier
    fraction, inliers (B, H, N) bool)."""
    moved = transform(T, pts_q[:, None])                                   # (B, H, N, 3)
    dist = (moved - matched_r[:, None]).norm(dim=-1)
    inliers = dist < threshold[:, None, None]
    w = weight[:, None]
    score = (w * inliers).sum(dim=-1) / w.sum(dim=-1).clamp_min(1e-12)
    return score, inliers


def coarse_pose(scores: torch.Tensor, pts_q: torch.Tensor, pts_r: torch.Tensor, threshold: torch.Tensor,
                n_triplets: int, n_keep: int, seed: int = 0, n_candidates: int = 1) -> dict:
    """The coarse stage's pose from the correlation A.

    scores (B, Nq, Nr), pts_q (B, Nq, 3), pts_r (B, Nr, 3) metres, threshold (B,) metres ->
    dict with T (B, 4, 4) (best hypothesis refitted on its inliers by weighted SVD), confidence
    (B,) = the winner's inlier score, inliers (B, Nq) bool, match_idx (B, Nq), weight (B, Nq),
    n_hypotheses, and candidates (B, K, 4, 4) / candidate_scores (B, K) / candidate_inliers
    (B, K, Nq): the ``n_candidates`` best-scoring hypotheses that differ from each other
    (``distinct_hypotheses``, at least ``threshold`` or 10 degrees apart), each refitted on its own
    inliers, best first (candidates[:, 0] == T); for verification on denser clouds."""
    T_all, residual = sample_triplet_hypotheses(scores, pts_q, pts_r, n_triplets, seed)
    n_keep = min(n_keep, n_triplets)
    keep = residual.topk(n_keep, dim=1, largest=False).indices             # residual ranking
    T_kept = torch.gather(T_all, 1, keep[..., None, None].expand(-1, -1, 4, 4))
    match_idx, weight = best_matches(scores)
    matched_r = gather_points(pts_r, match_idx)
    score, inliers = score_hypotheses(T_kept, pts_q, matched_r, weight, threshold)
    pick = distinct_hypotheses(T_kept, score, max(int(n_candidates), 1), threshold)   # (B, K)
    K = pick.shape[1]
    T_pick = torch.gather(T_kept, 1, pick[..., None, None].expand(-1, -1, 4, 4))
    inl = torch.gather(inliers, 1, pick[..., None].expand(-1, -1, inliers.shape[-1]))  # (B, K, Nq)
    B, Nq = weight.shape
    T_refit = weighted_svd_torch(pts_q[:, None].expand(-1, K, -1, -1).reshape(B * K, Nq, 3),
                                 matched_r[:, None].expand(-1, K, -1, -1).reshape(B * K, Nq, 3),
                                 (weight[:, None] * inl).reshape(B * K, Nq)).view(B, K, 4, 4)
    enough = inl.sum(dim=-1) >= 3
    candidates = torch.where(enough[..., None, None], T_refit, T_pick)
    cand_scores = torch.gather(score, 1, pick)
    return {"T": candidates[:, 0], "confidence": cand_scores[:, 0], "inliers": inl[:, 0],
            "match_idx": match_idx, "weight": weight, "n_hypotheses": n_keep,
            "candidates": candidates, "candidate_scores": cand_scores, "candidate_inliers": inl}


def distinct_hypotheses(T: torch.Tensor, score: torch.Tensor, k: int, min_shift: torch.Tensor) -> torch.Tensor:
    """Greedy non-maximum suppression over poses.

    T (B, H, 4, 4), score (B, H), min_shift (B,) metres -> (B, k) indices into H, best first:
    each next pick is the best-scoring hypothesis whose rotation differs by more than 10 degrees
    or translation by more than ``min_shift`` from every earlier pick (repeats the last pick when
    fewer than k differ)."""
    B, H = score.shape
    k = min(k, H)
    order = score.argsort(dim=1, descending=True, stable=True)
    picks = torch.zeros(B, k, dtype=torch.long, device=score.device)
    cos_limit = float(torch.cos(torch.deg2rad(torch.tensor(10.0))))
    R, t = T[..., :3, :3].reshape(B, H, 9), T[..., :3, 3]
    # (B, H, H): whether hypotheses i and j differ; cos of the angle of R_i^T R_j = (trace - 1) / 2
    cos = (R @ R.transpose(1, 2) - 1) / 2
    differ = ((cos < cos_limit) | (torch.cdist(t, t) > min_shift[:, None, None])).cpu().numpy()
    order = order.cpu().numpy()
    for b in range(B):
        chosen = [int(order[b, 0])]
        open_ = differ[b, chosen[0]].copy()     # (H,) differs from every pick so far
        while len(chosen) < k:
            left = np.flatnonzero(open_[order[b]])
            if len(left) == 0:
                break
            chosen.append(int(order[b, left[0]]))
            open_ &= differ[b, chosen[-1]]
        chosen += [chosen[-1]] * (k - len(chosen))
        picks[b] = torch.tensor(chosen, device=score.device)
    return picks


def fine_pose(scores: torch.Tensor, pts_q_aligned: torch.Tensor, pts_r: torch.Tensor,
              threshold: torch.Tensor, iters: int = 2) -> dict:
    """Weighted SVD on the fine correspondences, with ``iters`` rounds dropping the pairs whose
    residual exceeds ``threshold``.

    scores (B, Nq, Nr), pts_q_aligned (B, Nq, 3) query points already moved by the coarse pose,
    pts_r (B, Nr, 3), threshold (B,) metres -> dict with T_delta (B, 4, 4) (maps the aligned
    query into the reference frame), weight (B, Nq), match_idx (B, Nq), inliers (B, Nq) bool."""
    match_idx, weight = best_matches(scores)
    matched_r = gather_points(pts_r, match_idx)
    w = weight
    T = weighted_svd_torch(pts_q_aligned, matched_r, w)
    for _ in range(max(iters, 0)):
        dist = (transform(T, pts_q_aligned) - matched_r).norm(dim=-1)
        inl = dist < threshold[:, None]
        ok = inl.sum(dim=1) >= 3
        T_new = weighted_svd_torch(pts_q_aligned, matched_r, weight * inl)
        T = torch.where(ok[:, None, None], T_new, T)
    dist = (transform(T, pts_q_aligned) - matched_r).norm(dim=-1)
    return {"T_delta": T, "weight": weight, "match_idx": match_idx, "inliers": dist < threshold[:, None]}
